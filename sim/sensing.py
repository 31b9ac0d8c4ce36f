"""Range sensing: what each robot's sensor covers at one tick, as square windows.

A robot at ``(x, y)`` stands in cell ``(r, c) = (floor(y), floor(x))``; its window has side
``P = 2 * ceil(radius) + 1`` with top-left cell ``origin = (r - R, c - R)``, ``R = ceil(radius)``,
so window cell ``[i, j]`` is map cell ``(r - R + i, c - R + j)`` and the robot's cell is the
window centre.  A cell is *sensed* when it is inside the map and its centre
``(col + 0.5, row + 0.5)`` is within ``radius`` px (``<=``) of the robot's position: the paper's
disk sensor, which sees through obstacles.

With ``line_of_sight=True`` a sensed cell must also be visible: the segment from the centre of
the robot's cell to the centre of the target cell must not pass through the interior of an
obstacle cell other than the target (obstacle cells themselves are seen, what lies behind them
is not), nor through a lattice corner whose two off-segment cells are both obstacles (a
diagonal wall has no gaps).  Casting from the cell centre rather than the exact position
(at most 0.71 px off) makes the ray tables depend on the window offset only, so they are
computed once per radius and applied to all robots by gathering.

**Other robots** (:func:`sense_robots`): a robot senses every other robot whose exact position
is within ``radius`` px (``<=``) of its own, with that robot's id, true position and true
velocity.  The velocity is what a tracker gets by differencing two consecutive detections: the
world integrates semi-implicitly (``p_k = p_(k-1) + v_k * dt``, a held robot has ``v_k = 0``
and did not move), so the difference over one tick *is* ``v_k``; we report ``v_k`` itself rather
than re-deriving it with rounding.  The id stands for what a real team gets from tags or
beacons; it lets two robots agree on who gives way.  Line of sight applies to robots exactly as
to cells: the disk sensor sees robots through obstacles, and with ``line_of_sight=True`` a robot
is seen only if the ray from the observer's cell centre to its cell centre is clear by the rule
above.  Robots do not occlude cells or each other (they are points of radius 3 px).

**Imperfect sensors** (:func:`corrupt`): each sensed cell is misreported independently with
probability ``fp`` (free reported as obstacle, a false positive) or ``fn`` (obstacle reported
free, a false negative).  The draws of robot ``r`` at tick ``k`` come from their own stream,
``SeedSequence(entropy, spawn_key=(*noise.spawn_key, r, k))`` of the run's ``sensor`` stream
(:func:`cell_uniforms`): one uniform per window cell, so they depend neither on the team in a
batch nor on which ticks were sensed before (a restarted sim draws the same).  With both rates
0 nothing is drawn and the windows are exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .config import WorldConfig

__all__ = ["patch_side", "patch_offsets", "sense", "sense_robots", "cell_uniforms", "corrupt", "check_rate",
           "Reading", "observe", "scatter_patches", "sensed_mask"]


def patch_side(radius: float) -> int:
    """P = 2 * ceil(radius) + 1, the side of a sensor window (cells)."""
    return 2 * int(math.ceil(radius)) + 1


def patch_offsets(radius: float) -> np.ndarray:
    """(P, P, 2) int64: ``(drow, dcol)`` of each window cell relative to the robot's cell."""
    half = int(math.ceil(radius))
    d = np.arange(-half, half + 1, dtype=np.int64)
    drow, dcol = np.meshgrid(d, d, indexing="ij")
    return np.stack([drow, dcol], axis=-1)


