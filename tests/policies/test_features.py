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


# ------------------------------------------------------------------ crop decoder
def _tiny_ae():
    from policies.autoencoder import MapAutoencoder
    from sim.config import AutoencoderConfig

    torch.manual_seed(0)
    ae = MapAutoencoder(AutoencoderConfig(input_size=32, blocks=3, latent_dim=256))
    for m in ae.modules():  # non-trivial batch-norm statistics, so eval vs train mode would differ
        if isinstance(m, torch.nn.BatchNorm2d) and m.running_mean is not None:
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    return ae.eval()


def test_crop_decoder_is_the_autoencoders_decoder_pooled_to_the_crop_grid():
    from policies.autoencoder import config_to_dict
    from policies.features import CropDecoder

    ae = _tiny_ae()
    c = 7
    crop = CropDecoder(config_to_dict(ae.cfg), c)
    z = torch.rand(5, ae.latent_dim) * 2 - 1
    assert not torch.allclose(crop(z), CropDecoder(config_to_dict(ae.cfg), c)(z))  # random until loaded
    crop.load_from(ae)
    img = ae.decode(z.numpy())                          # (5, 32, 32) probabilities
    owner = (np.arange(32) * c) // 32                  # the observation builder's upsampling
    want = np.zeros((5, c, c))
    for r in range(c):
        for q in range(c):
            want[:, r, q] = img[:, owner == r][:, :, owner == q].mean(axis=(1, 2))
    np.testing.assert_allclose(crop(z).numpy(), want, atol=1e-5)
    crop.train(True)                                    # batch norms stay frozen, nothing learns
    np.testing.assert_allclose(crop(z).numpy(), want, atol=1e-5)
    assert not any(p.requires_grad for p in crop.parameters())


def test_decoder_features_read_the_decoded_crop_and_accept_precomputed_crops():
    from policies.autoencoder import config_to_dict

    ae = _tiny_ae()
    lo, hi = nav_bounds(ae.latent_dim, M)
    f = RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="navigation", latent_dim=ae.latent_dim,
                         max_neighbours=M, map_side=W, decoder_config=config_to_dict(ae.cfg), crop_side=9)
    f.crop.load_from(ae)
    obs = torch.as_tensor(np.random.default_rng(0).uniform(lo, hi, (4, lo.size)).astype(np.float32))
    out = f(obs)
    f.occupancy_override = f.crop(obs[:, :ae.latent_dim])
    np.testing.assert_array_equal(f(obs).detach().numpy(), out.detach().numpy())
    f.occupancy_override = torch.zeros(4, 9, 9)         # an empty crop: every ray runs its full length
    free = f(obs)[:, f.latent[0].out_features + 4 + 128: f.latent[0].out_features + 4 + 136]
    np.testing.assert_allclose(free.detach().numpy(), 1.0)
    with pytest.raises(ValueError, match="probe .* or the crop decoder"):
        RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="navigation", latent_dim=ae.latent_dim,
                         max_neighbours=M, map_side=W, decoder_config=config_to_dict(ae.cfg), probe_side=9)


def test_shipped_decoder_recovers_the_robots_crop():
    """Why the decoder: on real states of the small preset it gives the dilated crop back far
    better than a linear probe could (held-out ridge: IoU 0.94 whole crop, 0.89 centre)."""
    from policies.autoencoder import config_to_dict
    from policies.envs import NavEnvConfig, NavigationVecEnv
    from policies.features import CropDecoder
    from policies.latent_codec import load_autoencoder
    from sim.config import get_preset

    preset = get_preset("small")
    ae = load_autoencoder("small")
    env = NavigationVecEnv(preset, ae, NavEnvConfig(n_agents=4, world_ticks=200, teacher=True), seed=90001)
    obs = env.reset()
    crop = CropDecoder(config_to_dict(ae.cfg), 37)
    crop.load_from(ae)
    got, want = [], []
    for t in range(120):
        if t % 10 == 0:
            got.append(crop(torch.as_tensor(obs[:, :ae.latent_dim])).numpy() > 0.5)
            want.append(env.builder.crops(env.view))
        obs, *_ = env.step(env.teacher_action.copy())
    got, want = np.concatenate(got), np.concatenate(want)
    assert want.any()
    iou = (got & want).sum() / (got | want).sum()
    centre = slice(13, 24)
    iou_c = (got[:, centre, centre] & want[:, centre, centre]).sum() / max(1, (got[:, centre, centre] | want[:, centre, centre]).sum())
    assert iou >= 0.98 and iou_c >= 0.98, (iou, iou_c)


