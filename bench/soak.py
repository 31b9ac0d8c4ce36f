"""Soak: a long lockstep run of the distributed runtime with many agent processes, watching
their memory.

    python bench/soak.py                                   # N = 50, 5000 ticks (several minutes)
    python bench/soak.py --smoke                           # N = 5, 300 ticks (the default suite's)
    make soak                                              # the full soak under pytest (marker soak)
    python bench/soak.py --agents 20 --ticks 2000 --json runs/soak.json
    python bench/soak.py --agents 100 --explore --preset paper --planner utility --spawn anywhere --ticks 3000

``--explore``: a real exploration run instead of the memory soak: the Algorithm 1 map as it is,
the chosen preset, planner and spawn, stopping at the preset's 80 % (``--ticks`` is the tick
limit). OK when it reached 80 %, no setpoint was missed and every process stopped cleanly;
the per-process RSS is reported the same way (maps fill, so RSS growth is expected there).

What it runs: ``swarm run --runtime distributed`` (:func:`swarm.launcher.run_distributed`),
lockstep, the cheapest controller (``--planner random``), lossless radio, small preset (256 x
256), on the Algorithm 1 map of ``--seed`` / ``--difficulty`` with its four corners walled off
(96 x 96 px each, a ``.npy`` map in the output directory): their interiors are out of sensor
range, so coverage stays below the preset's 80 % stop and the run lasts exactly ``--ticks``
(``scenario.json`` carries ``max_steps`` but not ``stop_coverage``).

What it measures, every ``--sample-every`` seconds: the resident memory (``VmRSS`` of
``/proc/PID/status``) of every process of the run (sim, radio, each agent), and the tick (the
sim's ``ctl/progress``).  Reported: ticks per second (the sim's own figure, and ticks over wall
time between warm-up and the end), missed setpoints (the sim's failsafe count: must be 0
without faults), and per process the RSS at the first sample after warm-up (``--warmup``
ticks, default 10 % of the run) against the last sample before the end, with the drift in %
(flat: within ``--max-drift``, default 10 %), and the growth per tick of a linear fit in
between.  Every process must stay flat, the sim included: it journals its per-tick record
(positions, velocities, accelerations, flags) to ``nodes/sim.journal`` at every checkpoint and
drops it from memory, rebuilding ``nodes/sim.npz`` from the journal at the end.  Exit code 0
when the run finished every tick, no failsafe happened and every process stayed within the
drift limit; 1 otherwise.

Prints a line per sample and a short summary; writes everything to ``--json`` (default
``OUT/soak.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CORNER = 96  # px walled off in each corner of the 256 x 256 map


def rss_kib(pid: int) -> int | None:
    """Resident set size of ``pid`` in KiB (``VmRSS``), None when the process is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def soak_map(out: Path, seed: int, difficulty: float) -> Path:
    """The run's map: Algorithm 1's small-preset map of ``seed`` with the corners walled off."""
    from swarm.scenario import build_grid, small_scenario

    grid = build_grid(small_scenario(n=1, seed=seed, difficulty=difficulty)).copy()
    c = CORNER
    grid[:c, :c] = grid[:c, -c:] = grid[-c:, :c] = grid[-c:, -c:] = True
    path = out / "soak_map.npy"
    np.save(path, grid)
    return path


