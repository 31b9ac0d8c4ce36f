"""A choice policy trained on one preset, flown on another preset's worlds beside cost-utility.

The candidate-choice head's features are dimensionless (fractions, costs over Rs, the relative
cost), so a scorer trained on the small preset's 256 px maps can be flown on the paper preset's
512 px ones.  Every world is flown by both planners on the same seed (run seeds from
``--first-seed``, none of them a training, validation or results-page seed); the script prints
each world's ticks to 80 % and the geometric-mean speed-up.

    python bench/choice_transfer.py --weights policies/weights/choice_small.json --preset paper --per-cell 3
"""

from __future__ import annotations

import argparse
import math
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from tqdm import tqdm

from policies.choice import load_scorer
from policies.choice_episodes import run_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default="policies/weights/choice_small.json")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--agents", default="5,10", help="team sizes, comma-separated")
    ap.add_argument("--difficulty", default="0.2,0.4", help="Algorithm 1's d values, comma-separated")
    ap.add_argument("--per-cell", type=int, default=3, help="worlds per (N, d) cell")
    ap.add_argument("--first-seed", type=int, default=30000)
    ap.add_argument("--max-steps", type=int, default=9000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    scorer, _ = load_scorer(args.weights)
    cells = [(int(n), float(d)) for n in args.agents.split(",") for d in args.difficulty.split(",")]
    tasks = [{"seed": args.first_seed + k, "n_agents": n, "difficulty": d}
             for k, (n, d) in enumerate([c for c in cells for _ in range(args.per_cell)])]
    jobs = [{"task": t, "preset": args.preset, "max_steps": args.max_steps, "hidden": scorer.hidden, "theta": theta}
            for t in tasks for theta in (None, [float(x) for x in scorer.theta])]
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as ex:
        res = list(tqdm(ex.map(run_task, jobs), total=len(jobs), unit="episode", desc=f"{args.preset} worlds"))
    logs = []
    print(f"{'seed':>6} {'N':>3} {'d':>5} {'cost-utility':>13} {'choice':>8}   (ticks to 80 %; - = not reached)")
    for u, c in zip(res[::2], res[1::2]):
        t = u["task"]
        print(f"{t['seed']:>6} {t['n_agents']:>3} {t['difficulty']:>5} {u['t80'] or '-':>13} {c['t80'] or '-':>8}")
        a = u["t80"] or args.max_steps
        b = c["t80"] or args.max_steps
        logs.append(math.log(a / b))
    print(f"\nchoice policy {args.weights} on {len(logs)} {args.preset} worlds: geometric-mean speed-up over cost-utility "
          f"x{math.exp(sum(logs) / len(logs)):.3f}; faster on {sum(x > 0 for x in logs)}, slower on {sum(x < 0 for x in logs)}")


if __name__ == "__main__":
    main()
