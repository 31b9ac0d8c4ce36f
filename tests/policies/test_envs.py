"""The training environments: checkers, pooled VecEnv, same world/mind code, seeding."""

import warnings

import numpy as np
import pytest
import torch

from agents.codec import LosslessCodec
from agents.simple import RandomWaypointController
from agents.team import EmbeddedTeam
from policies.envs import (
    ExplEnvConfig,
    ExplorationVecEnv,
    NavEnvConfig,
    NavigationVecEnv,
    TeamTicker,
    scale_action,
)
from sim import mapgen
from sim.config import get_preset
from tests.policies.tiny import TINY_SHORT, tiny_autoencoder

torch.set_num_threads(1)
warnings.filterwarnings("ignore", message=".*render_mode.*")
PRESET = TINY_SHORT


@pytest.fixture(scope="module")
def ae():
    return tiny_autoencoder(0)


def test_scale_action_keeps_direction():
    a = scale_action(np.array([[1.0, 1.0], [0.5, 0.0], [3.0, 0.0]]), 5.0)
    np.testing.assert_allclose(a[0], [5 / np.sqrt(2), 5 / np.sqrt(2)])
    np.testing.assert_allclose(a[1], [2.5, 0.0])
    np.testing.assert_allclose(a[2], [5.0, 0.0])  # out-of-box values are clipped to the box first


def test_ticker_reproduces_embedded_team_step():
    """The env's split tick is EmbeddedTeam.step with the controller call cut out."""
    grid = mapgen.generate_map(64, 0.3, np.random.default_rng(3), clearing_radius=12)
    ref = EmbeddedTeam(grid, PRESET, 3, RandomWaypointController((64, 64)), LosslessCodec(), seed=5)
    mine = EmbeddedTeam(grid, PRESET, 3, RandomWaypointController((64, 64)), LosslessCodec(), seed=5)
    ticker = TeamTicker(mine)
    for _ in range(60):
        ref.step()
        view = ticker.begin()
        accel, targets = mine.controller.act(view)
        ticker.end(accel, targets)
    np.testing.assert_array_equal(ref.state.pos, mine.state.pos)
    np.testing.assert_array_equal(ref.state.vel, mine.state.vel)
    for k, v in ref.minds.state_dict().items():
        np.testing.assert_array_equal(v, mine.minds.state_dict()[k])
    assert ref.coverage == mine.coverage and ref.tick == mine.tick


def test_navigation_vecenv_pools_robots_and_is_seeded(ae):
    cfg = NavEnvConfig(n_agents=3, world_ticks=40, target_max_px=30)
    env = NavigationVecEnv(PRESET, ae, cfg, seed=7)
    assert env.num_envs == 3 and env.observation_space.shape == (2066,)
    obs = env.reset()
    assert obs.shape == (3, 2066) and env.observation_space.contains(obs[0])
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (45, 3, 2)).astype(np.float32)
    seen_done = False
    traj = []
    for a in acts:
        obs, rew, done, infos = env.step(a)
        traj.append(obs.copy())
        assert rew.shape == (3,) and done.shape == (3,)
        for i in np.flatnonzero(done):
            seen_done = True
            assert "terminal_observation" in infos[i] and "TimeLimit.truncated" in infos[i]
    assert seen_done  # the world ends after 40 ticks at the latest
    env2 = NavigationVecEnv(PRESET, ae, cfg, seed=7)
    env2.reset()
    for a, o in zip(acts, traj):
        np.testing.assert_array_equal(env2.step(a)[0], o)


def test_exploration_macro_step_uses_classical_navigator_by_default(ae):
    env = ExplorationVecEnv(PRESET, ae, ExplEnvConfig(n_agents=2, max_ticks=150), seed=2)
    obs = env.reset()
    assert obs.shape == (2, 2064)
    obs, rew, done, infos = env.step(np.zeros((2, 2), np.float32))
    assert infos[0]["navigator"] == "classical PathNavigator"
    assert env.team.tick == 50 and not done.any()  # one macro step of 50 ticks, coverage still below the stop
    assert 0.0 < infos[0]["coverage"] < PRESET.episode.stop_coverage
    assert np.isfinite(rew).all()


