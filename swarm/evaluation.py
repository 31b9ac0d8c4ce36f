"""The evaluation protocol every ``swarm eval`` sweep shares: seeded episodes in worker
processes, their aggregation per cell, and the navigation policy's held-out jobs.

Episode e of a cell uses run seed ``--seed + e``: the map, the spawns and the radio draws
depend only on it, so every planner meets the same worlds (:func:`seeded_scenarios`).  Every
episode's start positions are drawn once in the parent before any episode runs
(:func:`check_spawns`), so an impossible ``--spawn`` (or too many robots for the centre
clearing) is one line, not a traceback from a worker an hour in.
Episodes run on an executor (:mod:`swarm.executors`: spawned one-thread local worker
processes by default, or Ray tasks) and come back in scenario order whichever finishes first
(:func:`run_all`, :func:`map_in_workers`), so a sweep's numbers do not depend on where it ran;
results are simulated times, never wall clock.  ``swarm eval grid / noise / unfamiliar``
(:mod:`swarm.cmd_eval`), ``swarm eval results`` (:mod:`swarm.cmd_results`) and ``swarm eval
navigation`` (:mod:`swarm.cmd_eval_nav`) all run through here, so their numbers agree.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sim.config import get_preset

from .executors import Executor, LocalExecutor
from .scenario import Scenario, build_grid, check_spawn, spawn_from_arg

__all__ = ["run_episode", "map_in_workers", "run_all", "episode_time", "aggregate", "mean_curve", "seeded_scenarios",
           "check_spawns",
           "NAV_ROWS", "nav_job", "nav_args"]


def run_episode(sc_dict: dict) -> dict:
    """Run one scenario (given as :meth:`Scenario.to_dict`) and return its metrics + curve."""
    from .episode import run_embedded

    sc = Scenario.from_dict(sc_dict)
    team, metrics = run_embedded(sc, progress=False)
    metrics["curve"] = [round(float(c), 5) for c in team.recorder.curve]
    metrics["scenario"] = sc_dict
    return metrics


@contextmanager
def _opened(workers: int | Executor) -> Iterator[Executor]:
    """``workers`` itself (its owner closes it), or a local executor of that many processes for this call only."""
    if isinstance(workers, Executor):
        yield workers
    else:
        with LocalExecutor(workers) as executor:
            yield executor


def map_in_workers(fn: Callable[[Any], Any], items: list, workers: int | Executor) -> Iterator[Any]:
    """``fn`` (picklable) over ``items``, in order, on ``workers`` (an executor, or that many
    local one-thread processes; 1: in this one); yields each result once it and all before it
    are done.  Unstarted work is cancelled on an error."""
    done: dict[int, Any] = {}
    nxt = 0
    with _opened(workers) as executor, closing(executor.imap(fn, items)) as finished:  # an early stop cancels the rest now
        for i, r in finished:
            done[i] = r
            while nxt in done:
                yield done.pop(nxt)
                nxt += 1


def run_all(scenarios: list[Scenario], workers: int | Executor, out: Path, desc: str,
            episode: Callable[[dict], dict] | None = None) -> list[dict]:
    """Run every scenario with ``episode`` (default :func:`run_episode`; a picklable function of
    the scenario dict) on ``workers`` (an executor, or that many local processes); logs each
    result to ``out/episodes.jsonl`` in scenario order, whatever order they finish in, and
    returns them in that order.  The progress bar counts episodes as they finish."""
    episode = episode or run_episode
    out.mkdir(parents=True, exist_ok=True)
    done: dict[int, dict] = {}
    logged = 0
    with (_opened(workers) as executor, open(out / "episodes.jsonl", "w") as log,
          tqdm(total=len(scenarios), desc=desc, unit="episode") as bar,
          closing(executor.imap(episode, [s.to_dict() for s in scenarios])) as finished):
        for i, r in finished:
            done[i] = r
            bar.update(1)
            t = r.get("t80_s")
            bar.set_postfix_str(f"last T80 {t:.0f}s" if t is not None else "last: limit")
            while logged in done:
                log.write(json.dumps({k: v for k, v in done[logged].items() if k != "curve"}, default=float) + "\n")
                logged += 1
            log.flush()
    return [done[i] for i in range(len(scenarios))]


def episode_time(m: dict) -> float:
    """Time to 80 % in simulated seconds, or the time limit when never reached (Table 3)."""
    return float(m["t80_s"]) if m.get("t80_s") is not None else float(m["duration_s"])


def aggregate(results: list[dict], keys: tuple[str, ...]) -> dict[tuple, dict[str, float]]:
    """Mean and std of time, distance and other metrics per cell named by ``keys``."""
    cells: dict[tuple, list[dict]] = {}
    for r in results:
        sc = r["scenario"]
        cells.setdefault(tuple(sc[k] if k in sc else sc["radio"][k] for k in keys), []).append(r)
    table = {}
    for key, rs in cells.items():
        times = np.array([episode_time(r) for r in rs])
        dist = np.array([r["distance_px"] for r in rs])
        acc = np.array([r["accuracy"] for r in rs])
        table[key] = {
            "episodes": len(rs), "time_mean": float(times.mean()), "time_std": float(times.std()),
            "distance_mean": float(dist.mean()), "distance_std": float(dist.std()),
            "reached": int(sum(r.get("t80_s") is not None for r in rs)),
            "accuracy_mean": float(acc.mean()), "accuracy_std": float(acc.std()),
            "collisions_mean": float(np.mean([r["collisions"] for r in rs])),
            "curve_area_mean": float(np.mean([r.get("curve_area", 0.0) for r in rs])),
            "overlap_mean": float(np.mean([r.get("overlap_ratio", 0.0) for r in rs])),
            "bytes_per_robot_s_mean": float(np.mean([r["bytes_sent_per_robot_s"] for r in rs])),
        }
    return table


def mean_curve(curves: list[list[float]]) -> np.ndarray:
    """Mean of coverage curves of different lengths (each held at its last value)."""
    t = max(len(c) for c in curves)
    arr = np.array([np.pad(np.asarray(c, float), (0, t - len(c)), mode="edge") for c in curves])
    return arr.mean(0)


def seeded_scenarios(args: argparse.Namespace, planner: str, cells: Sequence[Callable[..., Scenario]]) -> list[Scenario]:
    """``args.episodes`` scenarios per cell (seeds ``args.seed + e``) of ``planner`` on
    ``args.preset`` (``args.max_steps``, ``args.codec``, ``args.spawn``, ``args.robot_sensing``);
    each cell rewrites the base scenario."""
    preset = get_preset(args.preset)
    if args.max_steps is not None:
        preset = preset.with_overrides(episode={"max_steps": args.max_steps})
    if not getattr(args, "robot_sensing", True):
        preset = preset.with_overrides(world={"robot_sensing": False})
    spawn = spawn_from_arg(getattr(args, "spawn", "centre"))
    out = []
    for extra in cells:
        for e in range(args.episodes):
            base = Scenario(preset=preset, difficulty=0.3, seed=args.seed + e, n_agents=1, planner=planner, codec=args.codec,
                            spawn=spawn)
            out.append(extra(base))
    return out


def check_spawns(scenarios: Sequence[Scenario]) -> None:
    """Draw the start positions of every scenario (each map built once, each distinct team
    once: planners and radio settings do not change them); :class:`swarm.errors.UsageError`
    naming the episode for the first impossible one."""
    from .errors import UsageError

    grids: dict[tuple, np.ndarray] = {}
    seen: set[tuple] = set()
    for sc in scenarios:
        where = (sc.preset.name, sc.preset.world, sc.seed, sc.difficulty, sc.map_path, sc.unfamiliar)
        team = (*where, sc.n_agents, sc.spawn)
        if team in seen:
            continue
        seen.add(team)
        if where not in grids:
            grids[where] = build_grid(sc)
        try:
            check_spawn(sc, grids[where])
        except UsageError as exc:
            kind = f"unfamiliar map {sc.unfamiliar}" if sc.unfamiliar else f"d={sc.difficulty:g}"
            raise UsageError(f"episode seed {sc.seed}, N={sc.n_agents}, {kind}: {exc}") from None


NAV_ROWS = ("learned", "learned + shield", "teacher (PathNavigator)")
"""The controllers of a navigation evaluation: the policy alone, behind the shield, its teacher."""


def nav_job(job: tuple) -> dict:
    """One row of the navigation table on one world: (preset, row, seed, ticks[, weights]) ->
    the :func:`policies.sac.evaluation.evaluate_navigation` record (a picklable worker
    function); ``weights`` defaults to the preset's shipped navigation policy."""
    from policies.controllers import LEARNED_SHIELD, deterministic_actions, load_policy, policy_encoder, policy_paths
    from policies.sac.evaluation import evaluate_navigation

    preset_name, row, seed, ticks = job[:4]
    preset = get_preset(preset_name)
    path = job[4] if len(job) > 4 and job[4] else policy_paths(preset_name, "navigation")[0]
    model, meta = load_policy(path, "navigation", preset)
    args = nav_args(preset, meta)
    if row == "learned + shield":
        args = replace(args, shield=True, **{f"shield_{k}": v for k, v in LEARNED_SHIELD.steering().items()})
    predict = None if row.startswith("teacher") else (lambda o: deterministic_actions(model, o))
    return evaluate_navigation(predict, args, preset, policy_encoder(meta, preset), [seed], ticks, drain=True)


def nav_args(preset, meta: dict):
    """The evaluation arguments of a navigation policy: its training world settings (metadata ``args``)."""
    from policies.sac.args import SacArgs

    tr = meta.get("args", {})
    return SacArgs(task="navigation", preset=preset, n_agents=int(meta.get("n_agents", 8)),
                   target_max_px=tr.get("target_max_px", 100.0), target_timeout=int(tr.get("target_timeout", 600)),
                   difficulty=tuple(tr.get("difficulty", (0.1, 0.4))), guide_ahead=float(tr.get("guide_ahead", 0.0) or 0.0),
                   progress=False)