class Sampler(threading.Thread):
    """Follows ``ctl/progress`` (a plain zenoh subscriber) and samples every process's RSS."""

    def __init__(self, out: Path, every: float, total_ticks: int, echo: bool = True) -> None:
        super().__init__(daemon=True)
        self.out, self.every, self.total, self.echo = out, every, total_ticks, echo
        self.tick = 0
        self.failsafe = 0
        self.samples: list[dict[str, Any]] = []
        self.stop = threading.Event()
        self.error: str | None = None

    def _procs(self) -> dict[str, int]:
        try:
            return {name: int(p["pid"]) for name, p in json.loads((self.out / "processes.json").read_text()).items()}
        except (OSError, ValueError, KeyError):
            return {}

    def run(self) -> None:
        try:
            self._run()
        except Exception as exc:  # reported in the summary, not a thread traceback
            self.error = f"{type(exc).__name__}: {exc}"

    def _run(self) -> None:
        from swarm.keys import Keys
        from swarm.nodes.common import node_config
        from swarm.transport import TransportSettings, open_session
        from swarm.wire.rejects import WireError
        from swarm.wire.runtime import decode_progress

        ep_path = self.out / "endpoints.json"
        while not ep_path.is_file() and not self.stop.is_set():
            time.sleep(0.1)
        if self.stop.is_set():
            return
        ep = json.loads(ep_path.read_text())
        keys = Keys(ep["run_id"])

        def on_progress(sample) -> None:
            try:
                p = decode_progress(sample.payload.to_bytes())
            except WireError:
                return
            if p.tick > self.tick:
                self.tick, self.failsafe = p.tick, p.failsafe

        t0 = time.monotonic()
        with open_session(node_config(TransportSettings(connect=tuple(ep["connect"]), listen=()))) as session:
            sub = session.declare_subscriber(keys.progress, on_progress)
            while not self.stop.is_set():
                procs = self._procs()
                rss = {name: rss_kib(pid) for name, pid in procs.items()}
                s = {"t": round(time.monotonic() - t0, 2), "tick": self.tick, "failsafe": self.failsafe,
                     "rss_kib": {k: v for k, v in rss.items() if v is not None}}
                self.samples.append(s)
                if self.echo:
                    agents = [v for k, v in s["rss_kib"].items() if k.startswith("agent-")]
                    print(f"[{s['t']:7.1f} s] tick {self.tick:5d}/{self.total}  failsafe {self.failsafe}  "
                          f"processes {len(s['rss_kib'])}  RSS sim {s['rss_kib'].get('sim', 0) / 1024:.0f} MiB, "
                          f"radio {s['rss_kib'].get('radio', 0) / 1024:.0f} MiB, agents "
                          f"{(np.mean(agents) if agents else 0) / 1024:.0f} MiB mean, total "
                          f"{sum(s['rss_kib'].values()) / 1024 ** 2:.2f} GiB", flush=True)
                self.stop.wait(self.every)
            sub.undeclare()


def analyse(samples: list[dict], warmup_tick: int, final_tick: int) -> dict[str, Any]:
    """RSS after warm-up (first sample at or past ``warmup_tick``) vs the last sample taken
    while the run still ticked (before ``final_tick``: after it the nodes write their results),
    per process; ticks/s in between."""
    warm = next((s for s in samples if s["tick"] >= warmup_tick), None)
    ending = [s for s in samples if warmup_tick <= s["tick"] < final_tick] or \
        [s for s in samples if s["tick"] >= warmup_tick]
    out: dict[str, Any] = {"warmup_sample": warm, "per_process": {}}
    if warm is None or not ending:
        return out
    per: dict[str, dict] = {}
    for name, base in warm["rss_kib"].items():
        last = next((s for s in reversed(ending) if name in s["rss_kib"]), None)
        if last is None:
            continue
        end = last["rss_kib"][name]
        pts = [(x["tick"], x["rss_kib"][name]) for x in ending if name in x["rss_kib"]]
        slope = float(np.polyfit(*zip(*pts), 1)[0]) * 1024 if len({t for t, _ in pts}) >= 2 else 0.0
        per[name] = {"warm_kib": base, "end_kib": end, "drift_pct": round(100.0 * (end - base) / base, 2),
                     "warm_tick": warm["tick"], "end_tick": last["tick"], "slope_bytes_per_tick": round(slope, 1)}
    out["per_process"] = per
    end_s = ending[-1]
    if end_s["t"] > warm["t"]:
        out["ticks_per_s_steady"] = round((end_s["tick"] - warm["tick"]) / (end_s["t"] - warm["t"]), 2)
    return out


def by_role(per: dict[str, dict]) -> dict[str, dict]:
    """Per role (sim, radio, agents): RSS after warm-up and at the end (MiB; agents: mean and
    max), and the largest |drift| in %."""
    roles: dict[str, dict] = {}
    for role, names in (("sim", ["sim"]), ("radio", ["radio"]),
                        ("agents", sorted((n for n in per if n.startswith("agent-")), key=lambda n: int(n[6:])))):
        rows = [per[n] for n in names if n in per]
        if not rows:
            continue
        warm = np.array([r["warm_kib"] for r in rows]) / 1024
        end = np.array([r["end_kib"] for r in rows]) / 1024
        drift = np.array([r["drift_pct"] for r in rows])
        roles[role] = {"processes": len(rows), "warm_mib_mean": round(float(warm.mean()), 1),
                       "end_mib_mean": round(float(end.mean()), 1), "warm_mib_max": round(float(warm.max()), 1),
                       "end_mib_max": round(float(end.max()), 1),
                       "max_abs_drift_pct": round(float(np.abs(drift).max()), 2),
                       "mean_drift_pct": round(float(drift.mean()), 2)}
    return roles