# ------------------------------------------------------------------ exploration map read-out
def test_centre_on_robot_puts_the_robots_cell_in_the_middle_and_fills_off_map_cells():
    from policies.features import centre_on_robot

    g = 4
    grid = torch.arange(2 * g * g, dtype=torch.float32).reshape(2, g, g) / 100.0
    pos = torch.tensor([[0.0, 0.0], [0.99, 0.30]])  # (x, y): cell (row 0, col 0); cell (row 1, col 3)
    out = centre_on_robot(grid, pos)
    assert out.shape == (2, 2, 2 * g - 1, 2 * g - 1)
    c = g - 1
    # robot 0 at the top-left corner: the map fills the bottom-right quarter of the canvas
    np.testing.assert_array_equal(out[0, 0, c:, c:].numpy(), grid[0].numpy())
    np.testing.assert_array_equal(out[0, 1, c:, c:].numpy(), np.ones((g, g)))
    assert float(out[0, 1, :c].sum()) == 0.0 and float(out[0, 1, :, :c].sum()) == 0.0
    np.testing.assert_array_equal(out[0, 0, :c].numpy(), 1.0)  # off the map reads as explored
    # robot 1 at (row 1, col 3): canvas cell (r, q) shows map cell (r - 2, q)... i.e. (1 + r - c, 3 + q - c)
    for r in range(2 * g - 1):
        for q in range(2 * g - 1):
            mr, mq = 1 + r - c, 3 + q - c
            inside = 0 <= mr < g and 0 <= mq < g
            assert float(out[1, 1, r, q]) == float(inside)
            assert float(out[1, 0, r, q]) == (float(grid[1, mr, mq]) if inside else 1.0)


def test_map_readout_reads_the_decoded_map_around_the_robot():
    """Exploration with the decoder: the same surroundings give the same canvas wherever the
    robot is; the CNN features change when the robot's surroundings do."""
    from policies.autoencoder import config_to_dict
    from policies.features import centre_on_robot

    ae = _tiny_ae()
    lo, hi = expl_bounds(ae.latent_dim, M)
    f = RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="exploration", latent_dim=ae.latent_dim,
                         max_neighbours=M, map_side=W, decoder_config=config_to_dict(ae.cfg), map_grid=8)
    f.crop.load_from(ae)
    k = 128 + 4                   # latent features, own position and velocity, then the CNN's 256
    assert f.features_dim == k + 256 + 2 + 5 * M
    g = 8
    a, b = torch.zeros(1, g, g), torch.zeros(1, g, g)
    a[0, 1:4, 1:3] = 1.0          # explored patch around the robot at cell (2, 1) ...
    b[0, 4:7, 3:5] = 1.0          # ... the same patch moved by (3, 2) cells, robot moved with it
    pa, pb = torch.tensor([[1.5 / g, 2.5 / g]]), torch.tensor([[3.5 / g, 5.5 / g]])
    ca, cb = centre_on_robot(a, pa)[0], centre_on_robot(b, pb)[0]
    both = (ca[1] > 0) & (cb[1] > 0)
    assert int(both.sum()) > 20
    np.testing.assert_array_equal(ca[0][both].numpy(), cb[0][both].numpy())
    obs = torch.zeros(2, lo.size)
    obs[:, ae.latent_dim:ae.latent_dim + 2] = pa
    c = a.clone()
    c[0, 2, 1] = 0.0              # the robot's own cell unexplored: a different scene
    f.occupancy_override = torch.cat([a, c])
    out = f(obs)[:, k:k + 256].detach()
    f.occupancy_override = None
    assert not torch.allclose(out[0], out[1])
    # From the latent equals from the precomputed decoded grid (what behaviour cloning feeds).
    z = torch.as_tensor(np.random.default_rng(1).uniform(lo, hi, (3, lo.size)).astype(np.float32))
    plain = f(z)
    f.occupancy_override = f.crop(z[:, :ae.latent_dim])
    np.testing.assert_array_equal(f(z).detach().numpy(), plain.detach().numpy())
    f.occupancy_override = None
    with pytest.raises(ValueError, match="map_grid must be at least 4"):
        RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="exploration", latent_dim=ae.latent_dim,
                         max_neighbours=M, map_side=W, decoder_config=config_to_dict(ae.cfg), map_grid=2)


