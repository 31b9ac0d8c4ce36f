"""A distributed run's MCAP recording, merged from the files its nodes wrote (``swarm run
--runtime distributed --mcap FILE``; the launcher calls :func:`write_distributed_mcap` after
its processes stopped).

No node writes MCAP and no process listens to the run for it: the sim's per-tick record
(``nodes/sim.npz``: positions, velocities, coverage), the radio's counters per tick
(``nodes/radio.npz``: ``tick_totals``), every agent's targets per tick and map snapshots every
``map_every`` ticks (``nodes/agent-K.npz``; the launcher passes ``--snapshot-every``) and the
faults the radio applied (``nodes/radio.json``) already hold everything, in simulated time.
The messages and their order are those of :class:`swarm.mcap_record.EmbeddedRecorder`, so a
lockstep run gives the embedded run's messages.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .mcap_record import MAP_EVERY, McapLog, faults_timeline_events, run_metadata
from .scenario import Scenario

__all__ = ["write_distributed_mcap", "snapshot_every", "radio_tick_arrays"]

_PLANES = ("fused_obs", "fused_exp", "self_obs", "self_exp")


def snapshot_every(map_every: int, frame_every: int = 0, watched: bool = False) -> int:
    """Ticks between an agent's map snapshots when the run records MCAP every ``map_every``
    ticks: the watched robot of an animation (``frame_every`` > 0) also needs the frame
    ticks, so it snapshots every gcd of the two."""
    if watched and frame_every:
        return math.gcd(int(map_every), int(frame_every))
    return int(map_every)


def radio_tick_arrays(totals_per_tick: dict[int, dict[str, int]]) -> dict[str, np.ndarray]:
    """What the radio node adds to ``nodes/radio.npz``: ``tick_totals_tick`` (T,) int64, the
    counter names ``tick_totals_names`` (C,) str and ``tick_totals`` (T, C) int64, the run's
    totals after scheduling each tick."""
    ticks = sorted(totals_per_tick)
    names = sorted({k for t in ticks for k in totals_per_tick[t]})
    table = np.asarray([[int(totals_per_tick[t].get(k, 0)) for k in names] for t in ticks], np.int64)
    return {"tick_totals_tick": np.asarray(ticks, np.int64), "tick_totals_names": np.asarray(names, dtype=str),
            "tick_totals": table.reshape(len(ticks), len(names))}


def _load(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write_distributed_mcap(run_dir: Path, sc: Scenario, path: Path, map_every: int = MAP_EVERY) -> dict[str, int]:
    """Write the MCAP file ``path`` of the distributed run in ``run_dir`` (its nodes stopped);
    returns the message count per topic.  A robot that was lost has no waypoints or maps for
    the ticks it did not act on; a radio that kept no per-tick counters gives no
    ``/radio/stats`` messages."""
    nodes = Path(run_dir) / "nodes"
    simz = _load(nodes / "sim.npz")
    if simz is None:
        raise FileNotFoundError(f"{nodes}/sim.npz missing: the sim wrote no results")
    radz = _load(nodes / "radio.npz") or {}
    n = sc.n_agents
    grid = simz["grid"]
    steps = len(simz["coverage"])
    every = max(1, int(map_every))
    targets: dict[int, dict[int, np.ndarray]] = {}
    snaps: dict[int, dict[int, np.ndarray]] = {}
    final: dict[int, tuple[int, tuple]] = {}
    for r in range(n):
        a = _load(nodes / f"agent-{r}.npz")
        if a is None:
            continue
        targets[r] = dict(zip(a["ticks"].tolist(), a["targets"]))
        if "snaps" in a:
            snaps[r] = {t: s for t, s in zip(a["snap_ticks"].tolist(), a["snaps"]) if t % every == 0}
        if len(a["ticks"]):
            final[r] = (int(a["ticks"][-1]), tuple(a[p][0] for p in _PLANES))
    radio_at: dict[int, dict[str, int]] = {}
    if "tick_totals" in radz:
        names = [str(s) for s in radz["tick_totals_names"]]
        for t, row in zip(radz["tick_totals_tick"].tolist(), radz["tick_totals"]):
            radio_at[int(t)] = dict(zip(names, (int(v) for v in row)))
    log = McapLog(path, n, sc.preset.world.dt, grid.shape, metadata=run_metadata(sc))
    log.grid("/world/map", 0, grid, np.ones_like(grid, bool))
    pos, vel = simz["pos"], simz["vel"]
    for k in range(steps):
        for r in range(n):
            log.robot_state(k, r, pos[k, r], vel[k, r])
            t = targets.get(r, {}).get(k)
            if t is not None:
                log.waypoint(k, r, t)
        log.coverage(k, float(simz["coverage"][k]))
        if k in radio_at:
            log.radio(k, radio_at[k])
        if k % every == 0:
            for r in range(n):
                s = snaps.get(r, {}).get(k)
                if s is not None:
                    log.maps(k, r, (s[0], s[1], s[2], s[3]))
    for r in range(n):  # the maps after each robot's last tick, when not recorded already
        if r in final and final[r][0] % every != 0:
            log.maps(final[r][0], r, final[r][1])
    timeline = faults_timeline_events(Path(run_dir))
    if timeline is not None:
        for e in timeline:
            log.fault(int(e["tick"]), e, "timeline")
    else:
        radj = json.loads((nodes / "radio.json").read_text()) if (nodes / "radio.json").is_file() else {}
        for rec in radj.get("faults_applied", []):
            if "faults" in rec:
                log.fault(int(rec["applied_from_tick"]), {"faults": rec["faults"]}, "radio")
    return log.close()
