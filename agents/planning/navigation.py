"""Classical low-level navigation: follow a grid path to the waypoint, avoid other robots.

:class:`PathNavigator` implements :class:`agents.types.Navigator`.  Per robot (keyed by id,
so a robot run alone and the same robot in a batch behave identically):

1. **path**: Dijkstra on the coarse configuration space (:mod:`agents.planning.grid`) from
   the robot to its waypoint, shortened by line-of-sight on the block grid; replanned when
   the waypoint changes, when the path ahead runs into newly known obstacles or the robot
   has drifted off it, and every ``replan_every`` ticks;
2. **tracking**: desired velocity toward a lookahead point on the path, at a speed that lets
   the robot slow down (at ``brake_share * amax``) for the corners ahead and stop at the end;
3. **safety and robots** (:mod:`agents.planning.avoidance`): the command must keep one tick
   plus a full brake out of forbidden cells (the world's own rule); other robots (this
   tick's neighbours and recent radio memory, extrapolated to now) are steered around, the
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
from .grid import CostField, GridParams, PlanGrid, build_plan_grid
from .avoidance import AvoidParams, select_velocity
from .local import LocalClearance, segment_cells

__all__ = ["NavParams", "PathNavigator", "shortcut_path", "robots_around"]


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
    search_margin: float = 64.0
    """The path search first stays in the start/goal box grown by this (px)."""
    comfort: float = 12.0
    """Robots predicted to pass closer than this (px) are steered around (soft)."""
    avoid_horizon: int = 15
    peer_window: int = 10
    robot_margin: float = 1.0
    window_half: int = 20

    @classmethod
    def from_world(cls, world: WorldConfig, **overrides: Any) -> "NavParams":
        """Physics from a :class:`sim.config.WorldConfig`, tuning from ``overrides``."""
        grid = overrides.pop("grid", GridParams())
        grid = replace(grid, collision_radius=float(world.collision_radius))
        return cls(
            max_velocity=float(world.max_velocity), max_acceleration=float(world.max_acceleration),
            dt=float(world.dt), grid=grid, **overrides,
        )


@dataclass
class _Track:
    """One robot's current path to its waypoint (polyline vertices and arc lengths)."""

    target: np.ndarray
    started: int
    path: np.ndarray | None = None
    arc: np.ndarray | None = None
    seg: int = 0
    s: float = 0.0
    planned: int = -(10**9)
    failed: bool = False
    best: float = math.inf
    best_tick: int = 0


