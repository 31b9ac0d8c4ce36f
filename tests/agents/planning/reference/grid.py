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
can, or settle a bounded number of blocks; see the planners for when each applies.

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

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

if TYPE_CHECKING:
    from agents.types import MindView

__all__ = [
    "GridParams",
    "Frontiers",
    "PlanGrid",
    "CostField",
    "dilate",
    "frontier_mask",
    "find_frontiers",
    "snap_targets",
    "block_offsets",
    "build_plan_grid",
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
    """
    offsets = np.asarray(offsets, dtype=np.int64).reshape(-1, 2)
    pad = int(np.abs(offsets).max()) if offsets.size else 0
    h, w = mask.shape
    src = np.pad(mask, pad, constant_values=fill) if pad else mask
    out = np.zeros((h, w), dtype=bool)
    for dr, dc in offsets:
        out |= src[pad - dr : pad - dr + h, pad - dc : pad - dc + w]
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


def find_frontiers(
    explored: np.ndarray, obstacles: np.ndarray, segment_size: int = 30, connectivity: int = 8
) -> Frontiers:
    """Frontier segments of one robot's maps (both (H, W) bool).

    Clusters are 8-connected components of the frontier mask (``scipy.ndimage.label``);
    each is cut along a grid of ``segment_size`` px tiles, so a long frontier offers several
    targets (one robot's sensor disk covers about one tile).  Only the explored cells'
    bounding box (grown by one cell) is looked at: frontiers cannot lie elsewhere.
    """
    h, w = explored.shape
    rows = np.flatnonzero(explored.any(axis=1))
    if rows.size == 0:
        empty = np.zeros((0, 2))
        return Frontiers(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), empty, np.zeros(0, np.int64))
    cols = np.flatnonzero(explored[rows[0] : rows[-1] + 1].any(axis=0))
    r0, r1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, h)
    c0, c1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, w)
    # Every neighbour of an explored cell lies in this crop (or past the map edge).
    mask = frontier_mask(explored[r0:r1, c0:c1], obstacles[r0:r1, c0:c1], connectivity)
    labels, _ = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    rr, cc = np.nonzero(labels)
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
    grid = build_plan_grid(view.map("fused_obs", i), params)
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


def block_offsets(radius: float, scale: int) -> np.ndarray:
    """Block offsets (K, 2) ``(dr, dc)`` whose blocks hold two cells with centres within
    ``radius`` px of each other (the conservative block-level dilation footprint)."""
    reach = int(np.ceil((radius + scale - 1) / scale))
    d = np.arange(-reach, reach + 1)
    gap = np.maximum(np.abs(d) * scale - (scale - 1), 0).astype(np.float64)
    dr, dc = np.meshgrid(d, d, indexing="ij")
    keep = gap[:, None] ** 2 + gap[None, :] ** 2 <= radius * radius
    return np.stack([dr[keep], dc[keep]], axis=1)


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


@dataclass
class PlanGrid:
    """One robot's coarse planning grid.

    ``blocked``: (Hc, Wc) bool, blocks that are not fully c-free; ``cost``: (Hc, Wc)
    float64 step-cost factor (1 in the open, ``1 + near_cost`` near obstacles, inf when
    blocked); ``scale``: cells per block side; ``shape``: (H, W) of the fine map.
    """

    blocked: np.ndarray
    cost: np.ndarray
    scale: int
    shape: tuple[int, int]

    def block_of(self, pos: np.ndarray) -> np.ndarray:
        """Blocks ``(row, col)`` int64 (..., 2) of positions (..., 2) ``(x, y)``, clipped to the grid."""
        pos = np.asarray(pos, dtype=np.float64)
        b = np.floor(pos[..., ::-1] / self.scale).astype(np.int64)
        return np.clip(b, 0, np.array(self.blocked.shape) - 1)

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
    blocked = dilate(coarse_obs, block_offsets(params.inflation, s), fill=True)
    cost = np.ones(blocked.shape)
    if params.near_cost > 0 and params.near_band > 0:
        near = dilate(blocked, block_offsets(params.near_band, s), fill=True) & ~blocked
        cost[near] += params.near_cost
    cost[blocked] = np.inf
    return PlanGrid(blocked, cost, s, (int(obstacles.shape[0]), int(obstacles.shape[1])))


class CostField:
    """Path costs (px) from one robot over a :class:`PlanGrid` (Dijkstra, 8-connected).

    ``start``: the robot's ``(x, y)``.  If its block is blocked (it stands close to an
    obstacle) the search starts from the nearest free block within ``escape`` px.
    ``ends``: optional (k, 2) blocks; with ``find_all_ends=False`` the search stops at the
    first one reached.  ``window``: optional ``(r0, r1, c0, c1)`` block box the search is
    confined to (the start must lie inside it).  ``max_nodes``: stop once this many blocks
    are settled (the cheapest ones: a bounded Dijkstra).  ``escape``: px.  ``ok`` is False
    when no free start exists.
    """

    def __init__(
        self,
        grid: PlanGrid,
        start: np.ndarray,
        ends: np.ndarray | None = None,
        find_all_ends: bool = True,
        window: tuple[int, int, int, int] | None = None,
        max_nodes: int | None = None,
        escape: float = 12.0,
    ) -> None:
        self.grid = grid
        self.start_pos = np.asarray(start, dtype=np.float64).reshape(2)
        hc, wc = grid.blocked.shape
        self.window = (0, hc, 0, wc) if window is None else tuple(int(v) for v in window)
        r0, r1, c0, c1 = self.window
        start_block = grid.nearest_free(grid.block_of(self.start_pos), int(np.ceil(escape / grid.scale)))
        inside = start_block is not None and r0 <= start_block[0] < r1 and c0 <= start_block[1] < c1
        self.ok = bool(inside)
        self.bounded = False
        self.start_block = start_block
        self.cum = np.full((hc, wc), np.inf)
        if not self.ok:
            return
        assert start_block is not None
        self._mcp = MCP_Geometric(grid.cost[r0:r1, c0:c1], fully_connected=True)
        starts = [(int(start_block[0]) - r0, int(start_block[1]) - c0)]
        local_ends = None
        if ends is not None:
            e = np.asarray(ends, dtype=np.int64).reshape(-1, 2)
            e = e[(e[:, 0] >= r0) & (e[:, 0] < r1) & (e[:, 1] >= c0) & (e[:, 1] < c1)]
            local_ends = [(int(a) - r0, int(b) - c0) for a, b in e]
        area = (r1 - r0) * (c1 - c0)
        coverage = 1.0 if max_nodes is None else min(1.0, max(int(max_nodes), 1) / max(area, 1))
        self.bounded = coverage < 1.0
        cum, _ = self._mcp.find_costs(
            starts, local_ends if local_ends else None, find_all_ends=find_all_ends, max_coverage=coverage
        )
        # MCP counts block steps; one block step is `scale` px.  The escape hop is added.
        hop = float(np.hypot(*(grid.centre_of(start_block) - self.start_pos)))
        self.cum[r0:r1, c0:c1] = cum * grid.scale + hop

    def cost_at_blocks(self, blocks: np.ndarray) -> np.ndarray:
        """Path cost (px) to blocks (k, 2) ``(row, col)``; inf where not reached."""
        b = np.asarray(blocks, dtype=np.int64).reshape(-1, 2)
        return self.cum[b[:, 0], b[:, 1]]

    def cost_at(self, pos: np.ndarray) -> np.ndarray:
        """Path cost (px) to the blocks of positions (k, 2) ``(x, y)``; inf where not reached."""
        return self.cost_at_blocks(self.grid.block_of(np.asarray(pos).reshape(-1, 2)))

    def path_to(self, block: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray | None:
        """Waypoints (K, 2) ``(x, y)`` px from the robot to ``block``: the robot's position,
        the block centres of the optimal path, then ``goal`` if given (it must lie in or next
        to the last block).  None when the block was not reached."""
        r, c = int(block[0]), int(block[1])
        if not np.isfinite(self.cum[r, c]):
            return None
        r0, _, c0, _ = self.window
        steps = np.array(self._mcp.traceback((r - r0, c - c0)), dtype=np.int64).reshape(-1, 2)
        pts = self.grid.centre_of(steps + np.array([r0, c0]))
        parts = [self.start_pos[None, :], pts]
        if goal is not None:
            parts.append(np.asarray(goal, dtype=np.float64).reshape(1, 2))
        path = np.concatenate(parts, axis=0)
        keep = np.r_[True, np.any(np.abs(np.diff(path, axis=0)) > 1e-9, axis=1)]
        return path[keep]