@pytest.mark.parametrize("teacher", ["frontier", "utility"])
def test_exploration_teacher_action_is_the_classical_planners_waypoint(ae, teacher):
    """``teacher=True``: each macro step's ``teacher_action`` is the action that picks the
    chosen classical planner's waypoint for the current view (a fresh planner agrees)."""
    from agents.planning.frontier import FrontierParams, NearestFrontierPlanner
    from agents.planning.utility import UtilityParams, UtilityPlanner

    cfg = ExplEnvConfig(n_agents=3, max_ticks=400, teacher=True, teacher_planner=teacher)
    env = ExplorationVecEnv(PRESET, ae, cfg, seed=5)
    env.reset()
    for _ in range(2):
        a = env.teacher_action.copy()
        assert a.shape == (3, 2) and a.dtype == np.float32 and (np.abs(a) <= 1).all()
        ref = (NearestFrontierPlanner(FrontierParams.from_world(PRESET.world)) if teacher == "frontier"
               else UtilityPlanner(UtilityParams.from_world(PRESET.world)))
        assert type(env.teacher) is type(ref)
        ref.reset(env.team.ids, int(env.team.seed))
        wp = ref.choose(env.view, np.ones(3, dtype=bool))
        np.testing.assert_allclose((a.astype(np.float64) + 1) / 2 * (PRESET.world.size - 1), wp, atol=1e-3)
        env.step(a)
    plain = ExplorationVecEnv(PRESET, ae, ExplEnvConfig(n_agents=2, max_ticks=400), seed=5)
    plain.reset()
    assert plain.teacher_action is None
    with pytest.raises(ValueError, match="unknown controller 'nearest'"):
        ExplorationVecEnv(PRESET, ae, ExplEnvConfig(n_agents=2, teacher=True, teacher_planner="nearest"), seed=5)


def test_scaled_reward_scales_only_the_reward(ae):
    from policies.envs import ScaledReward

    cfg = NavEnvConfig(n_agents=2, world_ticks=50, target_max_px=30, teacher=True)
    raw, scaled = NavigationVecEnv(PRESET, ae, cfg, seed=3), ScaledReward(NavigationVecEnv(PRESET, ae, cfg, seed=3), 0.01)
    o1, o2 = raw.reset(), scaled.reset()
    np.testing.assert_array_equal(o1, o2)
    for _ in range(5):
        act = scaled.teacher_action.copy()  # attributes pass through the wrapper
        o1, r1, d1, _ = raw.step(act)
        o2, r2, d2, _ = scaled.step(act)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(d1, d2)
        np.testing.assert_allclose(r2, r1 * 0.01, rtol=1e-5)


def test_exploration_dense_labels_inside_a_macro_step(ae):
    """``label_every=10``: a 50-tick macro step also yields the observations and teacher labels
    of ticks 10, 20, 30, 40 (the step's own observation is labelled by ``teacher_action``)."""
    short_sight = PRESET.with_overrides(world={"sensing_radius": 4.0})  # 80 % of 64 x 64 takes longer than a macro step
    env = ExplorationVecEnv(short_sight, ae, ExplEnvConfig(n_agents=2, max_ticks=400, teacher=True, label_every=10), seed=5)
    env.reset()
    env.step(env.teacher_action.copy())
    assert env.team.tick == 50
    assert len(env.extra_labels) == 4
    for obs, lab in env.extra_labels:
        assert obs.shape == (2, 2064) and lab.shape == (2, 2) and (np.abs(lab) <= 1).all()
    assert not np.array_equal(env.extra_labels[0][0], env.extra_labels[-1][0])  # the robots moved between labels