def shortcut_path(path: np.ndarray, grid: PlanGrid, max_skip: int = 64) -> np.ndarray:
    """Greedy line-of-sight shortening of a block path (K, 2) ``(x, y)``: from each kept
    vertex jump to the farthest later vertex (within ``max_skip``) whose straight segment
    stays in free blocks (sampled every quarter block)."""
    if path.shape[0] <= 2:
        return path
    keep = [0]
    a, last = 0, path.shape[0] - 1
    step = 0.25 * grid.scale
    while a < last:
        cand = np.arange(a + 1, min(a + max_skip, last) + 1)
        cells = segment_cells(path[a], path[cand], step)  # (k, S, 2) fine cells
        blocks = np.clip(cells // grid.scale, 0, np.array(grid.blocked.shape) - 1)
        free = ~grid.blocked[blocks[..., 0], blocks[..., 1]].any(axis=1)
        ok = np.flatnonzero(free)
        a = int(cand[ok[-1]]) if ok.size else a + 1
        keep.append(a)
    return path[keep]


def robots_around(view: MindView, i: int, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Other robots batch row ``i`` knows of: ids (m,), reported positions (m, 2) and
    velocities (m, 2), and the age (m,) in ticks of each report.  Sources: radio memory
    heard within ``window`` ticks, and this tick's real neighbours not in that memory."""
    me = int(view.ids[i])
    peers = view.peers
    last = peers.last_tick[i]
    fresh = (last >= 0) & (view.tick - last <= window)
    if 0 <= me < fresh.size:
        fresh[me] = False
    ids = np.flatnonzero(fresh)
    pos = peers.position[i, ids]
    vel = peers.velocity[i, ids]
    ages = (view.tick - last[ids]).astype(np.float64)
    nb = view.neighbours
    known = set(ids.tolist()) | {me}
    extra = [j for j in range(nb.ids.shape[1]) if nb.ids[i, j] >= 0 and int(nb.ids[i, j]) not in known]
    if extra:
        ids = np.concatenate([ids, nb.ids[i, extra]])
        pos = np.concatenate([pos, nb.position[i, extra]])
        vel = np.concatenate([vel, nb.velocity[i, extra]])
        ages = np.concatenate([ages, np.ones(len(extra))])
    return ids, pos, vel, ages


class PathNavigator:
    """Grid-path follower with robot avoidance (see the module docstring).

    ``dt`` for extrapolating peers is the physics tick; everything else is in ``params``.
    """

    def __init__(self, params: NavParams | None = None) -> None:
        self.params = params or NavParams()
        p = self.params
        self._avoid = AvoidParams(
            max_velocity=p.max_velocity, max_acceleration=p.max_acceleration, dt=p.dt,
            collision_radius=p.grid.collision_radius, horizon=p.avoid_horizon, comfort=p.comfort,
            robot_margin=p.robot_margin,
        )
        self._tracks: dict[int, _Track] = {}

    # ------------------------------------------------------------------ protocol
    def reset(self, ids: np.ndarray, rng: np.random.Generator | int | None = None) -> None:
        """Forget every path (``rng`` is unused: the navigator is deterministic)."""
        self._tracks = {}

    def accelerate(self, view: MindView, targets: np.ndarray, new_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations (n, 2) px/s^2 and stuck flags (n,) bool for every batch row."""
        p = self.params
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        new_target = np.asarray(new_target, dtype=bool).reshape(-1)
        n = view.n
        accel = np.zeros((n, 2))
        stuck = np.zeros(n, dtype=bool)
        for i in range(n):
            v_des, stuck[i] = self._one(view, i, targets[i], bool(new_target[i]))
            accel[i] = (v_des - view.vel[i]) / p.dt
        return accel, stuck

    def path_of(self, robot_id: int) -> np.ndarray | None:
        """The current path (K, 2) ``(x, y)`` px of robot ``robot_id`` (None if none)."""
        tr = self._tracks.get(int(robot_id))
        return None if tr is None or tr.path is None else tr.path.copy()

    # ------------------------------------------------------------------ one robot
    def _one(self, view: MindView, i: int, target: np.ndarray, new: bool) -> tuple[np.ndarray, bool]:
        p = self.params
        rid, tick = int(view.ids[i]), int(view.tick)
        pos, vel = view.pos[i], view.vel[i]
        tr = self._tracks.get(rid)
        if tr is None or new or not np.array_equal(tr.target, target):
            tr = _Track(target=target.copy(), started=tick, best_tick=tick)
            self._tracks[rid] = tr
        local = LocalClearance(view.fused_obs[i], view.shape, pos, p.window_half)
        replan = tr.path is None and not tr.failed
        replan |= tick - tr.planned >= p.replan_every
        if not replan and tr.path is not None and (tick + rid) % p.check_every == 0:
            if self._blocked_ahead(tr, pos, local):
                replan, tr.best, tr.best_tick = True, math.inf, tick
            elif self._deviation(tr, pos) > p.max_deviation:
                replan = True
        if replan:
            self._plan(view, i, tr)
        if tr.path is None:
            return self._choose_velocity(view, i, np.zeros(2), local), True
        self._advance(tr, pos)
        remaining = float(tr.arc[-1] - tr.s + self._deviation(tr, pos))
        v_des = self._track_velocity(tr, pos, vel, local, remaining)
        v_des = self._choose_velocity(view, i, v_des, local)
        if remaining < tr.best - p.progress_eps:
            tr.best, tr.best_tick = remaining, tick
        at_goal = remaining <= p.goal_tolerance
        stuck = not at_goal and (tick - tr.best_tick >= p.stuck_ticks or tick - tr.started >= p.max_ticks_per_target)
        return v_des, stuck

    def _plan(self, view: MindView, i: int, tr: _Track) -> None:
        p = self.params
        tr.planned = int(view.tick)
        grid = build_plan_grid(view.map("fused_obs", i), p.grid)
        goal_block = grid.nearest_free(grid.block_of(tr.target), int(math.ceil(p.goal_snap / grid.scale)))
        tr.path, tr.arc, tr.seg, tr.s = None, None, 0, 0.0
        tr.failed = True
        if goal_block is None:
            return
        start_block = grid.block_of(view.pos[i])
        m = int(math.ceil(p.search_margin / grid.scale))
        hc, wc = grid.blocked.shape
        box = (
            max(min(start_block[0], goal_block[0]) - m, 0), min(max(start_block[0], goal_block[0]) + m + 1, hc),
            max(min(start_block[1], goal_block[1]) - m, 0), min(max(start_block[1], goal_block[1]) + m + 1, wc),
        )
        field_ = CostField(grid, view.pos[i], goal_block[None, :], find_all_ends=False, window=box)
        reached = field_.ok and np.isfinite(field_.cum[goal_block[0], goal_block[1]])
        if not reached and box != (0, hc, 0, wc):
            field_ = CostField(grid, view.pos[i], goal_block[None, :], find_all_ends=False)
            reached = field_.ok and np.isfinite(field_.cum[goal_block[0], goal_block[1]])
        if not reached:
            return
        in_goal_block = np.array_equal(grid.block_of(tr.target), goal_block)
        goal = tr.target if in_goal_block else grid.centre_of(goal_block)
        raw = field_.path_to(goal_block, goal)
        path = shortcut_path(raw, grid)
        tr.path = path
        tr.arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
        tr.failed = False

    # ------------------------------------------------------------------ geometry
    @staticmethod
    def _project(tr: _Track, pos: np.ndarray, first: int, last: int) -> tuple[int, float, np.ndarray]:
        """Closest point to ``pos`` on segments ``first..last``: (segment, arc, point)."""
        a = tr.path[first : last + 1]
        b = tr.path[first + 1 : last + 2]
        d = b - a
        ll = np.maximum((d**2).sum(1), 1e-12)
        t = np.clip(((pos - a) * d).sum(1) / ll, 0.0, 1.0)
        q = a + d * t[:, None]
        k = int(np.argmin(((q - pos) ** 2).sum(1)))
        return first + k, float(tr.arc[first + k] + t[k] * math.sqrt(ll[k])), q[k]

    def _advance(self, tr: _Track, pos: np.ndarray) -> None:
        nseg = tr.path.shape[0] - 1
        if nseg <= 0:
            tr.seg, tr.s = 0, 0.0
            return
        seg, s, _ = self._project(tr, pos, tr.seg, min(tr.seg + 2, nseg - 1))
        if s >= tr.s:
            tr.seg, tr.s = seg, s

    def _deviation(self, tr: _Track, pos: np.ndarray) -> float:
        if tr.path is None or tr.path.shape[0] < 2:
            return float(np.hypot(*(tr.target - pos))) if tr.path is None else float(np.hypot(*(tr.path[0] - pos)))
        nseg = tr.path.shape[0] - 1
        _, _, q = self._project(tr, pos, tr.seg, min(tr.seg + 2, nseg - 1))
        return float(np.hypot(*(q - pos)))

    def _point_at(self, tr: _Track, s: float) -> np.ndarray:
        s = min(max(s, 0.0), float(tr.arc[-1]))
        k = int(np.clip(np.searchsorted(tr.arc, s, side="right") - 1, 0, tr.path.shape[0] - 2)) if tr.path.shape[0] > 1 else 0
        if tr.path.shape[0] == 1:
            return tr.path[0].copy()
        seg_len = tr.arc[k + 1] - tr.arc[k]
        t = 0.0 if seg_len <= 0 else (s - tr.arc[k]) / seg_len
        return tr.path[k] + (tr.path[k + 1] - tr.path[k]) * min(max(t, 0.0), 1.0)

    def _blocked_ahead(self, tr: _Track, pos: np.ndarray, local: LocalClearance) -> bool:
        """Does the path within the window now pass through a forbidden-ish cell?"""
        if local.empty:
            return False
        p = self.params
        reach = p.window_half - p.grid.inflation - 1
        ends = [self._point_at(tr, tr.s + d) for d in np.arange(0.0, reach, 1.0)]
        pts = np.array(ends)
        near = np.hypot(*(pts - pos).T) <= reach
        return bool(np.any(local.at(pts[near]) <= p.grid.collision_radius + 0.5))

    # ------------------------------------------------------------------ velocity
    def _turn_speed(self, angle: float) -> float:
        p = self.params
        if angle <= 1e-6:
            return p.max_velocity
        if angle <= math.pi / 2:
            return min(p.max_velocity, max(p.min_speed, p.turn_speed / math.sin(angle)))
        return p.min_speed + (p.turn_speed - p.min_speed) * (math.pi - angle) / (math.pi / 2)

    def _track_velocity(self, tr: _Track, pos: np.ndarray, vel: np.ndarray, local: LocalClearance, remaining: float) -> np.ndarray:
        p = self.params
        look = None
        for frac in (1.0, 0.5, 0.25):
            cand = self._point_at(tr, tr.s + p.lookahead * frac)
            if local.empty or np.all(local.at_cells(segment_cells(pos, cand[None, :])[0]) > p.grid.collision_radius + 0.5):
                look = cand
                break
        if look is None:
            look = self._point_at(tr, tr.s)
        to_look = look - pos
        dist = float(np.hypot(*to_look))
        if dist < 1e-9:
            return np.zeros(2)
        brake = p.brake_share * p.max_acceleration
        speed = min(p.max_velocity, math.sqrt(2.0 * brake * max(remaining - 0.5 * p.goal_tolerance, 0.0)), 2.0 * remaining)
        # Corners ahead: arrive at each with a speed that leaves at most turn_speed sideways.
        path, arc = tr.path, tr.arc
        horizon = p.max_velocity**2 / (2.0 * brake) + p.lookahead
        k = tr.seg + 1
        while k < path.shape[0] - 1 and arc[k] - tr.s <= horizon:
            u0, u1 = path[k] - path[k - 1], path[k + 1] - path[k]
            n0, n1 = float(np.hypot(*u0)), float(np.hypot(*u1))
            if n0 > 1e-9 and n1 > 1e-9:
                cosang = float(np.clip(np.dot(u0, u1) / (n0 * n1), -1.0, 1.0))
                vt = self._turn_speed(math.acos(cosang))
                ahead = max(arc[k] - tr.s - 0.5 * p.lookahead, 0.0)
                speed = min(speed, math.sqrt(vt * vt + 2.0 * brake * ahead))
            k += 1
        return to_look / dist * speed

    def _choose_velocity(self, view: MindView, i: int, v_des: np.ndarray, local: LocalClearance) -> np.ndarray:
        p = self.params
        ids, q, vq, ages = robots_around(view, i, p.peer_window)
        now = q + vq * (ages * p.dt)[:, None]
        return select_velocity(view.pos[i], view.vel[i], v_des, local, now, vq, ids < int(view.ids[i]), self._avoid)
