"""Reward terms of the paper's two policies (Sec. 6.2 and 6.3), as pure numpy functions.

Every function works on arrays batched over robots (leading axis ``n``) and returns float64
``(n,)`` rewards; none of them keeps state, so the environments (``policies.envs``) pass in
what happened this step.  Positions are ``(x, y)`` px, velocities px/s (``agents.types``).

Navigation (Sec. 6.2): ``R_i = R_term + R_prox + R_align + R_coll + R_predcoll``.
Exploration (Sec. 6.3): end bonus + self-exploration gain + waypoint-distance term.
"""

from __future__ import annotations

import numpy as np

from sim import kinematics

__all__ = [
    "ARRIVAL_REWARD",
    "ARRIVAL_RADIUS",
    "PROGRESS_SCALE",
    "ALIGN_SCALE",
    "COLLISION_PENALTY",
    "PRED_WINDOW",
    "PRED_SCALE",
    "NEAR_WAYPOINT_PX",
    "arrival_reward",
    "progress_reward",
    "alignment_reward",
    "predict_positions",
    "collision_now",
    "time_to_collision",
    "collision_reward",
    "predicted_collision_reward",
    "navigation_reward",
    "end_bonus",
    "self_exploration_reward",
    "waypoint_reward",
    "exploration_reward",
]

ARRIVAL_REWARD = 1500.0
ARRIVAL_RADIUS = 15.0
PROGRESS_SCALE = 4.0
ALIGN_SCALE = 2.0
COLLISION_PENALTY = -100.0
PRED_WINDOW = 15
PRED_SCALE = -10.0
NEAR_WAYPOINT_PX = 40.0


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return np.hypot(d[..., 0], d[..., 1])


# ---------------------------------------------------------------------------- navigation
def arrival_reward(pos: np.ndarray, target: np.ndarray, radius: float = ARRIVAL_RADIUS,
                   value: float = ARRIVAL_REWARD) -> tuple[np.ndarray, np.ndarray]:
    """Paper: "A large positive reward (+1500) is given if the agent reaches its current
    target (defined as being within a 15-unit radius)."

    ``pos``/``target``: (n, 2).  Returns ``(reward (n,), arrived (n,) bool)``; arrival is
    ``|pos - target| <= radius``.
    """
    arrived = _dist(pos, target) <= radius
    return np.where(arrived, value, 0.0), arrived


def progress_reward(prev_pos: np.ndarray, pos: np.ndarray, target: np.ndarray,
                    scale: float = PROGRESS_SCALE) -> np.ndarray:
    """Paper: "A reward proportional to the reduction in distance to the target compared to
    the previous step (4 x Delta d_target)."  ``scale * (|prev - t| - |pos - t|)``."""
    return scale * (_dist(prev_pos, target) - _dist(pos, target))


