"""A learned exploration head that scores candidate waypoints and picks one.

The paper's exploration policy outputs a continuous waypoint.  The strongest learned
explorers instead score a set of candidate viewpoints and pick the best (attention over
candidates).  This module is that head, beside the paper's: the candidates are the frontier
targets the cost-utility planner (:class:`agents.planning.utility.UtilityPlanner`) would weigh
(its staged search, tiers and blacklist are reused as they are), and a small network scores each
one from :data:`FEATURES`, a description of the candidate relative to the robot, its own maps,
and the neighbours' states and announced targets.  The robot flies to the arg max with the
classical :class:`agents.planning.navigation.PathNavigator`, as cost-utility does, so a
comparison of the two measures the choice alone.

The scorer is numpy float64 and scores each candidate from its own feature row (plus a
per-robot context repeated in every row), so a robot's choice does not depend on which other
robots share its batch: embedded == distributed holds bit for bit.

Its parameters are one flat vector (:class:`ChoiceScorer`), cloned from cost-utility's choices
by cross-entropy and then improved by evolution strategies on episodes
(:mod:`policies.train_choice`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents import bitmaps
from agents.planning.frontier import Scene
from agents.planning.utility import UtilityParams, UtilityPlanner, claimed_targets, discounted_utility, unexplored_fraction_packed
from agents.types import MindView

__all__ = ["FEATURES", "ChoiceScorer", "ChoicePlanner", "candidate_features", "load_scorer", "save_scorer", "FORMAT"]

FORMAT = "swarm-choice/1"

FEATURES = (
    "utility",          # unexplored fraction of the box of side 2 Rs around the candidate
    "utility_claimed",  # the same, discounted by stronger claims (cost-utility's U)
    "cost_relative",    # path cost / the largest candidate's (cost-utility's V)
    "cost",             # path cost / (4 Rs)
    "utility_wide",     # unexplored fraction of the box of side 4 Rs
    "heading",          # velocity / vmax projected on the unit vector toward the candidate
    "peer_near",        # exp(-d / Rs), d: candidate to the nearest heard or sensed robot
    "claims_all",       # sum of Burgard's P(d) over every announced target, stronger or not
    "previous",         # exp(-d / Rs), d: candidate to this robot's previous waypoint
    "border",           # min(distance to the map's edge / (3 Rs), 1)
    "progress",         # this robot's fused explored fraction (context)
    "candidates",       # log(1 + number of candidates) / 5 (context)
)
"""Names of the per-candidate feature columns, in order (all dimensionless, about [-1, 3])."""


def _unit_rows(d: np.ndarray) -> np.ndarray:
    n = np.hypot(d[:, 0], d[:, 1])
    return d / np.where(n > 0, n, 1.0)[:, None]


def candidate_features(view: MindView, i: int, targets: np.ndarray, cost: np.ndarray, claims: np.ndarray,
                       sensing_radius: float, vmax: float, claimed: tuple[np.ndarray, np.ndarray, np.ndarray],
                       previous: np.ndarray | None) -> np.ndarray:
    """(S, len(FEATURES)) float64 features of candidates ``targets`` (S, 2) px of batch row ``i``.

    ``cost``: (S,) finite path costs px; ``claims``: (m, 2) the targets of stronger claimants
    (what cost-utility discounts); ``claimed``: :func:`claimed_targets` of the row (ids,
    targets, positions of every robot heard from); ``previous``: (2,) this robot's last
    waypoint or None."""
    rs = float(sensing_radius)
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
    cost = np.asarray(cost, dtype=np.float64).reshape(-1)
    s = targets.shape[0]
    out = np.zeros((s, len(FEATURES)))
    if s == 0:
        return out
    h, w = view.shape
    pos = np.asarray(view.pos[i], dtype=np.float64)
    util = unexplored_fraction_packed(view.fused_exp[i], view.shape, targets, rs)
    out[:, 0] = util
    out[:, 1] = discounted_utility(util, targets, claims, rs)
    top = float(cost.max())
    out[:, 2] = cost / top if top > 0 else 0.0
    out[:, 3] = cost / (4.0 * rs)
    out[:, 4] = unexplored_fraction_packed(view.fused_exp[i], view.shape, targets, 2.0 * rs)
    out[:, 5] = _unit_rows(targets - pos) @ (np.asarray(view.vel[i], dtype=np.float64) / float(vmax))
    _, announced, peer_pos = claimed
    others = peer_pos
    if view.sensed is not None:
        sensed = view.sensed.position[i][view.sensed.ids[i] >= 0]
        others = np.concatenate([others.reshape(-1, 2), np.asarray(sensed, dtype=np.float64).reshape(-1, 2)])
    if others.size:
        d = np.hypot(*(targets[:, None, :] - others[None, :, :]).transpose(2, 0, 1)).min(axis=1)
        out[:, 6] = np.exp(-d / rs)
    if announced.size:
        d = np.hypot(*(targets[:, None, :] - announced[None, :, :]).transpose(2, 0, 1))
        out[:, 7] = np.clip(1.0 - d / rs, 0.0, None).sum(axis=1)
    if previous is not None:
        out[:, 8] = np.exp(-np.hypot(*(targets - previous).T) / rs)
    edge = np.minimum.reduce([targets[:, 0], w - targets[:, 0], targets[:, 1], h - targets[:, 1]])
    out[:, 9] = np.minimum(edge / (3.0 * rs), 1.0)
    out[:, 10] = bitmaps.popcount(view.fused_exp[i]) / float(h * w)
    out[:, 11] = np.log1p(s) / 5.0
    return out


@dataclass
class ChoiceScorer:
    """``score(f) = f @ w + v @ tanh(A f + b) + c`` per candidate row (one hidden layer beside a
    linear skip), parameters in one flat float64 vector ``theta`` (see :meth:`unflat`).

    ``hidden``: width of the tanh layer.  ``features``: column names the rows hold.
    """

    hidden: int = 8
    features: tuple[str, ...] = FEATURES
    theta: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.theta.size == 0:
            self.theta = np.zeros(self.size)
        self.theta = np.asarray(self.theta, dtype=np.float64).reshape(-1)
        if self.theta.size != self.size:
            raise ValueError(f"choice scorer: expected {self.size} parameters for {len(self.features)} features and "
                             f"{self.hidden} hidden units, got {self.theta.size}")

    @property
    def size(self) -> int:
        f, h = len(self.features), self.hidden
        return f + h * f + h + h + 1

    def unflat(self, theta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """``(w (F,), A (H, F), b (H,), v (H,), c)`` views of ``theta`` (default: own)."""
        t = self.theta if theta is None else theta
        f, h = len(self.features), self.hidden
        k = 0
        w = t[k:k + f]
        k += f
        a = t[k:k + h * f].reshape(h, f)
        k += h * f
        b = t[k:k + h]
        k += h
        v = t[k:k + h]
        k += h
        return w, a, b, v, float(t[k])

    def score(self, feats: np.ndarray) -> np.ndarray:
        """(S,) scores of feature rows (S, F); each row's score depends on that row alone."""
        w, a, b, v, c = self.unflat()
        x = np.asarray(feats, dtype=np.float64)
        # Row by row through einsum, not a matrix product: BLAS may block a (S, F) @ (F, H)
        # product differently for different S, and a candidate's score must not depend on S.
        hid = np.tanh(np.einsum("sf,hf->sh", x, a, optimize=False) + b)
        return np.einsum("sf,f->s", x, w, optimize=False) + np.einsum("sh,h->s", hid, v, optimize=False) + c

    def with_theta(self, theta: np.ndarray) -> ChoiceScorer:
        return ChoiceScorer(self.hidden, self.features, np.array(theta, dtype=np.float64))


