"""Choosing velocity commands that are safe near obstacles and other robots (batched).

The navigator proposes ``v_des`` per robot (follow the path).  This module checks it, and
if needed alternatives around it, against:

- **obstacles (hard)**: the world forbids cells within the collision radius of an obstacle
  cell; a command is admissible only if one tick of it followed by a full brake
  (:func:`agents.planning.local.braking_positions`) stays out of such cells (with
  ``paper_rule``, so do those positions extrapolated one more tick at their velocity).  The robot
  senses 30 px around it and brakes within 10 px, so once a command was admissible one
  stays admissible (braking);
- **robots (soft + hard)**: the others a robot knows of (:func:`known_others`: sensed now by
  its range sensor, else heard on the radio and extrapolated); a command that, held for ``horizon`` ticks against the others
  going on at constant velocity, brings the robot closer than ``comfort`` px to one of them
  is penalised (more for the robot that gives way: the higher id); one whose tick + brake
  comes within ``2 * collision_radius + robot_margin`` of another robot's brake trajectory
  (every robot running this controller brakes when it must) is inadmissible.

Among admissible candidates the cheapest wins: deviation from ``v_des`` plus the robot
penalty, plus a slight preference for turning to the same side (both robots of a head-on
encounter turn to their own right, so they pass instead of mirroring each other).

Rows are independent: every reduction runs over a candidate's own samples or, for the
robot penalty, is a sum in fixed column order, so a robot alone and the same robot in a
batch get bit-identical commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .local import BatchClearance, braking_positions

if TYPE_CHECKING:
    from ..types import MindView

__all__ = ["AvoidParams", "Others", "known_others", "held_positions", "candidates", "nearest_others", "select_velocities"]

_ANGLES = (30, -30, 60, -60, 90, -90, 135, -135, 180)
_FAR = 1e9


@dataclass(frozen=True)
class AvoidParams:
    """Physics and tuning (px, px/s, px/s^2, ticks)."""

    max_velocity: float = 10.0
    max_acceleration: float = 5.0
    dt: float = 0.1
    collision_radius: float = 3.0
    horizon: int = 15
    comfort: float = 12.0
    robot_margin: float = 1.0
    give_way_weight: float = 4.0
    keep_weight: float = 1.0
    side_bias: float = 0.02
    near_robots: float = 30.0
    max_others: int = 6
    """Only the nearest this many robots within ``near_robots`` are considered."""
    obstacle_margin: float = 0.0
    """Extra clearance (px) the tick + brake trajectory keeps beyond the collision radius:
    slack for a controller that only approximates this one (a policy cloned from it)."""
    paper_rule: bool = False
    """Also keep the paper's predicted-collision test (Sec. 6.2: position + velocity * dt
    within the collision radius) false at every tick of the tick + brake trajectory, not
    only the world's (position within it).  One tick of travel stricter near walls."""


@dataclass
class Others:
    """Other robots as each batch row knows them: ``pos``/``vel`` (n, m, 2) now-estimates,
    ``valid`` (n, m) bool, ``gives_way`` (n, m) bool (this row yields to that robot)."""

    pos: np.ndarray
    vel: np.ndarray
    valid: np.ndarray
    gives_way: np.ndarray


def known_others(view: MindView, peer_window: int, dt: float) -> Others:
    """Other robots each row knows of: radio memory heard within ``peer_window`` ticks
    (column r = robot r) then this tick's real neighbours not in that memory,
    extrapolated to now at their reported velocity (``dt`` s per tick), then the robots
    the range sensor sees now (``view.sensed``), whose true current state replaces any
    radio report of the same robot."""
    others = _radio_others(view, peer_window, dt)
    sensed = view.sensed
    if sensed is None:
        return others
    n, team = view.n, view.peers.last_tick.shape[1]
    s_ids = sensed.ids
    s_valid = (s_ids >= 0) & (s_ids != view.ids[:, None])
    rows, cols = np.nonzero(s_valid & (s_ids < team))
    seen = np.zeros((n, team), dtype=bool)
    seen[rows, s_ids[rows, cols]] = True
    nb_ids = view.neighbours.ids
    nb_seen = np.zeros(nb_ids.shape, dtype=bool)
    r2, c2 = np.nonzero((nb_ids >= 0) & (nb_ids < team))
    nb_seen[r2, c2] = seen[r2, nb_ids[r2, c2]]
    drop = np.concatenate([seen, nb_seen], axis=1)
    valid = np.concatenate([others.valid & ~drop, s_valid], axis=1)
    pos = np.concatenate([np.where(drop[..., None], _FAR, others.pos), np.where(s_valid[..., None], sensed.position, _FAR)], axis=1)
    vel = np.concatenate([np.where(drop[..., None], 0.0, others.vel), np.where(s_valid[..., None], sensed.velocity, 0.0)], axis=1)
    gives_way = np.concatenate([others.gives_way & ~drop, (s_ids < view.ids[:, None]) & s_valid], axis=1)
    return Others(pos, vel, valid, gives_way)


