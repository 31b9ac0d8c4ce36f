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

from sim.config import WorldConfig

from ..types import MindView
from .avoidance import AvoidParams, Others, known_others, select_velocities
from .costfield import CostField
from .grid import GridParams, plan_grid_of, take_path
from .local import BatchClearance, ClearanceCache
from .path import Polyline, PolylineTable, shortcut_path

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


class _Tracks:
    """Every robot's waypoint and progress bookkeeping, one row per robot id (rows never
    move, so a robot's state is the same whichever batch it comes in).

    ``target`` (R, 2) px; ``started``/``planned``/``best_tick`` (R,) ticks; ``failed`` (R,)
    bool (the last search found no path); ``best`` (R,) px, the least remaining path length
    seen; ``live`` (R,) bool (the row holds a track).  ``paths`` holds the current paths.
    """

    def __init__(self) -> None:
        self.row: dict[int, int] = {}
        self.target = np.zeros((0, 2))
        self.started = np.zeros(0, dtype=np.int64)
        self.planned = np.zeros(0, dtype=np.int64)
        self.best_tick = np.zeros(0, dtype=np.int64)
        self.failed = np.zeros(0, dtype=bool)
        self.best = np.zeros(0)
        self.live = np.zeros(0, dtype=bool)
        self.paths = PolylineTable()
        self._ids: np.ndarray | None = None
        self._rows = np.zeros(0, dtype=np.int64)

    def rows_of(self, ids: np.ndarray) -> np.ndarray:
        """Rows (n,) of robots ``ids`` (n,), new robots getting new (not live) rows."""
        if self._ids is not None and np.array_equal(self._ids, ids):
            return self._rows
        out = np.empty(ids.size, dtype=np.int64)
        for k, rid in enumerate(ids.tolist()):
            r = self.row.get(rid)
            if r is None:
                r = self.row[rid] = len(self.row)
            out[k] = r
        cap = self.live.size
        if len(self.row) > cap:
            grow = max(len(self.row), 2 * cap, 8) - cap
            self.target = np.concatenate([self.target, np.zeros((grow, 2))])
            self.started = np.concatenate([self.started, np.zeros(grow, dtype=np.int64)])
            self.planned = np.concatenate([self.planned, np.zeros(grow, dtype=np.int64)])
            self.best_tick = np.concatenate([self.best_tick, np.zeros(grow, dtype=np.int64)])
            self.failed = np.concatenate([self.failed, np.zeros(grow, dtype=bool)])
            self.best = np.concatenate([self.best, np.zeros(grow)])
            self.live = np.concatenate([self.live, np.zeros(grow, dtype=bool)])
        self.paths.reserve(len(self.row))
        self._ids, self._rows = ids.copy(), out
        return out

    def restart(self, rows: np.ndarray, targets: np.ndarray, tick: int) -> None:
        """New tracks toward ``targets`` (k, 2) for rows ``rows`` (k,): no path yet."""
        self.target[rows] = targets
        self.started[rows] = tick
        self.best_tick[rows] = tick
        self.planned[rows] = -(10**9)
        self.failed[rows] = False
        self.best[rows] = math.inf
        self.live[rows] = True
        self.paths.has[rows] = False