def test_waypoint_proposal_is_the_arg_max_cell_and_its_loss_the_cross_entropy_of_the_teachers_cell():
    from policies.autoencoder import config_to_dict

    ae = _tiny_ae()
    lo, hi = expl_bounds(ae.latent_dim, M)
    g = 8
    f = RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="exploration", latent_dim=ae.latent_dim,
                         max_neighbours=M, map_side=W, decoder_config=config_to_dict(ae.cfg), map_grid=g)
    with torch.no_grad():
        for mod in f.frontier.modules():
            if isinstance(mod, torch.nn.Conv2d):
                mod.weight.zero_()
                mod.bias.zero_()
    obs = torch.zeros(1, lo.size)
    obs[0, ae.latent_dim:ae.latent_dim + 2] = torch.tensor([2.5 / g, 5.5 / g])  # robot at cell (row 5, col 2)
    f.occupancy_override = torch.zeros(1, g, g)
    k = 128 + 4 + 256             # the proposal follows the CNN's features
    # the prior prefers near cells: with no frontier score the robot's own cell wins
    np.testing.assert_allclose(f(obs)[0, k:k + 2].detach().numpy(), [2 * 2.5 / g - 1, 2 * 5.5 / g - 1], atol=1e-6)
    with torch.no_grad():
        f.offset_score.zero_()
        f.offset_score[g - 1 - 3, g - 1 + 4] = 5.0          # 3 rows up, 4 columns right: cell (2, 6)
        f.offset_score[g - 1 + 4, g - 1 + 4] = 9.0          # (9, 6) would be off the map: never chosen
    np.testing.assert_allclose(f(obs)[0, k:k + 2].detach().numpy(), [2 * 6.5 / g - 1, 2 * 2.5 / g - 1], atol=1e-6)
    teacher = torch.tensor([[2 * 6.5 / g - 1, 2 * 2.5 / g - 1]])
    logits = f.proposal_logits[0]
    want = -torch.log_softmax(logits, dim=0)[(g - 1 - 3) * (2 * g - 1) + (g - 1 + 4)]
    torch.testing.assert_close(f.proposal_loss(obs[:, ae.latent_dim:ae.latent_dim + 2], teacher), want)
    f.occupancy_override = None


def _proposer(g: int, knots: int) -> RelativeFeatures:
    from policies.autoencoder import config_to_dict

    ae = _tiny_ae()
    lo, hi = expl_bounds(ae.latent_dim, M)
    torch.manual_seed(3)
    f = RelativeFeatures(gym.spaces.Box(lo, hi, dtype=np.float32), task="exploration", latent_dim=ae.latent_dim,
                         max_neighbours=M, map_side=W, decoder_config=config_to_dict(ae.cfg), map_grid=g,
                         neighbour_knots=knots)
    f.crop.load_from(ae)
    return f


