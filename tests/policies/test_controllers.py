"""Learned controllers: batch-invariant actions, the shipped small-preset files load and fit."""

import json

import numpy as np
import pytest
import torch

from policies.controllers import (
    WEIGHTS_DIR,
    deterministic_actions,
    load_learned_controller,
    load_policy,
    policy_encoder,
    policy_paths,
)
from policies.sac.args import SacArgs
from policies.sac.factories import encoder_of, make_env, make_model
from sim.config import get_preset

torch.set_num_threads(1)
SMALL = get_preset("small")


@pytest.fixture(scope="module")
def nav_model():
    model, meta = load_policy(policy_paths("small", "navigation")[0], "navigation", SMALL)
    return model, meta


def test_actions_do_not_depend_on_the_batch(nav_model):
    """A robot's action is the same alone (distributed: one robot per process) or in a batch
    (embedded: all robots at once); SB3's batched predict is not (last-bit BLAS differences)."""
    model, _ = nav_model
    obs = np.random.default_rng(0).uniform(-1, 1, (7, 2066)).astype(np.float32)
    batch = deterministic_actions(model, obs)
    alone = np.concatenate([deterministic_actions(model, obs[i:i + 1]) for i in range(7)])
    np.testing.assert_array_equal(batch, alone)
    np.testing.assert_allclose(batch, model.predict(obs, deterministic=True)[0], atol=1e-5)
    assert batch.dtype == np.float32 and (np.abs(batch) <= 1).all()


def test_encoder_is_batch_invariant():
    from policies.latent_codec import load_autoencoder

    enc = load_autoencoder("small")
    maps = (np.random.default_rng(1).random((4, 256, 256)) > 0.8).astype(np.float32)
    np.testing.assert_array_equal(enc.encode(maps), np.concatenate([enc.encode(maps[i:i + 1]) for i in range(4)]))


def test_shipped_small_policies_fit_the_preset(nav_model):
    _, meta = nav_model
    assert meta["obs_dim"] == 2066 and meta["preset"] == "small" and meta["latent_dim"] == 2048
    expl = json.loads(policy_paths("small", "exploration")[1].read_text())
    assert expl["obs_dim"] == 2064 and expl["task"] == "exploration"
    assert meta["autoencoder"] == "policies/weights/ae_small.pt"  # the preset's encoder
    for m in (meta, expl):  # each was trained on a shipped encoder, not a random one, and finds it
        assert m["autoencoder"].startswith("policies/weights/ae_small") and policy_encoder(m, SMALL) is not None
    ctrl = load_learned_controller("small")
    assert ctrl.macro_step == SMALL.episode.macro_step
    assert policy_paths("small", "navigation")[0].parent == WEIGHTS_DIR


def test_actions_and_latents_do_not_depend_on_torch_threads(nav_model):
    """The embedded runtime runs torch on the cores, a robot process on one thread."""
    from policies.latent_codec import load_autoencoder

    model, _ = nav_model
    enc = load_autoencoder("small")
    obs = np.random.default_rng(2).uniform(-1, 1, (5, 2066)).astype(np.float32)
    maps = (np.random.default_rng(3).random((5, 256, 256)) > 0.8).astype(np.float32)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a1, z1 = deterministic_actions(model, obs), enc.encode(maps)
        torch.set_num_threads(2)
        a2, z2 = deterministic_actions(model, obs), enc.encode(maps)
        assert torch.get_num_threads() == 2  # restored after the one-thread rows
    finally:
        torch.set_num_threads(before)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(z1, z2)


def _still_navigator(**kw):
    """A LearnedNavigator for two robots over an actor that always says "no acceleration"."""
    from types import SimpleNamespace

    from policies.controllers import LearnedNavigator

    class Actor:
        def __call__(self, obs, deterministic=True):
            return torch.zeros(len(obs), 2)

    builder = SimpleNamespace(navigation=lambda view, targets: np.zeros((view.n, 4), np.float32))
    nav = LearnedNavigator(SimpleNamespace(actor=Actor()), builder, amax=5.0, stuck_ticks=100, **kw)
    nav.reset(np.arange(2))
    return nav