@pytest.mark.parametrize("sight", [0, 18])
def test_navigation_teacher_keeps_the_papers_collision_rule(ae, sight):
    """The teacher the policy is cloned from never ends a target episode in a collision, the
    paper's predicted rule included (it plans with ``paper_rule``), and it arrives, also when
    it plans on the crop's window only (``teacher_sight``)."""
    env = NavigationVecEnv(get_preset("small"), ae, NavEnvConfig(n_agents=4, world_ticks=400, target_max_px=60,
                                                                 teacher=True, teacher_sight=sight), seed=3)
    env.reset()
    arrived = collided = 0
    for _ in range(400):
        _, _, dones, infos = env.step(env.teacher_action.copy())
        arrived += sum(bool(infos[i].get("arrived")) for i in np.flatnonzero(dones))
        collided += sum(bool(infos[i].get("collided")) for i in np.flatnonzero(dones))
    assert collided == 0
    assert arrived >= 8
    assert env.teacher.params.paper_rule


@pytest.mark.parametrize("respawn", [True, False])
def test_navigation_collision_respawns_the_robot_at_rest_in_free_space(ae, respawn):
    """A robot driven into the wall ends its target episode in a collision (with its kind); with
    ``respawn`` it restarts at rest at a free spot, so the next episode does not start pinned."""
    cfg = NavEnvConfig(n_agents=2, world_ticks=400, target_min_px=5, respawn=respawn)
    env = NavigationVecEnv(PRESET, ae, cfg, seed=2)
    env.reset()
    push = np.array([[1.0, 0.0], [0.0, 0.0]], dtype=np.float32)  # robot 0 full ahead, robot 1 still
    for _ in range(300):
        before = env.team.state.pos.copy()
        _, _, dones, infos = env.step(push)
        if dones[0] and infos[0]["collided"] and not infos[0]["arrived"]:
            break
    else:
        pytest.fail("robot 0 never collided")
    info = infos[0]
    assert info["collision_kind"] in ("world_obstacle", "predicted_obstacle")
    assert info["respawned"] is respawn
    pos, vel = env.team.state.pos[0], env.team.state.vel[0]
    if respawn:
        assert np.all(vel == 0.0)
        assert env.clearance[int(pos[1]), int(pos[0])] >= cfg.respawn_clearance
        assert np.hypot(*(pos - env.team.state.pos[1])) >= 2 * PRESET.world.collision_radius + 2
        assert np.hypot(*(pos - before[0])) > 1.0          # it was moved away from the wall
    else:
        assert np.hypot(*(pos - before[0])) <= PRESET.world.max_velocity * PRESET.world.dt + 1e-9
    # robot 1 stood still throughout and is untouched
    assert not dones[1] or not infos[1].get("collided")


def test_navigation_shield_lets_no_action_end_in_a_collision(ae):
    """With ``shield`` even random actions end no target episode in a collision (either rule);
    ``info["shielded"]`` marks the steps whose action it replaced."""
    rng = np.random.default_rng(0)
    ended = {}
    for shield in (False, True):
        env = NavigationVecEnv(PRESET, ae, NavEnvConfig(n_agents=3, world_ticks=300, shield=shield), seed=5)
        env.reset()
        collided = replaced = 0
        for _ in range(300):
            _, _, dones, infos = env.step(rng.uniform(-1, 1, (3, 2)).astype(np.float32))
            collided += sum(bool(infos[i].get("collided")) for i in np.flatnonzero(dones))
            replaced += sum(info["shielded"] for info in infos)
        ended[shield] = collided
        assert (replaced > 0) == shield
    assert ended[False] > 0 and ended[True] == 0


