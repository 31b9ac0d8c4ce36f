"""Point-robot kinematics, collisions with obstacles and between robots, and spawning.

Conventions: positions ``(x, y)`` in px (float64, ``x`` is the column), velocities in px/s,
accelerations in px/s^2; the robot stands in cell ``(row, col) = (floor(y), floor(x))``;
maps are boolean ``(H, W)`` grids, True = obstacle.

One tick (:func:`step`), for every robot at once:

1. a command with a NaN or inf component is rejected: it acts as zero acceleration and is
   counted in ``RobotState.rejected_commands`` (a policy blowing up must not teleport a robot);
2. ``a`` is clipped to ``amax`` in magnitude, keeping its direction (paper Sec. 6.2);
3. semi-implicit Euler: ``v' = clip(v + a * dt, vmax)``, ``p' = p + v' * dt``;
4. obstacle collision: ``p'`` lies in a *forbidden* cell, i.e. one whose centre is within
   ``collision_radius`` of an obstacle cell's centre, or outside the map (see
   :func:`forbidden_grid`).  Only the end position is checked: one tick moves at most
   ``vmax * dt`` px (1 px with the presets), far less than the dilation, so nothing tunnels;
5. robot collision: two resolved positions closer than ``2 * collision_radius`` while at least
   one of the two robots moves this tick.  Both robots of such a pair stop (resolution is
   symmetric, so the outcome does not depend on robot ids); stopping a robot can create a
   new conflict with a third one, so this repeats until nothing changes (at most N rounds);
6. a colliding robot stays at its old position with zero velocity; the collision is counted
   per robot and kind.  A robot can count both kinds in one tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .config import WorldConfig

__all__ = [
    "RobotState",
    "StepResult",
    "clip_norm",
    "forbidden_grid",
    "in_forbidden",
    "largest_component",
    "step",
    "spawn",
    "spawn_region",
]


@dataclass
class RobotState:
    """State of N robots.

    ``pos``/``vel``: (N, 2) float64, px and px/s.  Cumulative per-robot counters:
    ``distance`` (N,) float64 px travelled; ``obstacle_collisions``, ``robot_collisions``,
    ``rejected_commands`` (N,) int64 ticks.  Counters default to zeros.
    """

    pos: np.ndarray
    vel: np.ndarray
    distance: np.ndarray | None = None
    obstacle_collisions: np.ndarray | None = None
    robot_collisions: np.ndarray | None = None
    rejected_commands: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.pos = np.array(self.pos, dtype=np.float64).reshape(-1, 2)
        self.vel = np.array(self.vel, dtype=np.float64).reshape(-1, 2)
        n = self.pos.shape[0]
        if self.vel.shape != (n, 2):
            raise ValueError(f"pos {self.pos.shape} and vel {self.vel.shape} disagree")
        if self.distance is None:
            self.distance = np.zeros(n)
        for name in ("obstacle_collisions", "robot_collisions", "rejected_commands"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(n, dtype=np.int64))

    @classmethod
    def at_rest(cls, pos: np.ndarray) -> RobotState:
        """Robots at ``pos`` (N, 2) with zero velocity and zero counters."""
        pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
        return cls(pos=pos, vel=np.zeros_like(pos))

    @property
    def n(self) -> int:
        return int(self.pos.shape[0])


@dataclass
class StepResult:
    """Outcome of one tick: the new state and what happened to each robot (all (N,)).

    ``moved``: float64 px travelled this tick; ``obstacle_hit``/``robot_hit``: bool, the
    robot collided (and so stayed put); ``rejected``: bool, its command was not finite.
    """

    state: RobotState
    moved: np.ndarray
    obstacle_hit: np.ndarray
    robot_hit: np.ndarray
    rejected: np.ndarray


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """Rows of ``v`` (N, 2) longer than ``limit`` scaled to length ``limit``, direction kept.

    Rows with a non-finite component become zero (a direction cannot be trusted from them).
    Returns a new (N, 2) float64 array.
    """
    v = np.asarray(v, dtype=np.float64)
    finite = np.isfinite(v).all(axis=-1, keepdims=True)
    v = np.where(finite, v, 0.0)
    norm = np.hypot(v[..., 0], v[..., 1])[..., None]
    scale = np.where(norm > limit, limit / np.where(norm > 0.0, norm, 1.0), 1.0)
    return v * scale


def forbidden_grid(grid: np.ndarray, radius: float) -> np.ndarray:
    """Cells where a robot would collide with an obstacle: (H, W) bool.

    A cell is forbidden when its centre is within ``radius`` px (Euclidean, ``<=``) of the
    centre of an obstacle cell or of a cell outside the map (the map is padded with one ring of
    obstacles: the nearest outside cell is always in that ring).  Compute once per map.
    """
    padded = np.pad(np.asarray(grid, dtype=bool), 1, constant_values=True)
    dist = ndimage.distance_transform_edt(~padded)
    return dist[1:-1, 1:-1] <= radius


def in_forbidden(forbidden: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(N,) bool: position (N, 2) lies in a forbidden cell, outside the map, or is not finite."""
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    h, w = forbidden.shape
    ok = np.all(np.isfinite(pos), axis=1)
    safe = np.where(ok[:, None], pos, -1.0)
    col = np.floor(safe[:, 0]).astype(np.int64)
    row = np.floor(safe[:, 1]).astype(np.int64)
    inside = ok & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    hit = np.ones(pos.shape[0], dtype=bool)
    hit[inside] = forbidden[row[inside], col[inside]]
    return hit


