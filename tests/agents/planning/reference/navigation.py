"""Classical low-level navigation: follow a grid path to the waypoint, avoid other robots.

:class:`PathNavigator` implements :class:`agents.types.Navigator`.  Per robot (keyed by id,
so a robot run alone and the same robot in a batch behave identically):

1. **path**: Dijkstra on the coarse configuration space (:mod:`agents.planning.grid`) from
   the robot to its waypoint (or the path the planner found this tick, when it left one),
   shortened by line-of-sight on the block grid; replanned when
   the waypoint changes, when the path ahead runs into newly known obstacles or the robot
   has drifted off it, and every ``replan_every`` ticks;
2. **tracking**: desired velocity toward a lookahead point on the path, at a speed that lets
   the robot slow down (at ``brake_share * amax``) for the corners ahead and stop at the end;
3. **safety and robots** (:mod:`agents.planning.avoidance`): the command must keep one tick
   plus a full brake out of forbidden cells (the world's own rule); other robots (those the
   range sensor sees now, this tick's neighbours and recent radio memory, extrapolated to
   now: :func:`agents.planning.avoidance.known_others`) are steered around, the
   higher id giving way, so two robots in a corridor do not push against each other forever;
4. ``accel = (v_des - v) / dt`` (the world clips it to ``amax``, keeping its direction).

``stuck`` is True when no path exists, when the remaining path length has not shrunk by
``progress_eps`` for ``stuck_ticks`` ticks, or after ``max_ticks_per_target``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from agents.types import MindView
from sim.config import WorldConfig

from .avoidance import AvoidParams, Others, known_others, select_velocities
from .grid import CostField, GridParams, plan_grid_of, take_path
from .local import BatchClearance, ClearanceCache, LocalClearance
from .path import Polyline, shortcut_path

__all__ = ["NavParams", "PathNavigator", "route_guide"]

_LOOK_FRACTIONS = np.array([1.0, 0.5, 0.25, 0.0])


@dataclass(frozen=True)
class NavParams:
    """Tuning of :class:`PathNavigator` (px, px/s, px/s^2, ticks)."""

    max_velocity: float = 10.0
    max_acceleration: float = 5.0
    dt: float = 0.1
    grid: GridParams = field(default_factory=GridParams)
    lookahead: float = 6.0
    brake_share: float = 0.6
    """Fraction of amax the speed profile plans braking with (the rest is for steering)."""
    turn_speed: float = 2.5
    """Largest sideways speed (px/s) a corner may leave the robot with."""
    min_speed: float = 1.0
    replan_every: int = 100
    check_every: int = 5
    max_deviation: float = 5.0
    stuck_ticks: int = 100
    max_ticks_per_target: int = 1000
    progress_eps: float = 2.0
    goal_tolerance: float = 1.5
    goal_snap: float = 12.0
    """A waypoint in blocked space is moved to the nearest free block within this (px)."""
    search_margin: float = 32.0
    """The path search first stays in the start/goal box grown by this (px)."""
    comfort: float = 12.0
    """Robots predicted to pass closer than this (px) are steered around (soft)."""
    avoid_horizon: int = 15
    peer_window: int = 10
    robot_margin: float = 1.0
    window_half: int = 20
    """Obstacle clearance is looked up up to this far (cells) from the robot."""
    window_reuse: int = 10
    """A clearance window is reused until the robot moves this far (cells) from its centre."""
    obstacle_margin: float = 0.0
    """Extra obstacle clearance of the safety check (:class:`AvoidParams.obstacle_margin`)."""
    paper_rule: bool = False
    """Keep clear of the paper's predicted collisions too (:class:`AvoidParams.paper_rule`)."""

    @classmethod
    def from_world(cls, world: WorldConfig, **overrides: Any) -> NavParams:
        """Physics from a :class:`sim.config.WorldConfig`, tuning from ``overrides``."""
        grid = overrides.pop("grid", GridParams())
        grid = replace(grid, collision_radius=float(world.collision_radius))
        return cls(
            max_velocity=float(world.max_velocity), max_acceleration=float(world.max_acceleration),
            dt=float(world.dt), grid=grid, **overrides,
        )


@dataclass
class _Track:
    """One robot's waypoint, its current path and its progress bookkeeping."""

    target: np.ndarray
    started: int
    line: Polyline | None = None
    planned: int = -(10**9)
    failed: bool = False
    best: float = math.inf
    best_tick: int = 0


