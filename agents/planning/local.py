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

from .. import bitmaps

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

    :meth:`batch` checks every robot of a batch at once: each window keeps the packed words
    of the map it was built from (its rows, the words covering its columns), and the
    zone test compares those words with the map's under a bit mask of the zone.
    """

    def __init__(self, zone: int, reuse: int) -> None:
        self.zone = int(zone)
        self.reuse = int(reuse)
        self.half = self.zone + self.reuse
        # The map words a window row can touch: its cells may start at any bit of a word.
        self._nq = (2 * self.half + 1 + 63) // 64 + 1
        self.clear()

    def clear(self) -> None:
        side = 2 * self.half + 1
        self._windows: dict[int, LocalClearance] = {}
        self._slot: dict[int, int] = {}
        self._words = np.zeros((0, side, self._nq), dtype=np.uint64)
        self._dist = np.zeros((0, side + 2, side + 2))
        self._origin = np.zeros((0, 2), dtype=np.int64)
        self._centre = np.zeros((0, 2), dtype=np.int64)
        self._q0 = np.zeros(0, dtype=np.int64)
        self._empty = np.zeros(0, dtype=bool)
        self._have = np.zeros(0, dtype=bool)

    def _slots(self, ids: np.ndarray) -> np.ndarray:
        """Store rows (n,) of robots ``ids`` (n,), new robots getting new rows."""
        out = np.empty(len(ids), dtype=np.int64)
        for k, rid in enumerate(ids.tolist()):
            slot = self._slot.get(rid)
            if slot is None:
                slot = self._slot[rid] = len(self._slot)
            out[k] = slot
        need = len(self._slot)
        have = self._have.size
        if need > have:
            grow = max(need, 2 * have, 8) - have
            side = self._words.shape[1]
            self._words = np.concatenate([self._words, np.zeros((grow, side, self._nq), dtype=np.uint64)])
            self._dist = np.concatenate([self._dist, np.zeros((grow, side + 2, side + 2))])
            self._origin = np.concatenate([self._origin, np.zeros((grow, 2), dtype=np.int64)])
            self._centre = np.concatenate([self._centre, np.zeros((grow, 2), dtype=np.int64)])
            self._q0 = np.concatenate([self._q0, np.zeros(grow, dtype=np.int64)])
            self._empty = np.concatenate([self._empty, np.zeros(grow, dtype=bool)])
            self._have = np.concatenate([self._have, np.zeros(grow, dtype=bool)])
        return out

    def get(self, robot_id: int, packed: np.ndarray, shape: tuple[int, int], pos: np.ndarray) -> LocalClearance:
        """The window for robot ``robot_id`` at ``pos`` (2,) ``(x, y)``; ``packed``: (H, Wq)."""
        self.batch(np.array([int(robot_id)]), np.asarray(packed)[None], shape, np.asarray(pos, dtype=np.float64).reshape(1, 2))
        return self._windows[int(robot_id)]

    def batch(self, ids: np.ndarray, packed: np.ndarray, shape: tuple[int, int], pos: np.ndarray) -> BatchClearance:
        """The windows (as :meth:`get`) of robots ``ids`` (n,) with fused obstacle maps
        ``packed`` (n, H, Wq) uint64 at ``pos`` (n, 2) ``(x, y)``, stacked.  The result may
        share memory with the cache: it is valid until the next call."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
        slots = self._slots(ids)
        h, w = int(shape[0]), int(shape[1])
        row = np.floor(pos[:, 1]).astype(np.int64)
        col = np.floor(pos[:, 0]).astype(np.int64)
        centre = self._centre[slots]
        keep = self._have[slots] & (np.abs(col - centre[:, 1]) <= self.reuse) & (np.abs(row - centre[:, 0]) <= self.reuse)
        cand = np.flatnonzero(keep)
        if cand.size:
            keep[cand] = ~self._zone_changed(packed, cand, slots[cand], row[cand], col[cand], h, w)
        new = np.flatnonzero(~keep)
        for i in new.tolist():
            self._build(int(ids[i]), int(slots[i]), packed[i], (h, w), pos[i], int(row[i]), int(col[i]))
        if new.size:
            self._distances(ids[new], slots[new])
        return BatchClearance.stacked(self._dist, slots, self._origin[slots] - 1, self._empty[slots])

    def _distances(self, ids: np.ndarray, slots: np.ndarray) -> None:
        """The stored fields of the new windows of robots ``ids`` (k,) (store rows ``slots``):
        :attr:`LocalClearance.distance`, computed from each window's feature transform as
        ``scipy.ndimage.distance_transform_edt`` computes it (the same operations), written
        straight into the store."""
        self._dist[slots] = np.inf
        side = 2 * self.half + 1
        index = np.indices((side, side), dtype=np.int32)
        for rid, slot in zip(ids.tolist(), slots.tolist()):
            win = self._windows[rid]
            if win.empty:
                continue
            ft = ndimage.distance_transform_edt(~win.obstacles, return_distances=False, return_indices=True)
            ft -= index  # (2, P, P): offset to the nearest obstacle cell
            d = ft.astype(np.float64)
            d *= d
            np.sqrt(d[0] + d[1], out=self._dist[slot, 1:-1, 1:-1])

    def _build(self, rid: int, slot: int, packed: np.ndarray, shape: tuple[int, int], pos: np.ndarray, row: int, col: int) -> None:
        """A new window for robot ``rid`` (store row ``slot``) centred on cell ``(row, col)``
        (its field is stored by :meth:`_distances`)."""
        win = LocalClearance(packed, shape, pos, self.half)
        self._windows[rid] = win
        h, w = shape
        half, side = self.half, 2 * self.half + 1
        q0 = max(col - half, 0) // 64
        words = np.zeros((side, self._nq), dtype=np.uint64)
        r0, r1 = max(row - half, 0), min(row + half + 1, h)
        q1 = min(q0 + self._nq, packed.shape[1])
        if r0 < r1 and q0 < q1:
            words[r0 - (row - half) : r1 - (row - half), : q1 - q0] = packed[r0:r1, q0:q1]
        self._words[slot] = words
        self._origin[slot] = win.origin
        self._centre[slot] = (row, col)
        self._q0[slot] = q0
        self._empty[slot] = win.empty
        self._have[slot] = True

    def _zone_changed(
        self, packed: np.ndarray, rows: np.ndarray, slots: np.ndarray, row: np.ndarray, col: np.ndarray, h: int, w: int
    ) -> np.ndarray:
        """(k,) bool: has any obstacle bit within ``zone`` (clipped to the map) of cell
        ``(row, col)`` (k,) changed since the window in store rows ``slots`` was built?
        ``rows``: batch rows of ``packed`` (n, H, Wq)."""
        z = self.zone
        zr = row[:, None] + np.arange(-z, z + 1)[None, :]  # (k, 2z+1) map rows of the zone
        inside = (zr >= 0) & (zr < h)
        q = self._q0[slots][:, None] + np.arange(self._nq)[None, :]  # (k, nq) words
        now = packed[rows[:, None, None], np.minimum(np.maximum(zr, 0), h - 1)[:, :, None], np.minimum(q, packed.shape[-1] - 1)[:, None, :]]
        then = self._words[slots[:, None], zr - (self._centre[slots][:, 0:1] - self.half)]
        # The zone's columns [max(col - z, 0), min(col + z + 1, w)) as bits of those words.
        first = 64 * q
        lo = np.minimum(np.maximum(np.maximum(col - z, 0)[:, None] - first, 0), 64)
        hi = np.minimum(np.maximum(np.minimum(col + z + 1, w)[:, None] - first, 0), 64)
        mask = _LOW_BITS[hi] & ~_LOW_BITS[lo]
        diff = (now ^ then) & mask[:, None, :]
        diff[~inside] = 0
        return diff.any(axis=(1, 2))


