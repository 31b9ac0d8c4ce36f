"""Paths as polylines: line-of-sight shortening, projection, points by arc length, and the
speed a point robot may carry at each corner.

A path is (K, 2) float64 vertices ``(x, y)`` px; ``arc`` (K,) is the length along it.
"""

from __future__ import annotations

import math

import numpy as np

from .grid import PlanGrid
from .local import segment_cells

__all__ = ["Polyline", "shortcut_path", "corner_speeds"]


def shortcut_path(path: np.ndarray, grid: PlanGrid, max_skip: int = 64) -> np.ndarray:
    """Greedy line-of-sight shortening of a block path (K, 2) ``(x, y)``: from each kept
    vertex jump to the farthest later vertex (within ``max_skip``) whose straight segment
    stays in free blocks (sampled every quarter block)."""
    if path.shape[0] <= 2:
        return path
    keep = [0]
    a, last = 0, path.shape[0] - 1
    step = 0.25 * grid.scale
    top = np.array(grid.blocked.shape) - 1
    while a < last:
        cand = np.arange(a + 1, min(a + max_skip, last) + 1)
        cells = segment_cells(path[a], path[cand], step)  # (k, S, 2) fine cells
        blocks = np.clip(cells // grid.scale, 0, top)
        free = ~grid.blocked[blocks[..., 0], blocks[..., 1]].any(axis=1)
        ok = np.flatnonzero(free)
        a = int(cand[ok[-1]]) if ok.size else a + 1
        keep.append(a)
    return path[keep]


def corner_speeds(path: np.ndarray, vmax: float, turn_speed: float, min_speed: float) -> np.ndarray:
    """Largest speed (K,) px/s at each vertex: a turn by angle ``a`` at speed ``v`` leaves
    about ``v sin a`` sideways, kept at most ``turn_speed``; sharper than 90 degrees goes
    down to ``min_speed``.  The first vertex allows ``vmax``, the last one 0 (stop)."""
    k = path.shape[0]
    out = np.full(k, float(vmax))
    if k >= 3:
        u0 = path[1:-1] - path[:-2]
        u1 = path[2:] - path[1:-1]
        n = np.maximum(np.hypot(*u0.T) * np.hypot(*u1.T), 1e-12)
        ang = np.arccos(np.clip((u0 * u1).sum(1) / n, -1.0, 1.0))
        sharp = ang > math.pi / 2
        gentle = np.minimum(vmax, np.maximum(min_speed, turn_speed / np.maximum(np.sin(ang), 1e-9)))
        blunt = min_speed + (turn_speed - min_speed) * (math.pi - ang) / (math.pi / 2)
        out[1:-1] = np.where(sharp, blunt, gentle)
    out[-1] = 0.0
    return out


class Polyline:
    """A path with its arc lengths and corner speeds, and where a robot is along it."""

    def __init__(self, vertices: np.ndarray, vmax: float, turn_speed: float, min_speed: float) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 2)
        d = np.diff(self.vertices, axis=0)
        self.arc = np.r_[0.0, np.cumsum(np.hypot(d[:, 0], d[:, 1]))]
        self.length = float(self.arc[-1])
        self.speed = corner_speeds(self.vertices, vmax, turn_speed, min_speed)
        self.seg = 0
        self.s = 0.0

    def project(self, pos: np.ndarray, span: int = 3) -> tuple[int, float, float]:
        """Closest point to ``pos`` on the ``span`` segments from the current one:
        ``(segment, arc length, distance)`` (not stored; see :meth:`advance`)."""
        v = self.vertices
        if v.shape[0] < 2:
            return 0, 0.0, float(np.hypot(*(v[0] - pos)))
        last = min(self.seg + span, v.shape[0] - 1)
        a, b = v[self.seg : last], v[self.seg + 1 : last + 1]
        d = b - a
        ll = np.maximum((d * d).sum(1), 1e-12)
        t = np.clip(((pos - a) * d).sum(1) / ll, 0.0, 1.0)
        q = a + d * t[:, None]
        dist2 = ((q - pos) ** 2).sum(1)
        k = int(np.argmin(dist2))
        return self.seg + k, float(self.arc[self.seg + k] + t[k] * math.sqrt(ll[k])), float(math.sqrt(dist2[k]))

    def advance(self, pos: np.ndarray) -> float:
        """Move the robot's place along the path forward to its projection; returns the
        robot's distance (px) from the path."""
        seg, s, dist = self.project(pos)
        if s >= self.s:
            self.seg, self.s = seg, s
        return dist

    def points_at(self, s: np.ndarray) -> np.ndarray:
        """Points (k, 2) at arc lengths ``s`` (k,) (clipped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        if self.vertices.shape[0] == 1:
            return np.repeat(self.vertices, s.size, axis=0)
        return np.stack([np.interp(s, self.arc, self.vertices[:, 0]), np.interp(s, self.arc, self.vertices[:, 1])], axis=1)

    def speed_limit(self, brake: float, horizon: float, lead: float, tolerance: float) -> float:
        """Largest speed now that can slow (at ``brake`` px/s^2) to each corner's speed
        ``lead`` px before it (the lookahead starts turning early) and to a stop
        ``tolerance / 2`` before the end; corners beyond ``horizon`` px are ignored."""
        idx = np.arange(self.seg + 1, self.arc.size)
        dist = self.arc[idx] - self.s
        room = np.where(idx == self.arc.size - 1, dist - 0.5 * tolerance, dist - lead)
        near = dist <= horizon
        if not near.any():
            return math.inf
        vt = self.speed[idx[near]]
        return float(np.sqrt(vt * vt + 2.0 * brake * np.maximum(room[near], 0.0)).min())
