"""The hierarchical controller: a waypoint planner on top of a navigator (paper Sec. 6).

The same shape serves the classical baselines (frontier planners + :class:`PathNavigator`)
and the learned policy (exploration SAC + navigation SAC): anything implementing
:class:`agents.types.WaypointPlanner` and :class:`agents.types.Navigator` plugs in.

Per tick, for each robot of the batch (state is keyed by robot id, never by batch row, so a
robot run alone and the same robot in a batch of N give identical results):

- a new waypoint is chosen when the robot has none, when ``macro_step`` ticks have passed
  since its last choice, when it came within ``arrival_radius`` of its waypoint (unless the
  waypoint was already that close when chosen: then only the macro step renews it, so a
  planner with nothing better to offer is not asked every tick), or when the navigator
  reported it stuck at the previous tick;
- a planner with a ``notify_stuck(ids, targets, tick)`` method hears about stuck targets
  (the frontier planners blacklist them);
- the navigator turns the waypoints into accelerations.

With the frontier planners a waypoint usually lies about Rs away and is reached within
~20 ticks, so arrivals, not the macro step, set the pace: measured ~0.045 choices per robot
and tick (0.9 per tick for 20 robots).  The planner and the navigator of a tick share the
planning grid and the planner's path through the view's derived-data cache, so a choice
costs one grid and one search.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.types import MindView, Navigator, WaypointPlanner
from sim.config import EpisodeConfig, WorldConfig

from .frontier import FrontierParams, NearestFrontierPlanner
from .navigation import NavParams, PathNavigator
from .utility import UtilityParams, UtilityPlanner

__all__ = ["HierarchicalController", "make_controller", "make_planner", "CONTROLLERS"]

CONTROLLERS = ("frontier", "utility")


@dataclass
class _Robot:
    target: np.ndarray | None = None
    hold: np.ndarray | None = None
    last_choice: int = -(10**9)
    chosen_inside: bool = False
    stuck: bool = False


class HierarchicalController:
    """``planner`` picks waypoints, ``navigator`` follows them (see the module docstring).

    ``macro_step``: ticks between waypoint choices (paper: 50).  ``arrival_radius``: px
    (paper: a target counts as reached within 15).  ``first_choice_spread``: robot ``r``
    makes its first choice at tick ``r % first_choice_spread`` and holds its position until
    then (0: all at tick 0), which spreads the choices of a team over ticks.
    """

    def __init__(
        self,
        planner: WaypointPlanner,
        navigator: Navigator,
        macro_step: int = 50,
        arrival_radius: float = 15.0,
        first_choice_spread: int = 0,
    ) -> None:
        if macro_step < 1:
            raise ValueError(f"macro_step must be >= 1, got {macro_step}")
        if first_choice_spread < 0:
            raise ValueError(f"first_choice_spread must be >= 0, got {first_choice_spread}")
        self.first_choice_spread = int(first_choice_spread)
        self.planner = planner
        self.navigator = navigator
        self.macro_step = int(macro_step)
        self.arrival_radius = float(arrival_radius)
        self._robots: dict[int, _Robot] = {}
        self.choices = 0
        """Waypoint choices made since the last reset (all robots)."""

    def reset(self, ids: np.ndarray, seed: int = 0) -> None:
        """Start an episode for robots ``ids`` (n,); the run ``seed`` is passed on to the
        planner and the navigator (which derive per-robot streams from it if they need any:
        :func:`agents.types.robot_rng`)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        self._robots = {int(r): _Robot() for r in ids}
        self.choices = 0
        self.planner.reset(ids, seed)
        self.navigator.reset(ids, seed)

    def targets_of(self, ids: np.ndarray) -> np.ndarray:
        """Current waypoints (n, 2) of robots ``ids`` (NaN where none yet)."""
        out = np.full((len(ids), 2), np.nan)
        for k, r in enumerate(np.asarray(ids).reshape(-1)):
            rob = self._robots.get(int(r))
            if rob is not None and rob.target is not None:
                out[k] = rob.target
        return out

    def act(self, view: MindView) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations (n, 2) px/s^2 and current waypoints (n, 2) px for the batch."""
        n, tick = view.n, int(view.tick)
        robots = [self._robots.setdefault(int(r), _Robot()) for r in view.ids]
        which = np.zeros(n, dtype=bool)
        spread = self.first_choice_spread
        for i, rob in enumerate(robots):
            if rob.target is None and spread and tick < int(view.ids[i]) % spread:
                if rob.hold is None:
                    rob.hold = np.array(view.pos[i], dtype=np.float64)
                continue
            if rob.target is None or rob.stuck or tick - rob.last_choice >= self.macro_step:
                which[i] = True
            elif not rob.chosen_inside and np.hypot(*(rob.target - view.pos[i])) <= self.arrival_radius:
                which[i] = True
        new_target = np.zeros(n, dtype=bool)
        if which.any():
            chosen = np.asarray(self.planner.choose(view, which), dtype=np.float64).reshape(n, 2)
            for i in np.flatnonzero(which).tolist():
                rob = robots[i]
                fresh = rob.target is None or rob.stuck or not np.array_equal(chosen[i], rob.target)
                new_target[i] = fresh
                rob.target = chosen[i].copy()
                rob.last_choice = tick
                rob.chosen_inside = bool(np.hypot(*(rob.target - view.pos[i])) <= self.arrival_radius)
                rob.stuck = False
            self.choices += int(which.sum())
        targets = np.array([r.target if r.target is not None else r.hold for r in robots], dtype=np.float64).reshape(n, 2)
        accel, stuck = self.navigator.accelerate(view, targets, new_target)
        stuck = np.asarray(stuck, dtype=bool).reshape(n)
        if stuck.any():
            notify = getattr(self.planner, "notify_stuck", None)
            if callable(notify):
                notify(view.ids[stuck], targets[stuck], tick)
            for i in np.flatnonzero(stuck).tolist():
                robots[i].stuck = True
        return np.asarray(accel, dtype=np.float64).reshape(n, 2), targets


def make_planner(name: str, world_cfg: WorldConfig, options: dict[str, Any] | None = None) -> WaypointPlanner:
    """A classical waypoint planner by name, ``"frontier"`` or ``"utility"`` (see
    :func:`make_controller`), tuned for ``world_cfg``; ``options`` override its fields."""
    opts = dict(options or {})
    if name == "frontier":
        return NearestFrontierPlanner(FrontierParams.from_world(world_cfg, **opts))
    if name == "utility":
        own = {k: opts.pop(k) for k in list(opts) if k in UtilityParams.__dataclass_fields__}
        return UtilityPlanner(UtilityParams.from_world(world_cfg, frontier=FrontierParams.from_world(world_cfg, **opts), **own))
    raise ValueError(f"unknown controller {name!r} (known: {', '.join(CONTROLLERS)})")


def make_controller(
    name: str,
    world_cfg: WorldConfig,
    episode_cfg: EpisodeConfig,
    arrival_radius: float = 15.0,
    first_choice_spread: int = 0,
    planner_options: dict[str, Any] | None = None,
    navigator_options: dict[str, Any] | None = None,
) -> HierarchicalController:
    """A classical controller by name: ``"frontier"`` (nearest frontier) or ``"utility"``
    (Burgard-style coordinated cost-utility), both over a :class:`PathNavigator`, with the
    physics of ``world_cfg`` and the macro step of ``episode_cfg``.  ``planner_options``
    override :class:`FrontierParams` fields (and, for ``"utility"``, :class:`UtilityParams`
    ones); ``navigator_options`` override :class:`NavParams` fields."""
    planner = make_planner(name, world_cfg, planner_options)
    navigator = PathNavigator(NavParams.from_world(world_cfg, **dict(navigator_options or {})))
    return HierarchicalController(
        planner, navigator, macro_step=episode_cfg.macro_step, arrival_radius=arrival_radius,
        first_choice_spread=first_choice_spread,
    )