class PathNavigator:
    """Grid-path follower with robot avoidance (see the module docstring).

    The per-robot bookkeeping (projection onto the path, lookahead points, speed profile,
    the checks of the path ahead, the clearance windows) runs for the whole batch at once;
    only the path searches run robot by robot.  Every batched step is elementwise or a
    reduction over one robot's own data, so a robot alone gets bit for bit the result it
    gets inside any batch.
    """

    def __init__(self, params: NavParams | None = None) -> None:
        self.params = params or NavParams()
        p = self.params
        self._avoid = AvoidParams(
            max_velocity=p.max_velocity, max_acceleration=p.max_acceleration, dt=p.dt,
            collision_radius=p.grid.collision_radius, horizon=p.avoid_horizon, comfort=p.comfort,
            robot_margin=p.robot_margin, paper_rule=p.paper_rule,
            obstacle_margin=p.obstacle_margin,
        )
        self._tracks = _Tracks()
        self._windows = ClearanceCache(p.window_half + int(math.ceil(p.grid.inflation)) + 1, p.window_reuse)
        self.plans = 0
        """Paths set up since the last reset (searched, or taken from the planner), all robots."""

    # ------------------------------------------------------------------ protocol
    def reset(self, ids: np.ndarray, seed: int = 0) -> None:
        """Forget every path (``seed`` is unused: the navigator draws no random numbers)."""
        self._tracks = _Tracks()
        self._windows.clear()
        self.plans = 0

    def accelerate(self, view: MindView, targets: np.ndarray, new_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations (n, 2) px/s^2 and stuck flags (n,) bool for every batch row."""
        p = self.params
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        new_target = np.asarray(new_target, dtype=bool).reshape(-1)
        rows, off_path, clear = self._bookkeep(view, targets, new_target)
        looks, speed, stuck = self._profile(view, rows, off_path)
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
        rows, off_path, _ = self._bookkeep(view, targets, np.zeros(view.n, dtype=bool))
        self._profile(view, rows, off_path)
        paths = self._tracks.paths
        on = np.flatnonzero(paths.has[rows])
        if on.size:
            r = rows[on]
            out[on] = paths.points_at(r, (paths.s[r] + float(distance))[:, None])[:, 0]
        return out

    def path_of(self, robot_id: int) -> np.ndarray | None:
        """The current path (K, 2) ``(x, y)`` px of robot ``robot_id`` (None if none)."""
        row = self._tracks.row.get(int(robot_id))
        return None if row is None or not self._tracks.live[row] else self._tracks.paths.path(row)

    # ------------------------------------------------------------------ the batch
    def _bookkeep(self, view: MindView, targets: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, np.ndarray, BatchClearance]:
        """Path bookkeeping of every batch row: new tracks, (re)plans, progress along the
        paths.  Returns the track rows (n,), each robot's distance (n,) px from its path (0
        without one) and the batch's clearance windows."""
        p = self.params
        tr, paths = self._tracks, self._tracks.paths
        tick = int(view.tick)
        ids = np.asarray(view.ids, dtype=np.int64).reshape(-1)
        pos = np.asarray(view.pos, dtype=np.float64).reshape(-1, 2)
        rows = tr.rows_of(ids)
        # NaN targets never equal the stored ones (as np.array_equal): a new track each tick.
        fresh = new | ~tr.live[rows] | ~np.all(tr.target[rows] == targets, axis=1)
        if fresh.any():
            tr.restart(rows[fresh], targets[fresh], tick)
        clear = self._windows.batch(ids, view.fused_obs, view.shape, pos)
        has = paths.has[rows]
        replan = (~has & ~tr.failed[rows]) | (tick - tr.planned[rows] >= p.replan_every)
        off_path = np.zeros(ids.size)
        on = np.flatnonzero(has)
        if on.size:
            off_path[on] = paths.advance(rows[on], pos[on])
        check = np.flatnonzero(~replan & has & ((tick + ids) % p.check_every == 0))
        if check.size:
            blocked = self._blocked_ahead(rows[check], pos[check], clear, check)
            hit = check[blocked]
            replan[hit] = True
            tr.best[rows[hit]] = math.inf
            tr.best_tick[rows[hit]] = tick
            drift = check[~blocked]
            replan[drift[off_path[drift] > p.max_deviation]] = True
        again = np.flatnonzero(replan)
        for i in again.tolist():
            self._plan(view, i, int(rows[i]))
        again = again[paths.has[rows[again]]]
        if again.size:
            off_path[again] = paths.advance(rows[again], pos[again])
        return rows, off_path, clear

    def _profile(self, view: MindView, rows: np.ndarray, off_path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The lookahead points (n, 4, 2) (farthest first, the last on the path at the
        robot; the robot's position without a path), the speed profile's speeds (n,) px/s
        and the stuck flags (n,) bool; updates the progress records."""
        p = self.params
        tr, paths = self._tracks, self._tracks.paths
        tick = int(view.tick)
        n = rows.size
        looks = np.repeat(np.asarray(view.pos, dtype=np.float64).reshape(-1, 1, 2), 4, axis=1)
        speed = np.zeros(n)
        stuck = np.ones(n, dtype=bool)
        on = np.flatnonzero(paths.has[rows])
        if on.size == 0:
            return looks, speed, stuck
        r = rows[on]
        remaining = paths.length[r] - paths.s[r] + off_path[on]
        looks[on] = paths.points_at(r, paths.s[r][:, None] + (p.lookahead * _LOOK_FRACTIONS)[None, :])
        brake = p.brake_share * p.max_acceleration
        horizon = p.max_velocity**2 / (2.0 * brake) + p.lookahead
        # min() and max() of Python floats, as np.where: the same value, -0.0 and NaN included.
        room = remaining - 0.5 * p.goal_tolerance
        room = np.where(0.0 > room, 0.0, room)
        sp = np.full(on.size, p.max_velocity)
        for cand in (np.sqrt(2.0 * brake * room), 2.0 * remaining,
                     paths.speed_limit(r, brake, horizon, 0.5 * p.lookahead, p.goal_tolerance)):
            sp = np.where(cand < sp, cand, sp)
        speed[on] = sp
        better = remaining < tr.best[r] - p.progress_eps
        tr.best[r[better]] = remaining[better]
        tr.best_tick[r[better]] = tick
        at_goal = remaining <= p.goal_tolerance
        late = (tick - tr.best_tick[r] >= p.stuck_ticks) | (tick - tr.started[r] >= p.max_ticks_per_target)
        stuck[on] = ~at_goal & late
        return looks, speed, stuck

    # ------------------------------------------------------------------ one robot
    def _plan(self, view: MindView, i: int, row: int) -> None:
        """Search a path for batch row ``i`` (track row ``row``) to its target (first in
        the start/goal box, then everywhere)."""
        p = self.params
        tr = self._tracks
        self.plans += 1
        tr.planned[row] = int(view.tick)
        tr.failed[row] = True
        tr.paths.set(row, None)
        target = tr.target[row].copy()
        grid = plan_grid_of(view, i, p.grid)
        hint = take_path(view, i, target)
        if hint is not None:  # the planner just searched this very path on this very grid
            tr.paths.set(row, Polyline(shortcut_path(hint, grid), p.max_velocity, p.turn_speed, p.min_speed))
            tr.failed[row] = False
            return
        goal_block = grid.nearest_free(grid.block_of(target), int(math.ceil(p.goal_snap / grid.scale)))
        if goal_block is None:
            return
        start_block = grid.block_of(view.pos[i])
        m = int(math.ceil(p.search_margin / grid.scale))
        hc, wc = grid.blocked.shape
        lo, hi = np.minimum(start_block, goal_block) - m, np.maximum(start_block, goal_block) + m + 1
        box = (max(int(lo[0]), 0), min(int(hi[0]), hc), max(int(lo[1]), 0), min(int(hi[1]), wc))
        ends = goal_block[None, :]
        cost = CostField(grid, view.pos[i], ends, find_all_ends=False, window=box)
        reached = cost.ok and bool(np.isfinite(cost.cost_at_blocks(goal_block)[0]))
        if not reached and cost.ok and box != (0, hc, 0, wc):
            cost = CostField(grid, view.pos[i], ends, find_all_ends=False)
            reached = cost.ok and bool(np.isfinite(cost.cost_at_blocks(goal_block)[0]))
        if not reached:
            return
        goal = target if np.array_equal(grid.block_of(target), goal_block) else grid.centre_of(goal_block)
        route = cost.path_to(goal_block, goal)
        assert route is not None  # reached: the cost to goal_block is finite
        path = shortcut_path(route, grid)
        tr.paths.set(row, Polyline(path, p.max_velocity, p.turn_speed, p.min_speed))
        tr.failed[row] = False

    def _blocked_ahead(self, rows: np.ndarray, pos: np.ndarray, clear: BatchClearance, batch_rows: np.ndarray) -> np.ndarray:
        """(k,) bool: does the path of track rows ``rows`` (k,) inside the clearance window
        now run next to a known obstacle?  ``pos`` (k, 2) px; ``batch_rows`` (k,): the rows'
        windows in ``clear``."""
        p = self.params
        paths = self._tracks.paths
        reach = p.window_half - p.grid.inflation - 1
        pts = paths.points_at(rows, paths.s[rows][:, None] + np.arange(0.0, reach, 1.0)[None, :])  # (k, m, 2)
        near = np.hypot(pts[..., 0] - pos[:, None, 0], pts[..., 1] - pos[:, None, 1]) <= reach
        close = clear.at(pts, rows=batch_rows) <= p.grid.collision_radius + 0.5
        return np.any(near & close, axis=1) & ~clear.empty[batch_rows]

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
