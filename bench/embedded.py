"""Embedded runtime speed: ms per tick and ticks/s for N robots on a preset, lossless codec.

Measures the whole tick (sensing, self maps, Algorithm 2, decoding, fusion, planning,
kinematics, radio) and, in the same run, its parts, so the figures are comparable.
Real time is 10 ticks/s (dt = 0.1 s): the goal for N = 20 on the paper preset is < 25 ms.
With several planners (``--planner utility,learned-shield``) every team runs the same map and
seed and a last table gives each planner's time per tick as a ratio to the first one's,
measured in the same run.

    python bench/embedded.py --preset paper --agents 10,20 --ticks 300
    python bench/embedded.py --preset small --agents 5,20 --planner utility,learned-shield,learned
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--agents", default="10,20")
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--planner", default="utility", help="planner or comma-separated planners (the first is the baseline)")
    ap.add_argument("--difficulty", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    from agents import team as team_mod
    from agents.codec import LosslessCodec
    from agents.team import EmbeddedTeam
    from sim.config import get_preset
    from swarm.scenario import Scenario, build_grid, make_controller

    preset = get_preset(args.preset)
    planners = [p.strip() for p in args.planner.split(",") if p.strip()]
    original_sense, original_step = team_mod.sensing.sense, team_mod.kinematics.step
    print(f"preset {args.preset} ({preset.world.size}x{preset.world.size}), planner {args.planner}, d={args.difficulty}, "
          f"{args.ticks} ticks after {args.warmup} warm-up")
    table: dict[tuple[int, str], float] = {}
    for n, planner in [(int(x), p) for x in args.agents.split(",") for p in planners]:
        sc = Scenario(preset=preset, difficulty=args.difficulty, seed=args.seed, n_agents=n, planner=planner)
        team = EmbeddedTeam(build_grid(sc), preset, n, make_controller(sc), LosslessCodec(), seed=args.seed)
        # Time the parts by wrapping the calls the tick makes (same run, same state).
        parts: dict[str, float] = defaultdict(float)

        def timed(obj, name, label, parts=parts):
            fn = getattr(obj, name)

            def wrapper(*a, **k):
                t0 = time.perf_counter()
                try:
                    return fn(*a, **k)
                finally:
                    parts[label] += time.perf_counter() - t0
            setattr(obj, name, wrapper)

        timed(team.minds, "sense", "self maps")
        timed(team.minds, "integrate", "alg2+decode+fusion")
        timed(team.minds, "share", "encode")
        timed(team.controller, "act", "planner+navigator")
        timed(team_mod.kinematics, "step", "kinematics")
        timed(team.radio, "schedule", "radio")
        timed(team_mod.sensing, "sense", "sensing")
        for _ in range(args.warmup):
            team.step()
        parts.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.ticks):
            team.step()
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        ms = 1000 * total / args.ticks
        # CPU time is what the tick costs; wall time also counts waiting for a shared core.
        table[n, planner] = ms
        print(f"{planner} N={n:3d}: {ms:7.2f} ms/tick wall, {1000 * cpu / args.ticks:7.2f} ms/tick CPU  "
              f"{args.ticks / total:7.1f} ticks/s  ({100 / ms:.1f}x real time)  "
              f"coverage {team.coverage:.1%} at tick {team.tick}")
        for label, sec in sorted(parts.items(), key=lambda kv: -kv[1]):
            print(f"        {label:20s} {1000 * sec / args.ticks:7.2f} ms/tick")
        team_mod.sensing.sense, team_mod.kinematics.step = original_sense, original_step
    if len(planners) > 1:
        base = planners[0]
        print(f"\nms per tick (wall), and the ratio to {base} in this run:")
        print(f"{'N':>4}  " + "  ".join(f"{p:>22}" for p in planners))
        for n in sorted({k[0] for k in table}):
            cells = [f"{table[n, p]:8.1f} ms ({table[n, p] / table[n, base]:5.2f}x)" for p in planners]
            print(f"{n:>4}  " + "  ".join(f"{c:>22}" for c in cells))


if __name__ == "__main__":
    main()
