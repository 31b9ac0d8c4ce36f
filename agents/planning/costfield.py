"""Path costs over a planning grid: where a robot's search starts, which blocks it can reach,
and the Dijkstra search itself (:class:`CostField`, ``skimage.graph.MCP_Geometric`` on the
grid's block costs).  The grid and its conventions are :mod:`agents.planning.grid`'s."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

from .grid import PlanGrid

__all__ = ["CostField", "search_start", "reachable_blocks"]


def search_start(grid: PlanGrid, start: np.ndarray, window: tuple[int, int, int, int] | None = None,
                 escape: float = 12.0) -> np.ndarray | None:
    """The block (2,) ``(row, col)`` a search from position ``start`` (2,) ``(x, y)`` starts
    from: the start's own block, or the nearest free one within ``escape`` px when it is
    blocked; None when there is none or it lies outside ``window`` ``(r0, r1, c0, c1)``."""
    hc, wc = grid.blocked.shape
    r0, r1, c0, c1 = (0, hc, 0, wc) if window is None else window
    block = grid.nearest_free(grid.block_of(np.asarray(start, dtype=np.float64).reshape(2)), int(np.ceil(escape / grid.scale)))
    if block is None or not (r0 <= block[0] < r1 and c0 <= block[1] < c1):
        return None
    return block


def reachable_blocks(grid: PlanGrid, start_block: np.ndarray, window: tuple[int, int, int, int]) -> np.ndarray:
    """(Hc, Wc) bool: the blocks a :class:`CostField` search from ``start_block`` (a free
    block inside ``window``) confined to ``window`` reaches when nothing bounds it: the
    8-connected component of free blocks holding the start (the search steps to any of the
    8 neighbours that is not blocked)."""
    r0, r1, c0, c1 = window
    labels, _ = ndimage.label(~grid.blocked[r0:r1, c0:c1], structure=np.ones((3, 3), dtype=bool))
    out = np.zeros(grid.blocked.shape, dtype=bool)
    out[r0:r1, c0:c1] = labels == labels[int(start_block[0]) - r0, int(start_block[1]) - c0]
    return out


class CostField:
    """Path costs (px) from one robot over a :class:`PlanGrid` (Dijkstra, 8-connected).

    ``start``: the robot's ``(x, y)``.  If its block is blocked (it stands close to an
    obstacle) the search starts from the nearest free block within ``escape`` px.
    ``ends``: optional (k, 2) blocks; the search stops once the first of them
    (``find_all_ends=False``) or all of them are reached (``cum`` is then inf beyond the
    blocks settled so far; those it holds are exactly what the full search gives).
    ``window``: optional ``(r0, r1, c0, c1)`` block box the search is confined to (the start
    must lie inside it).  ``max_nodes``: stop once this many blocks are settled (the
    cheapest ones: a bounded Dijkstra).  ``escape``: px.  ``ok`` is False when no free start
    exists.  ``bounded`` is True when ``max_nodes`` may have cut the search short (a search
    without ``ends`` that ran out of blocks first is the full search).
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
        r0, r1, c0, c1 = (0, hc, 0, wc) if window is None else (int(v) for v in window)
        self.window = (r0, r1, c0, c1)
        start_block = search_start(grid, self.start_pos, self.window, escape)
        self.ok = start_block is not None
        self.bounded = False
        self.start_block = start_block
        self._local = np.full((r1 - r0, c1 - c0), np.inf)
        self._cum: np.ndarray | None = None
        if start_block is None:
            return
        self._mcp = MCP_Geometric(grid.cost_in(self.window), fully_connected=True)
        starts = [(int(start_block[0]) - r0, int(start_block[1]) - c0)]
        local_ends = None
        if ends is not None:
            e = np.asarray(ends, dtype=np.int64).reshape(-1, 2)
            e = e[(e[:, 0] >= r0) & (e[:, 0] < r1) & (e[:, 1] >= c0) & (e[:, 1] < c1)]
            local_ends = [(int(a) - r0, int(b) - c0) for a, b in e]
        area = (r1 - r0) * (c1 - c0)
        coverage = 1.0 if max_nodes is None else min(1.0, max(int(max_nodes), 1) / max(area, 1))
        cum, _ = self._mcp.find_costs(
            starts, local_ends if local_ends else None, find_all_ends=find_all_ends, max_coverage=coverage
        )
        if coverage < 1.0:
            # The search pops at most int(coverage * area) blocks; fewer (without ends) means
            # its heap ran dry: every reachable block is settled.
            settled = int(np.count_nonzero(np.isfinite(cum)))
            self.bounded = bool(local_ends) or settled >= int(coverage * area)
        # MCP counts block steps; one block step is `scale` px.  The escape hop is added.
        hop = float(np.hypot(*(grid.centre_of(start_block) - self.start_pos)))
        self._local = cum * grid.scale + hop

    @property
    def cum(self) -> np.ndarray:
        """(Hc, Wc) float64 path costs (px) to every block; inf where not reached."""
        if self._cum is None:
            r0, r1, c0, c1 = self.window
            self._cum = np.full(self.grid.blocked.shape, np.inf)
            self._cum[r0:r1, c0:c1] = self._local
        return self._cum

    def cost_at_blocks(self, blocks: np.ndarray) -> np.ndarray:
        """Path cost (px) to blocks (k, 2) ``(row, col)``; inf where not reached."""
        b = np.asarray(blocks, dtype=np.int64).reshape(-1, 2)
        r0, r1, c0, c1 = self.window
        inside = (b[:, 0] >= r0) & (b[:, 0] < r1) & (b[:, 1] >= c0) & (b[:, 1] < c1)
        out = np.full(b.shape[0], np.inf)
        out[inside] = self._local[b[inside, 0] - r0, b[inside, 1] - c0]
        return out

    def cost_at(self, pos: np.ndarray) -> np.ndarray:
        """Path cost (px) to the blocks of positions (k, 2) ``(x, y)``; inf where not reached."""
        return self.cost_at_blocks(self.grid.block_of(np.asarray(pos).reshape(-1, 2)))

    def path_to(self, block: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray | None:
        """Waypoints (K, 2) ``(x, y)`` px from the robot to ``block``: the robot's position,
        the block centres of the optimal path, then ``goal`` if given (it must lie in or next
        to the last block).  None when the block was not reached."""
        r, c = int(block[0]), int(block[1])
        if not np.isfinite(self.cost_at_blocks(np.array([r, c]))[0]):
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