def test_learned_navigator_gives_up_on_a_target_it_makes_no_progress_to():
    """A robot pinned against a wall (no progress for ``stuck_ticks``) reports ``stuck``, so
    the planner picks another waypoint; a robot closing in never does."""
    from types import SimpleNamespace

    nav = _still_navigator(progress_eps=2.0)
    targets = np.array([[200.0, 100.0], [200.0, 100.0]])
    flags = []
    for t in range(160):
        pos = np.array([[50.0, 100.0], [50.0 + 0.5 * t, 100.0]])  # robot 0 pinned, robot 1 at 5 px/s
        view = SimpleNamespace(n=2, ids=np.arange(2), tick=t, pos=pos)
        _, stuck = nav.accelerate(view, targets, np.array([t == 0, t == 0]))
        flags.append(stuck.copy())
    flags = np.array(flags)
    assert not flags[:100, 0].any() and flags[100:, 0].all()
    assert not flags[:, 1].any()


def test_a_waypoint_re_chosen_nearly_in_place_does_not_restart_the_stuck_count():
    """The learned planner re-picks nearly the same point every macro step when its robot is
    stuck; within ``retarget_px`` that is the same target, farther it is a new one."""
    from types import SimpleNamespace

    nav = _still_navigator(retarget_px=8.0)
    flags = []
    for t in range(160):
        jitter = 3.0 if (t // 50) % 2 else 0.0       # robot 0: a new choice every 50 ticks, 3 px apart
        hop = 20.0 if (t // 50) % 2 else 0.0         # robot 1: every 50 ticks 20 px elsewhere
        targets = np.array([[200.0 + jitter, 100.0], [200.0 + hop, 100.0]])
        view = SimpleNamespace(n=2, ids=np.arange(2), tick=t, pos=np.array([[50.0, 100.0], [50.0, 100.0]]))
        _, stuck = nav.accelerate(view, targets, np.full(2, t % 50 == 0))
        flags.append(stuck.copy())
    flags = np.array(flags)
    assert not flags[:100, 0].any() and flags[100:, 0].all()
    assert not flags[:, 1].any()


def test_learned_planner_blacklists_given_up_waypoints_for_its_proposal(tmp_path):
    """notify_stuck -> the proposal skips cells near that waypoint for that robot, for
    ``blacklist_ticks``; other robots and later ticks are not affected."""
    from policies.controllers import LearnedPlanner

    preset = SMALL.with_overrides(world={"size": 64, "clearing_radius": 12}, autoencoder={"input_size": 64, "blocks": 4})
    args = SacArgs(task="exploration", preset=preset, out=str(tmp_path / "e.zip"), steps=0, n_agents=2,
                     autoencoder="random", net_arch=[16], map_decoder=True, map_grid=16, expl_max_ticks=100,
                     progress=False, seed=1)
    enc, _ = encoder_of(args, preset)
    env = make_env(args, preset, enc, seed=4)
    env.reset()
    model, _, _ = make_model(args, env, preset, enc)
    planner = LearnedPlanner(model, env.builder, blacklist_ticks=300, blacklist_radius=12.0)
    view = env.view
    everyone = np.ones(view.n, dtype=bool)
    first = planner.choose(view, everyone)
    tick = int(view.tick)
    planner.notify_stuck(view.ids[:1], first[:1], tick)
    blocked = planner.blocked_cells(int(view.ids[0]), tick, view.shape)
    g = 16
    cell = np.minimum((first[0] / 64.0 * g).astype(int), g - 1)
    assert blocked[cell[1], cell[0]] and 0 < blocked.sum() < g * g
    second = planner.choose(view, everyone)
    assert np.hypot(*(second[0] - first[0])) > 12.0          # robot 0 goes elsewhere
    np.testing.assert_array_equal(second[1], first[1])        # robot 1 is not affected
    assert model.actor.features_extractor.blocked is None      # nothing leaks into later calls
    assert not planner.blocked_cells(int(view.ids[0]), tick + 300, view.shape).any()
    planner.reset(view.ids)
    np.testing.assert_array_equal(planner.choose(view, everyone), first)


def test_the_shielded_controller_filters_the_policy_and_the_plain_one_does_not():
    """``learned-shield`` loads the same policy with a SafetyShield on its navigator (the
    embedded/distributed equivalence test drives it); ``learned`` has none: no hidden filter."""
    from agents.planning.shield import SafetyShield
    from swarm.scenario import make_controller, small_scenario

    plain = make_controller(small_scenario(n=1, steps=1, planner="learned"))
    shielded = make_controller(small_scenario(n=1, steps=1, planner="learned-shield"))
    assert plain.navigator.shield is None
    assert isinstance(shielded.navigator.shield, SafetyShield) and shielded.navigator.shield.params.avoid.paper_rule
    from policies.controllers import LEARNED_SHIELD

    p = shielded.navigator.shield.params
    assert p.steering() == LEARNED_SHIELD.steering() and p.goal_pull > 0 and p.stall_ticks > 0


def test_the_learned_navigator_tells_its_shield_the_waypoints():
    """The shield's goal pull needs each robot's waypoint: LearnedNavigator passes its targets."""
    from policies.controllers import LearnedNavigator

    seen = {}

    class Actor:
        def __call__(self, obs, deterministic=True):
            return torch.ones((1, 2))

    class Model:
        actor = Actor()

    class Builder:
        def navigation(self, view, targets):
            return np.zeros((view.n, 4), dtype=np.float32)

    class Shield:
        def reset(self):
            pass

        def filter(self, view, accel, goals=None):
            seen["goals"] = goals
            return accel, np.zeros(view.n, bool)

    from agents.types import PeerMemory
    from tests.agents.planning.sim_loop import make_view

    obs = np.zeros((2, 16, 16), bool)
    view = make_view(0, np.array([[4.0, 4.0], [9.0, 9.0]]), np.zeros((2, 2)), obs, obs, obs, obs, PeerMemory.empty(2, 2))
    nav = LearnedNavigator(Model(), Builder(), 5.0, shield=Shield())
    targets = np.array([[12.0, 3.0], [1.0, 14.0]])
    accel, _ = nav.accelerate(view, targets, np.array([True, True]))
    assert np.array_equal(seen["goals"], targets) and np.allclose(accel, 5.0 / np.sqrt(2.0))


def test_frontier_waypoints_over_the_learned_navigator_need_no_exploration_policy(tmp_path, monkeypatch):
    """Planner ``frontier-learned-nav``: nearest-frontier waypoints, the shielded navigation
    policy; it loads with the navigation files alone, and a bad ``waypoints`` is refused."""
    import shutil

    import policies.controllers as controllers
    from agents.planning.frontier import NearestFrontierPlanner
    from policies.controllers import LearnedNavigator
    from swarm.scenario import make_controller, small_scenario

    for name in ("nav_small.zip", "nav_small.json"):
        shutil.copy(WEIGHTS_DIR / name, tmp_path / name)
    monkeypatch.setattr(controllers, "WEIGHTS_DIR", tmp_path)
    ctrl = make_controller(small_scenario(n=1, steps=1, planner="frontier-learned-nav"))
    assert isinstance(ctrl.planner, NearestFrontierPlanner) and isinstance(ctrl.navigator, LearnedNavigator)
    assert ctrl.navigator.shield is not None
    with pytest.raises(FileNotFoundError, match="no learned exploration policy"):
        load_learned_controller("small")
    with pytest.raises(ValueError, match="waypoints must be 'learned' or 'frontier'"):
        load_learned_controller("small", waypoints="nearest")


def test_a_route_guided_navigator_observes_and_pulls_toward_the_point_ahead(tmp_path):
    """``guide_ahead`` (read from the weights file's training args): the policy and the shield
    get the point that far along each robot's path, not the target; without it, the target."""
    import shutil

    from agents.planning.navigation import NavParams, PathNavigator
    from agents.types import PeerMemory
    from policies.controllers import LearnedNavigator
    from tests.agents.planning.sim_loop import make_view
    from tests.agents.planning.test_navigation import box

    seen = {}

    class Builder:
        def navigation(self, view, targets):
            seen["observed"] = np.array(targets)
            return np.zeros((view.n, 4), dtype=np.float32)

    class Shield:
        def reset(self):
            pass

        def filter(self, view, accel, goals=None):
            seen["pulled"] = np.array(goals)
            return accel, np.zeros(view.n, bool)

    g = box()
    g[1:70, 46:50] = True
    obs = g[None].repeat(2, axis=0)
    view = make_view(0, np.array([[30.5, 30.5], [20.5, 80.5]]), np.zeros((2, 2)), obs, obs, obs, obs, PeerMemory.empty(2, 2))
    targets = np.array([[70.5, 30.5], [30.5, 84.5]])
    world = SMALL.world
    model = type("M", (), {"actor": staticmethod(lambda o, deterministic=True: torch.zeros((1, 2)))})()
    nav = LearnedNavigator(model, Builder(), 5.0, shield=Shield(), guide_ahead=24.0, world=world)
    nav.reset(np.arange(2))
    nav.accelerate(view, targets, np.array([True, True]))
    ref = PathNavigator(NavParams.from_world(world, paper_rule=True))
    expect = ref.points_ahead(view, targets, 24.0)
    assert np.array_equal(seen["observed"], expect) and np.array_equal(seen["pulled"], expect)
    assert expect[0, 1] > 40.0 and np.array_equal(expect[1], targets[1])  # round the wall; near: the target
    with pytest.raises(ValueError, match="needs the world"):
        LearnedNavigator(model, Builder(), 5.0, guide_ahead=24.0)
    path, meta_path = policy_paths("small", "navigation")
    from policies.latent_codec import load_autoencoder

    enc = load_autoencoder("small")
    shipped = LearnedNavigator.from_file(path, SMALL, enc)
    assert shipped.guide_ahead == float(json.loads(meta_path.read_text())["args"].get("guide_ahead", 0.0) or 0.0)
    meta = json.loads(meta_path.read_text())
    meta["args"]["guide_ahead"] = 32.0
    shutil.copy(path, tmp_path / "nav.zip")
    (tmp_path / "nav.json").write_text(json.dumps(meta))
    assert LearnedNavigator.from_file(tmp_path / "nav.zip", SMALL, enc).guide_ahead == 32.0


def test_each_policy_reads_the_encoder_it_was_trained_on(tmp_path):
    import hashlib

    from policies.controllers import policy_encoder
    from policies.latent_codec import load_autoencoder

    shipped = json.loads(policy_paths("small", "navigation")[1].read_text())
    enc = policy_encoder(shipped, SMALL)
    maps = (np.random.default_rng(6).random((2, 256, 256)) > 0.8).astype(np.float32)
    np.testing.assert_array_equal(enc.encode(maps), load_autoencoder("small").encode(maps))
    other = WEIGHTS_DIR / "ae_small_b6.pt"
    meta = {"autoencoder": str(other), "autoencoder_sha256": hashlib.sha256(other.read_bytes()).hexdigest()}
    assert policy_encoder(meta, SMALL).cfg.blocks == 6
    with pytest.raises(ValueError, match="sha256 differs"):
        policy_encoder({**meta, "autoencoder_sha256": "0" * 64}, SMALL)
    with pytest.raises(ValueError, match="missing"):
        policy_encoder({"autoencoder": str(tmp_path / "gone.pt")}, SMALL)
    with pytest.raises(ValueError, match="random"):
        policy_encoder({"autoencoder": "random (untrained) - development only"}, SMALL)
