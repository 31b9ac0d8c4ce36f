"""Frontier-based waypoint planners: the shared machinery and the nearest-frontier baseline.

A planner sees one robot's fused maps (never ground truth).  Targets are frontier segments
(:func:`agents.planning.grid.find_frontiers`) snapped to a frontier cell in a free planning
block; costs are path lengths (px) on the coarse configuration space.  Candidates come in
tiers, the first non-empty one is used:

1. segments of at least ``min_segment`` cells, farther than ``min_distance``, not blacklisted;
2. any segment farther than ``min_distance``, not blacklisted;
3. any segment not blacklisted (even close: better than standing still);
4. no frontier left: the reachable block with the most unexplored cells within Rs;
5. nothing reachable is unexplored: stay.

Targets the navigator gave up on (:meth:`FrontierPlannerBase.notify_stuck`) are blacklisted
for ``blacklist_ticks`` per robot, then retried, so exploration never stalls on one target.
Everything is deterministic (ties break by cost, then segment order); no randomness is used.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sim.config import WorldConfig

from ..types import MindView
from .costfield import CostField
from .grid import (
    Frontiers,
    GridParams,
    PlanGrid,
    explored_extent_packed,
    find_frontiers,
    offer_path,
    plan_grid_of,
    snap_targets,
)

__all__ = ["FrontierParams", "FrontierPlannerBase", "NearestFrontierPlanner", "Scene", "least_explored_target"]


@dataclass(frozen=True)
class FrontierParams:
    """Tuning shared by the frontier planners (px, ticks)."""

    grid: GridParams = field(default_factory=GridParams)
    sensing_radius: float = 30.0
    segment_size: int = 30
    min_segment: int = 3
    min_distance: float = 16.0
    """Targets closer than this are only used when nothing else is left (the controller's
    arrival radius is 15 px)."""
    blacklist_ticks: int = 300
    blacklist_radius: float = 10.0
    connectivity: int = 8
    search_margin: int = 64
    """The path search is confined to the explored cells' bounding box plus this margin."""
    local_radius: float = 96.0
    """Searches first look at targets within this box half-side (px) around the robot; a
    nearest target found there is the global one when its path cost is below the distance
    to the box's inner edges (paths leaving the box are longer than that)."""
    search_nodes: int = 16384
    """Searches that need costs to many targets settle at most this many blocks first (the
    cheapest ones; ~4 ms of Dijkstra here), and search everything only if that found none."""

    @classmethod
    def from_world(cls, world: WorldConfig, **overrides: Any) -> FrontierParams:
        grid = overrides.pop("grid", GridParams())
        grid = replace(grid, collision_radius=float(world.collision_radius))
        rs = float(world.sensing_radius)
        overrides.setdefault("segment_size", max(int(round(rs)), 1))
        return cls(grid=grid, sensing_radius=rs, **overrides)


@dataclass
class Scene:
    """What one replan of one robot works on.

    ``explored``/``obstacles``: (H, W) bool fused maps; ``grid``: planning grid;
    ``frontiers``: segments; ``cell_ok``: (K,) bool, frontier cell lies in a free block;
    ``window``: block box ``(r0, r1, c0, c1)`` of the search.
    """

    explored: np.ndarray
    obstacles: np.ndarray
    grid: PlanGrid
    frontiers: Frontiers
    cell_ok: np.ndarray
    window: tuple[int, int, int, int]


