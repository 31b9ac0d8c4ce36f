"""A braking-safety term in the navigation clone's loss: what makes the network itself keep
clear of the paper's collision rule, without a shield at run time.

Why: the teacher drives right at the edge of the rule (its next-step prediction may not enter
a cell within the collision radius of an obstacle, nor come within two radii of another
robot). A clone that is off by a little collides: Gaussian noise of sigma 0.05 on the
teacher's own actions already ends 11 % of its target episodes in a collision. Imitation
alone cannot buy that precision, so the fit also pays for actions from which the robot could
no longer stop in time.

The term (a privileged training loss, in the spirit of asymmetric actor-critic training: it
reads the simulator's ground truth, which exists at training time only; the policy's inputs
do not change, and at run time the network alone acts):

1. apply the action for one tick (the world's semi-implicit Euler step,
   :func:`sim.kinematics.step`), then brake at full deceleration for ``horizon`` ticks;
2. at every tick of that path take the paper's prediction point ``p + v dt``;
3. penalise ``relu(1 + margin - D(q))^2``, where ``D`` is the distance (px) from ``q`` to
   the nearest forbidden cell centre, bilinear in ``q``; a point with ``D >= 1`` lies in no
   forbidden cell;
4. and, for each of the nearest other robots (braking from now on as well: they fly the same
   policy), ``relu(2 r + robot_margin - |q - q_j|)^2`` between the two prediction points while
   the robot moves.

Both are differentiable in the action, so the gradient says which way to steer or brake.
Arrays carry px and px/s; :func:`safety_context` returns one row per robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

__all__ = ["SafetyLossConfig", "safety_context", "braking_penalty", "distance_field"]


@dataclass(frozen=True)
class SafetyLossConfig:
    """Settings of the braking-safety term (px, ticks)."""

    weight: float = 0.0
    """Weight of the term beside the imitation MSE (0: off, the plain clone)."""
    horizon: int = 20
    """Braking ticks checked after the action (full stop from vmax takes vmax / amax / dt)."""
    margin_px: float = 1.0
    """Clearance kept beyond the forbidden cells, px."""
    robot_margin_px: float = 1.0
    """Clearance kept beyond two collision radii from another robot, px."""
    half: int = 16
    """Half side of the distance-field patch stored per state (cells): the braking path from
    vmax stays within about 11 px."""
    neighbours: int = 4
    """Other robots (nearest first, within ``2 * half`` px) whose paths are checked."""


def distance_field(forbidden: np.ndarray, cap: float) -> np.ndarray:
    """(H, W) float32: distance (px) from each cell centre to the nearest forbidden cell
    centre (cells off the map count as forbidden), capped at ``cap``."""
    padded = np.pad(~np.asarray(forbidden, dtype=bool), 1, constant_values=False)
    return np.minimum(ndimage.distance_transform_edt(padded)[1:-1, 1:-1], cap).astype(np.float32)


def safety_context(pos: np.ndarray, vel: np.ndarray, field: np.ndarray, cfg: SafetyLossConfig) -> dict[str, np.ndarray]:
    """What the term needs about the current state of N robots of one world.

    ``pos``/``vel``: (N, 2) px, px/s; ``field``: :func:`distance_field` of the world.
    Returns ``patch`` (N, P, P) float16 distance field around each robot's cell
    (P = 2 half + 1; cells off the map read 0), ``offset`` (N, 2) float32 the robot's position
    in patch px (x, y), ``vel`` (N, 2) float32, ``nbr_rel`` / ``nbr_vel`` (N, K, 2) float32
    the nearest other robots' relative positions and velocities, ``nbr_mask`` (N, K) bool."""
    pos = np.asarray(pos, dtype=np.float64)
    n = len(pos)
    h, w = field.shape
    k = int(cfg.half)
    p = 2 * k + 1
    padded = np.pad(field, k, constant_values=0.0)
    col = np.clip(np.floor(pos[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(pos[:, 1]).astype(np.int64), 0, h - 1)
    rr = row[:, None, None] + np.arange(p)[None, :, None]
    cc = col[:, None, None] + np.arange(p)[None, None, :]
    patch = padded[rr, cc].astype(np.float16)
    offset = (pos - np.stack([col - k, row - k], axis=1)).astype(np.float32)
    m = int(cfg.neighbours)
    rel = pos[None, :, :] - pos[:, None, :]                      # (n, n, 2): j relative to i
    dist = np.hypot(rel[..., 0], rel[..., 1])
    dist[np.arange(n), np.arange(n)] = np.inf
    order = np.argsort(dist, axis=1)[:, :m]
    take = np.take_along_axis(dist, order, axis=1)
    mask = np.isfinite(take) & (take <= 2.0 * k)
    nbr_rel = np.zeros((n, m, 2), np.float32)
    nbr_vel = np.zeros((n, m, 2), np.float32)
    if n > 1:
        cols = order.shape[1]
        nbr_rel[:, :cols] = np.take_along_axis(rel, order[..., None], axis=1)
        nbr_vel[:, :cols] = np.asarray(vel, dtype=np.float64)[order]
        full = np.zeros((n, m), bool)
        full[:, :cols] = mask
        mask = full
    else:
        mask = np.zeros((n, m), bool)
    return {"patch": patch, "offset": offset, "vel": np.asarray(vel, np.float32), "nbr_rel": nbr_rel,
            "nbr_vel": nbr_vel, "nbr_mask": mask}


def _clip_norm(v: Any, limit: float) -> Any:
    import torch

    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v * torch.clamp(limit / norm.clamp_min(1e-9), max=1.0)


def _brake(v: Any, dv: float) -> Any:
    """Velocities (..., 2) after one tick of full deceleration ``dv`` (px/s), never reversing."""
    import torch

    speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v * (torch.relu(speed - dv) / speed.clamp_min(1e-9))


def braking_penalty(action: Any, ctx: dict[str, Any], world: Any, cfg: SafetyLossConfig) -> Any:
    """(B,) penalty of actions ``action`` (B, 2) in [-1, 1] (acceleration / amax) from the
    states ``ctx`` (torch tensors of :func:`safety_context` rows); ``world``: the preset's
    :class:`sim.config.WorldConfig` (dt, amax, vmax, collision radius)."""
    import torch
    import torch.nn.functional as F

    dt, amax, vmax = float(world.dt), float(world.max_acceleration), float(world.max_velocity)
    field = ctx["patch"].float()[:, None]                      # (B, 1, P, P)
    side = field.shape[-1]
    start = ctx["offset"].float()
    v = _clip_norm(ctx["vel"].float() + _clip_norm(action, 1.0) * amax * dt, vmax)
    p = start + v * dt
    mask = ctx["nbr_mask"].float()
    nv = _brake(ctx["nbr_vel"].float(), amax * dt)              # the others brake from now on too
    nq = ctx["nbr_rel"].float() + start[:, None, :] + nv * dt
    need_obs = 1.0 + float(cfg.margin_px)
    need_rob = 2.0 * float(world.collision_radius) + float(cfg.robot_margin_px)
    total = torch.zeros(action.shape[0], dtype=torch.float32)
    for _ in range(int(cfg.horizon) + 1):
        moving = (torch.linalg.vector_norm(v, dim=-1) > 1e-6).float()
        q = p + v * dt
        # cell centre c sits at patch px c + 0.5; grid_sample's align_corners=True maps -1 / 1
        # to the first / last centre
        g = (q - 0.5) / (side - 1) * 2.0 - 1.0
        d = F.grid_sample(field, g[:, None, None, :], mode="bilinear", padding_mode="zeros", align_corners=True)[:, 0, 0, 0]
        total = total + moving * torch.relu(need_obs - d) ** 2
        gap = torch.linalg.vector_norm(q[:, None, :] - (nq + nv * dt), dim=-1)
        total = total + moving * (mask * torch.relu(need_rob - gap) ** 2).sum(dim=1)
        v = _brake(v, amax * dt)
        p = p + v * dt
        nv = _brake(nv, amax * dt)
        nq = nq + nv * dt
    return total


class ContextRecorder:
    """Collects :func:`safety_context` rows of a navigation VecEnv's robots, step by step
    (the distance field is computed once per world)."""

    def __init__(self, cfg: SafetyLossConfig) -> None:
        self.cfg = cfg
        self.rows: list[dict[str, np.ndarray]] = []
        self._world: tuple[int, int] | None = None
        self._field: np.ndarray | None = None

    def record(self, env: Any) -> None:
        """Append the current state of ``env``'s robots (before their action is applied)."""
        key = (id(env.team), int(env.episode))
        if key != self._world or self._field is None:
            self._field = distance_field(env.team.forbidden, cap=float(self.cfg.half))
            self._world = key
        st = env.team.state
        self.rows.append(safety_context(st.pos, st.vel, self._field, self.cfg))

    def arrays(self) -> dict[str, np.ndarray]:
        """Every recorded row, concatenated in recording order."""
        return {k: np.concatenate([r[k] for r in self.rows]) for k in self.rows[0]}
