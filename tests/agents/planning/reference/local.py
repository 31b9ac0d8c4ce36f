"""What a robot knows about obstacles right around it, and checks of short motions.

The world (``sim.kinematics``) stops a robot whose new position lies in a *forbidden* cell:
one whose centre is within the collision radius of an obstacle cell's centre, or outside
the map.  :class:`LocalClearance` gives, for cells near the robot, the distance (px) from
the cell's centre to the nearest obstacle centre the robot knows of (its fused map), so
"forbidden" is ``clearance <= collision_radius`` exactly as in the world.

A window covers ``2 * half + 1`` cells around one robot; queries farther than ``half - d``
from its centre are only right for distances up to ``d``.  :class:`BatchClearance` stacks
the windows of a batch so that checks of many candidate motions are one array lookup.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from agents import bitmaps

__all__ = ["LocalClearance", "ClearanceCache", "BatchClearance", "segment_cells", "braking_positions"]


class LocalClearance:
    """Clearance field of one robot's fused obstacle map around ``centre``.

    ``packed``: (H, Wq) uint64 fused obstacle map; ``shape``: (H, W); ``centre``: (2,)
    ``(x, y)`` px; ``half``: window half-side in cells.  Cells outside the map are obstacles.
    """

    def __init__(self, packed: np.ndarray, shape: tuple[int, int], centre: np.ndarray, half: int) -> None:
        h, w = shape
        row, col = int(np.floor(centre[1])), int(np.floor(centre[0]))
        self.centre = np.array([col + 0.5, row + 0.5])
        self.origin = np.array([row - half, col - half], dtype=np.int64)
        side = 2 * half + 1
        obst = np.ones((side, side), dtype=bool)
        r0, r1 = max(row - half, 0), min(row + half + 1, h)
        c0, c1 = max(col - half, 0), min(col + half + 1, w)
        if r0 < r1 and c0 < c1:
            obst[r0 - self.origin[0] : r1 - self.origin[0], c0 - self.origin[1] : c1 - self.origin[1]] = (
                bitmaps.unpack_region(packed, slice(r0, r1), c0, c1)
            )
        self.obstacles = obst
        self.empty = not obst.any()
        self._dist: np.ndarray | None = None

    @property
    def distance(self) -> np.ndarray:
        """(P + 2, P + 2) float64: centre distance (px) of each window cell to the nearest
        obstacle, with a ring of inf around the window (outside it nothing is known)."""
        if self._dist is None:
            side = self.obstacles.shape[0]
            self._dist = np.full((side + 2, side + 2), np.inf)
            if not self.empty:
                self._dist[1:-1, 1:-1] = ndimage.distance_transform_edt(~self.obstacles)
        return self._dist

    def at_cells(self, cells: np.ndarray) -> np.ndarray:
        """Clearance (px) of cells (..., 2) ``(row, col)``; inf outside the window (unknown)."""
        cells = np.asarray(cells, dtype=np.int64)
        if self.empty:
            return np.full(cells.shape[:-1], np.inf)
        rc = np.clip(cells - self.origin + 1, 0, self.obstacles.shape[0] + 1)
        return self.distance[rc[..., 0], rc[..., 1]]

    def at(self, pos: np.ndarray) -> np.ndarray:
        """Clearance (px) of the cells holding positions (..., 2) ``(x, y)``."""
        pos = np.asarray(pos, dtype=np.float64)
        return self.at_cells(np.floor(pos[..., ::-1]).astype(np.int64))

class ClearanceCache:
    """Per-robot :class:`LocalClearance` windows, reused while they give the same answers.

    Queries are thresholds up to ``reach`` px on cells up to ``zone - reach`` cells from the
    robot.  A window of half-side ``zone + reuse`` is reused while the robot stays within
    ``reuse`` cells of its centre and the obstacle bits within ``zone`` of the robot are
    unchanged: obstacles added farther away cannot bring a queried cell within ``reach``.
    (Without this every tick would pay an EDT: new obstacles keep appearing at the sensing
    edge, inside any window that is big enough.)
    """

    def __init__(self, zone: int, reuse: int) -> None:
        self.zone = int(zone)
        self.reuse = int(reuse)
        self._windows: dict[int, LocalClearance] = {}

    def clear(self) -> None:
        self._windows = {}

    def get(self, robot_id: int, packed: np.ndarray, shape: tuple[int, int], pos: np.ndarray) -> LocalClearance:
        """The window for robot ``robot_id`` at ``pos`` (2,) ``(x, y)``."""
        win = self._windows.get(int(robot_id))
        row, col = int(np.floor(pos[1])), int(np.floor(pos[0]))
        if win is not None and abs(col + 0.5 - win.centre[0]) <= self.reuse and abs(row + 0.5 - win.centre[1]) <= self.reuse:
            h, w = shape
            z = self.zone
            r0, r1 = max(row - z, 0), min(row + z + 1, h)
            c0, c1 = max(col - z, 0), min(col + z + 1, w)
            if r0 >= r1 or c0 >= c1:
                return win
            now = bitmaps.unpack_region(packed, slice(r0, r1), c0, c1)
            o = win.origin
            if np.array_equal(now, win.obstacles[r0 - o[0] : r1 - o[0], c0 - o[1] : c1 - o[1]]):
                return win
        win = LocalClearance(packed, shape, pos, self.zone + self.reuse)
        self._windows[int(robot_id)] = win
        return win


class BatchClearance:
    """The windows of a batch of robots, stacked: lookups for all robots at once.

    All windows must have the same side.  ``dist``: (n, P + 2, P + 2) float64;
    ``origin``: (n, 2) int64 cell of each window's first inner cell.
    """

    def __init__(self, windows: list[LocalClearance]) -> None:
        self.dist = np.stack([w.distance for w in windows])
        self.origin = np.stack([w.origin for w in windows]) - 1
        self.empty = np.array([w.empty for w in windows], dtype=bool)

    def select(self, rows: np.ndarray) -> BatchClearance:
        """The sub-batch of ``rows`` (k,) int."""
        out = BatchClearance.__new__(BatchClearance)
        out.dist, out.origin, out.empty = self.dist[rows], self.origin[rows], self.empty[rows]
        return out

    def at(self, pos: np.ndarray) -> np.ndarray:
        """Clearance (n, ...) of the cells holding positions (n, ..., 2) ``(x, y)``."""
        pos = np.asarray(pos, dtype=np.float64)
        n = pos.shape[0]
        extra = (1,) * (pos.ndim - 2)
        o = self.origin.reshape((n,) + extra + (2,))
        top = self.dist.shape[1] - 1
        r = np.clip(np.floor(pos[..., 1]).astype(np.int64) - o[..., 0], 0, top)
        c = np.clip(np.floor(pos[..., 0]).astype(np.int64) - o[..., 1], 0, top)
        idx = np.arange(n).reshape((n,) + extra)
        return self.dist[idx, r, c]

    def away(self, pos: np.ndarray) -> np.ndarray:
        """Unit vectors (n, 2) ``(x, y)`` up the clearance field at positions (n, 2)
        (zero where it is flat or unknown)."""
        n = pos.shape[0]
        top = self.dist.shape[1] - 1
        r = np.clip(np.floor(pos[:, 1]).astype(np.int64) - self.origin[:, 0], 1, top - 1)
        c = np.clip(np.floor(pos[:, 0]).astype(np.int64) - self.origin[:, 1], 1, top - 1)
        idx = np.arange(n)
        with np.errstate(invalid="ignore"):  # inf - inf where nothing is known: flat
            gx = self.dist[idx, r, c + 1] - self.dist[idx, r, c - 1]
            gy = self.dist[idx, r + 1, c] - self.dist[idx, r - 1, c]
        g = np.stack([gx, gy], axis=1)
        g = np.where(np.isfinite(g), g, 0.0)
        norm = np.sqrt(g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1])
        return g / np.where(norm > 0, norm, 1.0)[:, None]


def segment_cells(start: np.ndarray, ends: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Cells ``(row, col)`` sampled along segments ``start`` (2,) -> each of ``ends`` (k, 2).

    Returns (k, S, 2) int64 with S samples per segment (the longest one sets S, so shorter
    segments are sampled more densely); samples include both end points.
    """
    start = np.asarray(start, dtype=np.float64).reshape(1, 1, 2)
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 1, 2)
    longest = float(np.max(np.hypot(*(ends - start).reshape(-1, 2).T))) if ends.size else 0.0
    samples = max(int(np.ceil(longest / step)) + 1, 2)
    t = np.linspace(0.0, 1.0, samples).reshape(1, -1, 1)
    pts = start + (ends - start) * t
    return np.floor(pts[..., ::-1]).astype(np.int64)


