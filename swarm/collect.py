"""A distributed run's results from the files its nodes wrote: what ``swarm run`` writes.

The sim, the radio and every agent write their results into ``RUN_DIR/nodes/`` when they stop
(``sim.npz`` / ``sim.json``, ``radio.npz`` / ``radio.json``, ``agent-K.npz`` / ``agent-K.json``).
:func:`collect_results` turns them into the embedded run's outputs: the metrics of
:meth:`agents.team.EmbeddedTeam.summary` rebuilt from the sim's per-tick record, the radio's
bytes per tick and the agents' final maps (accuracy = the collective fused obstacle map against
the ground truth within the collective fused exploration), plus a ``distributed`` section.

Two callers, one code path, so their ``metrics.json`` are the same:

* the local launcher (``swarm run --runtime distributed``), after it stopped its processes;
* ``swarm collect --run-dir DIR`` (:func:`collect_run`), e.g. the compose file's ``collector``
  service once the sim's container has finished, where no launcher exists.

What only the supervisor knew is read back from files it wrote (:func:`run_facts`): the run id
and hub endpoints from ``endpoints.json``, the exit code of every process from
``processes.json`` (the launcher writes them there at the end; a compose run has none, its
exit codes belong to the container runtime).
"""

from __future__ import annotations

import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .scenario import Scenario

__all__ = ["CollectError", "collect_results", "run_facts", "wait_for_results", "recorded_view", "collect_run",
           "CollectedRun"]


class CollectError(RuntimeError):
    """The run directory does not hold a finished run's results (the message says what is missing)."""


def _read_json(path: Path) -> Any:
    from .nodes.common import read_json

    return read_json(path)


_NPZ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)
"""What ``np.load`` of a truncated or corrupt ``.npz`` raises (numpy does not wrap them)."""