def _radio_others(view: MindView, peer_window: int, dt: float) -> Others:
    """The radio's part of :func:`known_others`: memory, then this tick's neighbours."""
    n = view.n
    peers, nb = view.peers, view.neighbours
    age = view.tick - peers.last_tick  # (n, R)
    fresh = (peers.last_tick >= 0) & (age <= peer_window)
    team = fresh.shape[1]
    own = (view.ids[:, None] == np.arange(team)[None, :])
    fresh &= ~own
    nb_ids = nb.ids
    in_memory = np.zeros(nb_ids.shape, dtype=bool)
    real = nb_ids >= 0
    rows, cols = np.nonzero(real)
    ok = nb_ids[rows, cols] < team
    in_memory[rows[ok], cols[ok]] = fresh[rows[ok], nb_ids[rows[ok], cols[ok]]]
    nb_valid = real & ~in_memory & (nb_ids != view.ids[:, None])
    pos = np.concatenate([peers.position + peers.velocity * (age * dt)[..., None], nb.position + nb.velocity * dt], axis=1)
    vel = np.concatenate([peers.velocity, nb.velocity], axis=1)
    valid = np.concatenate([fresh, nb_valid], axis=1)
    ids = np.concatenate([np.broadcast_to(np.arange(team), (n, team)), nb_ids], axis=1)
    gives_way = ids < view.ids[:, None]
    pos = np.where(valid[..., None], pos, 1e9)
    return Others(pos, np.where(valid[..., None], vel, 0.0), valid, gives_way & valid)


def held_positions(pos: np.ndarray, vel: np.ndarray, v_cmd: np.ndarray, amax: float, dt: float, horizon: int) -> np.ndarray:
    """Positions (n, k, horizon, 2) while each command ``v_cmd`` (n, k, 2) is held.

    Under the world's rule (acceleration ``(v_cmd - v) / dt`` clipped to ``amax``) the
    velocity walks the straight segment from ``vel`` to ``v_cmd`` at ``amax * dt`` per tick;
    with ``|v_cmd| <= vmax`` the segment stays in the speed disk, so no clipping occurs.
    """
    diff = v_cmd - vel[:, None, :]
    gap = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])
    unit = diff / np.where(gap > 0, gap, 1.0)[..., None]
    k = np.arange(1, horizon + 1, dtype=np.float64)
    walked = np.minimum(amax * dt * k, gap[..., None])  # (n, k, H)
    v = vel[:, None, None, :] + unit[:, :, None, :] * walked[..., None]
    return pos[:, None, None, :] + np.cumsum(v, axis=2) * dt


def candidates(v_des: np.ndarray, away: np.ndarray, vmax: float) -> np.ndarray:
    """Candidate commands (n, k, 2): ``v_des``, half of it, turns of it by +-30..180
    degrees at full and half speed (at least 3 px/s), 3 px/s away from obstacles, zero."""
    speed = np.sqrt(v_des[:, 0] * v_des[:, 0] + v_des[:, 1] * v_des[:, 1])
    fallback = np.where(np.any(away != 0, axis=1)[:, None], away, np.array([1.0, 0.0]))
    base = np.where((speed > 1e-9)[:, None], v_des / np.where(speed > 1e-9, speed, 1.0)[:, None], fallback)
    s = np.minimum(np.maximum(speed, 3.0), vmax)[:, None]
    out = [v_des, 0.5 * v_des]
    for ang in _ANGLES:
        c, si = math.cos(math.radians(ang)), math.sin(math.radians(ang))
        d = np.stack([c * base[:, 0] - si * base[:, 1], si * base[:, 0] + c * base[:, 1]], axis=1)
        out.append(s * d)
        out.append(0.5 * s * d)
    out.append(min(3.0, vmax) * away)
    out.append(np.zeros_like(v_des))
    return np.stack(out, axis=1)


