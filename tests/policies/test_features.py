"""RelativeFeatures: the small preset's first layer is exact geometry on the paper's observation."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from policies.features import RelativeFeatures
from policies.observations import expl_bounds, nav_bounds

D, M, W = 16, 3, 256.0


def _nav(**kw) -> RelativeFeatures:
    lo, hi = nav_bounds(D, M)
    return RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="navigation", latent_dim=D,
                            max_neighbours=M, map_side=W, target_scale=50.0, neighbour_scale=30.0, **kw)


def _obs(pos, vel, target, nbrs) -> torch.Tensor:
    """pos/target px, vel / vmax, nbrs [(x px, y px, vx, vy)] * M."""
    flat = [v / W for v in pos] + list(vel) + [v / W for v in target]
    for x, y, vx, vy in nbrs:
        flat += [x / W, y / W, vx, vy]
    return torch.tensor([[0.0] * D + flat], dtype=torch.float32)


def test_target_and_neighbours_relative_to_the_robot():
    f = _nav()
    obs = _obs((100, 120), (0.5, -0.5), (150, 120), [(100, 150, 0.1, 0.2), (70, 120, 0, 0), (255, 255, 0, 0)])
    out = f(obs)[0, f.latent[0].out_features:].detach().numpy()
    pos, vel, tgt, nb = out[0:2], out[2:4], out[4:9], out[9:].reshape(M, 5)
    np.testing.assert_allclose(pos, [100 / W, 120 / W], rtol=1e-6)
    np.testing.assert_allclose(vel, [0.5, -0.5])
    np.testing.assert_allclose(tgt, [1.0, 0.0, 1.0, 1.0, 0.0], atol=1e-5)  # 50 px east: (1, 0), |.| = 1, unit (1, 0)
    np.testing.assert_allclose(nb[0], [0.0, 1.0, 1.0, 0.1, 0.2], atol=1e-5)  # 30 px south = one sensing radius
    np.testing.assert_allclose(nb[1], [-1.0, 0.0, 1.0, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(nb[2][:3], [3.0, 3.0, 3.0], atol=1e-5)  # a far (virtual) neighbour saturates the clip
    assert f.features_dim == out.size + f.latent[0].out_features


def test_features_do_not_depend_on_where_the_group_is():
    f = _nav()
    a = _obs((100, 120), (0.2, 0.1), (140, 90), [(110, 125, 0, 0)] * M)
    b = _obs((30, 40), (0.2, 0.1), (70, 10), [(40, 45, 0, 0)] * M)
    fa, fb = f(a)[0].detach().numpy(), f(b)[0].detach().numpy()
    k = f.latent[0].out_features
    np.testing.assert_allclose(fa[k + 2:], fb[k + 2:], atol=1e-5)  # all but the absolute position


def test_exploration_layout_and_bad_shape():
    lo, hi = expl_bounds(D, M)
    f = RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="exploration", latent_dim=D, max_neighbours=M,
                         map_side=W)
    obs = torch.zeros((4, D + 4 + 4 * M))
    assert f(obs).shape == (4, f.features_dim) == (4, 128 + 4 + 5 * M)
    lo, hi = nav_bounds(D, M)
    with pytest.raises(ValueError, match=r"expects observations of shape \(32,\), got \(34,\)"):
        RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="exploration", latent_dim=D, max_neighbours=M,
                         map_side=W)
    with pytest.raises(ValueError, match="task must be"):
        RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="fly", latent_dim=D, max_neighbours=M, map_side=W)
