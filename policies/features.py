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
- the latent through one learned ``Linear(D, latent_features)`` + LeakyReLU.

``W`` is the map side in px, so ``* W`` undoes the observation's normalisation.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from torch import nn

from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

__all__ = ["RelativeFeatures"]


class RelativeFeatures(BaseFeaturesExtractor):
    """Observation (B, D + 4 [+ 2] + 4M) -> features (B, latent_features + extra).

    ``task``: ``"navigation"`` (layout latent, pos, vel, target, neighbours) or
    ``"exploration"`` (latent, pos, vel, neighbours).  ``map_side`` px; scales in px.
    """

    def __init__(self, observation_space: gym.spaces.Box, *, task: str, latent_dim: int, max_neighbours: int,
                 map_side: float, target_scale: float = 50.0, neighbour_scale: float = 30.0,
                 clip: float = 3.0, latent_features: int = 128) -> None:
        if task not in ("navigation", "exploration"):
            raise ValueError(f"task must be 'navigation' or 'exploration', got {task!r}")
        d, m = int(latent_dim), int(max_neighbours)
        has_target = task == "navigation"
        want = d + 4 + (2 if has_target else 0) + 4 * m
        if observation_space.shape != (want,):
            raise ValueError(f"RelativeFeatures({task}) expects observations of shape ({want},), "
                             f"got {observation_space.shape}")
        extra = 4 + (5 if has_target else 0) + 5 * m
        super().__init__(observation_space, features_dim=int(latent_features) + extra)
        self.d, self.m, self.has_target = d, m, has_target
        self.side = float(map_side)
        self.t_gain = self.side / float(target_scale)
        self.n_gain = self.side / float(neighbour_scale)
        self.clip = float(clip)
        self.latent = nn.Sequential(nn.Linear(d, int(latent_features)), nn.LeakyReLU())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        d, m = self.d, self.m
        latent = obs[:, :d]
        pos, vel = obs[:, d:d + 2], obs[:, d + 2:d + 4]
        k = d + 4
        parts = [self.latent(latent), pos, vel]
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
