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

from agents.types import MindView
from sim.config import WorldConfig

from .frontier import FrontierParams, FrontierPlannerBase, Scene
from .grid import CostField

__all__ = ["UtilityParams", "UtilityPlanner", "claimed_targets", "discounted_utility", "unexplored_fraction"]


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


class UtilityPlanner(FrontierPlannerBase):
    """Cost-utility frontier choice with utility discounting by announced targets."""

    def __init__(self, params: UtilityParams | None = None) -> None:
        self.uparams = params or UtilityParams()
        if self.uparams.utility not in ("unit", "area"):
            raise ValueError(f"utility must be 'unit' or 'area', got {self.uparams.utility!r}")
        super().__init__(self.uparams.frontier)

    def active_claims(self, view: MindView, i: int) -> np.ndarray:
        """Claimed targets (m, 2) that count against batch row ``i`` (see module docstring)."""
        me = int(view.ids[i])
        ids, tgt, pos = claimed_targets(view, i, self.uparams.claim_window)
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
            util = unexplored_fraction(scene.explored, targets, self.params.sensing_radius)
        radius = self.params.sensing_radius if u.claim_radius is None else float(u.claim_radius)
        util = discounted_utility(util, targets, self.active_claims(view, i), radius)
        top = float(cost.max()) if cost.size else 0.0
        return util - u.beta_u * (cost / top if top > 0 else np.zeros_like(cost))

    def choose_one(self, view: MindView, i: int) -> np.ndarray:
        sc = self.scene(view, i)
        pos = np.asarray(view.pos[i], dtype=np.float64)
        box, _ = self.local_window(sc, pos)
        # Stages: near the robot, then the explored area (both bounded), then everything.
        stages = [(box, self.params.search_nodes), (sc.window, self.params.search_nodes), (sc.window, None)]
        field_: CostField | None = None
        for k, (window, nodes) in enumerate(stages):
            if field_ is not None and window == stages[k - 1][0] and not field_.bounded:
                continue  # the previous stage already searched all of this
            field_ = CostField(sc.grid, pos, window=window, max_nodes=nodes)
            if not field_.ok:
                return pos.copy()
            blocks = sc.frontiers.cells // sc.grid.scale
            reach = sc.cell_ok & np.isfinite(field_.cum[blocks[:, 0], blocks[:, 1]])
            snapped, targets = self.snapped_targets(sc, reach)
            banned = self.banned_mask(targets, int(view.ids[i]), int(view.tick))
            tier = self.tiers(sc, targets, snapped, pos, banned)
            usable = tier > 0
            # A partial search that found only second-rate targets may miss first-rate ones.
            if usable.any() and tier[usable].min() == 1:
                break
        assert field_ is not None
        if not usable.any():
            return self.fallback(view, i, sc, field_)
        best_tier = int(tier[usable].min())
        cand = np.flatnonzero(tier == best_tier)
        cost = field_.cost_at(targets[cand])
        score = self.scores(view, i, sc, targets[cand], cost)
        k = np.lexsort((np.arange(cand.size), cost, -score))[0]
        return self.chosen(view, i, sc, field_, targets[cand[k]])
