"""Paths as polylines: line-of-sight shortening, projection, points by arc length, and the
speed a point robot may carry at each corner.

A path is (K, 2) float64 vertices ``(x, y)`` px; ``arc`` (K,) is the length along it.
"""

from __future__ import annotations

import math

import numpy as np

from .grid import PlanGrid

__all__ = ["Polyline", "shortcut_path", "corner_speeds"]


def shortcut_path(path: np.ndarray, grid: PlanGrid, max_skip: int = 64) -> np.ndarray:
    """Greedy line-of-sight shortening of a block path (K, 2) ``(x, y)``: from each kept
    vertex jump to the farthest later vertex (within ``max_skip``) whose straight segment
    stays in free blocks (sampled every quarter block, as :func:`.local.segment_cells` samples:
    every candidate segment gets as many samples as the longest one needs)."""
    if path.shape[0] <= 2:
        return path
    keep = [0]
    a, last = 0, path.shape[0] - 1
    step = 0.25 * grid.scale
    while a < last:
        cand = np.arange(a + 1, min(a + max_skip, last) + 1)
        start = path[a][None, None, :]
        ends = path[cand][:, None, :]
        longest = float(np.max(np.hypot(*(ends - start).reshape(-1, 2).T)))
        t = np.linspace(0.0, 1.0, max(int(np.ceil(longest / step)) + 1, 2)).reshape(1, -1, 1)
        # The farthest visible candidate is wanted: look from the far end, a chunk at a time.
        nxt = a + 1
        for hi in range(cand.size, 0, -_SHORTCUT_CHUNK):
            lo = max(hi - _SHORTCUT_CHUNK, 0)
            free = np.flatnonzero(_segments_free(start, ends[lo:hi], t, grid))
            if free.size:
                nxt = int(cand[lo + free[-1]])
                break
        a = nxt
        keep.append(a)
    return path[keep]


_SHORTCUT_CHUNK = 16


def _segments_free(start: np.ndarray, ends: np.ndarray, t: np.ndarray, grid: PlanGrid) -> np.ndarray:
    """(k,) bool: do the segments ``start`` (1, 1, 2) -> ``ends`` (k, 1, 2) ``(x, y)``,
    sampled at fractions ``t`` (1, S, 1), stay in free blocks?"""
    cells = np.floor((start + (ends - start) * t)[..., ::-1]).astype(np.int64)  # (k, S, 2) as segment_cells
    s = grid.scale
    blocks = cells >> (s.bit_length() - 1) if s & (s - 1) == 0 else cells // s  # floor division, exactly
    hc, wc = grid.blocked.shape
    r = np.minimum(np.maximum(blocks[..., 0], 0), hc - 1)
    c = np.minimum(np.maximum(blocks[..., 1], 0), wc - 1)
    return ~grid.blocked[r, c].any(axis=1)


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


