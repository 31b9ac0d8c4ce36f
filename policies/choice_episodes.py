"""Episodes for the candidate-choice head: one seeded task, run to 80 % (or a tick limit).

A task is ``(seed, n_agents, difficulty)``; its map, spawns and radio draws are those of the
run seed ``seed`` (:func:`agents.team.run_seeds`, the same streams ``swarm run --seed`` uses), so
the teacher, the clone and every perturbed scorer meet the same world.  Everything here is a
picklable top-level function of plain data, for worker processes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.codec import LosslessCodec
from agents.planning.controller import HierarchicalController
from agents.planning.frontier import FrontierParams
from agents.planning.navigation import NavParams, PathNavigator
from agents.planning.utility import UtilityParams
from agents.team import EmbeddedTeam, run_seeds
from sim.config import EpisodeConfig, Preset, WorldConfig, get_preset
from sim.mapgen import generate_map

from .choice import ChoicePlanner, ChoiceScorer, load_scorer

FRACTIONS = (0.5, 0.6, 0.7, 0.8)
"""Explored fractions whose first ticks :func:`run_task` reports (the last one is T80)."""

__all__ = ["FRACTIONS", "Task", "choice_controller", "run_task", "task_grid", "choice_path", "load_choice_controller"]


@dataclass(frozen=True)
class Task:
    """One episode's world: run seed, team size and Algorithm 1's difficulty."""

    seed: int
    n_agents: int
    difficulty: float


def choice_controller(world: WorldConfig, episode: EpisodeConfig, scorer: ChoiceScorer,
                      record: list | None = None) -> HierarchicalController:
    """The learned choice over :class:`PathNavigator`, with every other setting exactly as
    :func:`agents.planning.controller.make_controller` gives ``"utility"``."""
    params = UtilityParams.from_world(world, frontier=FrontierParams.from_world(world))
    planner = ChoicePlanner(scorer, params, vmax=float(world.max_velocity), record=record)
    return HierarchicalController(planner, PathNavigator(NavParams.from_world(world)),
                                  macro_step=episode.macro_step, arrival_radius=15.0)


def choice_path(preset: str) -> Path:
    """The shipped choice policy of a preset: ``policies/weights/choice_<preset>.json``."""
    return Path(__file__).resolve().parent / "weights" / f"choice_{preset}.json"


def load_choice_controller(preset: str | Preset, path: str | Path | None = None) -> HierarchicalController:
    """Planner ``learned-choice``: the shipped (or ``path``) scorer over :class:`PathNavigator`.
    FileNotFoundError / ValueError (one line) when the file is missing, foreign or for
    another preset."""
    p = get_preset(preset) if isinstance(preset, str) else preset
    f = Path(path) if path is not None else choice_path(p.name)
    if not f.exists():
        raise FileNotFoundError(f"no choice policy for preset {p.name!r} at {f} (train one: swarm train choice "
                                f"--preset {p.name} --out {f})")
    scorer, doc = load_scorer(f)
    if doc.get("preset") != p.name:
        raise ValueError(f"{f}: a choice policy for preset {doc.get('preset')!r}, not {p.name!r}")
    return choice_controller(p.world, p.episode, scorer)


def task_grid(preset: Preset, task: Task) -> np.ndarray:
    """The ground map (H, W) bool of ``task``, as ``swarm run --seed`` draws it."""
    rng = np.random.default_rng(run_seeds(task.seed)["world"])
    w = preset.world
    return generate_map(w.size, task.difficulty, rng, clearing_radius=w.clearing_radius)


def run_task(job: dict[str, Any]) -> dict[str, Any]:
    """Run one episode; ``job``: ``task`` (a :class:`Task` as a dict), ``preset`` (name),
    ``max_steps``, ``theta`` (flat scorer parameters, or None for cost-utility itself),
    ``hidden``, and ``record`` (collect cloning labels: cost-utility flies and its choices are
    logged beside the features).

    Returns ``t80`` (ticks, or None when the limit came first), ``times`` (the first tick at
    each of :data:`FRACTIONS`, None where never), ``ticks``, ``decisions`` (the
    scorer's choices, i.e. RL transitions of the head), and ``labels`` when recording."""
    from agents.planning.controller import make_controller

    task = Task(**job["task"])
    preset = get_preset(job["preset"])
    grid = task_grid(preset, task)
    record: list | None = [] if job.get("record") else None
    if job.get("theta") is None and record is None:
        controller = make_controller("utility", preset.world, preset.episode)
    else:
        theta = np.zeros(ChoiceScorer(int(job["hidden"])).size) if job.get("theta") is None else np.asarray(job["theta"])
        controller = choice_controller(preset.world, preset.episode, ChoiceScorer(int(job["hidden"]), theta=theta), record)
    team = EmbeddedTeam(grid, preset, task.n_agents, controller, LosslessCodec(), seed=task.seed)
    counter = _count_choices(controller)
    metrics = team.run(max_steps=int(job["max_steps"]))
    t80 = metrics.get("t80_s")
    curve = np.asarray(team.recorder.curve, dtype=np.float64)
    times = [np.flatnonzero(curve >= f) for f in FRACTIONS]
    out: dict[str, Any] = {
        "task": asdict(task), "t80": None if t80 is None else int(round(float(t80) / preset.world.dt)),
        "times": [int(t[0]) if t.size else None for t in times],
        "ticks": int(team.tick), "decisions": counter(),
    }
    if record is not None:
        out["labels"] = [(np.asarray(f, dtype=np.float64), int(k)) for f, k in record]
    return out


def _count_choices(controller: HierarchicalController):
    """Wrap the planner's ``choose_one`` to count choices; returns a reader of the count."""
    planner: Any = controller.planner
    inner = planner.choose_one
    count = [0]

    def counted(view, i):
        count[0] += 1
        return inner(view, i)

    planner.choose_one = counted
    return lambda: count[0]