def run_soak(agents: int, ticks: int, out: Path, sample_every: float = 5.0, warmup: int | None = None,
             seed: int = 2, difficulty: float = 0.3, max_drift: float = 10.0, planner: str = "random",
             echo: bool = True, explore: bool = False, preset: str = "small", spawn: str = "centre") -> dict[str, Any]:
    """Run the soak (see the module doc) and return its report (also the JSON's content);
    ``explore``: the exploration run of the module doc instead."""
    from sim.config import get_preset
    from swarm.launcher import distributed_options, run_distributed
    from swarm.scenario import Scenario, spawn_from_arg

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if warmup is None:  # an exploration run may stop within seconds: compare from its first tick
        warmup = 1 if explore else max(1, ticks // 10)
    p = get_preset(preset).with_overrides(episode={"max_steps": ticks})
    sc = Scenario(preset=p, difficulty=difficulty, seed=seed, n_agents=agents, planner=planner,
                  map_path=None if explore else str(soak_map(out, seed, difficulty)), spawn=spawn_from_arg(spawn))
    opts = distributed_options(startup_timeout=900.0, run_timeout=max(600.0, ticks * 2.0), progress=False)
    sampler = Sampler(out, sample_every, ticks, echo=echo)
    sampler.start()
    t0 = time.monotonic()
    error: str | None = None
    metrics: dict[str, Any] = {}
    try:
        _, metrics, _, _ = run_distributed(sc, out, opts)
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}"
    finally:
        sampler.stop.set()
        sampler.join(10)
    wall = time.monotonic() - t0
    samples = sampler.samples
    dist = metrics.get("distributed", {})
    steps = int(metrics.get("steps", 0) or 0)
    ana = analyse(samples, warmup, ticks)
    per = ana.get("per_process", {})
    roles = by_role(per)
    max_drift_seen = max((abs(r["drift_pct"]) for r in per.values()), default=float("nan"))
    flat = [r for name, r in per.items() if name != "sim"]
    max_drift_flat = max((abs(r["drift_pct"]) for r in flat), default=float("nan"))
    failsafe = dist.get("failsafe")
    statuses = {"sim": dist.get("sim_status"), "radio": dist.get("radio_status"),
                **{f"agent-{k}": v for k, v in (dist.get("agent_status") or {}).items()}}
    clean = statuses["sim"] == "ok" and all(v in ("stopped", "ok") for k, v in statuses.items() if k != "sim")
    reached = metrics.get("t80_s") is not None
    if explore:
        ok = error is None and reached and clean and failsafe == 0 and bool(per) and len(per) == agents + 2
    else:
        ok = (error is None and steps == ticks and failsafe == 0 and bool(per) and len(per) == agents + 2
              and max_drift_seen <= max_drift)
    report = {
        "ok": ok, "error": error or sampler.error, "agents": agents, "ticks": ticks, "steps": steps, "planner": planner,
        "preset": preset, "spawn": spawn, "explore": explore, "t80_s": metrics.get("t80_s"), "clean_stop": clean,
        "statuses": statuses,
        "seed": seed, "difficulty": difficulty, "map": sc.map_path, "clock": "lockstep",
        "sample_every_s": sample_every, "warmup_tick": warmup, "wall_s": round(wall, 1),
        "ticks_per_s_sim": None if dist.get("ticks_per_s") is None else round(float(dist["ticks_per_s"]), 2),
            "ticks_per_s_steady": ana.get("ticks_per_s_steady"),
        "tick_ms_median": None if dist.get("tick_ms_median") is None else round(float(dist["tick_ms_median"]), 2), "failsafe": failsafe,
        "failsafe_per_robot": dist.get("failsafe_per_robot"), "lost_robots": dist.get("lost_robots"),
        "coverage": metrics.get("coverage"), "max_drift_limit_pct": max_drift,
        "max_abs_drift_pct": None if not per else round(max_drift_seen, 2),
        "max_abs_drift_pct_radio_agents": None if not flat else round(max_drift_flat, 2),
        "roles": roles,
        "per_process": per, "samples": samples,
    }
    return report


