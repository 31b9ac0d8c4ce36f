"""Features extractors of the small preset's SAC networks (SB3 ``BaseFeaturesExtractor``).

The paper's networks are plain MLPs on the concatenated observation (``policies.observations``),
and the ``paper`` preset keeps them.  On 2 CPU cores that MLP has to discover from a few
hundred thousand transitions that the target and the neighbours matter *relative to the
robot*, from absolute coordinates normalised by the map side (a neighbour 7 px away is 0.03
next to 2048 latent values).  :class:`RelativeFeatures` gives the first layer that geometry
as fixed arithmetic on the same observation, so the policy sees exactly what the paper's does
and only the network differs:

- target: ``(t - p) * W / target_scale`` (x, y), its norm and unit direction;
- each neighbour: ``(q_j - p) * W / neighbour_scale`` clipped to ``+-clip``, its norm (clipped),
  and its velocity (already / vmax); virtual neighbours sit far away and saturate the clip;
- own velocity (/ vmax) and position (/ map side) as given;
- the latent through one learned ``Linear(D, latent_features)`` + LeakyReLU;
- navigation, ``probe_side > 0``: a *crop probe*, a fixed linear map from the latent back to
  the robot's dilated obstacle crop at ``probe_side x probe_side`` (fitted by ridge regression
  on crops seen in training, :func:`fit_crop_probe`, and stored in the weights file as a
  buffer), its occupancy through a learned ``Linear(side^2, 64)``, and the free run from the
  robot's cell along 8 directions (cells, differentiable: the sum of the running product of
  ``1 - occupancy``).

``W`` is the map side in px, so ``* W`` undoes the observation's normalisation.

Why the probe: on held-out states a ridge fit of the latent predicts the 37 x 37 crop's centre
with IoU 0.93, so the latent carries where the walls are, yet a policy cloned from a few tens
of thousands of teacher labels did not learn to brake for them from the 2048 raw values.  The
probe is part of the network (it reads only the latent); it gives the first layer the
obstacle geometry the braking decision needs.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from torch import nn

from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

__all__ = ["RelativeFeatures", "fit_crop_probe", "pool_crops", "RAY_DIRECTIONS"]

RAY_DIRECTIONS = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))
"""(drow, dcol) of the 8 free-run rays (east first, clockwise in image coordinates)."""


def pool_crops(crops, side: int):
    """(n, c, c) bool crops -> (n, side, side) float64 block maxima (zero-padded to a multiple)."""
    import numpy as np

    crops = np.asarray(crops, dtype=bool)
    n, c, _ = crops.shape
    k = -(-c // int(side))
    pad = np.zeros((n, k * side, k * side), dtype=bool)
    off = (k * side - c) // 2
    pad[:, off:off + c, off:off + c] = crops
    return pad.reshape(n, side, k, side, k).max(axis=(2, 4)).astype(np.float64)


def fit_crop_probe(latents, crops, side: int, ridge: float = 10.0):
    """Ridge regression latent -> pooled crop: (D + 1, side^2) float32 (last row = bias).

    ``latents`` (n, D); ``crops`` (n, c, c) bool, the observation builder's dilated crops."""
    import numpy as np

    x = np.c_[np.asarray(latents, dtype=np.float64), np.ones(len(latents))]
    y = pool_crops(crops, side).reshape(len(latents), -1)
    a = x.T @ x + float(ridge) * np.eye(x.shape[1])
    return np.linalg.solve(a, x.T @ y).astype(np.float32)