class PathNavigator:
    """Grid-path follower with robot avoidance (see the module docstring)."""

    def __init__(self, params: NavParams | None = None) -> None:
        self.params = params or NavParams()
        p = self.params
        self._avoid = AvoidParams(
            max_velocity=p.max_velocity, max_acceleration=p.max_acceleration, dt=p.dt,
            collision_radius=p.grid.collision_radius, horizon=p.avoid_horizon, comfort=p.comfort,
            robot_margin=p.robot_margin, paper_rule=p.paper_rule,
            obstacle_margin=p.obstacle_margin,
        )
        self._tracks: dict[int, _Track] = {}
        self._windows = ClearanceCache(p.window_half + int(math.ceil(p.grid.inflation)) + 1, p.window_reuse)
        self.plans = 0
        """Paths set up since the last reset (searched, or taken from the planner), all robots."""

    # ------------------------------------------------------------------ protocol
    def reset(self, ids: np.ndarray, seed: int = 0) -> None:
        """Forget every path (``seed`` is unused: the navigator draws no random numbers)."""
        self._tracks = {}
        self._windows.clear()
        self.plans = 0

    def accelerate(self, view: MindView, targets: np.ndarray, new_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations (n, 2) px/s^2 and stuck flags (n,) bool for every batch row."""
        p = self.params
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        new_target = np.asarray(new_target, dtype=bool).reshape(-1)
        n = view.n
        looks = np.zeros((n, 4, 2))
        speed = np.zeros(n)
        stuck = np.zeros(n, dtype=bool)
        windows = []
        for i in range(n):
            looks[i], speed[i], stuck[i], win = self._prepare(view, i, targets[i], bool(new_target[i]))
            windows.append(win)
        clear = BatchClearance(windows)
        v_des = self._desired(view.pos, looks, speed, clear)
        v_cmd = select_velocities(view.pos, view.vel, v_des, clear, self._others(view), self._avoid)
        return (v_cmd - view.vel) / p.dt, stuck

    def points_ahead(self, view: MindView, targets: np.ndarray, distance: float) -> np.ndarray:
        """Route guidance (n, 2) px: per batch row, the point ``distance`` px further along
        the robot's path to its target than the robot (the target itself near the path's end,
        and where no path is known).  Keeps the same path bookkeeping as :meth:`accelerate`
        (replanning on a new target, on newly known obstacles ahead, on drifting off), so it
        can guide another controller (:class:`policies.controllers.LearnedNavigator`)
        without this navigator's commands."""
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        out = targets.copy()
        for i in range(view.n):
            self._prepare(view, i, targets[i], False)
            line = self._tracks[int(view.ids[i])].line
            if line is not None:
                out[i] = line.points_at(np.array([line.s + float(distance)]))[0]
        return out

    def path_of(self, robot_id: int) -> np.ndarray | None:
        """The current path (K, 2) ``(x, y)`` px of robot ``robot_id`` (None if none)."""
        tr = self._tracks.get(int(robot_id))
        return None if tr is None or tr.line is None else tr.line.vertices.copy()

    # ------------------------------------------------------------------ one robot
    def _prepare(self, view: MindView, i: int, target: np.ndarray, new: bool) -> tuple[np.ndarray, float, bool, LocalClearance]:
        """Path bookkeeping of batch row ``i``: (re)plans, progress, stuck flag; returns the
        lookahead points (4, 2) (farthest first, the last on the path at the robot), the
        profile's speed (px/s), stuck, and the robot's clearance window."""
        p = self.params
        rid, tick = int(view.ids[i]), int(view.tick)
        pos = view.pos[i]
        tr = self._tracks.get(rid)
        if tr is None or new or not np.array_equal(tr.target, target):
            tr = _Track(target=target.copy(), started=tick, best_tick=tick)
            self._tracks[rid] = tr
        local = self._windows.get(rid, view.fused_obs[i], view.shape, pos)
        replan = (tr.line is None and not tr.failed) or tick - tr.planned >= p.replan_every
        off_path = tr.line.advance(pos) if tr.line is not None else 0.0
        if not replan and tr.line is not None and (tick + rid) % p.check_every == 0:
            if self._blocked_ahead(tr.line, pos, local):
                replan, tr.best, tr.best_tick = True, math.inf, tick
            elif off_path > p.max_deviation:
                replan = True
        if replan:
            self._plan(view, i, tr)
            off_path = tr.line.advance(pos) if tr.line is not None else 0.0
        if tr.line is None:
            return np.repeat(pos[None, :], 4, axis=0), 0.0, True, local
        line = tr.line
        remaining = line.length - line.s + off_path
        looks = line.points_at(line.s + p.lookahead * _LOOK_FRACTIONS)
        brake = p.brake_share * p.max_acceleration
        horizon = p.max_velocity**2 / (2.0 * brake) + p.lookahead
        speed = min(
            p.max_velocity,
            math.sqrt(2.0 * brake * max(remaining - 0.5 * p.goal_tolerance, 0.0)),
            2.0 * remaining,
            line.speed_limit(brake, horizon, 0.5 * p.lookahead, p.goal_tolerance),
        )
        if remaining < tr.best - p.progress_eps:
            tr.best, tr.best_tick = remaining, tick
        at_goal = remaining <= p.goal_tolerance
        stuck = not at_goal and (tick - tr.best_tick >= p.stuck_ticks or tick - tr.started >= p.max_ticks_per_target)
        return looks, speed, stuck, local

    def _plan(self, view: MindView, i: int, tr: _Track) -> None:
        """Search a path to ``tr.target`` (first in the start/goal box, then everywhere)."""
        p = self.params
        self.plans += 1
        tr.planned = int(view.tick)
        tr.line, tr.failed = None, True
        grid = plan_grid_of(view, i, p.grid)
        hint = take_path(view, i, tr.target)
        if hint is not None:  # the planner just searched this very path on this very grid
            tr.line = Polyline(shortcut_path(hint, grid), p.max_velocity, p.turn_speed, p.min_speed)
            tr.failed = False
            return
        goal_block = grid.nearest_free(grid.block_of(tr.target), int(math.ceil(p.goal_snap / grid.scale)))
        if goal_block is None:
            return
        start_block = grid.block_of(view.pos[i])
        m = int(math.ceil(p.search_margin / grid.scale))
        hc, wc = grid.blocked.shape
        lo, hi = np.minimum(start_block, goal_block) - m, np.maximum(start_block, goal_block) + m + 1
        box = (max(int(lo[0]), 0), min(int(hi[0]), hc), max(int(lo[1]), 0), min(int(hi[1]), wc))
        ends = goal_block[None, :]
        cost = CostField(grid, view.pos[i], ends, find_all_ends=False, window=box)
        reached = cost.ok and np.isfinite(cost.cum[goal_block[0], goal_block[1]])
        if not reached and cost.ok and box != (0, hc, 0, wc):
            cost = CostField(grid, view.pos[i], ends, find_all_ends=False)
            reached = cost.ok and np.isfinite(cost.cum[goal_block[0], goal_block[1]])
        if not reached:
            return
        goal = tr.target if np.array_equal(grid.block_of(tr.target), goal_block) else grid.centre_of(goal_block)
        route = cost.path_to(goal_block, goal)
        assert route is not None  # reached: the cost to goal_block is finite
        path = shortcut_path(route, grid)
        tr.line = Polyline(path, p.max_velocity, p.turn_speed, p.min_speed)
        tr.failed = False

    def _blocked_ahead(self, line: Polyline, pos: np.ndarray, local: LocalClearance) -> bool:
        """Does the path inside the clearance window now run next to a known obstacle?"""
        if local.empty:
            return False
        p = self.params
        reach = p.window_half - p.grid.inflation - 1
        pts = line.points_at(line.s + np.arange(0.0, reach, 1.0))
        pts = pts[np.hypot(*(pts - pos).T) <= reach]
        return bool(np.any(local.at(pts) <= p.grid.collision_radius + 0.5))

    def _desired(self, pos: np.ndarray, looks: np.ndarray, speed: np.ndarray, clear: BatchClearance) -> np.ndarray:
        """Desired velocities (n, 2): toward the farthest lookahead point (of ``looks``
        (n, 4, 2)) that the straight line from the robot reaches without passing a cell
        within ``collision_radius + 0.5`` of a known obstacle, at ``speed`` (n,)."""
        p = self.params
        samples = int(math.ceil(p.lookahead / 0.5)) + 1
        t = np.linspace(0.0, 1.0, samples)
        seg = pos[:, None, None, :] + (looks[:, :3, None, :] - pos[:, None, None, :]) * t[None, None, :, None]
        visible = clear.at(seg).min(axis=2) > p.grid.collision_radius + 0.5  # (n, 3)
        first = np.where(visible.any(axis=1), np.argmax(visible, axis=1), 3)
        look = looks[np.arange(pos.shape[0]), first]
        d = look - pos
        dist = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        scale = np.where(dist > 1e-9, speed / np.where(dist > 1e-9, dist, 1.0), 0.0)
        return d * scale[:, None]

    def _others(self, view: MindView) -> Others:
        """Other robots each row knows of (:func:`agents.planning.avoidance.known_others`)."""
        return known_others(view, self.params.peer_window, self.params.dt)


def route_guide(world: WorldConfig) -> PathNavigator:
    """The path keeper of route guidance (:meth:`PathNavigator.points_ahead`), tuned the same
    in training (:class:`policies.envs.NavigationVecEnv`) and on the robots
    (:class:`policies.controllers.LearnedNavigator`): a policy observes exactly the points it
    was trained on."""
    return PathNavigator(NavParams.from_world(world, paper_rule=True))
