"""Batch-invariant inference: a robot alone gets what it gets in a batch of 20, bit for bit;
the crop cache returns exactly what the encoder would."""

import numpy as np
import pytest
import torch

from agents.codec import LosslessCodec
from agents.team import EmbeddedTeam
from policies.controllers import (
    LearnedNavigator,
    LearnedPlanner,
    load_learned_controller,
)
from policies.inference import FIXED_ROWS, LatentCache, batched_actions
from policies.latent_codec import load_autoencoder
from sim.config import get_preset
from swarm.scenario import Scenario, build_grid, make_controller

SMALL = get_preset("small")
N = 20


@pytest.fixture(scope="module")
def encoder():
    return load_autoencoder("small")


@pytest.fixture(scope="module")
def team_view():
    """A 20-robot view 120 ticks into a learned-shield run: spread out, maps part explored."""
    sc = Scenario(preset=SMALL, difficulty=0.3, seed=3, n_agents=N, planner="learned-shield")
    team = EmbeddedTeam(build_grid(sc), SMALL, N, make_controller(sc), LosslessCodec(), seed=3)
    for _ in range(120):
        team.step()
    return team.begin_tick()


@pytest.fixture(scope="module")
def controller(encoder):
    return load_learned_controller("small", encoder=encoder, shield=True)


def test_navigation_actions_alone_equal_the_batch_of_20(team_view, controller):
    nav: LearnedNavigator = controller.navigator
    targets = team_view.pos + np.linspace(-40, 40, 2 * N).reshape(N, 2)
    obs = nav.builder.navigation(team_view, targets)
    batch, _ = batched_actions(nav.model, obs)
    for i in range(N):
        alone_obs = nav.builder.navigation(team_view.subset([i]), targets[i:i + 1])
        np.testing.assert_array_equal(alone_obs[0], obs[i])
        alone, _ = batched_actions(nav.model, alone_obs)
        np.testing.assert_array_equal(alone[0], batch[i])
    # and the same robots in another order and another batch size (13 rows: a part chunk)
    order = np.random.default_rng(0).permutation(N)[:13]
    shuffled, _ = batched_actions(nav.model, obs[order])
    np.testing.assert_array_equal(shuffled, batch[order])
    # the chunks are not a different function: batched equals SB3's own predict to float noise
    np.testing.assert_allclose(batch, nav.model.predict(obs, deterministic=True)[0], atol=1e-5)


def test_exploration_waypoints_alone_equal_the_batch_of_20(team_view, controller, encoder):
    plan: LearnedPlanner = controller.planner
    plan.reset(team_view.ids)
    # a blacklist on some robots, so the per-row blocked cells travel with their rows
    plan.notify_stuck(team_view.ids[::3], team_view.pos[::3] + 20.0, tick=team_view.tick)
    every = np.ones(N, dtype=bool)
    batch = plan.choose(team_view, every)
    proposed = dict(plan._proposed)
    for i in range(N):
        alone = plan.choose(team_view.subset([i]), np.ones(1, dtype=bool))
        np.testing.assert_array_equal(alone[0], batch[i])
        np.testing.assert_array_equal(plan._proposed[int(team_view.ids[i])], proposed[int(team_view.ids[i])])
    assert np.isfinite(batch).all()


def test_exploration_computes_only_the_robots_that_choose(team_view, controller):
    plan: LearnedPlanner = controller.planner
    plan.reset(team_view.ids)
    which = np.zeros(N, dtype=bool)
    which[[2, 5, 11]] = True
    out = plan.choose(team_view, which)
    assert np.isfinite(out[which]).all() and np.isnan(out[~which]).all()
    np.testing.assert_array_equal(out[which], plan.choose(team_view, np.ones(N, dtype=bool))[which])


def test_actions_do_not_depend_on_torch_threads(team_view, controller):
    nav: LearnedNavigator = controller.navigator
    obs = nav.builder.navigation(team_view, team_view.pos + 30.0)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        two, _ = batched_actions(nav.model, obs)
        assert torch.get_num_threads() == 2  # restored after the one-thread chunks
        torch.set_num_threads(1)
        one, _ = batched_actions(nav.model, obs)
    finally:
        torch.set_num_threads(before)
    np.testing.assert_array_equal(one, two)