def test_sight_limited_clears_the_obstacles_outside_the_window_only():
    """The local teacher's map: fused obstacles within ``half`` cells (Chebyshev) of the robot's
    cell stay, all others are gone; the original view is untouched."""
    from agents import bitmaps
    from agents.types import MindView, NeighbourSet, PeerMemory
    from policies.envs import sight_limited

    obs = np.zeros((2, 12, 70), dtype=bool)
    obs[:, 3, 3] = obs[:, 5, 8] = obs[:, 9, 9] = obs[:, 6, 66] = True
    packed = bitmaps.pack(obs)
    nb = NeighbourSet(np.full((2, 1), -1), np.zeros((2, 1, 2)), np.zeros((2, 1, 2)), np.zeros((2, 1, 2)))
    view = MindView(0, np.arange(2), np.array([[5.7, 5.2], [65.1, 6.9]]), np.zeros((2, 2)), (12, 70), packed,
                    packed.copy(), packed.copy(), packed.copy(), nb, PeerMemory.empty(2, 2))
    got = bitmaps.unpack(sight_limited(view, 3).fused_obs, 70)
    want = np.zeros_like(obs)
    want[0, 3, 3] = want[0, 5, 8] = True       # robot 0 at cell (row 5, col 5): |dr|, |dc| <= 3
    want[1, 6, 66] = True                       # robot 1 at cell (row 6, col 65)
    assert np.array_equal(got, want)
    assert np.array_equal(view.fused_obs, packed)


def test_navigation_shield_goal_pull_uses_the_targets_and_keeps_every_rule(ae):
    """``shield_goal_pull`` reaches the shield with the env's targets: the same random actions
    are carried out differently once a replaced one is pulled, and still none collides."""
    runs = {}
    for pull in (0.0, 0.5):
        rng = np.random.default_rng(0)
        env = NavigationVecEnv(PRESET, ae, NavEnvConfig(n_agents=3, world_ticks=200, shield=True, shield_goal_pull=pull), seed=5)
        env.reset()
        collided, track = 0, []
        for _ in range(150):
            _, _, dones, infos = env.step(rng.uniform(-1, 1, (3, 2)).astype(np.float32))
            collided += sum(bool(infos[i].get("collided")) for i in np.flatnonzero(dones))
            track.append(env.team.state.pos.copy())
        assert collided == 0
        runs[pull] = np.array(track)
    assert not np.array_equal(runs[0.0], runs[0.5])


def test_route_guidance_changes_only_the_observed_target(ae):
    """With ``guide_ahead`` the observation's target slots hold the point that far along each
    robot's path; the world, the rewards and the episode ends (the real targets) are those of
    the unguided env under the same actions."""
    envs = {a: NavigationVecEnv(PRESET, ae, NavEnvConfig(n_agents=3, world_ticks=200, guide_ahead=a), seed=4) for a in (0.0, 16.0)}
    for e in envs.values():
        e.reset()
    d = int(ae.latent_dim)
    rng = np.random.default_rng(1)
    h, w = envs[16.0].team.grid.shape
    steered = 0
    for _ in range(120):
        act = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        out = {a: e.step(act) for a, e in envs.items()}
        (o0, r0, d0, _), (o1, r1, d1, _) = out[0.0], out[16.0]
        np.testing.assert_array_equal(r0, r1)
        np.testing.assert_array_equal(d0, d1)
        np.testing.assert_array_equal(envs[0.0].team.state.pos, envs[16.0].team.state.pos)
        rest = np.r_[0:d + 4, d + 6:o0.shape[1]]
        np.testing.assert_array_equal(o0[:, rest], o1[:, rest])
        g = envs[16.0].goals
        np.testing.assert_allclose(o1[:, d + 4:d + 6], g / [w, h], atol=1e-6)
        for i in np.flatnonzero(np.any(g != envs[16.0].targets, axis=1)):  # guided: a point on its path
            path = envs[16.0].guide.path_of(i)
            a, b = path[:-1], path[1:]
            t = np.clip(np.einsum("kj,kj->k", g[i] - a, b - a) / np.maximum(np.einsum("kj,kj->k", b - a, b - a), 1e-12), 0, 1)
            assert np.hypot(*(a + t[:, None] * (b - a) - g[i]).T).min() < 1e-6
            steered += 1
    assert steered > 0