def braking_positions(
    pos: np.ndarray, vel: np.ndarray, v_cmd: np.ndarray, vmax: float, amax: float, dt: float, horizon: int
) -> np.ndarray:
    """Positions (n, k, horizon, 2) of the world's kinematics if each candidate command
    ``v_cmd`` (n, k, 2) is tracked for one tick and the robot then brakes at ``amax``.
    ``pos``/``vel``: (n, 2).

    Mirrors ``sim.kinematics.step``: ``a = clip((v_cmd - v) / dt, amax)``,
    ``v' = clip(v + a dt, vmax)``, ``p' = p + v' dt``; braking keeps the direction.
    """
    v0 = vel[:, None, :]
    a = (v_cmd - v0) / dt
    na = np.sqrt(a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1])[..., None]
    a = np.where(na > amax, a * (amax / np.where(na > 0, na, 1.0)), a)
    v1 = v0 + a * dt
    n1 = np.sqrt(v1[..., 0] * v1[..., 0] + v1[..., 1] * v1[..., 1])[..., None]
    v1 = np.where(n1 > vmax, v1 * (vmax / np.where(n1 > 0, n1, 1.0)), v1)
    speed = np.minimum(n1[..., 0], vmax)
    unit = v1 / np.where(speed > 0, speed, 1.0)[..., None]
    k = np.arange(horizon, dtype=np.float64)
    # Speed after the first tick is |v1|, then it drops by amax*dt per tick until zero.
    speeds = np.maximum(speed[..., None] - amax * dt * k, 0.0)
    travelled = np.cumsum(speeds, axis=-1) * dt
    return pos[:, None, None, :] + unit[:, :, None, :] * travelled[..., None]