def nearest_others(pos: np.ndarray, others: Others, radius: float, keep: int) -> Others:
    """Per row, the ``keep`` nearest valid others within ``radius`` (n, keep), nearest first
    (ties in column order), padded with invalid entries."""
    n, m = others.valid.shape
    if m < keep:
        pad = keep - m
        others = Others(
            np.concatenate([others.pos, np.full((n, pad, 2), _FAR)], axis=1),
            np.concatenate([others.vel, np.zeros((n, pad, 2))], axis=1),
            np.concatenate([others.valid, np.zeros((n, pad), bool)], axis=1),
            np.concatenate([others.gives_way, np.zeros((n, pad), bool)], axis=1),
        )
    ex = others.pos[..., 0] - pos[:, None, 0]
    ey = others.pos[..., 1] - pos[:, None, 1]
    d = np.sqrt(ex * ex + ey * ey)
    valid = others.valid & (d <= radius)
    order = np.argsort(np.where(valid, d, np.inf), axis=1, kind="stable")[:, :keep]
    rows = np.arange(n)[:, None]
    sel = valid[rows, order]
    return Others(others.pos[rows, order], others.vel[rows, order], sel, others.gives_way[rows, order] & sel)


def _evaluate(
    cands: np.ndarray, pos: np.ndarray, vel: np.ndarray, v_des: np.ndarray, clear: BatchClearance,
    others: Others, p: AvoidParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row and candidate (n, k): admissible for obstacles, for robots, the cost, and
    the closest approach (px) of the brake trajectories to any other robot."""
    brake_h = int(math.ceil(p.max_velocity / (p.max_acceleration * p.dt))) + 2
    traj = braking_positions(pos, vel, cands, p.max_velocity, p.max_acceleration, p.dt, brake_h)
    ok_obst = np.all(clear.at(traj) > p.collision_radius + p.obstacle_margin, axis=2)
    if p.paper_rule:
        # Each tick's position plus that tick's velocity * dt; a robot at rest predicts nothing.
        prev = np.concatenate([np.broadcast_to(pos[:, None, None, :], traj[:, :, :1].shape), traj[:, :, :-1]], axis=2)
        ok_obst &= np.all(clear.at(2.0 * traj - prev) > p.collision_radius, axis=2)
    dv = cands - v_des[:, None, :]
    cost = (dv[..., 0] * dv[..., 0] + dv[..., 1] * dv[..., 1]) / p.max_velocity**2
    # Same-side preference: positive cross product = turned one way in every frame.
    cross = v_des[:, None, 0] * cands[..., 1] - v_des[:, None, 1] * cands[..., 0]
    cost = cost + p.side_bias * (cross < 0)
    ok_robot = np.ones(cost.shape, dtype=bool)
    closest = np.full(cost.shape, np.inf)
    cols = np.flatnonzero(others.valid.any(axis=0))
    if cols.size == 0:
        return ok_obst, ok_robot, cost, closest
    held = held_positions(pos, vel, cands, p.max_acceleration, p.dt, p.horizon)  # (n, k, H, 2)
    t = np.arange(1, p.horizon + 1, dtype=np.float64) * p.dt
    kb = np.arange(1, brake_h + 1, dtype=np.float64)
    lo = 2.0 * p.collision_radius
    need = lo + p.robot_margin
    n = pos.shape[0]
    for j in cols:  # fixed column order: the sum does not depend on the batch
        # Only the rows that know robot j: every other row adds 0 and keeps its flags.
        rows = np.flatnonzero(others.valid[:, j])
        every = rows.size == n
        h_j = held if every else held[rows]
        tr_j = traj if every else traj[rows]
        q = others.pos[rows, j, :]
        qv = others.vel[rows, j, :]
        # Soft: the command held against the other going on at constant velocity.
        pred = q[:, None, :] + qv[:, None, :] * t[None, :, None]  # (r, H, 2)
        dx = h_j[..., 0] - pred[:, None, :, 0]
        dy = h_j[..., 1] - pred[:, None, :, 1]
        # sqrt is monotone, so the sqrt of the least squared gap is the least gap, bit for bit.
        gap = np.sqrt((dx * dx + dy * dy).min(axis=2))  # (r, k)
        pen = np.clip((p.comfort - gap) / (p.comfort - lo), 0.0, None) ** 2
        weight = np.where(others.gives_way[rows, j], p.give_way_weight, p.keep_weight)
        add = np.zeros_like(cost)
        add[rows] = pen * weight[:, None]
        cost = cost + add
        # Hard: our brake trajectories against each other (the other brakes too, as this
        # controller would): never closer than `need`, or than now if already closer.
        qs = np.sqrt(qv[:, 0] * qv[:, 0] + qv[:, 1] * qv[:, 1])
        qu = qv / np.where(qs > 0, qs, 1.0)[:, None]
        q_trav = np.cumsum(np.maximum(qs[:, None] - p.max_acceleration * p.dt * kb[None, :], 0.0), axis=1) * p.dt
        q_brake = q[:, None, :] + qu[:, None, :] * q_trav[..., None]  # (r, Hb, 2)
        bx = tr_j[..., 0] - q_brake[:, None, :, 0]
        by = tr_j[..., 1] - q_brake[:, None, :, 1]
        bgap = np.sqrt((bx * bx + by * by).min(axis=2))  # (r, k)
        ex, ey = pos[rows, 0] - q[:, 0], pos[rows, 1] - q[:, 1]
        now = np.sqrt(ex * ex + ey * ey)
        ok_robot[rows] &= bgap >= np.minimum(need, now - 1e-6)[:, None]
        closest[rows] = np.minimum(closest[rows], bgap)
    return ok_obst, ok_robot, cost, closest


def select_velocities(
    pos: np.ndarray,
    vel: np.ndarray,
    v_des: np.ndarray,
    clear: BatchClearance,
    others: Others,
    params: AvoidParams,
) -> np.ndarray:
    """Velocity commands (n, 2) px/s to use instead of ``v_des`` (n, 2).

    ``pos``/``vel``: (n, 2); ``clear``: the batch's obstacle clearance; ``others``: the
    other robots each row knows of (now-estimates).
    """
    p = params
    others = nearest_others(pos, others, p.near_robots, p.max_others)
    valid = others.valid
    out = v_des.copy()
    busy = ~clear.empty | valid.any(axis=1)
    if not busy.any():
        return out
    ok_obst, ok_robot, cost, _ = _evaluate(v_des[:, None, :], pos, vel, v_des, clear, others, p)
    need = busy & ~(ok_obst[:, 0] & ok_robot[:, 0] & (cost[:, 0] <= 0.0))
    rows = np.flatnonzero(need)
    if rows.size == 0:
        return out
    sub = Others(others.pos[rows], others.vel[rows], valid[rows], others.gives_way[rows])
    sub_clear = clear.select(rows)
    cands = candidates(v_des[rows], sub_clear.away(pos[rows]), p.max_velocity)
    ok_obst, ok_robot, cost, closest = _evaluate(cands, pos[rows], vel[rows], v_des[rows], sub_clear, sub, p)
    both = ok_obst & ok_robot
    has_both = both.any(axis=1)
    admissible = np.where(has_both[:, None], both, ok_obst)
    # No command keeps both promises: keep off the obstacles and as far from robots as we can.
    score = np.where(has_both[:, None], cost, -closest)
    pick = np.argmin(np.where(admissible, score, np.inf), axis=1)
    chosen = cands[np.arange(rows.size), pick]
    out[rows] = np.where(np.any(admissible, axis=1)[:, None], chosen, 0.0)
    return out
