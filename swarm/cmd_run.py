"""``swarm run``: one exploration episode, embedded (one process) or distributed (processes).

Writes into ``--out DIR``: ``metrics.json``, ``scenario.json``, ``coverage.png`` and
``animation.gif`` (the ground map with explored cells and robots beside one robot's four
maps, like the paper's Fig. 8).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tqdm import tqdm

from .args import add_scenario_args, nonneg_int, positive_int
from .errors import UsageError
from .scenario import CODECS, PLANNERS, Scenario, build_grid, make_codec, make_controller, scenario_from_args

__all__ = ["register", "run_embedded", "write_outputs", "SCENARIO_OPTIONS"]

SCENARIO_OPTIONS = ("preset", "difficulty", "seed", "map", "unfamiliar", "loss", "latency", "noise", "trust",
                    "line_of_sight", "planner", "agents", "codec", "max_steps")
"""The options a ``scenario.json`` fixes (:meth:`swarm.scenario.Scenario.to_dict`)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run one exploration episode", description=__doc__)
    p.add_argument("--runtime", choices=("embedded", "distributed"), default="embedded")
    p.add_argument("--planner", choices=PLANNERS, default="utility")
    p.add_argument("--agents", type=positive_int, default=10, help="number of robots N (>= 1)")
    p.add_argument("--codec", choices=CODECS, default="lossless", help="how self maps travel on the radio")
    p.add_argument("--max-steps", type=positive_int, default=None, help="tick limit (default: the preset's 9000)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--frame-every", type=nonneg_int, default=None, help="ticks between animation frames (0: no animation)")
    p.add_argument("--watch", type=nonneg_int, default=0, help="robot whose four maps the animation shows")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="re-run the scenario a run wrote (RUN_DIR/scenario.json): it replaces the scenario options "
                        "(preset, map, seed, radio, planner, agents, codec, max steps), which must not be given too")
    add_scenario_args(p)
    try:
        from .launcher import add_distributed_args
    except ImportError:
        pass
    else:
        add_distributed_args(p)
    p.set_defaults(func=main, scenario_defaults={d: p.get_default(d) for d in SCENARIO_OPTIONS})


def _frame_every(args: argparse.Namespace, sc: Scenario) -> int:
    if args.frame_every is not None:
        return args.frame_every
    # About 60 frames over a typical episode (T80 is a few hundred seconds).
    return max(10, sc.preset.episode.max_steps // 300)


def run_embedded(sc: Scenario, frame_every: int = 0, watch: int = 0, progress: bool = True):
    """Run ``sc`` in one process; returns (team, metrics)."""
    from agents.team import EmbeddedTeam

    grid = build_grid(sc)
    team = EmbeddedTeam(grid, sc.preset, sc.n_agents, make_controller(sc), make_codec(sc), seed=sc.seed,
                        frame_every=frame_every, watch=watch)
    limit = sc.preset.episode.max_steps
    with tqdm(total=limit, desc=f"{sc.planner} N={sc.n_agents}", unit="tick", disable=not progress, leave=False) as bar:
        def tick(k: int, cov: float) -> None:
            bar.update(1)
            if k % 25 == 0:
                bar.set_postfix_str(f"explored {cov:.1%}")

        metrics = team.run(progress=tick)
    return team, metrics


def write_outputs(out: Path, sc: Scenario, grid, metrics: dict, curve, frames, watch: int) -> None:
    from .plots import plot_coverage, write_animation

    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float) + "\n")
    (out / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2) + "\n")
    plot_coverage(curve, sc.preset.world.dt, out / "coverage.png", sc.preset.episode.stop_coverage,
                  title=f"{sc.planner}, N={sc.n_agents}, {sc.preset.name}, d={sc.difficulty:g}, seed {sc.seed}")
    if frames:
        write_animation(grid, frames, out / "animation.gif", sc.preset.world.sensing_radius, watch)


def summary_line(metrics: dict) -> str:
    t80 = metrics.get("t80_s")
    t80s = f"{t80:.1f} s" if t80 is not None else "not reached"
    return (f"T80 {t80s} | explored {metrics['coverage']:.1%} in {metrics['steps']} ticks | "
            f"distance {metrics['distance_px']:.0f} px | collisions {metrics['collisions']} | "
            f"accuracy {metrics['accuracy']:.4f} | {metrics['bytes_sent_per_robot_s'] / 1024:.1f} KiB/s per robot")


def _scenario(args: argparse.Namespace) -> Scenario:
    """The run's scenario: from ``--scenario FILE`` (options that would contradict it are
    refused) or from the options."""
    if args.scenario is None:
        return scenario_from_args(args)
    given = [d for d, default in args.scenario_defaults.items() if getattr(args, d) != default]
    if given:
        flags = ", ".join("--" + d.replace("_", "-") for d in given)
        raise UsageError(f"--scenario {args.scenario} fixes the scenario; drop {flags}")
    try:
        return Scenario.from_file(args.scenario)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def main(args: argparse.Namespace) -> int:
    sc = _scenario(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    if args.watch >= sc.n_agents:
        raise UsageError(f"--watch {args.watch} names no robot (robots are 0..{sc.n_agents - 1})")
    start = time.perf_counter()
    if args.runtime == "embedded":
        team, metrics = run_embedded(sc, _frame_every(args, sc), args.watch)
        grid, curve, frames = team.grid, team.recorder.curve, team.frames
    else:
        from .launcher import run_distributed

        grid, metrics, curve, frames = run_distributed(sc, out, args, frame_every=_frame_every(args, sc))
    metrics["wall_s"] = round(time.perf_counter() - start, 3)
    metrics["runtime"] = args.runtime
    write_outputs(out, sc, grid, metrics, curve, frames, args.watch)
    print(f"{args.runtime} run: {summary_line(metrics)} | wall {metrics['wall_s']:.1f} s -> {out}")
    return 0