def _ray_blockers(di: int, dj: int) -> tuple[list[tuple[int, int]], list[tuple[tuple[int, int], tuple[int, int]]]]:
    """Cells whose interior the segment from cell (0, 0)'s centre to cell (di, dj)'s centre
    crosses (endpoints' cells excluded), and the off-segment cell pairs of lattice corners it
    passes through exactly.  Doubled coordinates keep every endpoint an integer."""
    singles: list[tuple[int, int]] = []
    if di or dj:
        # Segment (1 + 2*dj*t, 1 + 2*di*t), t in [0, 1]; cell (r, c) is (2c, 2c+2) x (2r, 2r+2).
        def interval(d: int, k: int) -> tuple[float, float]:
            if d == 0:
                return (-math.inf, math.inf) if k == 0 else (math.inf, -math.inf)
            a, b = (2 * k - 1) / (2 * d), (2 * k + 1) / (2 * d)
            return (min(a, b), max(a, b))

        for r in range(min(0, di), max(0, di) + 1):
            ty = interval(di, r)
            for c in range(min(0, dj), max(0, dj) + 1):
                if (r, c) in ((0, 0), (di, dj)):
                    continue
                tx = interval(dj, c)
                # Float division of small integers is correctly rounded, so equal rationals
                # compare equal and touching-only intervals are rejected exactly.
                lo, hi = max(tx[0], ty[0], 0.0), min(tx[1], ty[1], 1.0)
                if lo < hi:
                    singles.append((r, c))
    pairs: list[tuple[tuple[int, int], tuple[int, int]]] = []
    if di and dj:
        for a in range(min(0, dj) + 1, max(0, dj) + 1):
            # Lattice point (2a, 2b): (2a - 1) * di == (2b - 1) * dj, strictly inside the segment.
            num = (2 * a - 1) * di
            if num % dj or (num // dj) % 2 == 0:
                continue
            b = (num // dj + 1) // 2
            if (dj > 0) == (di > 0):
                pairs.append(((b - 1, a), (b, a - 1)))
            else:
                pairs.append(((b - 1, a - 1), (b, a)))
    return singles, pairs


@lru_cache(maxsize=8)
def _los_tables(half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CSR tables over flat window indices: (single_idx, single_ptr, pair_a, pair_b, pair_ptr)."""
    p = 2 * half + 1
    s_idx: list[int] = []
    s_ptr = [0]
    pa: list[int] = []
    pb: list[int] = []
    p_ptr = [0]
    flat = lambda rc: (rc[0] + half) * p + (rc[1] + half)  # noqa: E731
    for di in range(-half, half + 1):
        for dj in range(-half, half + 1):
            # Cells further than the window's inscribed disk (+1) are never sensed, and a robot
            # within the radius stands in a cell at most (half + sqrt 2) away: skip the rest.
            if di * di + dj * dj <= (half + 2) ** 2:
                singles, pairs = _ray_blockers(di, dj)
            else:
                singles, pairs = [], []
            s_idx.extend(flat(rc) for rc in singles)
            s_ptr.append(len(s_idx))
            pa.extend(flat(x) for x, _ in pairs)
            pb.extend(flat(y) for _, y in pairs)
            p_ptr.append(len(pa))
    arr = lambda x: np.asarray(x, dtype=np.int64)  # noqa: E731
    return arr(s_idx), arr(s_ptr), arr(pa), arr(pb), arr(p_ptr)


def _segment_any(values: np.ndarray, ptr: np.ndarray) -> np.ndarray:
    """(N, L) bool and CSR pointers (T+1,) -> (N, T) bool: any value within each segment."""
    n = values.shape[0]
    csum = np.zeros((n, values.shape[1] + 1), dtype=np.int32)
    np.cumsum(values, axis=1, out=csum[:, 1:])
    return (csum[:, ptr[1:]] - csum[:, ptr[:-1]]) > 0


def sense(
    grid: np.ndarray, pos: np.ndarray, radius: float, line_of_sight: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sensor windows of N robots (see the module docstring for the geometry).

    ``grid``: (H, W) bool ground map.  ``pos``: (N, 2) float64 (x, y) px, finite.
    Returns ``origin`` (N, 2) int64 ``(row0, col0)`` (may be negative / past the edge),
    ``sensed`` (N, P, P) bool and ``obstacles`` (N, P, P) bool (ground truth where sensed,
    False elsewhere).
    """
    grid = np.asarray(grid, dtype=bool)
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(pos).all():
        raise ValueError("sense() needs finite positions")
    h, w = grid.shape
    half = int(math.ceil(radius))
    p = 2 * half + 1
    n = pos.shape[0]
    cell = np.floor(pos[:, ::-1]).astype(np.int64)  # (row, col)
    origin = cell - half
    d = np.arange(p, dtype=np.int64)
    rows = origin[:, 0, None] + d  # (N, P)
    cols = origin[:, 1, None] + d
    in_r = (rows >= 0) & (rows < h)
    in_c = (cols >= 0) & (cols < w)
    inside = in_r[:, :, None] & in_c[:, None, :]

    # Offsets of cell centres from the exact position (sub-cell part matters for the disk).
    dy = rows + 0.5 - pos[:, 1, None]
    dx = cols + 0.5 - pos[:, 0, None]
    sensed = (dy[:, :, None] ** 2 + dx[:, None, :] ** 2 <= radius * radius) & inside

    window = grid[np.clip(rows, 0, h - 1)[:, :, None], np.clip(cols, 0, w - 1)[:, None, :]]
    window &= inside
    if line_of_sight and n:
        sensed &= ~_blocked(window, half)
    return origin, sensed, window & sensed


def _windows(grid: np.ndarray, cell: np.ndarray, half: int) -> np.ndarray:
    """(N, P, P) bool: the ground map around each robot's cell ``(row, col)`` (N, 2), cells
    off the map False."""
    h, w = grid.shape
    d = np.arange(-half, half + 1, dtype=np.int64)
    rows = cell[:, 0, None] + d
    cols = cell[:, 1, None] + d
    inside = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
    return grid[np.clip(rows, 0, h - 1)[:, :, None], np.clip(cols, 0, w - 1)[:, None, :]] & inside


def _blocked(window: np.ndarray, half: int) -> np.ndarray:
    """(N, P, P) bool: window cells whose ray from the centre cell is blocked (module docstring)."""
    n, p, _ = window.shape
    s_idx, s_ptr, pa, pb, p_ptr = _los_tables(half)
    flat = window.reshape(n, p * p)
    blocked = _segment_any(flat[:, s_idx], s_ptr)
    if len(pa):
        blocked |= _segment_any(flat[:, pa] & flat[:, pb], p_ptr)
    return blocked.reshape(n, p, p)


def sense_robots(
    pos: np.ndarray, vel: np.ndarray, radius: float, grid: np.ndarray | None = None, line_of_sight: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The other robots each of N robots senses (module docstring, "Other robots").

    ``pos``/``vel``: (N, 2) float64 px, px/s, finite; row r is robot r.  ``grid`` (H, W) bool
    is needed with ``line_of_sight`` only.  Returns ``ids`` (N, K) int64, the sensed robots of
    each row in ascending id order, -1 after them; ``position`` (N, K, 2) and ``velocity``
    (N, K, 2) float64, zero in empty slots.  K is the largest count of any row (0 when nobody
    senses anybody).
    """
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    vel = np.asarray(vel, dtype=np.float64).reshape(-1, 2)
    if vel.shape != pos.shape:
        raise ValueError(f"sense_robots(): pos {pos.shape} and vel {vel.shape} disagree")
    if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
        raise ValueError("sense_robots() needs finite positions and velocities")
    n = pos.shape[0]
    dx = pos[None, :, 0] - pos[:, None, 0]
    dy = pos[None, :, 1] - pos[:, None, 1]
    seen = dx * dx + dy * dy <= radius * radius
    np.fill_diagonal(seen, False)
    if line_of_sight and seen.any():
        if grid is None:
            raise ValueError("sense_robots() with line_of_sight needs the grid")
        half = int(math.ceil(radius))
        cell = np.floor(pos[:, ::-1]).astype(np.int64)
        blocked = _blocked(_windows(np.asarray(grid, dtype=bool), cell, half), half)
        i, j = np.nonzero(seen)
        off = cell[j] - cell[i] + half  # within the window: |floor(a) - floor(b)| <= ceil(|a - b|)
        seen[i, j] = ~blocked[i, off[:, 0], off[:, 1]]
    counts = seen.sum(axis=1)
    k = int(counts.max()) if n else 0
    ids = np.full((n, k), -1, dtype=np.int64)
    position = np.zeros((n, k, 2))
    velocity = np.zeros((n, k, 2))
    if k:
        i, j = np.nonzero(seen)  # row-major: ascending j within each row
        slot = np.arange(i.size) - np.repeat(np.cumsum(counts) - counts, counts)
        ids[i, slot] = j
        position[i, slot] = pos[j]
        velocity[i, slot] = vel[j]
    return ids, position, velocity


def check_rate(name: str, value: float) -> float:
    """``value`` as a float in [0, 1) (a sensor error rate); ValueError naming ``name`` otherwise."""
    v = float(value)
    if not (0.0 <= v < 1.0):
        raise ValueError(f"{name} must be a rate in [0, 1), got {value!r}")
    return v


def cell_uniforms(noise: np.random.SeedSequence, robots: np.ndarray, tick: int, side: int) -> np.ndarray:
    """(N, P, P) float64 uniforms in [0, 1): robot ``robots[i]``'s draws for its window at
    ``tick`` (module docstring, "Imperfect sensors"; P = ``side``)."""
    robots = np.asarray(robots, dtype=np.int64).reshape(-1)
    out = np.empty((robots.size, side, side))
    for i, r in enumerate(robots.tolist()):
        seq = np.random.SeedSequence(noise.entropy, spawn_key=(*noise.spawn_key, int(r), int(tick)))
        out[i] = np.random.default_rng(seq).random((side, side))
    return out


def corrupt(obstacles: np.ndarray, sensed: np.ndarray, uniforms: np.ndarray, fp: float, fn: float) -> np.ndarray:
    """Reported obstacles (N, P, P) bool: ``obstacles`` (ground truth in the ``sensed`` cells)
    with sensed free cells flipped where ``uniforms < fp`` and sensed obstacle cells where
    ``uniforms < fn`` (all three (N, P, P)).  Cells not sensed stay False."""
    flip = np.where(obstacles, uniforms < fn, uniforms < fp) & sensed
    return (obstacles ^ flip) & sensed


@dataclass
class Reading:
    """What the world's sensors give every robot at one tick (:func:`observe`).

    ``origin`` (N, 2), ``sensed`` and ``obstacles`` (N, P, P) as :func:`sense` returns them
    (``obstacles`` as reported: misread cells flipped when the sensor is imperfect);
    ``robots``: :func:`sense_robots`'s ``(ids, position, velocity)``, None when robot
    sensing is off (the paper's model).
    """

    origin: np.ndarray
    sensed: np.ndarray
    obstacles: np.ndarray
    robots: tuple[np.ndarray, np.ndarray, np.ndarray] | None


def observe(grid: np.ndarray, pos: np.ndarray, vel: np.ndarray, world: WorldConfig, tick: int,
            noise: np.random.SeedSequence | None = None) -> Reading:
    """Every robot's sensing at ``tick`` under ``world``'s sensor settings: the windows
    (:func:`sense`), misread with ``world.sensor_fp`` / ``sensor_fn`` from the ``noise``
    stream (needed only when a rate is above 0; nothing is drawn otherwise), and the other
    robots (:func:`sense_robots`) when ``world.robot_sensing``.  ``pos``/``vel`` (N, 2): row r
    is robot r.  Both runtimes sense through this function."""
    fp = check_rate("sensor_fp", world.sensor_fp)
    fn = check_rate("sensor_fn", world.sensor_fn)
    origin, sensed, obstacles = sense(grid, pos, world.sensing_radius, world.line_of_sight)
    if fp > 0.0 or fn > 0.0:
        if noise is None:
            raise ValueError("an imperfect sensor (sensor_fp / sensor_fn > 0) needs its noise stream")
        u = cell_uniforms(noise, np.arange(sensed.shape[0]), tick, sensed.shape[-1])
        obstacles = corrupt(obstacles, sensed, u, fp, fn)
    robots = sense_robots(pos, vel, world.sensing_radius, grid, world.line_of_sight) if world.robot_sensing else None
    return Reading(origin, sensed, obstacles, robots)


def scatter_patches(shape: tuple[int, int], origin: np.ndarray, patches: np.ndarray) -> np.ndarray:
    """Place N windows (N, P, P) bool at ``origin`` (N, 2) into full maps (N, H, W) bool;
    the parts of a window outside the map are dropped."""
    h, w = shape
    n, p, _ = patches.shape
    d = np.arange(p, dtype=np.int64)
    rows = np.broadcast_to(origin[:, 0, None, None] + d[None, :, None], (n, p, p))
    cols = np.broadcast_to(origin[:, 1, None, None] + d[None, None, :], (n, p, p))
    idx = np.broadcast_to(np.arange(n)[:, None, None], (n, p, p))
    keep = patches & (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    out = np.zeros((n, h, w), dtype=bool)
    out[idx[keep], rows[keep], cols[keep]] = True
    return out


def sensed_mask(
    grid: np.ndarray, pos: np.ndarray, radius: float, line_of_sight: bool = False
) -> np.ndarray:
    """(N, H, W) bool: the cells each robot senses, as full maps (for tests and plots)."""
    origin, sensed, _ = sense(grid, pos, radius, line_of_sight)
    return scatter_patches(np.asarray(grid).shape, origin, sensed)