_LOW_BITS = np.array([(1 << b) - 1 for b in range(65)], dtype=np.uint64)
"""``_LOW_BITS[b]``: the word with bits ``0 .. b - 1`` set (b = 0 .. 64)."""


class BatchClearance:
    """The windows of a batch of robots, stacked: lookups for all robots at once.

    All windows must have the same side.  ``dist``: (N, P + 2, P + 2) float64 fields, of
    which batch row ``i`` uses ``dist[rows[i]]``; ``origin``: (n, 2) int64 cell of each
    row's first entry; ``empty``: (n,) bool.
    """

    def __init__(self, windows: list[LocalClearance]) -> None:
        self.dist = np.stack([w.distance for w in windows])
        self.rows = np.arange(len(windows))
        self.origin = np.stack([w.origin for w in windows]) - 1
        self.empty = np.array([w.empty for w in windows], dtype=bool)

    @classmethod
    def stacked(cls, dist: np.ndarray, rows: np.ndarray, origin: np.ndarray, empty: np.ndarray) -> BatchClearance:
        """From the stacked fields (see the class docstring)."""
        out = cls.__new__(cls)
        out.dist, out.rows, out.origin, out.empty = dist, np.asarray(rows, dtype=np.int64), origin, empty
        return out

    def select(self, rows: np.ndarray) -> BatchClearance:
        """The sub-batch of ``rows`` (k,) int (sharing the fields)."""
        return BatchClearance.stacked(self.dist, self.rows[rows], self.origin[rows], self.empty[rows])

    def at(self, pos: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Clearance (n, ...) of the cells holding positions (n, ..., 2) ``(x, y)``; with
        ``rows`` (k,) int, positions (k, ..., 2) looked up in those rows' windows only."""
        pos = np.asarray(pos, dtype=np.float64)
        n = pos.shape[0]
        extra = (1,) * (pos.ndim - 2)
        idx = np.arange(n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        o = self.origin[idx].reshape((n,) + extra + (2,))
        top = self.dist.shape[1] - 1
        r = np.minimum(np.maximum(np.floor(pos[..., 1]).astype(np.int64) - o[..., 0], 0), top)
        c = np.minimum(np.maximum(np.floor(pos[..., 0]).astype(np.int64) - o[..., 1], 0), top)
        return self.dist[self.rows[idx].reshape((n,) + extra), r, c]

    def away(self, pos: np.ndarray) -> np.ndarray:
        """Unit vectors (n, 2) ``(x, y)`` up the clearance field at positions (n, 2)
        (zero where it is flat or unknown)."""
        top = self.dist.shape[1] - 1
        r = np.minimum(np.maximum(np.floor(pos[:, 1]).astype(np.int64) - self.origin[:, 0], 1), top - 1)
        c = np.minimum(np.maximum(np.floor(pos[:, 0]).astype(np.int64) - self.origin[:, 1], 1), top - 1)
        idx = self.rows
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
