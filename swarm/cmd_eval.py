"""``swarm eval``: the paper's evaluation protocol, the same seeds for every planner.

- ``swarm eval grid``: Tables 3-4 (time and summed distance to 80 %, mean and std over
  seeded episodes) for N x d, per planner, with Fig. 10-12 style plots.
- ``swarm eval noise``: Fig. 16 (final map accuracy over trust beta x noise sigma); with
  ``--paired`` also the mean fused-map accuracy during contact, and with ``--sensor-fp`` /
  ``--sensor-fn`` the same grid again under imperfect sensors (``docs/noise_grid.md``).
- ``swarm eval unfamiliar``: Sec. 7.2 (handcrafted maps), per planner.
- ``swarm eval autoencoder``: held-out reconstruction metrics of weights files
  (:mod:`swarm.cmd_eval_ae`).
- ``swarm eval navigation``: navigation policy files side by side on held-out worlds
  (:mod:`swarm.cmd_eval_nav`).
- ``swarm eval results``: the learned policy's page (``docs/results.md``), see
  :mod:`swarm.cmd_results`.

Episode e of a cell uses run seed ``--seed + e``: the map, the spawns and the radio draws
depend only on it, so every planner meets the same worlds.  Episodes run in parallel worker
processes (``--workers``), or as Ray tasks with ``--executor ray [--address A]``
(:mod:`swarm.executors`; the same numbers either way); results are simulated times, never wall clock (the protocol:
:mod:`swarm.evaluation`).  ``--spawn`` (default ``centre``, the paper's setting) applies to every
episode; every episode's start positions are checked before the first one runs.
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from .args import add_spawn_arg, difficulty_list, float_list, int_list, nonneg_int, positive_int, preset_name, sensor_rate
from .cmd_eval_ae import register_autoencoder_eval
from .cmd_eval_faults import register_faults_eval
from .cmd_eval_nav import register_navigation_eval
from .cmd_results import register_results
from .errors import UsageError
from .evaluation import aggregate, check_spawns, mean_curve, run_all, seeded_scenarios
from .executors import Executor, add_executor_args, uses_executor
from .noise_paired import run_paired_episode
from .scenario import CODECS, Scenario, planner_list

__all__ = ["register", "main_grid", "main_noise", "main_unfamiliar"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluation sweeps (paper Tables 3-5)", description=__doc__)
    esub = p.add_subparsers(dest="eval_command", required=True, metavar="SWEEP")

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--preset", type=preset_name, default="small")
        q.add_argument("--episodes", type=positive_int, default=10, help="seeded episodes per cell")
        q.add_argument("--seed", type=nonneg_int, default=0, help="first episode's run seed")
        q.add_argument("--max-steps", type=positive_int, default=None, help="tick limit (default: the preset's 9000)")
        q.add_argument("--workers", type=positive_int, default=max(1, min(2, os.cpu_count() or 1)),
                       help="parallel episodes: local processes, or the CPUs of a local Ray instance")
        add_executor_args(q)
        q.add_argument("--codec", choices=CODECS, default="lossless")
        add_spawn_arg(q)
        q.add_argument("--no-robot-sensing", dest="robot_sensing", action="store_false",
                       help="robots know each other only through the radio (the paper's model); by default the "
                            "range sensor also reports the other robots within Rs")
        q.add_argument("--out", required=True)

    g = esub.add_parser("grid", help="time and distance to 80 %% over N x d (Tables 3-4)")
    g.add_argument("--planner", type=planner_list, default=["frontier", "utility"], help="comma-separated planners")
    g.add_argument("--agents", type=int_list, default=[1, 5, 10, 15, 20])
    g.add_argument("--difficulty", type=difficulty_list, default=[0.1, 0.2, 0.3, 0.4])
    common(g)
    g.set_defaults(func=main_grid)

    n = esub.add_parser("noise", help="final map accuracy over beta x sigma (Fig. 16)")
    n.add_argument("--planner", type=planner_list, default=["utility"])
    n.add_argument("--beta", type=float_list, default=[0.1, 0.3, 0.5, 0.7, 0.9])
    n.add_argument("--sigma", type=float_list, default=[0.0, 0.001, 0.002, 0.003, 0.004])
    n.add_argument("--agents", type=positive_int, default=10)
    n.add_argument("--difficulty", type=difficulty_list, default=[0.35])
    n.add_argument("--paired", action="store_true",
                   help="one episode per sigma and seed, driven with --drive-beta; every beta fuses the same "
                        "deliveries beside it (removes the trajectory's share of the differences; see swarm/noise_paired.py)")
    n.add_argument("--drive-beta", type=float, default=None, help="trust of the minds that drive a paired episode (default: the preset's)")
    n.add_argument("--sensor-fp", type=sensor_rate, default=0.0, metavar="R",
                   help="also run the grid with imperfect sensors: free cells read as obstacles at this rate")
    n.add_argument("--sensor-fn", type=sensor_rate, default=0.0, metavar="R",
                   help="also run the grid with imperfect sensors: obstacle cells read as free at this rate")
    common(n)
    n.set_defaults(func=main_noise, codec="latent")

    u = esub.add_parser("unfamiliar", help="handcrafted unfamiliar maps (Sec. 7.2)")
    u.add_argument("--planner", type=planner_list, default=["frontier", "utility"])
    u.add_argument("--agents", type=int_list, default=[10])
    common(u)
    u.set_defaults(func=main_unfamiliar)

    register_results(esub, common)
    register_faults_eval(esub, common)
    register_autoencoder_eval(esub)
    register_navigation_eval(esub)


def _markdown_table(title: str, rows: list, cols: list, cell) -> str:
    head = "| N / d | " + " | ".join(f"{c:.2f}" for c in cols) + " |"
    sep = "|" + "---|" * (len(cols) + 1)
    body = [f"| {r} | " + " | ".join(cell(r, c) for c in cols) + " |" for r in rows]
    return "\n".join([f"**{title}**", "", head, sep, *body, ""])


@uses_executor
def main_grid(args: argparse.Namespace, executor: Executor) -> int:
    from .plots import plot_curves, plot_grid_tables

    out = Path(args.out)
    md = [f"# Exploration grid: preset `{args.preset}`, {args.episodes} episodes per cell, seeds "
          f"{args.seed}..{args.seed + args.episodes - 1}", ""]
    summary = {}
    cells = [lambda s, n=n, d=d: replace(s, n_agents=n, difficulty=d) for n in args.agents for d in args.difficulty]
    check_spawns(seeded_scenarios(args, args.planner[0], cells))
    for planner in args.planner:
        results = run_all(seeded_scenarios(args, planner, cells), executor, out / planner, f"eval {planner}")
        table = aggregate(results, ("n_agents", "difficulty"))
        summary[planner] = {f"{n},{d}": v for (n, d), v in table.items()}
        with open(out / planner / "table.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["planner", "N", "d", "episodes", "reached_80", "time_mean_s", "time_std_s", "distance_mean_px", "distance_std_px",
                        "collisions_mean", "accuracy_mean", "curve_area_mean", "overlap_mean", "bytes_per_robot_s_mean"])
            for (n, d), v in sorted(table.items()):
                w.writerow([planner, n, d, v["episodes"], v["reached"], f"{v['time_mean']:.2f}", f"{v['time_std']:.2f}",
                            f"{v['distance_mean']:.1f}", f"{v['distance_std']:.1f}", f"{v['collisions_mean']:.2f}",
                            f"{v['accuracy_mean']:.4f}", f"{v['curve_area_mean']:.4f}", f"{v['overlap_mean']:.3f}",
                            f"{v['bytes_per_robot_s_mean']:.0f}"])
        md.append(f"## {planner}\n")
        md.append(_markdown_table("Average time (s) to 80 % (limit counts as the time limit)", args.agents, args.difficulty,
                                  lambda n, d, table=table: f"{table[(n, d)]['time_mean']:.2f} ± {table[(n, d)]['time_std']:.2f}"))
        md.append(_markdown_table("Average summed distance (px)", args.agents, args.difficulty,
                                  lambda n, d, table=table: f"{table[(n, d)]['distance_mean']:.0f} ± {table[(n, d)]['distance_std']:.0f}"))
        md.append(_markdown_table("Episodes reaching 80 %", args.agents, args.difficulty,
                                  lambda n, d, table=table: f"{table[(n, d)]['reached']}/{table[(n, d)]['episodes']}"))
        plot_grid_tables(table, args.agents, args.difficulty, out / planner, planner)
        by_n: dict[int, list] = {}
        for r in results:
            by_n.setdefault(r["scenario"]["n_agents"], []).append(r["curve"])
        plot_curves({f"N={n}": mean_curve(c) for n, c in sorted(by_n.items())}, 0.1, out / planner / "coverage_curves.png",
            f"{planner}: mean coverage")
    (out / "results.md").write_text("\n".join(md) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print("\n".join(md))
    print(f"-> {out / 'results.md'}")
    return 0


@uses_executor
def main_noise(args: argparse.Namespace, executor: Executor) -> int:
    from sim.config import get_preset

    out = Path(args.out)
    for b in args.beta + ([args.drive_beta] if args.drive_beta is not None else []):
        if not 0.0 <= b <= 1.0:
            raise UsageError(f"trust beta must lie in [0, 1], got {b}")
    # Exact sensors always; the imperfect ones beside them when a rate is given.
    sensors = [(0.0, 0.0)] + ([(args.sensor_fp, args.sensor_fn)] if args.sensor_fp or args.sensor_fn else [])

    def world(fp: float, fn: float) -> dict:
        return {"sensor_fp": fp, "sensor_fn": fn}

    cells: list[Callable[..., Scenario]]
    if args.paired:
        drive = args.drive_beta if args.drive_beta is not None else get_preset(args.preset).mind.trust
        cells = [lambda s, sg=sg, d=d, fp=fp, fn=fn: replace(
                     s, n_agents=args.agents, difficulty=d,
                     preset=s.preset.with_overrides(mind={"trust": drive}, radio={"noise_sigma": sg}, world=world(fp, fn)))
                 for fp, fn in sensors for sg in args.sigma for d in args.difficulty]
        episode = functools.partial(run_paired_episode, betas=list(args.beta))
        how = f"paired (driven with beta={drive:g}, every beta fused on the same deliveries)"
    else:
        cells = [lambda s, b=b, sg=sg, d=d, fp=fp, fn=fn: replace(
                     s, n_agents=args.agents, difficulty=d,
                     preset=s.preset.with_overrides(mind={"trust": b}, radio={"noise_sigma": sg}, world=world(fp, fn)))
                 for fp, fn in sensors for b in args.beta for sg in args.sigma for d in args.difficulty]
        episode, how = None, "one episode per cell (the paper's protocol)"
    md = [f"# Noise test: accuracy over beta x sigma, N={args.agents}, d={args.difficulty}, codec {args.codec}, "
          f"{args.episodes} episodes, {how}", ""]
    check_spawns(seeded_scenarios(args, args.planner[0], cells))
    rows: list[list] = []
    for planner in args.planner:
        results = run_all(seeded_scenarios(args, planner, cells), executor, out / planner, f"noise {planner}", episode)
        acc: dict[tuple, list] = {}
        contact: dict[tuple, list] = {}
        for r in results:
            sc = r["scenario"]
            sigma, sensor = sc["radio"]["noise_sigma"], (sc.get("sensor_fp", 0.0), sc.get("sensor_fn", 0.0))
            if args.paired:
                for b, a in r["paired_accuracy"].items():
                    acc.setdefault((sensor, float(b), sigma), []).append(a)
                for b, a in r["contact_accuracy"].items():
                    if a is not None:
                        contact.setdefault((sensor, float(b), sigma), []).append(a)
            else:
                acc.setdefault((sensor, sc["trust"], sigma), []).append(r["accuracy"])
        for fp, fn in sensors:
            exact = fp == 0.0 and fn == 0.0
            label = "exact sensors" if exact else f"imperfect sensors (fp {fp:g}, fn {fn:g})"
            tag = "" if exact else f"_fp{fp:g}_fn{fn:g}"
            measures = [("final", "final collective map accuracy", acc)]
            if args.paired:
                measures.append(("contact", "mean fused-map accuracy during contact", contact))
            for key, title, values in measures:
                grid, spread = _noise_table(values, (fp, fn), args.beta, args.sigma)
                if key == "final" and exact:  # the file earlier pages link to
                    with open(out / planner / "accuracy.csv", "w", newline="") as f:
                        w = csv.writer(f)
                        w.writerow(["beta"] + [f"sigma={s:g}" for s in args.sigma])
                        for b, row in zip(args.beta, grid):
                            w.writerow([b] + [f"{v:.5f}" for v in row])
                for b, row, sd in zip(args.beta, grid, spread):
                    rows.extend([planner, fp, fn, key, b, sg, f"{v:.6f}", f"{e:.6f}"] for sg, v, e in zip(args.sigma, row, sd))
                md.append(f"## {planner}: {title}, {label}\n\n| beta / sigma | " + " | ".join(f"{s:g}" for s in args.sigma) + " |")
                md.append("|" + "---|" * (len(args.sigma) + 1))
                for b, row, sd in zip(args.beta, grid, spread):
                    md.append(f"| {b:g} | " + " | ".join(f"{100 * v:.3f} % ± {100 * e:.3f}" for v, e in zip(row, sd)) + " |")
                md.append("")
                if len(args.beta) >= 2 and len(args.sigma) >= 2 and np.isfinite(grid).all():
                    name = "accuracy_contour" if key == "final" else "contact_contour"
                    _noise_contour(grid, args.sigma, args.beta, f"{title.capitalize()}\n({planner}, {label})",
                                   out / planner / f"{name}{tag}.png")
    with open(out / "grid.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["planner", "sensor_fp", "sensor_fn", "measure", "beta", "sigma", "accuracy_mean", "accuracy_std"])
        w.writerows(rows)
    (out / "results.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


def _noise_table(values: dict, sensor: tuple, betas: list[float], sigmas: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (beta rows x sigma columns) of ``values`` keyed ``(sensor, beta, sigma)``; NaN where empty."""
    got = [[values.get((sensor, float(b), s), []) for s in sigmas] for b in betas]
    mean = np.array([[np.mean(v) if v else np.nan for v in row] for row in got])
    return mean, np.array([[np.std(v) if v else np.nan for v in row] for row in got])