def test_batched_actions_of_no_rows_and_of_exact_chunks(controller):
    nav: LearnedNavigator = controller.navigator
    a, p = batched_actions(nav.model, np.zeros((0, 2066), np.float32))
    assert a.shape == (0, 2) and p is None
    obs = np.random.default_rng(1).uniform(-1, 1, (2 * FIXED_ROWS, 2066)).astype(np.float32)
    full, _ = batched_actions(nav.model, obs)
    np.testing.assert_array_equal(full[FIXED_ROWS:], batched_actions(nav.model, obs[FIXED_ROWS:])[0])


# ----------------------------------------------------------------------- the crop cache
def test_cached_crop_latents_equal_fresh_encodings(team_view, encoder):
    from policies.observations import ObservationBuilder

    cached = ObservationBuilder(encoder, SMALL)
    fresh = encoder.encode(cached.crop_images(team_view))
    first = cached.crop_latents(team_view)
    again = cached.crop_latents(team_view)
    np.testing.assert_array_equal(first, fresh)
    np.testing.assert_array_equal(again, fresh)
    assert cached.cache.hits >= N and cached.cache.misses <= N


def test_latent_cache_encodes_each_distinct_image_once_and_evicts_the_oldest():
    calls = []

    def enc(images):
        calls.append(len(images))
        return images.reshape(len(images), -1).sum(axis=1, keepdims=True).astype(np.float32) * np.ones((1, 3), np.float32)

    cache = LatentCache(capacity=2)
    a, b, c = np.eye(3, dtype=bool), np.zeros((3, 3), dtype=bool), np.ones((3, 3), dtype=bool)
    b[0, 1] = True
    out = cache.encode(np.stack([a, b, a]), enc)
    assert calls == [2] and (cache.hits, cache.misses) == (0, 3)
    np.testing.assert_array_equal(out[:, 0], [3, 1, 3])
    cache.encode(np.stack([a]), enc)           # a hit: a becomes the newest
    cache.encode(np.stack([c]), enc)           # evicts b, the oldest
    assert len(cache) == 2 and calls == [2, 1]
    cache.encode(np.stack([b]), enc)
    assert calls == [2, 1, 1] and cache.hits == 1


def test_latent_cache_of_capacity_zero_keeps_nothing():
    cache = LatentCache(capacity=0)
    img = np.zeros((1, 4, 4), dtype=bool)
    enc = lambda x: np.zeros((len(x), 2), np.float32)  # noqa: E731
    cache.encode(img, enc)
    cache.encode(img, enc)
    assert len(cache) == 0 and cache.misses == 2
    with pytest.raises(ValueError, match="capacity"):
        LatentCache(-1)


def test_assigning_another_encoder_empties_the_cache(team_view, encoder):
    from policies.observations import ObservationBuilder

    b = ObservationBuilder(encoder, SMALL)
    b.crop_latents(team_view)
    assert len(b.cache) > 0
    b.encoder = encoder
    assert len(b.cache) == 0


def test_the_fused_encoder_follows_weight_changes(encoder):
    """The folded conv + batch-norm weights are kept between calls but never go stale."""
    from policies.autoencoder import MapAutoencoder

    model = MapAutoencoder(encoder.cfg)
    model.load_state_dict(encoder.state_dict())
    maps = (np.random.default_rng(4).random((2, 256, 256)) > 0.8).astype(np.float32)
    before = model.encode(maps)
    np.testing.assert_array_equal(before, encoder.encode(maps))
    with torch.no_grad():
        model.encoder[1][0].weight.mul_(1.5)
        model.encoder[1][1].running_var.mul_(2.0)
    after = model.encode(maps)
    assert not np.array_equal(after, before)
    reference = MapAutoencoder(encoder.cfg)
    reference.load_state_dict(model.state_dict())
    np.testing.assert_array_equal(after, reference.encode(maps))