def test_neighbour_term_scores_distance_to_neighbours_and_their_lead_points_piecewise_linearly():
    from policies.features import NEIGHBOUR_LEAD

    g = 8                           # 32 px cells on the 256 px map
    f = _proposer(g, knots=3)
    with torch.no_grad():
        f.neighbour_score.copy_(torch.tensor([[-4.0, -2.0, -1.0], [0.0, 0.0, 0.0]]))
    pos = torch.tensor([[0.5 / g, 0.5 / g]])                 # robot in cell (0, 0): canvas centre (7, 7)
    # one real neighbour at rest on the centre of cell (row 0, col 2), two virtual ones on the far corner
    nb = torch.tensor([[[2.5 / g, 0.5 / g, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]]])
    t = f.neighbour_term(pos, nb)[0]
    assert t.shape == (2 * g - 1, 2 * g - 1)
    assert t[7, 9].item() == pytest.approx(-4.0)             # on the neighbour: the first knot
    assert t[7, 8].item() == pytest.approx(-2.0)             # one cell (32 px) away
    assert t[8, 9].item() == pytest.approx(-2.0)
    d = float(np.hypot(1.0, 1.0))                            # diagonal: 1.414 cells, between knots 1 and 2
    assert t[8, 8].item() == pytest.approx(-2.0 * (2 - d) - 1.0 * (d - 1), rel=1e-5)
    assert t[7, 12].item() == pytest.approx(0.0)             # 3 cells away: past the last knot
    assert t[14, 14].item() == 0.0                           # the virtual neighbours' corner adds nothing
    # the lead point: NEIGHBOUR_LEAD px ahead along velocity / vmax, scored by the second row
    with torch.no_grad():
        f.neighbour_score.copy_(torch.tensor([[0.0, 0.0, 0.0], [-3.0, 0.0, 0.0]]))
    moving = nb.clone()
    moving[0, 0, 2:] = torch.tensor([32.0 / NEIGHBOUR_LEAD, 0.0])   # heading one cell east
    t = f.neighbour_term(pos, moving)[0]
    assert t[7, 10].item() == pytest.approx(-3.0) and t[7, 9].item() == pytest.approx(0.0)


def test_neighbour_term_starts_at_zero_and_steers_the_proposal_away_from_a_neighbour():
    g = 8
    plain, with_nb = _proposer(g, knots=0), _proposer(g, knots=4)
    with_nb.load_state_dict({**plain.state_dict(), "neighbour_score": with_nb.neighbour_score}, strict=True)
    lo, hi = expl_bounds(plain.d, M)
    z = torch.as_tensor(np.random.default_rng(5).uniform(lo, hi, (6, lo.size)).astype(np.float32))
    np.testing.assert_array_equal(with_nb(z).detach().numpy(), plain(z).detach().numpy())
    # two equal frontiers, east and west of the robot; a neighbour next to the east one
    obs = torch.zeros(1, lo.size)
    d = plain.d
    obs[0, d:d + 2] = torch.tensor([3.5 / g, 3.5 / g])                      # robot in cell (3, 3)
    obs[0, d + 4:d + 8] = torch.tensor([5.5 / g, 3.5 / g, 0.0, 0.0])        # neighbour in cell (3, 5)
    obs[0, d + 8:] = torch.tensor([1.0, 1.0, 0.0, 0.0] * (M - 1))           # the rest virtual
    with torch.no_grad():
        for mod in with_nb.frontier.modules():
            if isinstance(mod, torch.nn.Conv2d):
                mod.weight.zero_()
                mod.bias.zero_()
        with_nb.offset_score.fill_(-100.0)
        with_nb.offset_score[g - 1, g - 1 + 2] = 1.0                        # cell (3, 5)
        with_nb.offset_score[g - 1, g - 1 - 2] = 1.0                        # cell (3, 1)
        with_nb.neighbour_score.copy_(torch.tensor([[-1.0, -0.5, 0.0, 0.0], [0.0] * 4]))
    with_nb.occupancy_override = torch.zeros(1, g, g)
    k = 128 + 4 + 256
    np.testing.assert_allclose(with_nb(obs)[0, k:k + 2].detach().numpy(), [2 * 1.5 / g - 1, 2 * 3.5 / g - 1], atol=1e-6)
    with pytest.raises(ValueError, match="neighbour_knots must be >= 0"):
        _proposer(g, knots=-1)