def _noise_contour(grid: np.ndarray, sigmas: list[float], betas: list[float], title: str, path: Path) -> None:
    """A Fig. 16-style contour of accuracy (%) over sigma (x) and beta (y)."""
    from .plots import plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=110)
    cs = ax.contourf(sigmas, betas, 100 * grid, levels=12, cmap="viridis")
    fig.colorbar(cs, ax=ax, label="accuracy (%)")
    ax.set_xlabel("noise sigma")
    ax.set_ylabel("trust beta")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@uses_executor
def main_unfamiliar(args: argparse.Namespace, executor: Executor) -> int:
    from sim.unfamiliar import UNFAMILIAR_KINDS

    out = Path(args.out)
    cells = [lambda s, n=n, k=k: replace(s, n_agents=n, unfamiliar=k) for n in args.agents for k in UNFAMILIAR_KINDS]
    md = [f"# Unfamiliar maps: preset `{args.preset}`, {args.episodes} episodes per kind", ""]
    check_spawns(seeded_scenarios(args, args.planner[0], cells))
    for planner in args.planner:
        results = run_all(seeded_scenarios(args, planner, cells), executor, out / planner, f"unfamiliar {planner}")
        table = aggregate(results, ("n_agents", "unfamiliar"))
        md.append(f"## {planner}\n\n| N | map kind | time to 80 % (s) | distance (px) | reached |\n|---|---|---|---|---|")
        for (n, k), v in sorted(table.items()):
            md.append(f"| {n} | {k} | {v['time_mean']:.1f} ± {v['time_std']:.1f} | {v['distance_mean']:.0f} | "
                      f"{v['reached']}/{v['episodes']} |")
        md.append("")
    (out / "results.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0
