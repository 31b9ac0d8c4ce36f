"""One exploration episode as a library: run it in one process, write what a run leaves
behind, say it in one line.  ``swarm run``, the evaluations and ``swarm collect`` share it."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from .scenario import Scenario, build_grid, make_codec, make_controller, spawn_usage_error

__all__ = ["frame_every_for", "run_embedded", "write_outputs", "summary_line"]


def frame_every_for(frame_every: int | None, sc: Scenario) -> int:
    """Ticks between animation frames: ``frame_every`` when given, else about 60 frames over
    a typical episode (T80 is a few hundred seconds)."""
    if frame_every is not None:
        return frame_every
    return max(10, sc.preset.episode.max_steps // 300)


def run_embedded(sc: Scenario, frame_every: int = 0, watch: int = 0, progress: bool = True,
                 on_tick: Callable[[Any], None] | None = None):
    """Run ``sc`` in one process; returns (team, metrics).  Robots that cannot start as
    ``sc.spawn`` asks are a :class:`swarm.errors.UsageError` before the first tick.
    ``on_tick(team)``: called before the first tick and after every tick (a recorder)."""
    from agents.team import EmbeddedTeam
    from sim.spawn import SpawnError

    if sc.faults is not None:  # process events have no meaning here: refused before anything runs
        sc.faults.check(sc.n_agents, sc.preset.episode.max_steps, "embedded")
    grid = build_grid(sc)
    try:
        team = EmbeddedTeam(grid, sc.preset, sc.n_agents, make_controller(sc), make_codec(sc), seed=sc.seed,
                            frame_every=frame_every, watch=watch, spawn=sc.spawn,
                            fault_schedule=None if sc.faults is None else sc.faults.radio_schedule())
    except SpawnError as exc:
        raise spawn_usage_error(sc, exc) from None
    limit = sc.preset.episode.max_steps
    with tqdm(total=limit, desc=f"{sc.planner} N={sc.n_agents}", unit="tick", disable=not progress, leave=False) as bar:
        def tick(k: int, cov: float) -> None:
            if on_tick is not None:
                on_tick(team)
            bar.update(1)
            if k % 25 == 0:
                bar.set_postfix_str(f"explored {cov:.1%}")

        if on_tick is not None:
            on_tick(team)
        metrics = team.run(progress=tick)
    if sc.faults is not None:
        from .faultplan import embedded_timeline

        metrics["faults_timeline"] = embedded_timeline(sc.faults, team)
    return team, metrics


def write_outputs(out: Path, sc: Scenario, grid, metrics: dict, curve, frames, watch: int) -> None:
    """What a run leaves in ``out``: metrics.json, scenario.json, coverage.png and, with
    frames, animation.gif (both runtimes and ``swarm collect`` write through here)."""
    from .plots import plot_coverage, write_animation

    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float) + "\n")
    (out / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2) + "\n")
    plot_coverage(curve, sc.preset.world.dt, out / "coverage.png", sc.preset.episode.stop_coverage,
                  title=f"{sc.planner}, N={sc.n_agents}, {sc.preset.name}, d={sc.difficulty:g}, seed {sc.seed}")
    if frames:
        write_animation(grid, frames, out / "animation.gif", sc.preset.world.sensing_radius, watch, dt=sc.preset.world.dt)


def summary_line(metrics: dict) -> str:
    """The one line a finished run prints."""
    t80 = metrics.get("t80_s")
    t80s = f"{t80:.1f} s" if t80 is not None else "not reached"
    return (f"T80 {t80s} | explored {metrics['coverage']:.1%} in {metrics['steps']} ticks | "
            f"distance {metrics['distance_px']:.0f} px | collisions {metrics['collisions']} | "
            f"accuracy {metrics['accuracy']:.4f} | {metrics['bytes_sent_per_robot_s'] / 1024:.1f} KiB/s per robot")