class PolylineTable:
    """The current paths of many robots in padded arrays, so that projecting robots onto
    their paths, points by arc length and corner speed limits run for a whole batch at once.

    Row ``r`` holds one :class:`Polyline`'s data (or none): ``vertices`` (R, L, 2) px (rows
    padded with their last vertex), ``arc`` (R, L) px (padded with inf), ``speed`` (R, L)
    px/s, ``count`` (R,) vertices, ``length`` (R,) px, and the robot's place along it,
    ``seg`` (R,) and ``s`` (R,) px (:meth:`Polyline.advance`).  Every method works row by
    row with elementwise operations and per-row reductions only, so a row's results do not
    depend on which other rows are in the call: each equals, bit for bit, what the
    :class:`Polyline` methods give for that path alone.
    """

    def __init__(self) -> None:
        self.vertices = np.zeros((0, 2, 2))
        self.arc = np.zeros((0, 2))
        self.speed = np.zeros((0, 2))
        self.count = np.zeros(0, dtype=np.int64)
        self.length = np.zeros(0)
        self.seg = np.zeros(0, dtype=np.int64)
        self.s = np.zeros(0)
        self.has = np.zeros(0, dtype=bool)

    def _grow(self, rows: int, width: int) -> None:
        r0, w0 = self.arc.shape
        if rows <= r0 and width <= w0:
            return
        r1, w1 = max(rows, 2 * r0, 8), max(width, w0)
        vert = np.zeros((r1, w1, 2))
        vert[:r0, :w0] = self.vertices
        vert[:r0, w0:] = self.vertices[:r0, w0 - 1 : w0]
        arc = np.full((r1, w1), np.inf)
        arc[:r0, :w0] = self.arc
        speed = np.zeros((r1, w1))
        speed[:r0, :w0] = self.speed
        self.vertices, self.arc, self.speed = vert, arc, speed
        grow = r1 - r0
        self.count = np.concatenate([self.count, np.ones(grow, dtype=np.int64)])
        self.length = np.concatenate([self.length, np.zeros(grow)])
        self.seg = np.concatenate([self.seg, np.zeros(grow, dtype=np.int64)])
        self.s = np.concatenate([self.s, np.zeros(grow)])
        self.has = np.concatenate([self.has, np.zeros(grow, dtype=bool)])

    def reserve(self, rows: int) -> None:
        """Make room for rows ``0 .. rows - 1`` (new rows hold no path)."""
        self._grow(rows, 2)

    def set(self, row: int, line: Polyline | None) -> None:
        """Row ``row`` takes ``line`` (its place reset to the start), or holds no path."""
        if line is None:
            self._grow(row + 1, 2)
            self.has[row] = False
            return
        k = line.vertices.shape[0]
        self._grow(row + 1, k)
        self.vertices[row, :k] = line.vertices
        self.vertices[row, k:] = line.vertices[-1]
        self.arc[row, :k] = line.arc
        self.arc[row, k:] = np.inf
        self.speed[row, :k] = line.speed
        self.speed[row, k:] = 0.0
        self.count[row], self.length[row] = k, line.length
        self.seg[row], self.s[row], self.has[row] = 0, 0.0, True

    def path(self, row: int) -> np.ndarray | None:
        """Vertices (K, 2) of row ``row``'s path (a copy), or None."""
        if row >= self.has.size or not self.has[row]:
            return None
        return self.vertices[row, : self.count[row]].copy()

    def advance(self, rows: np.ndarray, pos: np.ndarray, span: int = 3) -> np.ndarray:
        """:meth:`Polyline.advance` of rows ``rows`` (k,) (all holding a path) with robots at
        ``pos`` (k, 2): moves each place forward to the projection on the ``span`` segments
        from the current one; returns the distances (k,) px of the robots from their paths."""
        rows = np.asarray(rows, dtype=np.int64)
        pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
        width = self.arc.shape[1]
        seg, count = self.seg[rows], self.count[rows]
        idx = seg[:, None] + np.arange(span)[None, :]  # (k, span) segment indices
        valid = idx < np.minimum(seg + span, count - 1)[:, None]
        r = rows[:, None]
        a = self.vertices[r, np.minimum(idx, width - 1)]
        b = self.vertices[r, np.minimum(idx + 1, width - 1)]
        d = b - a
        ll = np.maximum(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1], 1e-12)
        e = pos[:, None, :] - a
        t = np.clip((e[..., 0] * d[..., 0] + e[..., 1] * d[..., 1]) / ll, 0.0, 1.0)
        q = a + d * t[..., None]
        f = q - pos[:, None, :]
        dist2 = np.where(valid, f[..., 0] * f[..., 0] + f[..., 1] * f[..., 1], np.inf)
        k = np.argmin(dist2, axis=1)
        one = np.arange(rows.size)
        best = seg + k
        s_new = self.arc[rows, np.minimum(best, width - 1)] + t[one, k] * np.sqrt(ll[one, k])
        dist = np.sqrt(dist2[one, k])
        # A one-vertex path: the place stays at its start, the distance is to the vertex.
        single = count < 2
        if single.any():
            v0 = self.vertices[rows, 0]
            dist = np.where(single, np.hypot(v0[:, 0] - pos[:, 0], v0[:, 1] - pos[:, 1]), dist)
            best = np.where(single, 0, best)
            s_new = np.where(single, 0.0, s_new)
        forward = s_new >= self.s[rows]
        self.seg[rows] = np.where(forward, best, seg)
        self.s[rows] = np.where(forward, s_new, self.s[rows])
        return dist

    def points_at(self, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """:meth:`Polyline.points_at` for rows ``rows`` (k,): points (k, m, 2) at arc lengths
        ``s`` (k, m) (clipped to each path), interpolated as :func:`numpy.interp` does."""
        rows = np.asarray(rows, dtype=np.int64)
        s = np.asarray(s, dtype=np.float64)
        s = np.clip(s, 0.0, self.length[rows][:, None])
        arc = self.arc[rows]  # (k, L)
        last = self.count[rows][:, None] - 1  # (k, 1)
        width = arc.shape[1]
        # numpy.interp's interval: the last vertex whose arc length is <= s.
        j = np.count_nonzero(arc[:, None, :] <= s[..., None], axis=-1) - 1  # (k, m)
        j1 = np.minimum(j + 1, width - 1)
        r = np.arange(rows.size)[:, None]
        xj, xj1 = arc[r, j], arc[r, j1]
        vert = self.vertices[rows]
        out = np.empty(s.shape + (2,))
        with np.errstate(invalid="ignore", divide="ignore"):
            for c in range(2):
                yj, yj1 = vert[r, j, c], vert[r, j1, c]
                slope = (yj1 - yj) / (xj1 - xj)
                val = slope * (s - xj) + yj
                bad = np.isnan(val)
                if bad.any():  # numpy.interp's second try, from the other end
                    val = np.where(bad, slope * (s - xj1) + yj1, val)
                    val = np.where(np.isnan(val) & (yj == yj1), yj, val)
                out[..., c] = np.where((j == last) | (xj == s), yj, val)
        return out

    def speed_limit(self, rows: np.ndarray, brake: float, horizon: float, lead: float, tolerance: float) -> np.ndarray:
        """:meth:`Polyline.speed_limit` (k,) px/s of rows ``rows`` (k,); inf where no corner
        or end lies within ``horizon``."""
        rows = np.asarray(rows, dtype=np.int64)
        arc = self.arc[rows]
        idx = np.arange(arc.shape[1])[None, :]
        dist = arc - self.s[rows][:, None]
        room = np.where(idx == self.count[rows][:, None] - 1, dist - 0.5 * tolerance, dist - lead)
        use = (idx > self.seg[rows][:, None]) & (idx < self.count[rows][:, None]) & (dist <= horizon)
        vt = self.speed[rows]
        with np.errstate(invalid="ignore"):
            lim = np.sqrt(vt * vt + 2.0 * brake * np.maximum(room, 0.0))
        return np.where(use, lim, np.inf).min(axis=1)
