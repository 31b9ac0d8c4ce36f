"""What a robot knows about obstacles right around it, and checks of short motions.

The world (``sim.kinematics``) stops a robot whose new position lies in a *forbidden* cell:
one whose centre is within the collision radius of an obstacle cell's centre, or outside
the map.  :class:`LocalClearance` gives, for cells near the robot, the distance (px) from
the cell's centre to the nearest obstacle centre the robot knows of (its fused map), so
"forbidden" is ``clearance <= collision_radius`` exactly as in the world.

Everything here is for one robot and a window of ``2 * half + 1`` cells around it; queries
farther than ``half - d`` from the centre are only right for distances up to ``d``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .. import bitmaps

__all__ = ["LocalClearance", "segment_cells", "braking_positions"]


class LocalClearance:
    """Clearance field of one robot's fused obstacle map around ``centre``.

    ``packed``: (H, Wq) uint64 fused obstacle map; ``shape``: (H, W); ``centre``: (2,)
    ``(x, y)`` px; ``half``: window half-side in cells.  Cells outside the map are obstacles.
    """

    def __init__(self, packed: np.ndarray, shape: tuple[int, int], centre: np.ndarray, half: int) -> None:
        h, w = shape
        row, col = int(np.floor(centre[1])), int(np.floor(centre[0]))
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
        """(P, P) float64: centre distance (px) of each window cell to the nearest obstacle."""
        if self._dist is None:
            if self.empty:
                self._dist = np.full(self.obstacles.shape, np.inf)
            else:
                self._dist = ndimage.distance_transform_edt(~self.obstacles)
        return self._dist

    def at_cells(self, cells: np.ndarray) -> np.ndarray:
        """Clearance (px) of cells (..., 2) ``(row, col)``; inf outside the window (unknown)."""
        cells = np.asarray(cells, dtype=np.int64)
        if self.empty:
            return np.full(cells.shape[:-1], np.inf)
        rc = cells - self.origin
        side = self.obstacles.shape[0]
        inside = np.all((rc >= 0) & (rc < side), axis=-1)
        out = np.full(cells.shape[:-1], np.inf)
        out[inside] = self.distance[rc[inside][:, 0], rc[inside][:, 1]]
        return out

    def at(self, pos: np.ndarray) -> np.ndarray:
        """Clearance (px) of the cells holding positions (..., 2) ``(x, y)``."""
        pos = np.asarray(pos, dtype=np.float64)
        return self.at_cells(np.floor(pos[..., ::-1]).astype(np.int64))

    def gradient_away(self, pos: np.ndarray) -> np.ndarray:
        """Unit vector (2,) ``(x, y)`` pointing away from the nearest known obstacle cell
        (zero when none is in the window)."""
        if self.empty:
            return np.zeros(2)
        rr, cc = np.nonzero(self.obstacles)
        ox = cc + self.origin[1] + 0.5
        oy = rr + self.origin[0] + 0.5
        d2 = (ox - pos[0]) ** 2 + (oy - pos[1]) ** 2
        k = int(np.argmin(d2))
        v = np.asarray(pos, dtype=np.float64) - np.array([ox[k], oy[k]])
        n = float(np.hypot(*v))
        return v / n if n > 0 else np.zeros(2)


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
    """Positions (k, horizon, 2) of the world's kinematics if each candidate velocity
    command ``v_cmd`` (k, 2) is tracked for one tick and the robot then brakes at ``amax``.

    Mirrors ``sim.kinematics.step``: ``a = clip((v_cmd - v) / dt, amax)``,
    ``v' = clip(v + a dt, vmax)``, ``p' = p + v' dt``; braking keeps the direction.
    """
    v_cmd = np.asarray(v_cmd, dtype=np.float64).reshape(-1, 2)
    a = (v_cmd - vel[None, :]) / dt
    na = np.hypot(a[:, 0], a[:, 1])[:, None]
    a = np.where(na > amax, a * (amax / np.where(na > 0, na, 1.0)), a)
    v1 = vel[None, :] + a * dt
    n1 = np.hypot(v1[:, 0], v1[:, 1])[:, None]
    v1 = np.where(n1 > vmax, v1 * (vmax / np.where(n1 > 0, n1, 1.0)), v1)
    speed = np.hypot(v1[:, 0], v1[:, 1])
    unit = v1 / np.where(speed > 0, speed, 1.0)[:, None]
    k = np.arange(horizon, dtype=np.float64)
    # Speed after the first tick is |v1|, then it drops by amax*dt per tick until zero.
    speeds = np.maximum(speed[:, None] - amax * dt * k[None, :], 0.0)
    travelled = np.cumsum(speeds, axis=1) * dt
    return pos[None, None, :] + unit[:, None, :] * travelled[:, :, None]