class RelativeFeatures(BaseFeaturesExtractor):
    """Observation (B, D + 4 [+ 2] + 4M) -> features (B, latent_features + extra).

    ``task``: ``"navigation"`` (layout latent, pos, vel, target, neighbours) or
    ``"exploration"`` (latent, pos, vel, neighbours).  ``map_side`` px; scales in px.
    """

    def __init__(self, observation_space: gym.spaces.Box, *, task: str, latent_dim: int, max_neighbours: int,
                 map_side: float, target_scale: float = 50.0, neighbour_scale: float = 30.0,
                 clip: float = 3.0, latent_features: int = 128, probe_side: int = 0) -> None:
        if task not in ("navigation", "exploration"):
            raise ValueError(f"task must be 'navigation' or 'exploration', got {task!r}")
        d, m = int(latent_dim), int(max_neighbours)
        has_target = task == "navigation"
        want = d + 4 + (2 if has_target else 0) + 4 * m
        if observation_space.shape != (want,):
            raise ValueError(f"RelativeFeatures({task}) expects observations of shape ({want},), "
                             f"got {observation_space.shape}")
        extra = 4 + (5 if has_target else 0) + 5 * m
        side = int(probe_side) if has_target else 0
        if side < 0 or (side and side % 2 == 0):
            raise ValueError(f"probe_side must be 0 (off) or odd, got {probe_side}")
        extra += (64 + len(RAY_DIRECTIONS)) if side else 0
        super().__init__(observation_space, features_dim=int(latent_features) + extra)
        self.side_cells = side
        if side:
            self.register_buffer("probe_w", torch.zeros(d + 1, side * side))
            self.register_buffer("probe_fitted", torch.zeros((), dtype=torch.bool))
            self.occ = nn.Sequential(nn.Linear(side * side, 64), nn.LeakyReLU())
            c = side // 2
            rays = [[(c + k * dr) * side + (c + k * dc) for k in range(1, c + 1)] for dr, dc in RAY_DIRECTIONS]
            self.register_buffer("ray_index", torch.tensor(rays, dtype=torch.long))
        self.d, self.m, self.has_target = d, m, has_target
        self.side = float(map_side)
        self.t_gain = self.side / float(target_scale)
        self.n_gain = self.side / float(neighbour_scale)
        self.clip = float(clip)
        self.latent = nn.Sequential(nn.Linear(d, int(latent_features)), nn.LeakyReLU())

    def set_probe(self, weights) -> None:
        """Install a fitted probe, (D + 1, side^2) from :func:`fit_crop_probe`."""
        w = torch.as_tensor(weights, dtype=torch.float32)
        if not self.side_cells or tuple(w.shape) != tuple(self.probe_w.shape):
            raise ValueError(f"probe of shape {tuple(w.shape)} does not fit "
                             f"{tuple(self.probe_w.shape) if self.side_cells else 'an extractor without a probe'}")
        self.probe_w.copy_(w)
        self.probe_fitted.fill_(True)

    def occupancy(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, D) latents -> (B, side^2) probe occupancy in [0, 1]."""
        return (latent @ self.probe_w[:-1] + self.probe_w[-1]).clamp(0.0, 1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        d, m = self.d, self.m
        latent = obs[:, :d]
        pos, vel = obs[:, d:d + 2], obs[:, d + 2:d + 4]
        k = d + 4
        parts = [self.latent(latent), pos, vel]
        if self.side_cells:
            occ = self.occupancy(latent)
            free = torch.cumprod(1.0 - occ[:, self.ray_index], dim=2).sum(dim=2)  # (B, 8) cells
            parts += [self.occ(occ), free / float(self.side_cells // 2)]
        if self.has_target:
            rel = (obs[:, k:k + 2] - pos) * self.t_gain
            dist = torch.linalg.vector_norm(rel, dim=1, keepdim=True)
            parts += [rel.clamp(-self.clip, self.clip), dist.clamp(max=self.clip), rel / (dist + 1e-6)]
            k += 2
        nb = obs[:, k:k + 4 * m].reshape(-1, m, 4)
        rel_n = ((nb[:, :, :2] - pos[:, None, :]) * self.n_gain).clamp(-self.clip, self.clip)
        dist_n = torch.linalg.vector_norm(rel_n, dim=2, keepdim=True).clamp(max=self.clip)
        parts.append(torch.cat([rel_n, dist_n, nb[:, :, 2:]], dim=2).reshape(-1, 5 * m))
        return torch.cat(parts, dim=1)