def _candidate_pairs(old: np.ndarray, new: np.ndarray, stopped: np.ndarray, min_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(i, j)`` (two (P,) int64 arrays) that can come closer than ``min_dist`` in
    :func:`_robot_conflicts`: a superset of them, found in O(N log N + P).

    A robot's resolved position is its ``old`` or its ``new`` one (an already ``stopped``
    robot's is always ``old``), so by the triangle inequality a pair can conflict only if
    ``|old_i - old_j| < min_dist + s_i + s_j`` with ``s`` the length of the step.  Robots are
    sorted by x, pairs within the largest such reach in x are listed, then the per-pair bound
    is checked (with a relative margin far above rounding, so nothing that can conflict is
    left out).
    """
    n = old.shape[0]
    step_len = np.where(stopped, 0.0, np.hypot(new[:, 0] - old[:, 0], new[:, 1] - old[:, 1]))
    reach = float(min_dist) + 2.0 * float(step_len.max(initial=0.0))
    if not (np.isfinite(reach) and np.isfinite(old).all()):
        i, j = np.triu_indices(n, k=1)
        return i.astype(np.int64), j.astype(np.int64)
    margin = 1e-9 * (1.0 + reach)
    order = np.argsort(old[:, 0], kind="stable")
    xs = old[order, 0]
    last = np.searchsorted(xs, xs + reach + margin, side="right")
    count = last - np.arange(n) - 1
    total = int(count.sum())
    first = np.repeat(np.arange(n), count)
    offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    a, b = order[first], order[first + 1 + offset]
    d = old[a] - old[b]
    bound = float(min_dist) + step_len[a] + step_len[b]
    keep = d[:, 0] ** 2 + d[:, 1] ** 2 < bound * bound * (1.0 + 1e-9) + margin
    a, b = a[keep], b[keep]
    return np.minimum(a, b), np.maximum(a, b)


def _robot_conflicts(old: np.ndarray, new: np.ndarray, stopped: np.ndarray, min_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Resolve robot-robot collisions: returns (robot_hit, stopped), both (N,) bool.

    Rounds of the rule of the module docstring (step 5), evaluated on the candidate pairs of
    :func:`_candidate_pairs` only: the other pairs can never be close, so each round finds
    exactly the conflicts an all-pairs round would, with the same float arithmetic."""
    n = old.shape[0]
    stopped = stopped.copy()
    hit = np.zeros(n, dtype=bool)
    i, j = _candidate_pairs(old, new, stopped, min_dist)
    if i.size == 0:
        return hit, stopped
    changed = np.any(new != old, axis=1)
    for _ in range(n + 1):
        p = np.where(stopped[:, None], old, new)
        moving = changed & ~stopped
        d = p[i] - p[j]
        close = (d[:, 0] ** 2 + d[:, 1] ** 2) < min_dist * min_dist
        conflict = close & (moving[i] | moving[j])
        if not conflict.any():
            break
        involved = np.zeros(n, dtype=bool)
        involved[i[conflict]] = True
        involved[j[conflict]] = True
        hit |= involved
        stopped |= involved
    return hit, stopped


def step(
    state: RobotState,
    accel: np.ndarray,
    grid: np.ndarray,
    cfg: WorldConfig,
    forbidden: np.ndarray | None = None,
) -> StepResult:
    """Advance N robots by one tick of ``cfg.dt`` s (see the module docstring for the rules).

    ``accel``: (N, 2) commanded accelerations (px/s^2, any magnitude).  ``grid``: (H, W) bool
    ground map.  ``forbidden``: :func:`forbidden_grid` of ``grid`` for ``cfg.collision_radius``;
    pass it (computed once per map) to avoid recomputing it every tick.
    """
    accel = np.asarray(accel, dtype=np.float64).reshape(-1, 2)
    n = state.n
    if accel.shape != (n, 2):
        raise ValueError(f"accel has shape {accel.shape}, expected ({n}, 2)")
    if forbidden is None:
        forbidden = forbidden_grid(grid, cfg.collision_radius)

    rejected = ~np.all(np.isfinite(accel), axis=1)
    a = clip_norm(accel, cfg.max_acceleration)
    v_new = clip_norm(state.vel + a * cfg.dt, cfg.max_velocity)
    p_new = state.pos + v_new * cfg.dt

    obstacle_hit = in_forbidden(forbidden, p_new)
    robot_hit, stopped = _robot_conflicts(state.pos, p_new, obstacle_hit, 2.0 * cfg.collision_radius)

    pos = np.where(stopped[:, None], state.pos, p_new)
    vel = np.where(stopped[:, None], 0.0, v_new)
    moved = np.hypot(pos[:, 0] - state.pos[:, 0], pos[:, 1] - state.pos[:, 1])
    new_state = RobotState(
        pos=pos,
        vel=vel,
        distance=state.distance + moved,
        obstacle_collisions=state.obstacle_collisions + obstacle_hit,
        robot_collisions=state.robot_collisions + robot_hit,
        rejected_commands=state.rejected_commands + rejected,
    )
    return StepResult(new_state, moved, obstacle_hit, robot_hit, rejected)


def largest_component(allowed: np.ndarray) -> np.ndarray:
    """(H, W) bool: the largest 4-connected component of ``allowed`` (robots cannot squeeze
    diagonally), the lowest-labelled on ties; ValueError when ``allowed`` has no cell."""
    labels, count = ndimage.label(allowed)
    if count == 0:
        raise ValueError("the map has no cell where a robot fits (everything is forbidden)")
    sizes = np.bincount(labels.ravel())[1:]
    return labels == int(np.argmax(sizes)) + 1


def spawn_region(
    allowed: np.ndarray, centre: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Cells (K, 2) (row, col) of ``allowed`` (H, W) bool within ``radius`` px of ``centre`` in
    its 4-connected component, and the centre (x, y) actually used (see :func:`spawn`)."""
    h, w = allowed.shape
    row, col = int(np.floor(centre[1])), int(np.floor(centre[0]))
    if 0 <= row < h and 0 <= col < w and allowed[row, col]:
        labels, _ = ndimage.label(allowed)  # 4-connectivity: robots cannot squeeze diagonally
        region = labels == labels[row, col]
    else:
        # The centre is blocked (a user map): use the largest free component, around its cell
        # nearest the requested centre, so the team still starts together.
        region = largest_component(allowed)
        rr, cc = np.nonzero(region)
        k = int(np.argmin((cc + 0.5 - centre[0]) ** 2 + (rr + 0.5 - centre[1]) ** 2))
        centre = np.array([cc[k] + 0.5, rr[k] + 0.5])
    rr, cc = np.nonzero(region)
    near = (cc + 0.5 - centre[0]) ** 2 + (rr + 0.5 - centre[1]) ** 2 <= radius * radius
    return np.stack([rr[near], cc[near]], axis=1), centre


def spawn(
    n: int,
    grid: np.ndarray,
    cfg: WorldConfig,
    rng: np.random.Generator,
    centre: np.ndarray | None = None,
    *,
    margin: float = 1.0,
    forbidden: np.ndarray | None = None,
    max_rounds: int = 200,
) -> np.ndarray:
    """Random start positions (n, 2) float64 (x, y) px in the central clearing.

    Every position is within ``cfg.clearing_radius`` of ``centre`` (default: the map centre
    ``(W / 2, H / 2)``), in a non-forbidden cell of the 4-connected free component that holds the
    centre, and at least ``2 * collision_radius + margin`` px from every other one.  If the centre
    cell is forbidden (user maps), the largest free component is used instead, around its cell
    nearest to the requested centre.  Rejection sampling in batches: deterministic for a given
    ``rng`` state.  Raises ValueError if ``n`` robots do not fit after ``max_rounds`` batches.
    Runs choose between this and the other start modes through :mod:`sim.spawn`.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    grid = np.asarray(grid, dtype=bool)
    h, w = grid.shape
    if forbidden is None:
        forbidden = forbidden_grid(grid, cfg.collision_radius)
    centre = np.array([w / 2.0, h / 2.0] if centre is None else centre, dtype=np.float64)
    radius = float(cfg.clearing_radius)
    cells, centre = spawn_region(~forbidden, centre, radius)
    min_dist = 2.0 * cfg.collision_radius + margin
    if n == 0:
        return np.zeros((0, 2))
    if len(cells) < n:
        raise ValueError(
            f"cannot spawn {n} robots: only {len(cells)} free cells within {radius} px of "
            f"centre {tuple(centre.tolist())}"
        )
    placed = np.zeros((0, 2))
    for _ in range(max_rounds):
        k = max(8 * (n - len(placed)), 32)
        pick = cells[rng.integers(0, len(cells), size=k)]
        cand = pick[:, ::-1] + rng.random((k, 2))
        d = cand - centre
        cand = cand[d[:, 0] ** 2 + d[:, 1] ** 2 <= radius * radius]
        if len(placed):
            dd = cand[:, None, :] - placed[None, :, :]
            cand = cand[((dd ** 2).sum(-1) >= min_dist * min_dist).all(axis=1)]
        # Greedy in draw order among this batch's survivors (they may overlap each other).
        for c in cand:
            if len(placed) == n:
                break
            if len(placed) == 0 or (((placed - c) ** 2).sum(-1) >= min_dist * min_dist).all():
                placed = np.vstack([placed, c])
        if len(placed) == n:
            return placed
    raise ValueError(
        f"cannot spawn {n} robots {min_dist} px apart within {radius} px of centre "
        f"{tuple(centre.tolist())} ({len(cells)} free cells; placed {len(placed)} in {max_rounds} rounds)"
    )
