"""A safety shield: any navigator's accelerations, filtered by the classical avoidance rule.

A learned navigation policy (:class:`policies.controllers.LearnedNavigator`) proposes an
acceleration per robot.  :class:`SafetyShield` turns it into the velocity it would reach
after one tick and asks :func:`agents.planning.avoidance.select_velocities` whether that
command keeps one tick plus a full brake out of the cells the world forbids (and, with
``paper_rule``, out of the paper's predicted collisions), and away from the other robots
the mind knows of.  An admissible proposal that no robot penalises passes unchanged, bit
for bit; otherwise the cheapest admissible alternative around it is used (the same
candidates and costs as :class:`agents.planning.navigation.PathNavigator`).

This is a change of design on top of the paper (whose policy acts alone): the policy still
decides where to go, the shield only vetoes what would collide.  Per robot (keyed by id)
and bit-identical alone or in a batch, so both runtimes give the same commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim import kinematics
from sim.config import WorldConfig

from ..types import MindView
from .avoidance import AvoidParams, known_others, select_velocities
from .local import BatchClearance, ClearanceCache

__all__ = ["ShieldParams", "SafetyShield"]


@dataclass(frozen=True)
class ShieldParams:
    """Tuning of :class:`SafetyShield`: the avoidance check (px, px/s, px/s^2, ticks) with the
    paper's predicted-collision rule on, and how it knows the other robots and the obstacles."""

    avoid: AvoidParams = field(default_factory=lambda: AvoidParams(paper_rule=True))
    peer_window: int = 10
    """Radio memory of other robots is used while it is at most this old (ticks)."""
    window_half: int = 20
    window_reuse: int = 10
    """Obstacle clearance windows (cells), as :class:`agents.planning.navigation.NavParams`."""

    @classmethod
    def from_world(cls, world: WorldConfig, **avoid: Any) -> "ShieldParams":
        """Physics from a :class:`sim.config.WorldConfig`; ``avoid`` overrides the check's tuning."""
        return cls(avoid=AvoidParams(max_velocity=float(world.max_velocity), max_acceleration=float(world.max_acceleration),
                                     dt=float(world.dt), collision_radius=float(world.collision_radius),
                                     **{"paper_rule": True, **avoid}))


class SafetyShield:
    """Filters accelerations (n, 2) px/s^2 so they keep the avoidance rule (module docstring)."""

    def __init__(self, params: ShieldParams | None = None) -> None:
        self.params = params or ShieldParams()
        p = self.params
        # The brake of the check runs up to vmax^2 / (2 amax) + vmax dt px; the window covers it.
        self._windows = ClearanceCache(p.window_half + int(math.ceil(p.avoid.collision_radius)) + 1, p.window_reuse)
        self.checked = 0
        """Robot-ticks filtered since the last reset."""
        self.changed = 0
        """Of those, the ones whose acceleration the shield replaced."""

    def reset(self) -> None:
        self._windows.clear()
        self.checked = 0
        self.changed = 0

    def filter(self, view: MindView, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(safe accelerations (n, 2) px/s^2, replaced (n,) bool) for the proposals ``accel``
        (n, 2) px/s^2 of ``view``'s rows.  Rows not replaced are returned unchanged."""
        p, a_p = self.params, self.params.avoid
        accel = np.asarray(accel, dtype=np.float64).reshape(-1, 2)
        n = view.n
        if accel.shape[0] != n:
            raise ValueError(f"accel has {accel.shape[0]} rows, the view {n}")
        windows = [self._windows.get(int(view.ids[i]), view.fused_obs[i], view.shape, view.pos[i]) for i in range(n)]
        a = kinematics.clip_norm(accel, a_p.max_acceleration)
        v_des = kinematics.clip_norm(view.vel + a * a_p.dt, a_p.max_velocity)
        v_cmd = select_velocities(view.pos, view.vel, v_des, BatchClearance(windows),
                                  known_others(view, p.peer_window, a_p.dt), a_p)
        replaced = np.any(v_cmd != v_des, axis=1)
        out = accel.copy()
        out[replaced] = (v_cmd[replaced] - view.vel[replaced]) / a_p.dt
        self.checked += n
        self.changed += int(replaced.sum())
        return out, replaced