def least_explored_target(scene: Scene, cost: CostField, radius: float, banned: np.ndarray) -> np.ndarray | None:
    """The reached free block with the most unexplored cells within ``radius`` px (a box),
    ties to the cheaper one; None if no reached block sees an unexplored cell.
    ``banned``: (k,) bool over blocks flattened, excluded."""
    g = scene.grid
    s = g.scale
    unknown = ~scene.explored
    hc, wc = g.blocked.shape
    if unknown.shape != (hc * s, wc * s):
        unknown = np.pad(unknown, ((0, hc * s - unknown.shape[0]), (0, wc * s - unknown.shape[1])))
    counts = np.zeros((hc, wc), dtype=np.int64)
    for dr in range(s):
        for dc in range(s):
            counts += unknown[dr::s, dc::s]
    k = max(int(round(radius / s)), 1)
    integ = np.pad(counts.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    r = np.arange(hc)
    c = np.arange(wc)
    r0, r1 = np.clip(r - k, 0, hc), np.clip(r + k + 1, 0, hc)
    c0, c1 = np.clip(c - k, 0, wc), np.clip(c + k + 1, 0, wc)
    box = integ[r1][:, c1] - integ[r0][:, c1] - integ[r1][:, c0] + integ[r0][:, c0]
    ok = np.isfinite(cost.cum) & (box > 0) & ~banned.reshape(hc, wc)
    if not ok.any():
        return None
    flat = np.flatnonzero(ok)
    best = flat[np.lexsort((cost.cum.ravel()[flat], -box.ravel()[flat]))[0]]
    return g.centre_of(np.array(divmod(int(best), wc)))


class FrontierPlannerBase:
    """Shared frontier machinery; subclasses implement :meth:`choose_one` (see the module
    docstring).  State (the blacklists) is kept per robot id."""

    def __init__(self, params: FrontierParams | None = None) -> None:
        self.params = params or FrontierParams()
        self._blacklist: dict[int, list[tuple[float, float, int]]] = {}

    # ------------------------------------------------------------------ protocol
    def reset(self, ids: np.ndarray, seed: int = 0) -> None:
        """Forget every blacklist (``seed`` is unused: the planners draw no random numbers)."""
        self._blacklist = {int(r): [] for r in np.asarray(ids).reshape(-1)}

    def choose(self, view: MindView, which: np.ndarray) -> np.ndarray:
        """Waypoints (n, 2) ``(x, y)`` px; rows where ``which`` is False hold the position."""
        out = np.array(view.pos, dtype=np.float64, copy=True)
        for i in np.flatnonzero(np.asarray(which, dtype=bool)):
            out[i] = self.choose_one(view, int(i))
        return out

    def notify_stuck(self, ids: np.ndarray, targets: np.ndarray, tick: int) -> None:
        """Blacklist ``targets`` (k, 2) for robots ``ids`` (k,) until ``tick + blacklist_ticks``."""
        until = int(tick) + self.params.blacklist_ticks
        for rid, t in zip(np.asarray(ids).reshape(-1), np.asarray(targets, dtype=np.float64).reshape(-1, 2)):
            self._blacklist.setdefault(int(rid), []).append((float(t[0]), float(t[1]), until))

    def blacklisted(self, robot_id: int, tick: int) -> np.ndarray:
        """Active blacklisted points (b, 2) ``(x, y)`` of one robot (expired ones dropped)."""
        entries = [e for e in self._blacklist.get(int(robot_id), []) if e[2] > tick]
        self._blacklist[int(robot_id)] = entries
        return np.array([(e[0], e[1]) for e in entries], dtype=np.float64).reshape(-1, 2)

    # ------------------------------------------------------------------ one robot
    def scene(self, view: MindView, i: int) -> Scene:
        """Maps, planning grid and frontier segments of batch row ``i``."""
        p = self.params
        obstacles = view.map("fused_obs", i)
        explored = view.map("fused_exp", i)
        grid = plan_grid_of(view, i, p.grid)
        rows, cols = explored_extent_packed(view.fused_exp[i], view.shape[1])  # of `explored`, from its words
        fr = find_frontiers(explored, obstacles, p.segment_size, p.connectivity, extent=(rows, cols))
        blocks = fr.cells // grid.scale
        cell_ok = ~grid.blocked[blocks[:, 0], blocks[:, 1]]
        pos = view.pos[i]
        r_lo = min(rows[0] if rows.size else pos[1], pos[1]) - p.search_margin
        r_hi = max(rows[-1] if rows.size else pos[1], pos[1]) + p.search_margin
        c_lo = min(cols[0] if cols.size else pos[0], pos[0]) - p.search_margin
        c_hi = max(cols[-1] if cols.size else pos[0], pos[0]) + p.search_margin
        hc, wc = grid.blocked.shape
        s = grid.scale
        window = (max(int(r_lo) // s, 0), min(int(r_hi) // s + 1, hc), max(int(c_lo) // s, 0), min(int(c_hi) // s + 1, wc))
        return Scene(explored, obstacles, grid, fr, cell_ok, window)

    def local_window(self, scene: Scene, pos: np.ndarray) -> tuple[tuple[int, int, int, int], float]:
        """Block box of ``local_radius`` around ``pos`` inside the scene's window, and the
        distance (px) from ``pos`` to the nearest side of it that is not the window's."""
        g = scene.grid
        s = g.scale
        r0, r1, c0, c1 = scene.window
        k = int(np.ceil(self.params.local_radius / s))
        b = g.block_of(pos)
        box = (max(int(b[0]) - k, r0), min(int(b[0]) + k + 1, r1), max(int(b[1]) - k, c0), min(int(b[1]) + k + 1, c1))
        sides = []
        if box[0] > r0:
            sides.append(pos[1] - box[0] * s)
        if box[1] < r1:
            sides.append(box[1] * s - pos[1])
        if box[2] > c0:
            sides.append(pos[0] - box[2] * s)
        if box[3] < c1:
            sides.append(box[3] * s - pos[0])
        return box, float(min(sides)) if sides else np.inf

    @staticmethod
    def in_box(blocks: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """(k,) bool: blocks (k, 2) inside ``box``."""
        return (blocks[:, 0] >= box[0]) & (blocks[:, 0] < box[1]) & (blocks[:, 1] >= box[2]) & (blocks[:, 1] < box[3])

    def tiers(self, scene: Scene, targets: np.ndarray, snapped: np.ndarray, pos: np.ndarray, banned: np.ndarray) -> np.ndarray:
        """Tier (1..3, 0 = unusable) of each segment's snapped target, (S,) int64."""
        p = self.params
        far = np.hypot(*(targets - pos).T) >= p.min_distance
        big = scene.frontiers.size >= p.min_segment
        usable = (snapped >= 0) & ~banned
        return np.where(usable, np.where(far, np.where(big, 1, 2), 3), 0)

    def banned_mask(self, points: np.ndarray, robot_id: int, tick: int) -> np.ndarray:
        """(k,) bool: points (k, 2) within ``blacklist_radius`` of an active blacklist entry."""
        black = self.blacklisted(robot_id, tick)
        if black.size == 0 or points.size == 0:
            return np.zeros(points.shape[0], dtype=bool)
        d2 = ((points[:, None, :] - black[None, :, :]) ** 2).sum(-1)
        return (d2 <= self.params.blacklist_radius**2).any(axis=1)

    def snapped_targets(self, scene: Scene, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Snapped cell index (S,) (-1: none) and target ``(x, y)`` (S, 2) per segment."""
        snapped = snap_targets(scene.frontiers, ok)
        cells = scene.frontiers.cells[np.maximum(snapped, 0)]
        targets = np.stack([cells[:, 1] + 0.5, cells[:, 0] + 0.5], axis=1) if cells.size else np.zeros((0, 2))
        return snapped, targets

    def fallback(self, view: MindView, i: int, scene: Scene, cost: CostField) -> np.ndarray:
        """Tiers 4 and 5: the least explored reachable area, else the robot's position."""
        g = scene.grid
        hc, wc = g.blocked.shape
        centres = g.centre_of(np.stack(np.unravel_index(np.arange(hc * wc), (hc, wc)), axis=1))
        banned = self.banned_mask(centres, int(view.ids[i]),
            int(view.tick)) if self._blacklist.get(int(view.ids[i])) else np.zeros(hc * wc, dtype=bool)
        target = least_explored_target(scene, cost, self.params.sensing_radius, banned) if cost.ok else None
        return np.array(view.pos[i], dtype=np.float64) if target is None else target

    def choose_one(self, view: MindView, i: int) -> np.ndarray:
        """The waypoint ``(x, y)`` px for batch row ``i``."""
        raise NotImplementedError

    @staticmethod
    def chosen(view: MindView, i: int, scene: Scene, cost: CostField, target: np.ndarray) -> np.ndarray:
        """Return ``target`` (2,), leaving the path the search found to it for the navigator."""
        target = np.array(target, dtype=np.float64)
        offer_path(view, i, target, cost.path_to(scene.grid.block_of(target), target))
        return target


class NearestFrontierPlanner(FrontierPlannerBase):
    """Yamauchi-style baseline: the frontier target with the smallest path cost.

    The Dijkstra search stops at the first tier-1 target it reaches, first inside the local
    box (exact when that target is nearer than the box's edge), then over the explored
    area; only when none is reachable does it search everything reachable.
    """

    def choose_one(self, view: MindView, i: int) -> np.ndarray:
        sc = self.scene(view, i)
        pos = np.asarray(view.pos[i], dtype=np.float64)
        rid, tick = int(view.ids[i]), int(view.tick)
        snapped, targets = self.snapped_targets(sc, sc.cell_ok)
        banned = self.banned_mask(targets, rid, tick)
        tier = self.tiers(sc, targets, snapped, pos, banned)
        first = np.flatnonzero(tier == 1)
        box, edge = self.local_window(sc, pos)
        near = first[self.in_box(sc.grid.block_of(targets[first]), box)] if first.size else first
        if near.size:
            cost = CostField(sc.grid, pos, sc.grid.block_of(targets[near]), find_all_ends=False, window=box)
            c = cost.cost_at(targets[near])
            k = int(np.argmin(c))
            if c[k] <= edge:
                return self.chosen(view, i, sc, cost, targets[near[k]])
        if first.size:
            ends = sc.grid.block_of(targets[first])
            cost = CostField(sc.grid, pos, ends, find_all_ends=False, window=sc.window)
            c = cost.cost_at(targets[first])
            if np.isfinite(c).any():
                return self.chosen(view, i, sc, cost, targets[first[int(np.argmin(c))]])
        cost = CostField(sc.grid, pos, window=sc.window)
        if not cost.ok:
            return pos.copy()
        blocks = sc.frontiers.cells // sc.grid.scale
        reach = sc.cell_ok & np.isfinite(cost.cost_at_blocks(blocks))
        snapped, targets = self.snapped_targets(sc, reach)
        banned = self.banned_mask(targets, rid, tick)
        tier = self.tiers(sc, targets, snapped, pos, banned)
        if (tier > 0).any():
            c = np.where(tier > 0, cost.cost_at(targets), np.inf)
            best = np.lexsort((np.arange(tier.size), c, np.where(tier > 0, tier, 99)))[0]
            return self.chosen(view, i, sc, cost, targets[best])
        return self.fallback(view, i, sc, cost)
