"""A safety shield: any navigator's accelerations, filtered by the classical avoidance rule.

A learned navigation policy (:class:`policies.controllers.LearnedNavigator`) proposes an
acceleration per robot.  :class:`SafetyShield` turns it into the velocity it would reach
after one tick and asks :func:`agents.planning.avoidance.select_velocities` whether that
command keeps one tick plus a full brake out of the cells the world forbids (and, with
``paper_rule``, out of the paper's predicted collisions), and away from the other robots
the mind knows of.  An admissible proposal that no robot penalises passes unchanged, bit
for bit; otherwise the cheapest admissible alternative around it is used (the same
candidates and costs as :class:`agents.planning.navigation.PathNavigator`).  Given the
robots' goals and a ``goal_pull``, a replaced proposal is searched around the proposal plus
a pull toward the goal: a policy pushing into a wall at a slant is then slid along it
rather than held at rest in front of it (the nearest safe command to "into the wall" is
"stay", and a memoryless policy proposes the same again next tick).  With ``slide_ticks``,
a robot held at rest even so (the wall square across its way) slides along the wall for a
while, and turns back if it is held again at a corner; one that can slide neither way (it
came so close to an obstacle that it may only move away) takes the most goal-ward free
heading instead.  A pulled search never turns a command that moves into a standstill.  With
``stall_ticks``, a robot that has barely moved for that long while its goal is still away
(a policy dithering at rest beside a wall, which no veto would ever correct) is steered by the
pull alone, through the same check, for as many ticks.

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
from .avoidance import AvoidParams, Others, known_others, select_velocities
from .local import BatchClearance, ClearanceCache

__all__ = ["ShieldParams", "SafetyShield", "STEERING"]

STEERING = ("goal_pull", "slide_ticks", "stall_ticks")
"""The :class:`ShieldParams` fields that steer a replaced proposal (the rest is the check).
Training configurations and weights' metadata carry them as ``shield_<name>``
(:class:`policies.sac.args.SacArgs`, :class:`policies.envs.NavEnvConfig`), with these
fields' defaults."""

