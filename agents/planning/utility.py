"""Coordinated cost-utility frontier assignment after Burgard et al. 2005 ("Coordinated
multi-robot exploration", IEEE T-RO 21(3)), decentralised over the radio.

Each frontier target t has a utility U_t (by default the unexplored fraction of the box of
side 2 Rs around it; Burgard's constant 1 with ``utility="unit"``) and a cost V_t, its path
length normalised by the largest candidate's.  As
in Burgard's assignment, targets already taken by other robots lower the utility of the
targets around them: ``U_t <- U_t - sum_j P(|t - t_j|)`` with ``P(d) = max(0, 1 - d / r)``
(Burgard's P(d), with ``r = claim_radius``, Rs by default).  The robot picks
``argmax U_t - beta_u * V_t``.

Candidates are first the targets within ``local_radius`` of the robot, then those of the
explored area (both bounded Dijkstra searches), then all; the first stage that offers a
first-tier target (see :mod:`agents.planning.frontier`) decides.

Here "taken" means the targets of robots this robot heard from over the radio within
``claim_window`` ticks (radio memory and this tick's neighbours).  Burgard assigns
sequentially; robots here choose at the same ticks, so two robots aiming at the same spot
would both leave it.  A claim therefore only counts when the claimant is nearer to its
target than this robot is (ties: the lower id keeps it), which lets exactly one of them stay.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.config import WorldConfig

from .. import bitmaps
from ..types import MindView
from .costfield import CostField, reachable_blocks, search_start
from .frontier import FrontierParams, FrontierPlannerBase, Scene

__all__ = [
    "UtilityParams",
    "UtilityPlanner",
    "claimed_targets",
    "discounted_utility",
    "unexplored_fraction",
    "unexplored_fraction_packed",
]


@dataclass(frozen=True)
class UtilityParams:
    """Tuning of :class:`UtilityPlanner` on top of the shared :class:`FrontierParams`."""

    frontier: FrontierParams = field(default_factory=FrontierParams)
    beta_u: float = 1.0
    """Weight of the normalised cost against the utility (Burgard's beta)."""
    utility: str = "area"
    """"area": unexplored fraction within Rs of the target; "unit": U = 1 (Burgard's
    initial value).  Measured on 256 px maps (d = 0.2, 0.4; 10 robots; 6 episodes), "area"
    reached 80 % in 166 ticks on average, "unit" in 202, nearest frontier in 216."""
    claim_radius: float | None = None
    """r of P(d) in px; None means the sensing radius."""
    claim_window: int = 50

    @classmethod
    def from_world(cls, world: WorldConfig, **overrides: Any) -> UtilityParams:
        front = overrides.pop("frontier", None) or FrontierParams.from_world(world)
        return cls(frontier=front, **overrides)


def claimed_targets(view: MindView, i: int, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets other robots announced, as heard by batch row ``i`` within ``window`` ticks.

    Returns ids (m,), their targets (m, 2) and their reported positions (m, 2): from the
    radio memory, plus this tick's real neighbours the memory does not hold.
    """
    me = int(view.ids[i])
    last = view.peers.last_tick[i]
    fresh = (last >= 0) & (view.tick - last <= window)
    if 0 <= me < fresh.size:
        fresh[me] = False
    ids = np.flatnonzero(fresh)
    tgt = view.peers.target[i, ids]
    pos = view.peers.position[i, ids]
    nb = view.neighbours
    known = set(ids.tolist()) | {me}
    extra = [j for j in range(nb.ids.shape[1]) if nb.ids[i, j] >= 0 and int(nb.ids[i, j]) not in known]
    if extra:
        ids = np.concatenate([ids, nb.ids[i, extra]])
        tgt = np.concatenate([tgt, nb.target[i, extra]])
        pos = np.concatenate([pos, nb.position[i, extra]])
    return ids.astype(np.int64), tgt.reshape(-1, 2), pos.reshape(-1, 2)


def discounted_utility(
    utility: np.ndarray,
    targets: np.ndarray,
    claims: np.ndarray,
    radius: float,
) -> np.ndarray:
    """Burgard's ``U_t - sum_j P(|t - t_j|)``, ``P(d) = max(0, 1 - d / radius)``.

    ``utility``: (S,), ``targets``: (S, 2), ``claims``: (m, 2) claimed targets.  Returns (S,).
    """
    if claims.size == 0 or targets.size == 0:
        return np.asarray(utility, dtype=np.float64).copy()
    d = np.hypot(*(targets[:, None, :] - claims[None, :, :]).transpose(2, 0, 1))
    return utility - np.clip(1.0 - d / radius, 0.0, None).sum(axis=1)


def unexplored_fraction(explored: np.ndarray, targets: np.ndarray, radius: float) -> np.ndarray:
    """Unexplored fraction (S,) of the box of side ``2 radius + 1`` cells around each target
    (S, 2) ``(x, y)``, clipped to the map (a per-target loop, not per cell)."""
    h, w = explored.shape
    k = int(round(radius))
    out = np.zeros(targets.shape[0])
    for s, (x, y) in enumerate(targets):
        r, c = int(np.floor(y)), int(np.floor(x))
        box = explored[max(r - k, 0) : min(r + k + 1, h), max(c - k, 0) : min(c + k + 1, w)]
        out[s] = 1.0 - box.mean() if box.size else 0.0
    return out


def unexplored_fraction_packed(packed: np.ndarray, shape: tuple[int, int], targets: np.ndarray, radius: float) -> np.ndarray:
    """:func:`unexplored_fraction` (S,) on the packed explored map ``packed`` (H, Wq)
    uint64 of ``shape`` (H, W), every target at once: the explored cells of each box are a
    popcount of its rows' words under a column mask, and ``1 - count / size`` is what
    ``1 - box.mean()`` computes (the mean of booleans sums them exactly)."""
    h, w = int(shape[0]), int(shape[1])
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(targets.shape[0])
    if targets.shape[0] == 0:
        return out
    k = int(round(radius))
    r = np.floor(targets[:, 1]).astype(np.int64)
    c = np.floor(targets[:, 0]).astype(np.int64)
    r0, r1 = np.maximum(r - k, 0), np.minimum(r + k + 1, h)
    c0, c1 = np.maximum(c - k, 0), np.minimum(c + k + 1, w)
    # The slices' stops as Python reads them (a negative stop counts from the end).
    r1 = np.clip(np.where(r1 < 0, r1 + h, r1), 0, h)
    c1 = np.clip(np.where(c1 < 0, c1 + w, c1), 0, w)
    r0, c0 = np.minimum(r0, h), np.minimum(c0, w)
    size = np.maximum(r1 - r0, 0) * np.maximum(c1 - c0, 0)
    span_r = int(max(int((r1 - r0).max()), 1))
    span_c = int(max(int((c1 - c0).max()), 1))
    rows = r0[:, None] + np.arange(span_r)[None, :]  # (S, rows of the tallest box)
    q = (c0 // 64)[:, None] + np.arange((span_c + 63) // 64 + 1)[None, :]  # (S, nq) words
    words = packed[np.clip(rows, 0, h - 1)[:, :, None], np.minimum(q, packed.shape[-1] - 1)[:, None, :]]
    first = 64 * q
    lo = np.clip(c0[:, None] - first, 0, 64)
    hi = np.clip(c1[:, None] - first, 0, 64)
    mask = _LOW_BITS[hi] & ~_LOW_BITS[lo]  # (S, nq): the box's columns in each word
    bits = words & mask[:, None, :]
    bits[rows >= r1[:, None]] = 0
    count = bitmaps.popcount(bits, axis=(1, 2))
    nonempty = size > 0
    out[nonempty] = 1.0 - count[nonempty].astype(np.float64) / size[nonempty]
    return out


_LOW_BITS = np.array([(1 << b) - 1 for b in range(65)], dtype=np.uint64)
"""``_LOW_BITS[b]``: the word with bits ``0 .. b - 1`` set (b = 0 .. 64)."""


class UtilityPlanner(FrontierPlannerBase):
    """Cost-utility frontier choice with utility discounting by announced targets."""

    def __init__(self, params: UtilityParams | None = None) -> None:
        self.uparams = params or UtilityParams()
        if self.uparams.utility not in ("unit", "area"):
            raise ValueError(f"utility must be 'unit' or 'area', got {self.uparams.utility!r}")
        super().__init__(self.uparams.frontier)

    def active_claims(self, view: MindView, i: int,
                      claimed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Claimed targets (m, 2) that count against batch row ``i`` (see module docstring);
        ``claimed``: :func:`claimed_targets` of that row when the caller has it already."""
        me = int(view.ids[i])
        ids, tgt, pos = claimed if claimed is not None else claimed_targets(view, i, self.uparams.claim_window)
        if ids.size == 0:
            return np.zeros((0, 2))
        theirs = np.hypot(*(pos - tgt).T)
        mine = np.hypot(*(view.pos[i][None, :] - tgt).T)
        stronger = (theirs < mine) | ((theirs == mine) & (ids < me))
        return tgt[stronger]

    def scores(self, view: MindView, i: int, scene: Scene, targets: np.ndarray, cost: np.ndarray) -> np.ndarray:
        """``U - beta_u * V / max V`` per target (S,); ``cost`` (S,) finite px."""
        u = self.uparams
        if u.utility == "unit":
            util = np.ones(targets.shape[0])
        else:
            # scene.explored is the unpacked view.fused_exp[i]: count on the packed words.
            util = unexplored_fraction_packed(view.fused_exp[i], view.shape, targets, self.params.sensing_radius)
        radius = self.params.sensing_radius if u.claim_radius is None else float(u.claim_radius)
        util = discounted_utility(util, targets, self.active_claims(view, i), radius)
        top = float(cost.max()) if cost.size else 0.0
        return util - u.beta_u * (cost / top if top > 0 else np.zeros_like(cost))

    def choose_one(self, view: MindView, i: int) -> np.ndarray:
        sc = self.scene(view, i)
        pos = np.asarray(view.pos[i], dtype=np.float64)
        box, _ = self.local_window(sc, pos)
        g = sc.grid
        blocks = sc.frontiers.cells // g.scale
        # Stages: near the robot, then the explored area (both bounded), then everything.
        stages = [(box, self.params.search_nodes), (sc.window, self.params.search_nodes), (sc.window, None)]
        field_: CostField | None = None
        searched: tuple[tuple[int, int, int, int], int | None] | None = None
        complete = False
        for k, (window, nodes) in enumerate(stages):
            if k > 0 and window == stages[k - 1][0] and complete:
                continue  # the previous stage already searched all of this
            r0, r1, c0, c1 = window
            if nodes is None or nodes >= (r1 - r0) * (c1 - c0):
                # Nothing bounds this search: what it reaches is the start's free component,
                # and only the costs to the candidates are needed (searched below, once).
                start = search_start(g, pos, window)
                if start is None:
                    return pos.copy()
                reached = reachable_blocks(g, start, window)[blocks[:, 0], blocks[:, 1]]
                field_, searched, complete = None, (window, nodes), True
            else:
                field_ = CostField(g, pos, window=window, max_nodes=nodes)
                if not field_.ok:
                    return pos.copy()
                reached = np.isfinite(field_.cost_at_blocks(blocks))
                searched, complete = (window, nodes), not field_.bounded
            reach = sc.cell_ok & reached
            snapped, targets = self.snapped_targets(sc, reach)
            banned = self.banned_mask(targets, int(view.ids[i]), int(view.tick))
            tier = self.tiers(sc, targets, snapped, pos, banned)
            usable = tier > 0
            # A partial search that found only second-rate targets may miss first-rate ones.
            if usable.any() and tier[usable].min() == 1:
                break
        assert searched is not None
        if not usable.any():
            if field_ is None:
                field_ = CostField(g, pos, window=searched[0], max_nodes=searched[1])
            return self.fallback(view, i, sc, field_)
        best_tier = int(tier[usable].min())
        cand = np.flatnonzero(tier == best_tier)
        if field_ is None:
            # The full search settles blocks in the same order; it may stop once every
            # candidate's block is settled, which leaves their costs and paths as they are.
            ends = np.unique(g.block_of(targets[cand]), axis=0)
            field_ = CostField(g, pos, ends, find_all_ends=True, window=searched[0], max_nodes=searched[1])
        cost = field_.cost_at(targets[cand])
        score = self.scores(view, i, sc, targets[cand], cost)
        k = np.lexsort((np.arange(cand.size), cost, -score))[0]
        return self.chosen(view, i, sc, field_, targets[cand[k]])
