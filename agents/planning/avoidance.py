"""Choosing a velocity command that is safe near obstacles and other robots (one robot).

The navigator proposes ``v_des`` (follow the path).  This module checks it, and if needed
alternatives around it, against:

- **obstacles (hard)**: the world forbids cells within the collision radius of an obstacle
  cell; a command is admissible only if one tick of it followed by a full brake
  (:func:`agents.planning.local.braking_positions`) stays out of such cells.  Since the
  robot senses 30 px around it and brakes within 10 px, an admissible command always exists
  once one did (braking);
- **robots (soft + hard)**: others are extrapolated at constant velocity; a command that
  leads, while held for ``horizon`` ticks, closer than ``comfort`` px to one of them is
  penalised (more for the robot that gives way: the higher id), and one whose next position
  comes within ``2 * collision_radius + margin`` while closing in is inadmissible.

Among admissible candidates the cheapest wins: deviation from ``v_des`` plus the robot
penalty, plus a slight preference for turning to the same side (both robots of a head-on
encounter turn to their own right, so they pass instead of mirroring each other).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .local import LocalClearance, braking_positions

__all__ = ["AvoidParams", "held_positions", "select_velocity"]


@dataclass(frozen=True)
class AvoidParams:
    """Physics and tuning (px, px/s, px/s^2, s, ticks)."""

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


def held_positions(pos: np.ndarray, vel: np.ndarray, v_cmd: np.ndarray, amax: float, dt: float, horizon: int) -> np.ndarray:
    """Positions (k, horizon, 2) while each command ``v_cmd`` (k, 2) is held.

    Under the world's rule (acceleration ``(v_cmd - v) / dt`` clipped to ``amax``) the
    velocity walks the straight segment from ``vel`` to ``v_cmd`` at ``amax * dt`` per tick;
    with ``|v_cmd| <= vmax`` the segment stays in the speed disk, so no clipping occurs.
    """
    diff = np.asarray(v_cmd, dtype=np.float64).reshape(-1, 2) - vel[None, :]
    gap = np.hypot(diff[:, 0], diff[:, 1])
    unit = diff / np.where(gap > 0, gap, 1.0)[:, None]
    k = np.arange(1, horizon + 1, dtype=np.float64)
    walked = np.minimum(amax * dt * k[None, :], gap[:, None])  # (k, H)
    v = vel[None, None, :] + unit[:, None, :] * walked[:, :, None]
    return pos[None, None, :] + np.cumsum(v, axis=1) * dt


def _candidates(v_des: np.ndarray, away: np.ndarray, vmax: float) -> np.ndarray:
    speed = float(np.hypot(*v_des))
    base = v_des / speed if speed > 1e-9 else (away if np.any(away) else np.array([1.0, 0.0]))
    s = max(speed, 3.0)
    out = [v_des, 0.5 * v_des]
    for ang in (30, -30, 60, -60, 90, -90, 135, -135, 180):
        a = math.radians(ang)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        d = rot @ base
        out.append(min(s, vmax) * d)
        out.append(0.5 * min(s, vmax) * d)
    out.append(min(3.0, vmax) * away)
    out.append(np.zeros(2))
    return np.array(out)


def select_velocity(
    pos: np.ndarray,
    vel: np.ndarray,
    v_des: np.ndarray,
    local: LocalClearance,
    others_pos: np.ndarray,
    others_vel: np.ndarray,
    gives_way: np.ndarray,
    params: AvoidParams,
) -> np.ndarray:
    """The velocity command (2,) to use instead of ``v_des`` (2,) px/s.

    ``others_pos``/``others_vel``: (m, 2) other robots' positions (now) and velocities;
    ``gives_way``: (m,) bool, True where this robot yields to that one.
    """
    p = params
    d_other = np.hypot(*(others_pos - pos[None, :]).T) if others_pos.size else np.zeros(0)
    near = d_other <= p.near_robots
    others_pos, others_vel, gives_way = others_pos[near], others_vel[near], gives_way[near]
    if local.empty and others_pos.shape[0] == 0:
        return v_des
    brake_h = int(math.ceil(p.max_velocity / (p.max_acceleration * p.dt))) + 2
    if others_pos.shape[0] == 0:
        traj = braking_positions(pos, vel, v_des[None, :], p.max_velocity, p.max_acceleration, p.dt, brake_h)
        if np.all(local.at(traj) > p.collision_radius):
            return v_des
    away = local.gradient_away(pos)
    cands = _candidates(v_des, away, p.max_velocity)
    traj = braking_positions(pos, vel, cands, p.max_velocity, p.max_acceleration, p.dt, brake_h)
    admissible = np.all(local.at(traj) > p.collision_radius, axis=1)
    cost = ((cands - v_des[None, :]) ** 2).sum(1) / p.max_velocity**2
    # Same-side preference: positive cross product = turned one way in every frame.
    cross = v_des[0] * cands[:, 1] - v_des[1] * cands[:, 0]
    cost += p.side_bias * (cross < 0)
    if others_pos.shape[0]:
        held = held_positions(pos, vel, cands, p.max_acceleration, p.dt, p.horizon)  # (k, H, 2)
        k = np.arange(1, p.horizon + 1, dtype=np.float64)[:, None, None]
        pred = others_pos[None, :, :] + others_vel[None, :, :] * (k * p.dt)  # (H, m, 2)
        gap = np.hypot(*(held[:, :, None, :] - pred[None, :, :, :]).transpose(3, 0, 1, 2))  # (k, H, m)
        closest = gap.min(axis=1)  # (k, m)
        lo = 2.0 * p.collision_radius
        pen = np.clip((p.comfort - closest) / (p.comfort - lo), 0.0, None) ** 2
        weight = np.where(gives_way, p.give_way_weight, p.keep_weight)
        cost += (pen * weight[None, :]).sum(1)
        now = np.hypot(*(pos[None, :] - others_pos).T)  # (m,)
        nxt = gap[:, 0, :]
        need = lo + p.robot_margin
        admissible_r = np.all((nxt >= need) | (nxt >= now[None, :]), axis=1)
        both = admissible & admissible_r
        if both.any():
            admissible = both
    if not admissible.any():
        return np.zeros(2)
    cost = np.where(admissible, cost, np.inf)
    return cands[int(np.argmin(cost))]