class ChoicePlanner(UtilityPlanner):
    """Cost-utility's candidates, the learned :class:`ChoiceScorer`'s pick (module docstring).

    ``record``: when set, each choice appends ``(features (S, F), teacher index)`` to it and the
    *teacher's* (cost-utility's) pick is flown, so the same object collects cloning labels.
    Per-robot state (the previous waypoint) is keyed by robot id, as the blacklists are.
    """

    def __init__(self, scorer: ChoiceScorer, params: UtilityParams | None = None, vmax: float = 10.0,
                 record: list | None = None) -> None:
        super().__init__(params)
        self.scorer = scorer
        self.vmax = float(vmax)
        self.record = record
        self._previous: dict[int, np.ndarray] = {}

    def reset(self, ids: np.ndarray, seed: int = 0) -> None:
        super().reset(ids, seed)
        self._previous = {}

    def scores(self, view: MindView, i: int, scene: Scene, targets: np.ndarray, cost: np.ndarray) -> np.ndarray:
        rid = int(view.ids[i])
        claimed = claimed_targets(view, i, self.uparams.claim_window)
        feats = candidate_features(view, i, targets, cost, self.active_claims(view, i, claimed), self.params.sensing_radius,
                                   self.vmax, claimed, self._previous.get(rid))
        if self.record is not None:
            teacher = super().scores(view, i, scene, targets, cost)
            k = int(np.lexsort((np.arange(targets.shape[0]), cost, -teacher))[0])
            self.record.append((feats, k))
            out = teacher
        else:
            out = self.scorer.score(feats)
        k = int(np.lexsort((np.arange(targets.shape[0]), cost, -out))[0])
        self._previous[rid] = np.array(targets[k], dtype=np.float64)
        return out


def save_scorer(scorer: ChoiceScorer, path: str | Path, meta: dict[str, Any]) -> dict:
    """Write ``path`` (JSON: the parameters as exact float64 reprs, and ``meta``); returns the
    document.  One small text file: no pickle to trust, and a diff shows what training changed."""
    theta = [float(x) for x in scorer.theta]
    doc = {"format": FORMAT, "features": list(scorer.features), "hidden": scorer.hidden, "theta": theta,
           "theta_sha256": hashlib.sha256(np.asarray(theta, dtype="<f8").tobytes()).hexdigest(), **meta}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def load_scorer(path: str | Path) -> tuple[ChoiceScorer, dict]:
    """(scorer, document) of a file :func:`save_scorer` wrote; ValueError (one line) otherwise."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no such choice policy (train one: swarm train choice)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a choice policy file ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{p}: not a choice policy file (format {doc.get('format') if isinstance(doc, dict) else None!r}, "
                         f"expected {FORMAT!r})")
    if tuple(doc.get("features", ())) != FEATURES:
        raise ValueError(f"{p}: features {doc.get('features')!r} differ from this version's {list(FEATURES)!r}")
    try:
        theta = np.asarray(doc["theta"], dtype=np.float64)
        scorer = ChoiceScorer(int(doc["hidden"]), FEATURES, theta)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{p}: bad choice policy parameters ({exc})") from None
    if not np.isfinite(scorer.theta).all():
        raise ValueError(f"{p}: non-finite choice policy parameters")
    return scorer, doc
