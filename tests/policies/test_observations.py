"""Observation layout and normalisation (paper Sec. 6.2 / 6.3)."""

import numpy as np
import pytest
import torch

from agents import bitmaps
from agents.types import MindView, NeighbourSet, PeerMemory
from policies.autoencoder import MapAutoencoder
from policies.observations import (
    ObservationBuilder,
    expl_layout,
    nav_bounds,
    nav_layout,
)
from tests.policies.tiny import TINY

torch.set_num_threads(1)
PRESET = TINY


@pytest.fixture(scope="module")
def builder():
    torch.manual_seed(0)
    return ObservationBuilder(MapAutoencoder(PRESET.autoencoder).eval(), PRESET)


def _view(obs_map, pos, vel, nb_ids, nb_pos, nb_vel):
    n = len(pos)
    packed = bitmaps.pack(np.broadcast_to(obs_map, (n,) + obs_map.shape))
    nb = NeighbourSet(ids=np.array(nb_ids), position=np.array(nb_pos, float), velocity=np.array(nb_vel, float),
                      target=np.array(nb_pos, float))
    return MindView(tick=0, ids=np.arange(n), pos=np.array(pos, float), vel=np.array(vel, float), shape=obs_map.shape,
                    fused_obs=packed, fused_exp=packed, self_obs=packed, self_exp=packed, neighbours=nb,
                    peers=PeerMemory.empty(n, n))


def test_navigation_layout_and_ranges(builder):
    grid = np.zeros((64, 64), dtype=bool)
    # robot 0 has one real neighbour (robot 1) and two virtual ones (opposite corner (63, 63), zero velocity)
    view = _view(grid, [[10.0, 20.0], [12.0, 20.0]], [[10.0, 0.0], [-6.0, 8.0]],
                 [[1, -1, -1], [0, -1, -1]],
                 [[[12.0, 20.0], [63.0, 63.0], [63.0, 63.0]], [[10.0, 20.0], [63.0, 63.0], [63.0, 63.0]]],
                 [[[-6.0, 8.0], [0, 0], [0, 0]], [[10.0, 0.0], [0, 0], [0, 0]]])
    obs = builder.navigation(view, np.array([[32.0, 16.0], [0.0, 64.0]]))
    m = PRESET.mind.max_neighbours
    assert obs.shape == (2, 2048 + 4 + 2 + 4 * m) == (2, 2066)
    assert obs.dtype == np.float32
    lay = nav_layout(2048, m)
    np.testing.assert_allclose(obs[0, lay["pos"]], [10 / 64, 20 / 64])
    np.testing.assert_allclose(obs[0, lay["vel"]], [1.0, 0.0])
    np.testing.assert_allclose(obs[1, lay["vel"]], [-0.6, 0.8])
    np.testing.assert_allclose(obs[0, lay["target"]], [0.5, 0.25])
    np.testing.assert_allclose(obs[1, lay["target"]], [0.0, 1.0])
    nb0 = obs[0, lay["neighbours"]].reshape(m, 4)
    np.testing.assert_allclose(nb0[0], [12 / 64, 20 / 64, -0.6, 0.8])
    np.testing.assert_allclose(nb0[1], [63 / 64, 63 / 64, 0.0, 0.0])
    lo, hi = nav_bounds(2048, m)
    assert np.all(obs >= lo) and np.all(obs <= hi)
    assert np.all(np.abs(obs[:, lay["latent"]]) < 1.0)  # tanh latent


def test_exploration_layout(builder):
    grid = np.zeros((64, 64), dtype=bool)
    view = _view(grid, [[10.0, 20.0]], [[0.0, -10.0]], [[-1, -1, -1]], [[[63.0, 63.0]] * 3], [[[0.0, 0.0]] * 3])
    obs = builder.exploration(view)
    assert obs.shape == (1, 2048 + 4 + 4 * 3)
    lay = expl_layout(2048, 3)
    np.testing.assert_allclose(obs[0, lay["vel"]], [0.0, -1.0])


@pytest.mark.parametrize("shape", [(32, 128), (128, 48), (40, 40), (128, 128)])
def test_exploration_image_is_the_map_stretched_to_the_encoder_side(builder, shape):
    """Any map shape: image pixel (r, c) shows map point (c W / S, r H / S), i.e. the same
    normalisation as the observation's position; nothing is padded (a pad would read as
    unexplored land)."""
    h, w = shape
    s = PRESET.autoencoder.input_size
    explored = np.zeros(shape, dtype=bool)
    explored[: h // 2, : w // 4] = True          # the top half of the left quarter
    pos = [[w * 0.125, h * 0.25]]                # the middle of that block, as (x, y) px
    view = _view(explored, pos, [[0.0, 0.0]], [[-1, -1, -1]], [[[0.0, 0.0]] * 3], [[[0.0, 0.0]] * 3])
    img = builder.exploration_images(view)[0]
    assert img.shape == (s, s)
    want = np.zeros((s, s))
    want[: s // 2, : s // 4] = 1.0
    np.testing.assert_allclose(img, want, atol=1e-6)
    x, y = np.asarray(pos[0]) / np.array([w, h])          # what the observation holds
    assert img[int(y * s), int(x * s)] == 1.0
    assert img.mean() == pytest.approx(explored.mean())


def test_crop_is_centred_dilated_and_walls_outside(builder):
    grid = np.zeros((64, 64), dtype=bool)
    grid[20, 30] = True  # one obstacle 10 px right of the robot at (20.5, 20.5)
    view = _view(grid, [[20.5, 20.5]], [[0, 0]], [[-1, -1, -1]], [[[63.0, 63.0]] * 3], [[[0.0, 0.0]] * 3])
    crop = builder.crops(view)[0]
    half = builder.half
    assert half == 18 and crop.shape == (37, 37)
    # dilated by the collision radius (3 px): a disk of radius 3 around (row half, col half + 10)
    assert crop[half, half + 10] and crop[half, half + 7] and crop[half + 3, half + 10]
    assert not crop[half, half + 6] and not crop[half, half]
    # near the corner, outside the map counts as obstacle
    view2 = _view(np.zeros((64, 64), bool), [[5.5, 5.5]], [[0, 0]], [[-1, -1, -1]], [[[63.0, 63.0]] * 3], [[[0.0, 0.0]] * 3])
    c2 = builder.crops(view2)[0]
    assert c2[0, 0] and not c2[half, half]
    img = builder.crop_images(view)
    assert img.shape == (1, 64, 64) and set(np.unique(img)) <= {0.0, 1.0}