_AT_REST = 1e-6
"""Speeds (px/s) below this are rest: a robot held there by the check would stay for good."""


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
    goal_pull: float = 0.0
    """When a proposal is replaced and :meth:`SafetyShield.filter` is given the robots' goals,
    the alternative is chosen around the proposal plus ``goal_pull * vmax`` toward the goal
    instead of around the proposal alone (0: off).  Without it a policy that keeps pushing
    into a wall is held at rest there for good: the nearest safe command to "into the wall"
    is "stay"."""
    slide_ticks: int = 0
    """With ``goal_pull``: a robot the check would hold at rest even so (a wall square across
    its way to the goal) slides along the wall instead: for this many ticks, or until its goal
    changes, the pull of its replaced proposals points along the wall rather than at the goal
    (the other way round if it is held at rest again while sliding; if neither side is free,
    the first free heading of a fan around the goal's direction, the most goal-ward first).
    0: off."""
    slide_speed: float = 3.0
    """Speed (px/s) of the first command of a slide."""
    stall_ticks: int = 0
    """With ``goal_pull`` and goals: a robot that moved less than ``stall_px`` in this many
    ticks while its goal is more than two collision radii away is *rescued*: for the next
    ``stall_ticks`` ticks its proposal is replaced by ``goal_pull * vmax`` toward the goal,
    which passes the check (and the slides) like any replaced proposal.  The veto alone never
    corrects a policy that dithers at rest beside a wall: "hardly move" is always safe (seen on
    the results grid: robots of a held-out world at rest for 7000 ticks). 0: off."""
    stall_px: float = 2.0
    """Distance (px) a robot must move within ``stall_ticks`` not to count as stalled."""

    @classmethod
    def from_world(cls, world: WorldConfig, **overrides: Any) -> ShieldParams:
        """Physics from a :class:`sim.config.WorldConfig`; the :data:`STEERING` fields
        (``goal_pull``, ``slide_ticks``, ``stall_ticks``) given in ``overrides`` set those
        fields (the others keep their defaults above), the rest overrides the check's tuning
        (:class:`agents.planning.avoidance.AvoidParams`)."""
        steer = {k: type(getattr(cls, k))(overrides.pop(k)) for k in STEERING if k in overrides}
        check = AvoidParams(max_velocity=float(world.max_velocity), max_acceleration=float(world.max_acceleration),
                            dt=float(world.dt), collision_radius=float(world.collision_radius),
                            **{"paper_rule": True, **overrides})
        return cls(avoid=check, **steer)

    def steering(self) -> dict[str, float | int]:
        """The :data:`STEERING` fields by name: what a configuration stores as ``shield_<name>``."""
        return {k: getattr(self, k) for k in STEERING}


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
        self._slides: dict[int, tuple[np.ndarray, int, np.ndarray]] = {}
        """Robot id -> (unit direction (2,) of its slide along a wall, tick it began, the goal
        (2,) it slides for: a new goal ends the slide)."""
        self._anchors: dict[int, tuple[np.ndarray, int]] = {}
        """Robot id -> (position (2,) px, tick) it last moved ``stall_px`` away from."""
        self._rescues: dict[int, int] = {}
        """Robot id -> tick its rescue ends (``stall_ticks``)."""
        self.rescued = 0
        """Robot-ticks of :attr:`checked` spent rescued."""

    def reset(self) -> None:
        self._windows.clear()
        self._slides = {}
        self._anchors = {}
        self._rescues = {}
        self.checked = 0
        self.changed = 0
        self.rescued = 0

    def filter(self, view: MindView, accel: np.ndarray, goals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(safe accelerations (n, 2) px/s^2, replaced (n,) bool) for the proposals ``accel``
        (n, 2) px/s^2 of ``view``'s rows.  Rows not replaced are returned unchanged.
        ``goals`` (n, 2) px: where each robot is heading, used by ``goal_pull`` only."""
        p, a_p = self.params, self.params.avoid
        accel = np.asarray(accel, dtype=np.float64).reshape(-1, 2)
        n = view.n
        if accel.shape[0] != n:
            raise ValueError(f"accel has {accel.shape[0]} rows, the view {n}")
        if goals is not None:
            goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
            if goals.shape[0] != n:
                raise ValueError(f"goals has {goals.shape[0]} rows, the view {n}")
        clear = self._windows.batch(view.ids, view.fused_obs, view.shape, view.pos)
        a = kinematics.clip_norm(accel, a_p.max_acceleration)
        v_des = kinematics.clip_norm(view.vel + a * a_p.dt, a_p.max_velocity)
        rescue = self._stalled(view, goals)
        if rescue.any():
            assert goals is not None  # _stalled rescues nobody without goals
            pull = p.goal_pull * a_p.max_velocity * _toward(goals, view.pos)
            v_des[rescue] = pull[rescue]
        others = known_others(view, p.peer_window, a_p.dt)
        v_cmd = select_velocities(view.pos, view.vel, v_des, clear, others, a_p)
        replaced = np.any(v_cmd != v_des, axis=1) | rescue
        if goals is not None and p.goal_pull > 0.0 and replaced.any():
            v_cmd = self._pull(view, goals, v_des, v_cmd, replaced, clear, others)
        out = accel.copy()
        out[replaced] = (v_cmd[replaced] - view.vel[replaced]) / a_p.dt
        self.checked += n
        self.changed += int(replaced.sum())
        self.rescued += int(rescue.sum())
        return out, replaced

    def _stalled(self, view: MindView, goals: np.ndarray | None) -> np.ndarray:
        """(n,) bool: rows rescued this tick (``stall_ticks``); updates the anchors."""
        p = self.params
        out = np.zeros(view.n, dtype=bool)
        if goals is None or p.stall_ticks <= 0 or p.goal_pull <= 0.0:
            return out
        tick = int(view.tick)
        away = np.hypot(*(goals - view.pos).T) > 2.0 * p.avoid.collision_radius
        for i, rid in enumerate(view.ids.tolist()):
            until = self._rescues.get(rid)
            if until is not None and tick < until and away[i]:
                out[i] = True
                continue
            anchor = self._anchors.get(rid)
            if anchor is None or tick < anchor[1] or np.hypot(*(view.pos[i] - anchor[0])) > p.stall_px:
                self._anchors[rid] = (view.pos[i].copy(), tick)
            elif tick - anchor[1] >= p.stall_ticks and away[i]:
                self._rescues[rid] = tick + p.stall_ticks
                self._anchors[rid] = (view.pos[i].copy(), tick + p.stall_ticks)
                out[i] = True
        return out

    def _pull(self, view: MindView, goals: np.ndarray, v_des: np.ndarray, v_cmd: np.ndarray, replaced: np.ndarray,
              clear: BatchClearance, others) -> np.ndarray:
        """Commands (n, 2) px/s of the replaced rows searched around ``v_des`` plus the pull
        toward the goal, or along the wall while a slide lasts (``goal_pull``, ``slide_ticks``)."""
        p, a_p = self.params, self.params.avoid
        tick = int(view.tick)
        ids = view.ids.tolist()
        way = kinematics.clip_norm(goals - view.pos, 1.0)
        sliding = np.zeros(view.n, dtype=bool)
        for i in np.flatnonzero(replaced).tolist():
            active = self._slides.get(int(ids[i]))
            if active is not None and tick - active[1] < p.slide_ticks and np.array_equal(active[2], goals[i]):
                way[i], sliding[i] = active[0], True
        v_alt = kinematics.clip_norm(v_des + p.goal_pull * a_p.max_velocity * way, a_p.max_velocity)
        plain = v_cmd
        v_cmd = v_cmd.copy()
        rows = np.flatnonzero(replaced)
        v_cmd[rows] = _select_rows(rows, view, v_alt, clear, others, a_p)
        # The pull must not turn a command that moves into a standstill: a robot at rest whose
        # pulled command is "stay" sees the same state next tick, and a memoryless policy
        # proposes the same again, so it would wait there for good (seen in open space, with
        # the goal behind an obstacle and the proposal pointing elsewhere).
        frozen = (np.hypot(v_cmd[:, 0], v_cmd[:, 1]) < _AT_REST) & (np.hypot(plain[:, 0], plain[:, 1]) >= _AT_REST)
        v_cmd[frozen] = plain[frozen]
        if p.slide_ticks <= 0:
            return v_cmd
        held = replaced & (np.hypot(v_cmd[:, 0], v_cmd[:, 1]) < _AT_REST) & (np.hypot(view.vel[:, 0], view.vel[:, 1]) < _AT_REST)
        if not held.any():
            return v_cmd
        unit = _toward(goals, view.pos)
        left = np.stack([-unit[:, 1], unit[:, 0]], axis=1)  # the side the avoidance rule's bias turns to
        # A fresh hold slides left of the goal first; one held again mid-slide turns back.
        # Where neither side is free (a robot that came within the collision rule's reach of
        # an obstacle may only move away from it), the fan tries the other headings, the most
        # goal-ward first: any move changes what the robot sees, and so what its policy says.
        first = np.where(sliding[:, None], -way, left)
        todo = held & np.any(first != 0.0, axis=1)
        for cand in (first, -first, *(_turned(unit, a) for a in _FAN)):
            rows = np.flatnonzero(todo)
            if rows.size == 0:
                break
            slide = p.slide_speed * cand
            ok = np.all(_select_rows(rows, view, slide, clear, others, a_p) == slide[rows], axis=1)
            for i, take in zip(rows.tolist(), ok.tolist()):
                if take:
                    v_cmd[i] = slide[i]
                    self._slides[int(ids[i])] = (cand[i].copy(), tick, goals[i].copy())
                    todo[i] = False
        return v_cmd


_FAN = np.radians([22.5, -22.5, 45.0, -45.0, 67.5, -67.5, 112.5, -112.5, 135.0, -135.0, 157.5, -157.5, 180.0])
"""Headings (rad, from the goal's direction) a held robot tries after the two slides."""


def _toward(goals: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Unit vectors (n, 2) from ``pos`` to ``goals`` (n, 2) px; zero where they coincide."""
    return kinematics.clip_norm((goals - pos) * 1e9, 1.0)


def _turned(unit: np.ndarray, angle: float) -> np.ndarray:
    """Unit vectors (n, 2) turned by ``angle`` rad (toward +y, the way ``left`` turns)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([c * unit[:, 0] - s * unit[:, 1], s * unit[:, 0] + c * unit[:, 1]], axis=1)


def _select_rows(rows: np.ndarray, view: MindView, v_des: np.ndarray, clear: BatchClearance, others: Others,
                 params: AvoidParams) -> np.ndarray:
    """:func:`select_velocities` (k, 2) px/s for batch rows ``rows`` (k,) only, of ``v_des``
    (n, 2): rows are independent, so this equals those rows of the whole batch's answer."""
    sub = Others(others.pos[rows], others.vel[rows], others.valid[rows], others.gives_way[rows])
    return select_velocities(view.pos[rows], view.vel[rows], v_des[rows], clear.select(rows), sub, params)