def alignment_reward(pos: np.ndarray, vel: np.ndarray, target: np.ndarray,
                     scale: float = ALIGN_SCALE) -> np.ndarray:
    """Paper: "A reward based on the cosine similarity between the agent's velocity vector and
    the vector towards the target (2 x (cos theta)^3)."

    Zero where the velocity or the vector to the target is zero (no heading is defined).
    """
    vel = np.asarray(vel, dtype=np.float64)
    to_t = np.asarray(target, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    nv = np.hypot(vel[..., 0], vel[..., 1])
    nt = np.hypot(to_t[..., 0], to_t[..., 1])
    ok = (nv > 1e-12) & (nt > 1e-12)
    cos = np.where(ok, (vel * to_t).sum(-1) / np.where(ok, nv * nt, 1.0), 0.0)
    return scale * np.clip(cos, -1.0, 1.0) ** 3


def predict_positions(pos: np.ndarray, vel: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """Constant-velocity extrapolation: (n, steps, 2), row t-1 = ``pos + vel * dt * t``."""
    t = np.arange(1, int(steps) + 1, dtype=np.float64)
    return np.asarray(pos, dtype=np.float64)[:, None, :] + np.asarray(vel, dtype=np.float64)[:, None, :] * (dt * t)[None, :, None]


def _collides(points: np.ndarray, forbidden: np.ndarray, robot_radius: float, moving: np.ndarray) -> np.ndarray:
    """points (n, T, 2) -> (n, T) bool: obstacle (forbidden cell / off-map) or two robots'
    points at the same t closer than ``2 * robot_radius`` (a robot never collides with itself).
    Only robots that move (``moving`` (n,) bool) can collide: "its current velocity leads to"
    the collision, so a robot at rest that another one approaches is not the one penalised."""
    n, steps, _ = points.shape
    obst = kinematics.in_forbidden(forbidden, points.reshape(-1, 2)).reshape(n, steps)
    if n < 2:
        return obst & moving[:, None]
    d = points[:, None, :, :] - points[None, :, :, :]          # (n, n, T, 2)
    close = (d[..., 0] ** 2 + d[..., 1] ** 2) < (2.0 * robot_radius) ** 2
    close[np.arange(n), np.arange(n), :] = False
    return (obst | close.any(axis=1)) & moving[:, None]


def _moving(vel: np.ndarray) -> np.ndarray:
    vel = np.asarray(vel, dtype=np.float64)
    return np.hypot(vel[..., 0], vel[..., 1]) > 0.0


def collision_now(pos: np.ndarray, vel: np.ndarray, forbidden: np.ndarray, dt: float,
                  robot_radius: float) -> np.ndarray:
    """Paper's collision test, (n,) bool: "if its current velocity leads to being within the
    collision radius to an obstacle in next step" (``pos + vel * dt`` in a cell of
    :func:`sim.kinematics.forbidden_grid` of the ground map, i.e. within ``collision_radius``
    of an obstacle, or off the map) "or another robot (if its current velocity leads to being
    within less than twice the collision radius distance of another robot)" (both robots
    extrapolated one step).  A robot at rest never collides by this test (its velocity leads
    nowhere); the world's own hits are added by the environment."""
    return _collides(predict_positions(pos, vel, dt, 1), forbidden, robot_radius, _moving(vel))[:, 0]


def time_to_collision(pos: np.ndarray, vel: np.ndarray, forbidden: np.ndarray, dt: float,
                      robot_radius: float, window: int = PRED_WINDOW) -> np.ndarray:
    """First step ``t`` in 1..window at which the constant-velocity prediction collides (as
    :func:`collision_now`, at every future step); 0 where no collision is predicted. (n,) int64."""
    hit = _collides(predict_positions(pos, vel, dt, window), forbidden, robot_radius, _moving(vel))
    first = np.argmax(hit, axis=1) + 1
    return np.where(hit.any(axis=1), first, 0).astype(np.int64)


def collision_reward(collided: np.ndarray, value: float = COLLISION_PENALTY) -> np.ndarray:
    """Paper: "A negative reward (-100) if the agent collides with a static obstacle ... or
    another robot".  ``collided``: (n,) bool (see :func:`collision_now`)."""
    return np.where(np.asarray(collided, dtype=bool), value, 0.0)


def predicted_collision_reward(t_coll: np.ndarray, window: int = PRED_WINDOW,
                               scale: float = PRED_SCALE) -> np.ndarray:
    """Paper: "R_predcoll = S_coll x (T_coll_window - t_coll + 1) / T_coll_window, where t_coll
    is the predicted time to collision ... (t_coll <= T_coll_window), and S_coll is a negative
    scaling factor (-10)", with T_coll_window = 15.  ``t_coll`` (n,) int in 1..window, 0 = none
    predicted (reward 0).  So a collision predicted next step costs S, one at the end of the
    window S / T."""
    t = np.asarray(t_coll, dtype=np.int64)
    hit = (t >= 1) & (t <= window)
    return np.where(hit, scale * (window - t + 1) / float(window), 0.0)


def navigation_reward(prev_pos: np.ndarray, pos: np.ndarray, vel: np.ndarray, target: np.ndarray,
                      collided: np.ndarray, t_coll: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """"The total reward for agent A_i is R_i = R_term + R_prox + R_align + R_coll + R_predcoll."

    ``prev_pos``/``pos``/``vel``: state before / after this tick; ``collided``, ``t_coll``: from
    :func:`collision_now` / :func:`time_to_collision` (or the world's actual hits).
    Returns ``(total (n,), terms)`` with ``terms`` holding each component and ``arrived``.
    """
    term, arrived = arrival_reward(pos, target)
    terms = {
        "term": term,
        "prox": progress_reward(prev_pos, pos, target),
        "align": alignment_reward(pos, vel, target),
        "coll": collision_reward(collided),
        "predcoll": predicted_collision_reward(t_coll),
    }
    total = terms["term"] + terms["prox"] + terms["align"] + terms["coll"] + terms["predcoll"]
    terms["arrived"] = arrived
    return total, terms


# ---------------------------------------------------------------------------- exploration
def end_bonus(f_exp: float | np.ndarray, done: np.ndarray | bool) -> np.ndarray:
    """Paper: "A large positive reward at the end of the episode, scaled by global fractional
    exploration progress (f_exp) as 100 x (2 x f_exp - 1)".  0 where ``done`` is False."""
    done = np.asarray(done, dtype=bool)
    return np.where(done, 100.0 * (2.0 * np.asarray(f_exp, dtype=np.float64) - 1.0), 0.0)


def self_exploration_reward(f_exp: float | np.ndarray, self_prev: np.ndarray, self_now: np.ndarray) -> np.ndarray:
    """Paper: "A reward proportional to the increase in fractional self-explored progress
    (f_self_exp) in this step as compared to the previous step, scaled as
    (200 + 300 x f_exp) x f_self_exp".  ``self_prev``/``self_now`` (n,): fraction of the map
    in each robot's self exploration map before / after the macro step; ``f_exp``: global
    fraction now.  Returns ``(200 + 300 f_exp) * (self_now - self_prev)``."""
    gain = np.asarray(self_now, dtype=np.float64) - np.asarray(self_prev, dtype=np.float64)
    return (200.0 + 300.0 * np.asarray(f_exp, dtype=np.float64)) * gain


def waypoint_reward(pos: np.ndarray, waypoint: np.ndarray, near_px: float = NEAR_WAYPOINT_PX) -> np.ndarray:
    """Paper: "A negative reward (-3) if the agent picks the next waypoint to be very near to
    (<= 40 pixels from) the current location, and a positive reward (+1.5) otherwise."
    ``pos``: where the robot was when it picked ``waypoint`` (n, 2)."""
    return np.where(_dist(pos, waypoint) <= near_px, -3.0, 1.5)


def exploration_reward(f_exp: float, self_prev: np.ndarray, self_now: np.ndarray, pos: np.ndarray,
                       waypoint: np.ndarray, done: bool) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """"The total reward for agent A_i is the sum of these individual components.\""""
    terms = {
        "end": end_bonus(f_exp, np.full(len(self_now), bool(done))),
        "self": self_exploration_reward(f_exp, self_prev, self_now),
        "waypoint": waypoint_reward(pos, waypoint),
    }
    return terms["end"] + terms["self"] + terms["waypoint"], terms
