"""``swarm eval faults``: how exploration degrades under communication faults, per planner.

Every planner meets the same seeded worlds (:mod:`swarm.evaluation`) once without faults (the
``none`` level, always first) and once per fault level.  A level is a fault scenario file
(``--faults FILE[,FILE]``, :mod:`swarm.faultplan`) or one value of a sweep (``--sweep
loss=0.3,0.6,0.9``: one event at ``--sweep-from`` setting that key, lifted at
``--sweep-until`` when given).  Episodes run embedded, so radio events land exactly on their
tick and a level's numbers are reproducible bit for bit.

Writes to ``--out``: ``report.md`` (a table per level and planner: T80, final coverage, map
accuracy, collisions, bytes, deliveries and drops by reason), ``coverage.png`` (mean coverage
curves, one panel per level, its fault windows shaded), ``sweep.png`` with a sweep (T80 and
accuracy against the swept value), ``summary.json`` and ``episodes.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.radio import COUNTERS, LinkFaults

from .args import difficulty_list, positive_int
from .errors import UsageError
from .evaluation import check_spawns, episode_time, mean_curve, run_all, seeded_scenarios
from .executors import Executor, uses_executor
from .faultplan import FaultPlan, FaultPlanError, load_fault_plan, parse_fault_plan
from .scenario import Scenario, planner_list

__all__ = ["register_faults_eval", "main_faults", "FaultLevel", "sweep_levels", "fault_windows", "SWEEP_KEYS"]

SWEEP_KEYS = ("loss", "noise", "latency", "bandwidth", "channel")
"""Radio keys a ``--sweep`` can vary (the fault file's names and units)."""


@dataclass(frozen=True)
class FaultLevel:
    """One row group of the report: a name and the plan its episodes run (None: no faults)."""

    name: str
    plan: FaultPlan | None
    value: float | None = None
    """The swept value (sweeps only)."""


def _sweep_value(key: str, text: str) -> float | int:
    try:
        v = float(text)
    except ValueError:
        raise UsageError(f"--sweep {key}: {text!r} is not a number") from None
    return int(v) if key == "latency" and v.is_integer() else v


def sweep_levels(spec: str, start: int, until: int | None) -> list[FaultLevel]:
    """The levels of ``--sweep KEY=V1,V2,...``: one plan per value, the key set at tick
    ``start`` (and the radio cleared at ``until`` when given); every value validated as a
    fault file's would be (one line naming the sweep otherwise)."""
    key, sep, values = spec.partition("=")
    key = key.strip()
    if not sep or key not in SWEEP_KEYS:
        raise UsageError(f"--sweep {spec!r}: expected KEY=V1,V2,... with KEY one of {', '.join(SWEEP_KEYS)}")
    words = [w.strip() for w in values.split(",") if w.strip()]
    if not words:
        raise UsageError(f"--sweep {spec!r}: no values")
    if until is not None and until <= start:
        raise UsageError(f"--sweep-until {until} must be after --sweep-from {start}")
    levels = []
    for w in words:
        v = _sweep_value(key, w)
        events: list[dict[str, Any]] = [{"tick": start, key: v}]
        if until is not None:
            events.append({"tick": until, "clear": True})
        name = f"{key}={w}"
        levels.append(FaultLevel(name, parse_fault_plan({"event": events}, f"--sweep {name}"), float(v)))
    return levels


def fault_windows(plan: FaultPlan | None, limit: int) -> list[tuple[int, int]]:
    """``[(first, end), ...]`` ticks (end exclusive, at most ``limit``) during which the radio
    runs with some fault in force, from the plan's radio events."""
    if plan is None:
        return []
    windows: list[tuple[int, int]] = []
    start: int | None = None
    for t, f in sorted(plan.radio_schedule().items()):
        faulty = f != LinkFaults()
        if faulty and start is None:
            start = t
        elif not faulty and start is not None:
            windows.append((start, t))
            start = None
    if start is not None:
        windows.append((start, limit))
    return [(a, min(b, limit)) for a, b in windows if a < limit]


def _levels(args: argparse.Namespace, n_agents: int, max_steps: int) -> list[FaultLevel]:
    levels = [FaultLevel("none", None)]
    for path in args.faults or []:
        plan = load_fault_plan(path, n_agents, max_steps, "embedded")
        levels.append(FaultLevel(Path(path).stem, plan))
    if args.sweep:
        levels += sweep_levels(args.sweep, args.sweep_from, args.sweep_until)
    if len(levels) == 1:
        raise UsageError("give --faults FILE[,FILE] or --sweep KEY=V1,V2,... (the report compares them with no faults)")
    names = [lv.name for lv in levels]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise UsageError(f"two fault levels are both named {dup[0]!r}: rename one of the files")
    for lv in levels:
        if lv.plan is not None:
            try:
                lv.plan.check(n_agents, max_steps, "embedded")
            except FaultPlanError as exc:
                raise UsageError(str(exc)) from None
    return levels


def _cell(results: list[dict]) -> dict[str, Any]:
    """Mean figures of one (level, planner) cell's episodes."""
    times = np.array([episode_time(r) for r in results])
    radio = {k: float(np.mean([r.get("radio", {}).get(k, 0) for r in results]))
             for k in (*COUNTERS, "dropped_bandwidth", "dropped_channel")}
    return {
        "episodes": len(results), "reached": int(sum(r.get("t80_s") is not None for r in results)),
        "t80_mean": float(times.mean()), "t80_std": float(times.std()),
        "coverage_mean": float(np.mean([r["coverage"] for r in results])),
        "accuracy_mean": float(np.mean([r["accuracy"] for r in results])),
        "collisions_robot_mean": float(np.mean([r.get("collisions_robot", 0) for r in results])),
        "collisions_obstacle_mean": float(np.mean([r.get("collisions_obstacle", 0) for r in results])),
        "bytes_per_robot_s_mean": float(np.mean([r["bytes_sent_per_robot_s"] for r in results])),
        "radio_mean": radio,
    }


def _si(v: float) -> str:
    return f"{v / 1000:.1f} k" if v >= 1000 else f"{v:.0f}"


def report_markdown(command: str, levels: list[FaultLevel], planners: list[str], table: dict[tuple[str, str], dict],
                    notes: str = "") -> str:
    """The report's markdown: the command, then one table row per level and planner."""
    head = ("| faults | planner | T80 (s) | reached 80 % | final coverage | map accuracy | collisions robot / obstacle "
            "| bytes / robot / s | delivered | dropped: loss / range / fault / bandwidth / channel |")
    lines = ["# Degradation under communication faults", "", f"Written by `{command}`.", "",
             "Means per episode over the same seeded worlds for every level and planner; T80 counts the time limit "
             "for an episode that never reached 80 %. Drops are per episode, by the radio's reason.", ""]
    if notes:
        lines += [notes.strip(), ""]
    lines += [head, "|" + "---|" * 10]
    for lv in levels:
        for p in planners:
            c = table[(lv.name, p)]
            r = c["radio_mean"]
            drops = " / ".join(_si(r[k]) for k in ("dropped_loss", "dropped_range", "dropped_fault",
                                                         "dropped_bandwidth", "dropped_channel"))
            lines.append(f"| {lv.name} | {p} | {c['t80_mean']:.1f} ± {c['t80_std']:.1f} | {c['reached']}/{c['episodes']} "
                         f"| {c['coverage_mean']:.3f} | {c['accuracy_mean']:.4f} | {c['collisions_robot_mean']:.1f} / "
                         f"{c['collisions_obstacle_mean']:.1f} | {_si(c['bytes_per_robot_s_mean'])} "
                         f"| {_si(r['delivered'])} | {drops} |")
    lines.append("")
    return "\n".join(lines)


def _plot_coverage(levels: list[FaultLevel], planners: list[str], curves: dict[tuple[str, str], np.ndarray],
                   dt: float, stop: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(levels))
    rows = math.ceil(len(levels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False, sharey=True)
    limit = max(len(c) for c in curves.values())
    for ax, lv in zip(axes.flat, levels):
        for a, b in fault_windows(lv.plan, limit):
            ax.axvspan(a * dt, b * dt, color="tab:red", alpha=0.12, lw=0)
        for p in planners:
            c = curves[(lv.name, p)]
            ax.plot(np.arange(len(c)) * dt, c, label=p)
        ax.axhline(stop, color="grey", lw=0.8, ls="--")
        ax.set_title(lv.name + ("  (shaded: faults)" if lv.plan is not None else ""), fontsize=9)
        ax.set_xlabel("time (s)")
        ax.set_ylim(0, 1)
    for ax in axes[:, 0]:
        ax.set_ylabel("explored fraction")
    for ax in list(axes.flat)[len(levels):]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_sweep(key: str, levels: list[FaultLevel], planners: list[str], table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    swept = [lv for lv in levels if lv.value is not None]
    xs = [lv.value for lv in swept]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    for p in planners:
        t = [table[(lv.name, p)]["t80_mean"] for lv in swept]
        s = [table[(lv.name, p)]["t80_std"] for lv in swept]
        a1.errorbar(xs, t, yerr=s, marker="o", capsize=3, label=p)
        a2.plot(xs, [table[(lv.name, p)]["accuracy_mean"] for lv in swept], marker="o", label=p)
        a1.axhline(table[("none", p)]["t80_mean"], ls=":", lw=0.8, color=a1.lines[-1].get_color())
    a1.set_xlabel(key)
    a1.set_ylabel("T80 (s), dotted: no faults")
    a2.set_xlabel(key)
    a2.set_ylabel("map accuracy")
    a1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def register_faults_eval(esub: argparse._SubParsersAction, common: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add ``swarm eval faults`` (``common``: the flags every sweep shares)."""
    f = esub.add_parser("faults", help="degradation report: planners under fault files or a loss/latency/bandwidth sweep",
                        description=__doc__)
    f.add_argument("--planner", type=planner_list, default=["utility"], help="comma-separated planners")
    f.add_argument("--faults", type=lambda s: [w for w in s.split(",") if w], default=None, metavar="FILE[,FILE]",
                   help="fault scenario files, one level each (see scenarios/)")
    f.add_argument("--sweep", default=None, metavar="KEY=V1,V2,...",
                   help=f"one level per value of a radio key ({', '.join(SWEEP_KEYS)}), set at --sweep-from")
    f.add_argument("--sweep-from", type=int, default=0, metavar="TICK", help="tick the swept value lands on")
    f.add_argument("--sweep-until", type=int, default=None, metavar="TICK",
                   help="tick the radio is cleared again (default: the fault lasts to the end)")
    f.add_argument("--agents", type=positive_int, default=5)
    f.add_argument("--difficulty", type=difficulty_list, default=[0.3], help="one difficulty")
    f.add_argument("--notes", default=None, metavar="FILE", help="markdown put under the report's header")
    common(f)
    f.set_defaults(func=main_faults)


def _command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this report (its flags as parsed, defaults included)."""
    words = ["swarm eval faults", f"--preset {args.preset}", f"--planner {','.join(args.planner)}"]
    if args.faults:
        words.append(f"--faults {','.join(args.faults)}")
    if args.sweep:
        words.append(f"--sweep {args.sweep} --sweep-from {args.sweep_from}")
        if args.sweep_until is not None:
            words.append(f"--sweep-until {args.sweep_until}")
    words += [f"--agents {args.agents}", f"--difficulty {args.difficulty[0]:g}", f"--episodes {args.episodes}",
              f"--seed {args.seed}"]
    if args.max_steps is not None:
        words.append(f"--max-steps {args.max_steps}")
    words += [f"--codec {args.codec}", f"--out {args.out}"]
    return " ".join(words)


@uses_executor
def main_faults(args: argparse.Namespace, executor: Executor) -> int:
    if len(args.difficulty) != 1:
        raise UsageError(f"--difficulty: give one value for a degradation report, got {len(args.difficulty)}")
    if args.sweep_from < 0:
        raise UsageError(f"--sweep-from must be a tick >= 0, got {args.sweep_from}")
    probe = seeded_scenarios(args, args.planner[0], [lambda s: s])[0]
    max_steps = probe.preset.episode.max_steps
    if args.sweep_from >= max_steps:
        raise UsageError(f"--sweep-from {args.sweep_from} is past the run's last tick {max_steps - 1}")
    levels = _levels(args, args.agents, max_steps)
    notes = Path(args.notes).read_text() if args.notes else ""
    out = Path(args.out)
    d = float(args.difficulty[0])

    def cell(plan: FaultPlan | None) -> Callable[[Scenario], Scenario]:
        return lambda s: replace(s, n_agents=args.agents, difficulty=d, faults=plan)

    scenarios: list[Scenario] = []
    index: list[tuple[str, str]] = []
    for lv in levels:
        for p in args.planner:
            for sc in seeded_scenarios(args, p, [cell(lv.plan)]):
                scenarios.append(sc)
                index.append((lv.name, p))
    check_spawns(scenarios)
    results = run_all(scenarios, executor, out, f"faults ({len(levels)} levels x {len(args.planner)} planners)")
    groups: dict[tuple[str, str], list[dict]] = {}
    for key, r in zip(index, results):
        groups.setdefault(key, []).append(r)
    table = {key: _cell(rs) for key, rs in groups.items()}
    curves = {key: mean_curve([r["curve"] for r in rs]) for key, rs in groups.items()}

    command = _command_line(args)
    (out / "report.md").write_text(report_markdown(command, levels, args.planner, table, notes))
    _plot_coverage(levels, args.planner, curves, probe.preset.world.dt, probe.preset.episode.stop_coverage,
                   out / "coverage.png")
    if args.sweep:
        _plot_sweep(args.sweep.split("=")[0], levels, args.planner, table, out / "sweep.png")
    summary = {"levels": [{"name": lv.name, "value": lv.value, "plan": None if lv.plan is None else lv.plan.to_json(),
                           "windows": fault_windows(lv.plan, max_steps)} for lv in levels],
               "cells": [{"faults": k[0], "planner": k[1], **v} for k, v in table.items()]}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for lv in levels:
        line = ", ".join(f"{p} T80 {table[(lv.name, p)]['t80_mean']:.1f} s ({table[(lv.name, p)]['reached']}/"
                         f"{table[(lv.name, p)]['episodes']})" for p in args.planner)
        print(f"{lv.name}: {line}")
    print(f"wrote {out / 'report.md'}, {out / 'coverage.png'}")
    return 0
