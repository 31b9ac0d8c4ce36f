"""Embedded runtime speed: ms per tick by phase and ticks/s for N robots, lossless codec.

Measures the whole tick and, in the same run, its phases (sensing, self maps, Algorithm 2,
decoding, fusion, target selection, navigation, share/encode, kinematics, radio), so the
figures are comparable.  Real time is 10 ticks/s (dt = 0.1 s): the goal for N = 20 on the
paper preset is < 25 ms, and N = 100 should run at >= 2x real time (<= 50 ms).

A last table puts the runs side by side with each phase's ms per robot: a phase whose ms per
robot grows with N grows faster than linearly.  The first tick (the planners' first choices
for every robot, the caches filling) and building the team are timed on their own.

With several planners (``--planner utility,learned-shield``) every team runs the same map and
seed and a table gives each planner's time per tick as a ratio to the first one's.

    python bench/embedded.py --preset paper --agents 10,20 --ticks 300
    python bench/embedded.py --runs paper:20,paper:50,paper:100,small:100,small:500 --spawn anywhere --ticks 40
    python bench/embedded.py --preset small --agents 5,20 --planner utility,learned-shield,learned
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

# (label, depth): phases in print order; a deeper phase is part of the one above it.
PHASES: list[tuple[str, int]] = [
    ("sensing", 0),
    ("self maps", 0),
    ("inbox (radio pop)", 0),
    ("integrate", 0),
    ("alg2 choose", 1),
    ("decode", 1),
    ("fusion", 1),
    ("planning", 0),
    ("target selection", 1),
    ("navigation", 1),
    ("share", 0),
    ("encode", 1),
    ("kinematics", 0),
    ("radio schedule", 0),
    ("metrics", 0),
]


class PhaseTimer:
    """Time per phase label (``clock``: CPU time of this thread by default), accumulated by
    wrapping the callables a tick makes."""

    def __init__(self, clock: Callable[[], float] = time.thread_time) -> None:
        self.clock = clock
        self.sec: dict[str, float] = defaultdict(float)
        self._undo: list[Callable[[], None]] = []
        self.labels: set[str] = set()

    def wrap(self, obj: Any, name: str, label: str) -> None:
        fn = getattr(obj, name)
        had_own = isinstance(obj, type(time)) or name in getattr(obj, "__dict__", {})
        sec = self.sec
        self.labels.add(label)
        clock = self.clock

        def wrapper(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                sec[label] += clock() - t0

        setattr(obj, name, wrapper)
        self._undo.append((lambda: setattr(obj, name, fn)) if had_own else (lambda: delattr(obj, name)))

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()


def parse_runs(args: argparse.Namespace) -> list[tuple[str, int]]:
    """``--runs paper:20,small:500`` or every ``--agents`` on ``--preset``."""
    if args.runs:
        out = []
        for item in args.runs.split(","):
            preset, _, n = item.strip().partition(":")
            out.append((preset, int(n)))
        return out
    return [(args.preset, int(x)) for x in args.agents.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--agents", default="10,20")
    ap.add_argument("--runs", default="", help="preset:N pairs, e.g. paper:20,paper:100,small:500 (overrides --preset/--agents)")
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--planner", default="utility", help="planner or comma-separated planners (the first is the baseline)")
    ap.add_argument("--spawn", default="centre", help="centre|anywhere|FILE (robots beyond ~50 need anywhere)")
    ap.add_argument("--difficulty", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="what the phases and the tables measure: CPU time (robust on a loaded machine) or wall time")
    args = ap.parse_args()

    from agents import mind as mind_mod
    from agents import team as team_mod
    from agents.codec import LosslessCodec
    from agents.team import EmbeddedTeam
    from sim.config import get_preset
    from swarm.scenario import Scenario, build_grid, make_controller, spawn_from_arg

    spawn = spawn_from_arg(args.spawn)
    planners = [p.strip() for p in args.planner.split(",") if p.strip()]
    runs = parse_runs(args)
    print(f"planner {args.planner}, spawn {args.spawn}, d={args.difficulty}, seed {args.seed}, "
          f"{args.ticks} ticks after {args.warmup} warm-up (the first tick timed apart)")
    table: dict[tuple[str, int, str], float] = {}
    per_phase: dict[tuple[str, int, str], dict[str, float]] = {}
    first: dict[tuple[str, int, str], tuple[float, float]] = {}
    for (preset_name, n), planner in [(r, p) for r in runs for p in planners]:
        preset = get_preset(preset_name)
        sc = Scenario(preset=preset, difficulty=args.difficulty, seed=args.seed, n_agents=n, planner=planner, spawn=spawn)
        t_build = time.perf_counter()
        team = EmbeddedTeam(build_grid(sc), preset, n, make_controller(sc), LosslessCodec(), seed=args.seed, spawn=spawn)
        t_build = time.perf_counter() - t_build
        timer = PhaseTimer(time.thread_time if args.clock == "cpu" else time.perf_counter)
        timer.wrap(team_mod.sensing, "observe", "sensing")
        timer.wrap(team.minds, "sense", "self maps")
        timer.wrap(team.minds, "integrate", "integrate")
        timer.wrap(mind_mod, "choose_neighbours", "alg2 choose")
        timer.wrap(team.minds._cache, "decode", "decode")
        timer.wrap(team.minds._cache, "decode_soft", "decode")
        timer.wrap(mind_mod, "fuse_packed", "fusion")
        timer.wrap(mind_mod, "fuse_soft", "fusion")
        timer.wrap(team.controller, "act", "planning")
        for part, name, label in (("planner", "choose", "target selection"), ("navigator", "accelerate", "navigation")):
            if hasattr(team.controller, part):
                timer.wrap(getattr(team.controller, part), name, label)
        timer.wrap(team.minds, "share", "share")
        timer.wrap(team.codec, "encode", "encode")
        timer.wrap(team_mod.kinematics, "step", "kinematics")
        timer.wrap(team.radio, "schedule", "radio schedule")
        timer.wrap(team.radio, "pop_due", "inbox (radio pop)")
        timer.wrap(team.recorder, "record", "metrics")
        try:
            t0 = timer.clock()
            team.step()
            first[preset_name, n, planner] = (timer.clock() - t0, t_build)
            for _ in range(max(0, args.warmup - 1)):
                team.step()
            timer.sec.clear()
            t0, c0 = time.perf_counter(), time.thread_time()
            for _ in range(args.ticks):
                team.step()
            total, cpu = time.perf_counter() - t0, time.thread_time() - c0
        finally:
            timer.restore()
        wall_ms, cpu_ms = 1000 * total / args.ticks, 1000 * cpu / args.ticks
        ms = cpu_ms if args.clock == "cpu" else wall_ms
        key = (preset_name, n, planner)
        table[key] = ms
        phases = {label: 0.0 for label in timer.labels}
        phases.update({label: 1000 * s / args.ticks for label, s in timer.sec.items()})
        phases["total"] = ms
        phases["other"] = ms - sum(phases.get(label, 0.0) for label, depth in PHASES if depth == 0)
        per_phase[key] = phases
        # CPU time is what the tick costs; wall time also counts waiting for a shared core.
        print(f"\n{planner} {preset_name} N={n}: {wall_ms:.2f} ms/tick wall, {cpu_ms:.2f} ms/tick CPU, "
              f"{1000 / ms:.1f} ticks/s by {args.clock} time ({100 / ms:.2f}x real time), coverage {team.coverage:.1%} "
              f"at tick {team.tick}; first tick {1000 * first[key][0]:.0f} ms, building the team "
              f"{1000 * first[key][1]:.0f} ms")
        print(f"    {'phase (' + args.clock + ')':24s} {'ms/tick':>9} {'ms/robot':>9} {'share':>6}")
        for label, depth in PHASES + [("other", 0), ("total", 0)]:
            if label in phases:
                v = phases[label]
                print(f"    {'  ' * depth + label:24s} {v:9.2f} {v / n:9.4f} {v / ms:6.1%}")
    if len(runs) > 1:
        for planner in planners:
            keys = [(p, n, planner) for p, n in runs]
            print(f"\n{planner}: {args.clock} ms per tick (ms per robot) by phase; the first tick ({args.clock}) and the "
                  "build (wall) in ms")
            heads = [f"{p}:{n}" for p, n, _ in keys]
            print(f"{'phase':22s}" + "".join(f"{h:>20}" for h in heads))
            for label, depth in PHASES + [("other", 0), ("total", 0)]:
                cells = []
                for k in keys:
                    got = per_phase[k].get(label)
                    cells.append(f"{got:8.2f} ({got / k[1]:7.4f})" if got is not None else "-")
                print(f"{'  ' * depth + label:22s}" + "".join(f"{c:>20}" for c in cells))
            print(f"{'first tick':22s}" + "".join(f"{1000 * first[k][0]:>20.0f}" for k in keys))
            print(f"{'build':22s}" + "".join(f"{1000 * first[k][1]:>20.0f}" for k in keys))
            print(f"{'ticks/s (' + args.clock + ')':22s}" + "".join(f"{1000 / table[k]:>20.1f}" for k in keys))
    if len(planners) > 1:
        base = planners[0]
        print(f"\nms per tick ({args.clock}), and the ratio to {base} in this run:")
        print(f"{'run':>12}  " + "  ".join(f"{p:>22}" for p in planners))
        for p, n in runs:
            cells = [f"{table[p, n, q]:8.1f} ms ({table[p, n, q] / table[p, n, base]:5.2f}x)" for q in planners]
            print(f"{p + ':' + str(n):>12}  " + "  ".join(f"{c:>22}" for c in cells))


if __name__ == "__main__":
    main()