def summary_lines(r: dict[str, Any]) -> list[str]:
    kind = "exploration run" if r.get("explore") else "soak"
    lines = [f"{kind}: N={r['agents']} agents, {r['steps']}/{r['ticks']} ticks lockstep ({r['planner']}, "
             f"{r.get('preset', 'small')} preset, spawn {r.get('spawn', 'centre')}) in {r['wall_s']:.0f} s: "
             f"{'OK' if r['ok'] else 'FAILED'}" + (f" ({r['error']})" if r.get("error") else "")]
    if r.get("explore"):
        t80 = r.get("t80_s")
        lines.append(f"  reached 80 %: {'yes, T80 ' + format(t80, '.1f') + ' s' if t80 is not None else 'no'}; "
                     f"coverage {r.get('coverage')}; every process stopped cleanly: {r.get('clean_stop')}")
    lines.append(f"  ticks/s: {r['ticks_per_s_sim']} (sim), {r['ticks_per_s_steady']} (steady, after warm-up); "
                 f"tick median {r['tick_ms_median']} ms; failsafe (missed setpoints): {r['failsafe']}")
    for role, x in r["roles"].items():
        lines.append(f"  RSS {role:6s} ({x['processes']:2d}): after warm-up {x['warm_mib_mean']:.1f} MiB mean "
                     f"(max {x['warm_mib_max']:.1f}), end {x['end_mib_mean']:.1f} MiB mean (max {x['end_mib_max']:.1f}), "
                     f"drift mean {x['mean_drift_pct']:+.2f} %, max |drift| {x['max_abs_drift_pct']:.2f} %")
    lines.append(f"  max |RSS drift|: all processes {r['max_abs_drift_pct']} % (limit {r['max_drift_limit_pct']:g} %), "
                 f"radio + agents {r['max_abs_drift_pct_radio_agents']} %; warm-up tick "
                 f"{r['warmup_tick']}, {len(r['samples'])} samples")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=50)
    p.add_argument("--ticks", type=int, default=5000)
    p.add_argument("--smoke", action="store_true", help="N = 5, 300 ticks, a sample every 0.5 s")
    p.add_argument("--sample-every", type=float, default=None, metavar="S", help="seconds between samples (default 5)")
    p.add_argument("--warmup", type=int, default=None, metavar="TICKS",
                   help="ticks of warm-up (default 10 %% of the run; 1 with --explore)")
    p.add_argument("--max-drift", type=float, default=10.0, metavar="PCT", help="allowed RSS drift per process (%%)")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--difficulty", type=float, default=0.3)
    p.add_argument("--explore", action="store_true",
                   help="an exploration run to 80 %% on the generated map (see the module doc) instead of the soak")
    p.add_argument("--preset", default="small", choices=("small", "paper"))
    p.add_argument("--planner", default="random", help="controller of every agent (default random: the cheapest)")
    p.add_argument("--spawn", default=None,
                   help="centre, anywhere or a file of start positions (default: centre up to 50 robots, which is "
                        "what fits in the centre clearing, else anywhere)")
    p.add_argument("--out", default=None, metavar="DIR", help="run directory (default runs/soak or runs/soak-smoke)")
    p.add_argument("--json", default=None, metavar="FILE", help="report (default OUT/soak.json)")
    a = p.parse_args(argv)
    if a.smoke:
        a.agents, a.ticks = 5, 300
    every = a.sample_every if a.sample_every is not None else (0.5 if a.smoke else 5.0)
    if a.agents < 1 or a.ticks < 10 or every <= 0:
        print("soak: --agents >= 1, --ticks >= 10 and --sample-every > 0 please", file=sys.stderr)
        return 2
    out = Path(a.out or ("runs/soak-smoke" if a.smoke else "runs/soak"))
    print(f"soak: {a.agents} agents, {a.ticks} ticks, a sample every {every:g} s -> {out}", flush=True)
    spawn = a.spawn or ("centre" if a.agents <= 50 else "anywhere")
    report = run_soak(a.agents, a.ticks, out, sample_every=every, warmup=a.warmup, seed=a.seed,
                      difficulty=a.difficulty, max_drift=a.max_drift, planner=a.planner, explore=a.explore,
                      preset=a.preset, spawn=spawn)
    path = Path(a.json) if a.json else out / "soak.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
    for line in summary_lines(report):
        print(line)
    print(f"  report: {path}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
