"""``swarm eval navigation``: navigation policy files side by side on the same held-out worlds.

    swarm eval navigation --weights policies/weights/nav_small.zip,runs/ft/nav_ft.zip \\
        --seeds 90101-90112 --shield --teacher --workers 2 --out runs/nav_cmp.md

Each file flies the same worlds (the results page's protocol: every target set in a world's
first ``--ticks`` ticks is followed to its end; :func:`policies.sac.evaluation.evaluate_navigation`),
alone and, with ``--shield``, behind the safety shield; ``--teacher`` adds the classical
navigator.  Per row: targets, arrived, collided (the paper's rule), timeouts, mean ticks to
arrive, mean return and, behind the shield, the share of actions it replaced.  Choose seeds
that no training run used for its own model selection (the trainers evaluate on 90001-90003).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .args import positive_int, preset_name, seed_range
from .errors import UsageError
from .evaluation import map_in_workers, nav_job

__all__ = ["register_navigation_eval", "main_navigation"]


def register_navigation_eval(esub: argparse._SubParsersAction) -> None:
    n = esub.add_parser("navigation", help="navigation policy files side by side on the same held-out worlds")
    n.add_argument("--weights", required=True, help="comma-separated navigation policy files (.zip)")
    n.add_argument("--preset", type=preset_name, default="small")
    n.add_argument("--seeds", type=seed_range, default=seed_range("90101-90112"), help="worlds (default 90101-90112)")
    n.add_argument("--ticks", type=positive_int, default=800, help="ticks in which targets are counted (default 800)")
    n.add_argument("--shield", action="store_true", help="also fly each file behind the safety shield")
    n.add_argument("--teacher", action="store_true", help="also fly the classical navigator (the teacher)")
    n.add_argument("--workers", type=positive_int, default=1)
    n.add_argument("--out", default=None, help="also write the table (.md) or the records (.json)")
    n.set_defaults(func=main_navigation)


def main_navigation(args: argparse.Namespace) -> int:
    import json

    from tqdm import tqdm

    from policies.sac.evaluation import merge_navigation_evals

    files = [w.strip() for w in str(args.weights).split(",") if w.strip()]
    for f in files:
        if not Path(f).is_file() or not Path(f).with_suffix(".json").is_file():
            raise UsageError(f"--weights: {f} is not a policy file with its .json beside it")
    rows: list[tuple[str, str, str | None]] = []  # (label, row kind, file)
    for f in files:
        rows.append((f, "learned", f))
        if args.shield:
            rows.append((f"{f} + shield", "learned + shield", f))
    if args.teacher:
        rows.append(("teacher (PathNavigator)", "teacher (PathNavigator)", files[0]))
    jobs = [(args.preset, kind, int(s), int(args.ticks), f) for _, kind, f in rows for s in args.seeds]
    done = []
    with tqdm(total=len(jobs), desc="navigation worlds", unit="world") as bar:
        for ev in map_in_workers(nav_job, jobs, int(args.workers)):
            done.append(ev)
            bar.update(1)
    merged = {}
    for i, (label, _, _) in enumerate(rows):
        k = len(args.seeds)
        merged[label] = merge_navigation_evals(done[i * k:(i + 1) * k])
    lines = [f"worlds {args.seeds[0]}-{args.seeds[-1]} ({len(args.seeds)}), targets counted in the first {args.ticks} ticks\n",
             "| policy | targets | arrived | collided | timeout | ticks to arrive | return | shield replaced |",
             "|---|---|---|---|---|---|---|---|"]
    for label, ev in merged.items():
        fin = ev["finished"]
        tta = ev["mean_ticks_to_arrive"]
        tta_text = "-" if tta is None else f"{tta:.0f}"
        lines.append(f"| {label} | {fin} | {ev['success_rate']:.1%} | {ev['collision_rate']:.1%} | "
                     f"{ev['timeout'] / fin if fin else 0:.1%} | {tta_text} | {ev['mean_return']:.2f} | "
                     f"{ev['shielded_share']:.1%} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(merged, indent=1, default=float) + "\n" if out.suffix == ".json" else table + "\n")
        print(f"wrote {out}")
    best = max(merged.items(), key=lambda kv: kv[1]["success_rate"] - 2 * kv[1]["collision_rate"])
    print(f"best by arrived - 2 x collided: {best[0]} ({best[1]['success_rate']:.1%} arrived, {best[1]['collision_rate']:.1%} collided)")
    return 0
