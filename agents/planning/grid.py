"""Grid geometry for the classical planners: frontiers, configuration space, path costs.

Conventions (see :mod:`agents.types`): positions are ``(x, y)`` px, cell ``(row, col) =
(floor(y), floor(x))``; maps are bool ``(H, W)``, True = obstacle / explored.

Planning runs on a grid of ``scale x scale`` blocks, at most 256 blocks a side by default
(scale 1 on the 256 px small preset, 2 on the 512 px paper preset).  Measured here (2
shared cores): Dijkstra (``skimage.graph.MCP_Geometric``) over a full 512 x 512 grid costs
60-100 ms, over 256 x 256 ~12 ms (~2 ms of it the MCP constructor), over 128 x 128 ~3 ms.
Coarser grids close narrow passages: scale 4 on 512 (and scale 2 on 256, whose Perlin
features are half as wide) cut off up to a third of the reachable area of d = 0.4 maps,
scale 2 on 512 keeps all of it within sensing reach.  The searches are also cropped to the
region that matters (for a waypoint choice a box around the robot first, then the explored
cells; for a path the start/goal box first), stop at the first goal reached where they
can, or settle a bounded number of blocks; see the planners for when each applies.  The
searches themselves are :mod:`agents.planning.costfield`.

Configuration space: a cell is *c-free* when its centre is farther than ``inflation`` px from
every known obstacle cell's centre (and from the outside of the map); unknown cells count
as free (optimistic, as usual for frontier exploration).  A block is free only if all of its
cells are c-free, computed conservatively at block level: a block is blocked when an
obstacle *block* lies within the inflation of any of its cells (so the effective inflation
is between ``inflation`` and ``inflation + scale - 1`` px).  Any point inside a free block is
therefore in a c-free cell, and a straight move between two 8-adjacent free blocks never
enters a cell within ``inflation`` of an obstacle: paths do not cut corners.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from .. import bitmaps

if TYPE_CHECKING:
    from ..types import MindView

__all__ = [
    "GridParams",
    "Frontiers",
    "PlanGrid",
    "dilate",
    "frontier_mask",
    "find_frontiers",
    "explored_extent",
    "explored_extent_packed",
    "snap_targets",
    "block_offsets",
    "build_plan_grid",
    "build_plan_grid_packed",
    "plan_grid_of",
    "offer_path",
    "take_path",
]

_N8 = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
_N4 = [(-1, 0), (0, -1), (0, 1), (1, 0)]


@dataclass(frozen=True)
class GridParams:
    """How the fused obstacle map becomes a planning grid (lengths in px)."""

    collision_radius: float = 3.0
    """The world's collision radius (a cell within it of an obstacle centre is forbidden)."""
    safety_margin: float = 1.5
    """Extra inflation that absorbs tracking errors of the point robot."""
    scale: int | None = None
    """Side of a planning block in cells; None: :meth:`scale_for` the map (at most
    ``max_blocks`` blocks a side)."""
    max_blocks: int = 256
    near_band: float = 3.0
    """Width of the band around the inflated obstacles where steps cost extra."""
    near_cost: float = 1.0
    """Extra cost factor inside that band (keeps paths off walls when there is room)."""

    @property
    def inflation(self) -> float:
        return float(self.collision_radius + self.safety_margin)

    def scale_for(self, shape: tuple[int, int]) -> int:
        """Block side for a map of ``shape``: ``scale``, or the smallest one that keeps
        the grid within ``max_blocks`` a side (256 -> 1, 512 -> 2)."""
        if self.scale is not None:
            return int(self.scale)
        return max(1, -(-max(int(shape[0]), int(shape[1])) // int(self.max_blocks)))


def dilate(mask: np.ndarray, offsets: np.ndarray, fill: bool) -> np.ndarray:
    """OR of ``mask`` (H, W) bool shifted by every ``(dr, dc)`` in ``offsets`` (K, 2).

    ``fill`` is the value assumed outside the array.  Cheaper than
    ``scipy.ndimage.binary_dilation`` for small footprints (measured 10x on 256 x 256).
    Offsets sharing a row shift share their column shifts: the row's ``dc`` set is ORed
    once over the padded height, then shifted by each ``dr`` that uses that set (a 5 x 5
    square takes 4 + 4 ORs instead of 25).
    """
    offsets = np.asarray(offsets, dtype=np.int64).reshape(-1, 2)
    pad = int(np.abs(offsets).max()) if offsets.size else 0
    h, w = mask.shape
    if pad:
        src = np.full((h + 2 * pad, w + 2 * pad), bool(fill))
        src[pad : pad + h, pad : pad + w] = mask
    else:
        src = np.asarray(mask, dtype=bool)
    out = np.zeros((h, w), dtype=bool)
    by_row: dict[int, set[int]] = {}
    for dr, dc in offsets.tolist():
        by_row.setdefault(dr, set()).add(dc)
    columns: dict[frozenset[int], np.ndarray] = {}
    for dr, dcs in by_row.items():
        key = frozenset(dcs)
        band = columns.get(key)
        if band is None:
            first, *rest = sorted(dcs)
            band = src[:, pad - first : pad - first + w].copy()
            for dc in rest:
                band |= src[:, pad - dc : pad - dc + w]
            columns[key] = band
        out |= band[pad - dr : pad - dr + h]
    return out


def frontier_mask(explored: np.ndarray, obstacles: np.ndarray, connectivity: int = 8) -> np.ndarray:
    """Frontier cells (H, W) bool: explored, not an obstacle, next to an unexplored cell.

    ``connectivity``: 4 or 8 (which neighbours count).  Cells outside the map are not
    unexplored (the outside is not to be explored).
    """
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")
    unknown = ~explored
    near_unknown = dilate(unknown, np.array(_N8 if connectivity == 8 else _N4), fill=False)
    return explored & ~obstacles & near_unknown


@dataclass
class Frontiers:
    """Frontier cells grouped into segments (a connected cluster cut by a tile grid).

    ``cells``: (K, 2) int64 ``(row, col)``; ``segment``: (K,) int64 segment of each cell;
    ``centroid``: (S, 2) float64 ``(x, y)`` px of each segment; ``size``: (S,) int64 cells.
    """

    cells: np.ndarray
    segment: np.ndarray
    centroid: np.ndarray
    size: np.ndarray

    @property
    def count(self) -> int:
        return int(self.size.shape[0])


def explored_extent(explored: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows (a,) and columns (b,) holding an explored cell of ``explored`` (H, W) bool."""
    rows = np.flatnonzero(explored.any(axis=1))
    cols = np.flatnonzero(explored[rows[0] : rows[-1] + 1].any(axis=0)) if rows.size else rows
    return rows, cols


def explored_extent_packed(packed: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`explored_extent` of a packed map (H, Wq) uint64 ``width`` cells wide."""
    rows = np.flatnonzero(packed.any(axis=1))
    cols = np.flatnonzero(bitmaps.unpack(np.bitwise_or.reduce(packed, axis=0)[None], width)[0])
    return rows, cols


def find_frontiers(
    explored: np.ndarray, obstacles: np.ndarray, segment_size: int = 30, connectivity: int = 8,
    extent: tuple[np.ndarray, np.ndarray] | None = None,
) -> Frontiers:
    """Frontier segments of one robot's maps (both (H, W) bool).

    Clusters are 8-connected components of the frontier mask (``scipy.ndimage.label``);
    each is cut along a grid of ``segment_size`` px tiles, so a long frontier offers several
    targets (one robot's sensor disk covers about one tile).  Only the explored cells'
    bounding box (grown by one cell) is looked at: frontiers cannot lie elsewhere.
    ``extent``: :func:`explored_extent` of ``explored`` when the caller has it.
    """
    h, w = explored.shape
    rows, cols = explored_extent(explored) if extent is None else extent
    if rows.size == 0:
        empty = np.zeros((0, 2))
        return Frontiers(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), empty, np.zeros(0, np.int64))
    r0, r1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, h)
    c0, c1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, w)
    # Every neighbour of an explored cell lies in this crop (or past the map edge).
    mask = frontier_mask(explored[r0:r1, c0:c1], obstacles[r0:r1, c0:c1], connectivity)
    labels, _ = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    rr, cc = np.nonzero(mask)  # the labelled cells, in the same (row-major) order
    lab = labels[rr, cc]
    rr = rr + r0
    cc = cc + c0
    if rr.size == 0:
        empty = np.zeros((0, 2))
        return Frontiers(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), empty, np.zeros(0, np.int64))
    seg = max(int(segment_size), 1)
    tiles_per_row = (w + seg - 1) // seg
    tiles = (rr // seg) * tiles_per_row + cc // seg
    key = lab.astype(np.int64) * (tiles_per_row * ((h + seg - 1) // seg)) + tiles
    _, segment = np.unique(key, return_inverse=True)
    size = np.bincount(segment)
    cx = np.bincount(segment, weights=cc + 0.5) / size
    cy = np.bincount(segment, weights=rr + 0.5) / size
    return Frontiers(np.stack([rr, cc], axis=1).astype(np.int64), segment.astype(np.int64), np.stack([cx, cy], axis=1), size)


def snap_targets(frontiers: Frontiers, ok: np.ndarray) -> np.ndarray:
    """For each segment, the index (into ``frontiers.cells``) of its ``ok`` cell nearest to
    its centroid, -1 where no cell is ok.  ``ok``: (K,) bool.  Returns (S,) int64."""
    out = np.full(frontiers.count, -1, dtype=np.int64)
    if frontiers.count == 0:
        return out
    rr, cc = frontiers.cells[:, 0], frontiers.cells[:, 1]
    seg = frontiers.segment
    d2 = (cc + 0.5 - frontiers.centroid[seg, 0]) ** 2 + (rr + 0.5 - frontiers.centroid[seg, 1]) ** 2
    d2 = np.where(ok, d2, np.inf)
    order = np.lexsort((np.arange(seg.size), d2, seg))
    first = np.flatnonzero(np.r_[True, np.diff(seg[order]) != 0])
    pick = order[first]
    good = np.isfinite(d2[pick])
    out[seg[pick[good]]] = pick[good]
    return out


def plan_grid_of(view: MindView, i: int, params: GridParams) -> PlanGrid:
    """:func:`build_plan_grid` of batch row ``i``'s fused obstacles, computed once per view:
    the planner and the navigator of a tick share it (kept in the view's derived-data cache)."""
    cache = getattr(view, "_cache", None)
    key = ("plan_grid", int(i), params)
    if cache is not None and key in cache:
        return cache[key]
    grid = build_plan_grid_packed(view.fused_obs[i], view.shape, params)
    if cache is not None:
        cache[key] = grid
    return grid


def offer_path(view: MindView, i: int, target: np.ndarray, path: np.ndarray | None) -> None:
    """Leave the path (K, 2) a planner found to its chosen ``target`` for batch row ``i`` in
    the view, so the navigator of the same tick need not search it again."""
    cache = getattr(view, "_cache", None)
    if cache is not None and path is not None:
        cache[("path_hint", int(i))] = (np.array(target, dtype=np.float64), path)


def take_path(view: MindView, i: int, target: np.ndarray) -> np.ndarray | None:
    """The path :func:`offer_path` left for row ``i`` if it leads to ``target``, else None."""
    cache = getattr(view, "_cache", None)
    hint = cache.get(("path_hint", int(i))) if cache is not None else None
    if hint is None or not np.array_equal(hint[0], target):
        return None
    return hint[1]


@functools.lru_cache(maxsize=64)
def block_offsets(radius: float, scale: int) -> np.ndarray:
    """Block offsets (K, 2) ``(dr, dc)`` whose blocks hold two cells with centres within
    ``radius`` px of each other (the conservative block-level dilation footprint).  Cached:
    the array is read-only."""
    reach = int(np.ceil((radius + scale - 1) / scale))
    d = np.arange(-reach, reach + 1)
    gap = np.maximum(np.abs(d) * scale - (scale - 1), 0).astype(np.float64)
    dr, dc = np.meshgrid(d, d, indexing="ij")
    keep = gap[:, None] ** 2 + gap[None, :] ** 2 <= radius * radius
    out = np.stack([dr[keep], dc[keep]], axis=1)
    out.flags.writeable = False
    return out


def _downsample_any(mask: np.ndarray, scale: int) -> np.ndarray:
    """(H, W) bool -> (ceil(H/s), ceil(W/s)) bool, True where any cell of the block is;
    cells past the map edge count as True (outside is an obstacle)."""
    h, w = mask.shape
    hc, wc = -(-h // scale), -(-w // scale)
    if hc * scale != h or wc * scale != w:
        mask = np.pad(mask, ((0, hc * scale - h), (0, wc * scale - w)), constant_values=True)
    out = np.zeros((hc, wc), dtype=bool)
    for r in range(scale):
        for c in range(scale):
            out |= mask[r::scale, c::scale]
    return out


class PlanGrid:
    """One robot's coarse planning grid.

    ``blocked``: (Hc, Wc) bool, blocks that are not fully c-free; ``cost``: (Hc, Wc)
    float64 step-cost factor (1 in the open, ``1 + near_cost`` near obstacles, inf when
    blocked); ``scale``: cells per block side; ``shape``: (H, W) of the fine map.  The cost
    is kept as a code per block, ``code`` (Hc, Wc) uint8 into ``table`` (4,) float64, and
    looked up where it is used (:meth:`cost_in`).
    """

    def __init__(self, blocked: np.ndarray, scale: int, shape: tuple[int, int], code: np.ndarray, table: np.ndarray) -> None:
        self.blocked = blocked
        self.scale = int(scale)
        self.shape = (int(shape[0]), int(shape[1]))
        self.code = code
        self.table = table
        self._cost: np.ndarray | None = None

    @property
    def cost(self) -> np.ndarray:
        """(Hc, Wc) float64 step-cost factors."""
        if self._cost is None:
            self._cost = self.table[self.code]
        return self._cost

    def cost_in(self, window: tuple[int, int, int, int]) -> np.ndarray:
        """The cost factors (r1 - r0, c1 - c0) float64 of the block box ``(r0, r1, c0, c1)``."""
        r0, r1, c0, c1 = window
        if self._cost is not None:
            return self._cost[r0:r1, c0:c1]
        return self.table[self.code[r0:r1, c0:c1]]

    def block_of(self, pos: np.ndarray) -> np.ndarray:
        """Blocks ``(row, col)`` int64 (..., 2) of positions (..., 2) ``(x, y)``, clipped to the grid."""
        pos = np.asarray(pos, dtype=np.float64)
        b = np.floor(pos[..., ::-1] / self.scale).astype(np.int64)
        return np.minimum(np.maximum(b, 0), np.array(self.blocked.shape) - 1)  # integers: as np.clip

    def centre_of(self, blocks: np.ndarray) -> np.ndarray:
        """Centres ``(x, y)`` px (..., 2) of blocks (..., 2) ``(row, col)``."""
        return (np.asarray(blocks, dtype=np.float64)[..., ::-1] + 0.5) * self.scale

    def nearest_free(self, block: np.ndarray, max_blocks: int) -> np.ndarray | None:
        """The free block nearest to ``block`` (Euclidean, ties by row then col) within
        ``max_blocks``, or None."""
        r, c = int(block[0]), int(block[1])
        if not self.blocked[r, c]:
            return np.array([r, c])
        hc, wc = self.blocked.shape
        r0, r1 = max(r - max_blocks, 0), min(r + max_blocks + 1, hc)
        c0, c1 = max(c - max_blocks, 0), min(c + max_blocks + 1, wc)
        fr, fc = np.nonzero(~self.blocked[r0:r1, c0:c1])
        if fr.size == 0:
            return None
        d2 = (fr + r0 - r) ** 2 + (fc + c0 - c) ** 2
        k = np.lexsort((fc, fr, d2))[0]
        if d2[k] > max_blocks * max_blocks:
            return None
        return np.array([fr[k] + r0, fc[k] + c0])


def build_plan_grid(obstacles: np.ndarray, params: GridParams) -> PlanGrid:
    """The coarse planning grid of a fused obstacle map (H, W) bool (cost: ~0.3 ms at 512)."""
    s = params.scale_for(obstacles.shape)
    coarse_obs = _downsample_any(np.asarray(obstacles, dtype=bool), s)
    return _grid_of_coarse(coarse_obs, s, (int(obstacles.shape[0]), int(obstacles.shape[1])), params)


def _grid_of_coarse(coarse_obs: np.ndarray, s: int, shape: tuple[int, int], params: GridParams) -> PlanGrid:
    """The planning grid of the block obstacles ``coarse_obs`` (Hc, Wc) bool."""
    blocked = dilate(coarse_obs, block_offsets(params.inflation, s), fill=True)
    # cost = table[2 * blocked + near]: 1 in the open, 1 + near_cost near, inf when blocked.
    code = blocked.view(np.uint8) << 1
    if params.near_cost > 0 and params.near_band > 0:
        code |= dilate(blocked, block_offsets(params.near_band, s), fill=True).view(np.uint8)
    return PlanGrid(blocked, s, shape, code, np.array([1.0, 1.0 + params.near_cost, np.inf, np.inf]))


_PAIR_NIBBLE = np.array([sum(1 << k for k in range(4) if (b >> (2 * k)) & 3) for b in range(256)], dtype=np.uint8)
"""``_PAIR_NIBBLE[b]``: bit k set where bit 2k or 2k + 1 of byte ``b`` is (pairs of cells
ORed into one block)."""


def _downsample_packed(packed: np.ndarray, shape: tuple[int, int], scale: int) -> np.ndarray:
    """:func:`_downsample_any` on a packed map (H, Wq) uint64 for ``scale`` 1 or 2:
    (ceil(H/s), ceil(Wc/64)) uint64 words of the coarse map, cells past the edge True."""
    h, w = int(shape[0]), int(shape[1])
    if scale == 1:
        return np.array(packed, dtype=np.uint64, copy=True)
    hc, wc = -(-h // 2), -(-w // 2)
    fine = np.zeros((2 * hc, packed.shape[-1]), dtype=np.uint64)
    fine[:h] = packed
    if 2 * wc != w:  # the last block's missing cell lies outside: an obstacle
        fine[:h, w // 64] |= np.uint64(1 << (w % 64))
    if 2 * hc != h:
        fine[h] = _row_of_ones(2 * wc, packed.shape[-1])
    rows = fine[0::2] | fine[1::2]  # (hc, Wq)
    b = rows.view(np.uint8)  # (hc, 8 Wq), cell 8 j + k = bit k of byte j
    half = _PAIR_NIBBLE[b[:, 0::2]] | (_PAIR_NIBBLE[b[:, 1::2]] << np.uint8(4))  # (hc, 4 Wq)
    qc = -(-wc // 64)
    out = np.zeros((hc, 8 * qc), dtype=np.uint8)
    out[:, : min(half.shape[1], 8 * qc)] = half[:, : 8 * qc]
    return out.view(np.uint64)


def _row_of_ones(width: int, words: int) -> np.ndarray:
    """(words,) uint64 with the bits of columns ``0 .. width - 1`` set."""
    out = np.zeros(words, dtype=np.uint64)
    full, rest = divmod(int(width), 64)
    out[:full] = np.uint64(0xFFFFFFFFFFFFFFFF)
    if rest:
        out[full] = np.uint64((1 << rest) - 1)
    return out


def build_plan_grid_packed(packed: np.ndarray, shape: tuple[int, int], params: GridParams) -> PlanGrid:
    """:func:`build_plan_grid` of a packed fused obstacle map (H, Wq) uint64 of ``shape``
    (H, W), bit for bit; blocks of scale 1 or 2 are ORed on the packed words (other scales
    unpack the map first)."""
    h, w = int(shape[0]), int(shape[1])
    s = params.scale_for((h, w))
    if s not in (1, 2):
        return build_plan_grid(bitmaps.unpack(packed, w), params)
    coarse = bitmaps.unpack(_downsample_packed(packed, (h, w), s), -(-w // s))
    return _grid_of_coarse(coarse, s, (h, w), params)