def _load_npz(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at ``path``; CollectError naming the file when it is
    unreadable (a node killed mid-write leaves a truncated one) or lacks a ``required`` array."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except _NPZ_ERRORS as exc:
        raise CollectError(f"{path} is unreadable ({exc.__class__.__name__}: {exc})") from None
    return _require(path, arrays, required)


def _require(path: Path, arrays: dict[str, np.ndarray], required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """``arrays`` (read from ``path``), or CollectError naming the ``required`` ones it lacks."""
    missing = [k for k in required if k not in arrays]
    if missing:
        raise CollectError(f"{path} lacks the array(s) {', '.join(missing)}")
    return arrays


def collect_results(out: Path, sc: Scenario, frame_every: int = 0, watch: int = 0):
    """(grid, metrics, curve, frames) from the files the nodes wrote into ``out/nodes``."""
    from agents import bitmaps
    from agents.team import Frame
    from sim.metrics import EpisodeRecorder

    nodes = Path(out) / "nodes"
    if not (nodes / "sim.npz").is_file():
        raise CollectError(f"the sim wrote no results ({nodes}/sim.npz missing; see {out}/logs/sim.log)")
    simz = _load_npz(nodes / "sim.npz", ("grid", "coverage", "moved", "obstacle_hit", "robot_hit", "self_exp"))
    simj = _read_json(nodes / "sim.json") or {}
    radj = _read_json(nodes / "radio.json") or {}
    grid = simz["grid"]
    h, w = grid.shape
    n = sc.n_agents
    bytes_at: dict[int, int] = {}
    if (nodes / "radio.npz").is_file():
        radz = _load_npz(nodes / "radio.npz", ("tick", "bytes"))
        bytes_at = dict(zip(radz["tick"].tolist(), radz["bytes"].tolist()))
    cfg = sc.preset
    rec = EpisodeRecorder(n, cfg.world.dt, horizon_s=cfg.episode.max_steps * cfg.world.dt)
    steps = len(simz["coverage"])
    for k in range(steps):
        rec.record(float(simz["coverage"][k]), simz["moved"][k], simz["obstacle_hit"][k], simz["robot_hit"][k],
                   bytes_sent=int(bytes_at.get(k, 0)))
    agent_frame_keys = ("ticks", "targets", "self_obs", "self_exp") if frame_every else ()
    agents: dict[int, dict] = {}
    agent_json: dict[int, dict] = {}
    for r in range(n):
        if (nodes / f"agent-{r}.npz").is_file():
            agents[r] = _load_npz(nodes / f"agent-{r}.npz", ("fused_obs", "fused_exp", *agent_frame_keys))
            agent_json[r] = _read_json(nodes / f"agent-{r}.json") or {}
    wq = bitmaps.words_per_row(w)
    fused_obs = np.zeros((h, wq), np.uint64)
    fused_exp = np.zeros((h, wq), np.uint64)
    for a in agents.values():
        fused_obs |= a["fused_obs"][0]
        fused_exp |= a["fused_exp"][0]
    metrics = rec.summary(ground=grid, obstacles=bitmaps.unpack(fused_obs, w), explored=bitmaps.unpack(fused_exp, w),
                          self_exp=bitmaps.unpack(simz["self_exp"], w))
    metrics["rejected_messages"] = int(sum(sum(j.get("mind_rejected", {}).values()) for j in agent_json.values()))
    metrics["radio"] = radj.get("totals", {})
    metrics["rejected_commands"] = int(simj.get("rejected_commands", 0)) + int(
        sum(j.get("nonfinite_setpoints", 0) for j in agent_json.values()))
    metrics["distributed"] = {
        "clock": simj.get("clock"), "stop_reason": simj.get("stop_reason"), "sim_status": simj.get("status"),
        "ticks_per_s": simj.get("ticks_per_s"), "tick_ms_median": simj.get("tick_ms_median"),
        "failsafe": simj.get("failsafe"), "failsafe_per_robot": simj.get("failsafe_per_robot"),
        "lost_robots": simj.get("lost_robots", []), "events": simj.get("events", []),
        "missing_maps": [r for r in range(n) if r not in agents],
        "agent_status": {r: j.get("status") for r, j in agent_json.items()},
        "radio_status": radj.get("status"),
        "rejects": {"sim": simj.get("rejects", {}), "radio": radj.get("rejects", {}),
                    **{f"agent-{r}": j.get("rejects", {}) for r, j in agent_json.items()}},
        "wire_bytes_out": int(simj.get("bytes_out", 0)) + int(radj.get("bytes_out", 0))
        + int(sum(j.get("bytes_out", 0) for j in agent_json.values())),
        "faults_applied": len(radj.get("faults_applied", [])),
        "restarts": (_read_json(Path(out) / "restarts.json") or {}).get("events", []),
        "agent_restarts": {r: j.get("restarts", 0) for r, j in agent_json.items()},
        "restored_tick": {r: j.get("restored_tick") for r, j in agent_json.items() if j.get("restarts")},
    }
    frames = []
    if frame_every and len(simz.get("frame_tick", [])):
        _require(nodes / "sim.npz", simz, ("pos", "frame_union", "frame_pos"))
        targets = {r: dict(zip(a["ticks"].tolist(), a["targets"])) for r, a in agents.items()}
        wa = agents.get(watch)
        snaps = dict(zip(wa["snap_ticks"].tolist(), wa["snaps"])) if wa is not None and "snaps" in wa else {}
        zero = np.zeros((h, w), bool)

        def tgt(k: int) -> np.ndarray:
            out_t = np.array(simz["pos"][min(k, steps)], dtype=np.float64)
            for r, t in targets.items():
                if k in t:
                    out_t[r] = t[k]
            return out_t

        def four(planes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            a, b, c, d = (bitmaps.unpack(p, w) for p in planes)
            return a, b, c, d

        for i, k in enumerate(simz["frame_tick"].tolist()):
            s = snaps.get(k)
            maps = four(s[j] for j in range(4)) if s is not None else (zero, zero, zero, zero)
            frames.append(Frame(k, bitmaps.unpack(simz["frame_union"][i], w), simz["frame_pos"][i], tgt(k), maps))
        if wa is not None:
            final = four(wa[name][0] for name in ("fused_obs", "fused_exp", "self_obs", "self_exp"))
            last = int(wa["ticks"][-1]) if len(wa["ticks"]) else 0
            frames.append(Frame(steps, bitmaps.unpack(fused_exp, w), simz["pos"][-1], tgt(last), final))
    return grid, metrics, list(rec.curve), frames


def run_facts(run_dir: Path) -> dict[str, Any]:
    """What the supervisor adds to ``metrics["distributed"]``, from its files: the exit code
    per process (``processes.json``; empty when none was written, as in a compose run), the run
    id and the sim's and the radio's listen endpoints (``endpoints.json``; None in client mode)."""
    run_dir = Path(run_dir)
    procs = _read_json(run_dir / "processes.json") or {}
    ep = _read_json(run_dir / "endpoints.json") or {}
    return {
        "processes": {name: p.get("returncode") for name, p in procs.items() if isinstance(p, dict)},
        "run_id": ep.get("run_id"),
        "hub": ep.get("hub"),
        "radio_hub": ep.get("radio"),
    }


def wait_for_results(run_dir: Path, n_agents: int, timeout: float) -> list[str]:
    """Wait up to ``timeout`` seconds for the sim's, the radio's and every agent's final files
    (each writes them when it stops, a little after the sim); returns the ones still missing.

    Written atomically (``*.npz`` first, then ``*.json``), so a file that is there is whole."""
    nodes = Path(run_dir) / "nodes"
    wanted = ["sim.json", "radio.json"] + [f"agent-{r}.json" for r in range(n_agents)]
    end = time.monotonic() + max(0.0, float(timeout))
    while True:
        missing = [name for name in wanted if not (nodes / name).is_file()]
        if not missing or time.monotonic() >= end:
            return missing
        time.sleep(0.2)


def recorded_view(run_dir: Path, n_agents: int) -> tuple[int, int | None]:
    """(frame_every flag, watched robot) of what the nodes recorded: animation frames are
    there when the sim kept ``frame_tick`` (``--frame-every``), and the watched robot is the
    one agent that kept map snapshots (``--snapshot-every``); None when none did."""
    nodes = Path(run_dir) / "nodes"
    try:
        with np.load(nodes / "sim.npz") as simz:
            frames = int("frame_tick" in simz.files and len(simz["frame_tick"]) > 0)
    except _NPZ_ERRORS:  # collect_results names the unreadable file
        frames = 0
    for r in range(n_agents):
        try:
            with np.load(nodes / f"agent-{r}.npz") as z:
                if "snaps" in z.files:
                    return frames, r
        except _NPZ_ERRORS:
            continue
    return frames, None


@dataclass(frozen=True)
class CollectedRun:
    """What :func:`collect_run` wrote and what it could not find."""

    out: Path
    metrics: dict
    missing: list[str]
    watch: int


def collect_run(run_dir: Path, out: Path | None = None, watch: int | None = None, wait_s: float = 0.0) -> CollectedRun:
    """Write ``metrics.json``, ``scenario.json``, ``coverage.png`` and ``animation.gif`` (when
    the sim recorded frames) into ``out`` (default: ``run_dir``), as ``swarm run`` does.

    ``watch``: the robot whose maps the animation shows (default: the one that recorded them).
    ``wait_s``: how long to wait for node files still being written.  ``wall_s`` is the sim's
    own run time (the launcher's figure is the whole command's, which no file records)."""
    from .episode import write_outputs

    run_dir = Path(run_dir)
    try:
        sc = Scenario.from_file(run_dir / "scenario.json")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CollectError(f"{run_dir} is not a run directory: cannot read scenario.json ({exc})") from None
    missing = wait_for_results(run_dir, sc.n_agents, wait_s)
    if "sim.json" in missing or not (run_dir / "nodes" / "sim.npz").is_file():
        raise CollectError(f"the sim of {run_dir} has not finished: no {run_dir}/nodes/sim.npz / sim.json yet")
    frame_every, recorded = recorded_view(run_dir, sc.n_agents)
    if watch is not None and not 0 <= watch < sc.n_agents:
        raise CollectError(f"--watch {watch} names no robot (robots are 0..{sc.n_agents - 1})")
    view = watch if watch is not None else (recorded if recorded is not None else 0)
    grid, metrics, curve, frames = collect_results(run_dir, sc, frame_every=frame_every, watch=view)
    metrics["distributed"].update(run_facts(run_dir))
    metrics["wall_s"] = (_read_json(run_dir / "nodes" / "sim.json") or {}).get("wall_s")
    metrics["runtime"] = "distributed"
    target = Path(out) if out is not None else run_dir
    write_outputs(target, sc, grid, metrics, curve, frames, view)
    return CollectedRun(target, metrics, missing, view)

