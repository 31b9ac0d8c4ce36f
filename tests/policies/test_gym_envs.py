"""Gymnasium registration and checkers, rgb_array render, seeding, VecEnv method semantics,
and the PettingZoo ParallelEnv view of a team."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import policies
from policies.envs import ExplEnvConfig, ExplorationVecEnv, NavEnvConfig, NavigationVecEnv
from policies.gym_envs import ExplorationEnv, NavigationEnv, SingleRobotEnv, TeamParallelEnv, parallel_env
from sim.config import get_preset
from tests.policies.tiny import TINY_SHORT, tiny_autoencoder

torch.set_num_threads(1)
PRESET = TINY_SHORT


@pytest.fixture(scope="module")
def ae():
    return tiny_autoencoder(0)


def _nav1(ae, **kw):
    return lambda s: NavigationVecEnv(PRESET, ae, NavEnvConfig(n_agents=1, world_ticks=60, target_max_px=30, **kw), seed=s)


def _expl1(ae):
    return lambda s: ExplorationVecEnv(PRESET, ae, ExplEnvConfig(n_agents=1, max_ticks=150), seed=s)


@pytest.mark.parametrize("which", ["nav", "nav-guided", "expl"])
def test_gymnasium_and_sb3_checkers_pass_without_warnings(ae, which):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    make = {"nav": _nav1(ae), "nav-guided": _nav1(ae, guide_ahead=16.0), "expl": _expl1(ae)}[which]
    env = SingleRobotEnv(make, seed=1, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a recommendation the checkers print is a failure here
        warnings.filterwarnings("ignore", message=".*not having a spec")  # built without gymnasium.make
        gym_check(env)
        sb3_check(env, warn=True)


@pytest.mark.parametrize("task", ["navigation", "exploration"])
def test_gymnasium_make_builds_both_registered_envs(ae, task):
    from gymnasium.utils.env_checker import check_env as gym_check

    env_id = policies.ENV_IDS[task]
    assert env_id in gym.registry
    extra = {"world_ticks": 60, "target_max_px": 30} if task == "navigation" else {"max_ticks": 150}
    env = gym.make(env_id, preset=PRESET, encoder=ae, render_mode="rgb_array", **extra)
    assert isinstance(env.unwrapped, NavigationEnv if task == "navigation" else ExplorationEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check(env.unwrapped)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.std() > 0


def test_make_rejects_an_unknown_option_in_one_line(ae):
    with pytest.raises(TypeError, match="unknown NavEnvConfig option.*wrold_ticks"):
        gym.make(policies.ENV_IDS["navigation"], preset=PRESET, encoder=ae, wrold_ticks=5)
    with pytest.raises(ValueError, match="render_mode"):
        NavigationEnv(preset=PRESET, encoder=ae, render_mode="human")


def test_the_default_env_reads_the_shipped_autoencoder():
    env = gym.make(policies.ENV_IDS["navigation"])
    assert env.observation_space.shape == (2066,)
    assert env.unwrapped.vec.builder.encoder.cfg == get_preset("small").autoencoder


def test_seeded_reset_repeats_and_unseeded_reset_moves_on(ae):
    env = NavigationEnv(preset=PRESET, encoder=ae, world_ticks=60, target_max_px=30)
    a, _ = env.reset(seed=4)
    grid_a = env.vec.team.grid.copy()
    b, _ = env.reset(seed=4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(env.vec.team.grid, grid_a)
    env.reset()                                  # no seed: the next world of seed 4
    assert env.vec.episode == 1 and not np.array_equal(env.vec.team.grid, grid_a)
    env.reset(seed=4)
    np.testing.assert_array_equal(env.vec.team.grid, grid_a)


def test_unseeded_reset_after_a_finished_world_starts_the_world_already_built(ae):
    env = ExplorationEnv(preset=PRESET, encoder=ae, max_ticks=150)
    env.reset(seed=2)
    for _ in range(10):
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
        if term or trunc:
            break
    assert term or trunc
    built = env.vec.episode                       # the VecEnv moved on when the episode ended
    obs, _ = env.reset()
    assert env.vec.episode == built == 1 and env.observation_space.contains(obs)


def test_single_robot_envs_refuse_a_team_size(ae):
    with pytest.raises(TypeError, match="n_agents is fixed"):
        NavigationEnv(preset=PRESET, encoder=ae, n_agents=5)


def test_vecenv_methods_act_once_on_the_shared_world_and_refuse_a_subset(ae):
    env = NavigationVecEnv(PRESET, ae, NavEnvConfig(n_agents=3, world_ticks=40), seed=1)
    env.reset()
    calls = []
    env.probe = lambda x: calls.append(x) or x * 2
    assert env.env_method("probe", 5) == [10, 10, 10] and calls == [5]
    assert env.env_method("probe", 1, indices=[2, 0, 1]) == [2, 2, 2]
    env.set_attr("marker", 7)
    assert env.get_attr("marker", indices=[1]) == [7]
    with pytest.raises(ValueError, match="share one world"):
        env.set_attr("marker", 8, indices=[0])
    with pytest.raises(ValueError, match="share one world"):
        env.env_method("probe", 1, indices=1)
    assert env.marker == 7 and calls == [5, 1]    # a refused call changed nothing


@pytest.mark.parametrize("task", ["exploration", "navigation"])
def test_parallel_env_passes_the_pettingzoo_api_test(ae, task):
    from pettingzoo.test import parallel_api_test

    extra = {"max_ticks": 400} if task == "exploration" else {"world_ticks": 40, "target_max_px": 30}
    env = parallel_env(task=task, preset=PRESET, n_agents=3, encoder=ae, **extra)
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # the test only warns on a wrong key set
        parallel_api_test(env, num_cycles=60)


def test_parallel_env_world_is_the_episode_and_targets_renew(ae):
    env = parallel_env(task="navigation", preset=PRESET, n_agents=2, encoder=ae, world_ticks=30, target_max_px=25,
                       render_mode="rgb_array")
    obs, _ = env.reset(seed=2)
    assert set(obs) == {"robot_0", "robot_1"} and env.state().shape == (2, 2066)
    ends = []
    for t in range(30):
        obs, rew, term, trunc, infos = env.step({a: np.array([1.0, 0.0], np.float32) for a in env.agents})
        ends += [a for a, i in infos.items() if "arrived" in i and not i["world_over"]]
        if t < 29:
            assert env.agents == ["robot_0", "robot_1"] and not any(term.values()) and not any(trunc.values())
    assert env.agents == [] and all(trunc.values()) and not any(term.values())  # the world's end truncates all
    assert ends                                      # a target episode ended inside the world (collided at least)
    assert env.render().shape[2] == 3
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"robot_0": np.zeros(2)})


def test_parallel_env_max_cycles_and_bad_agent(ae):
    env = parallel_env(task="navigation", preset=PRESET, n_agents=2, encoder=ae, world_ticks=100, max_cycles=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="robot_9"):
        env.step({"robot_9": np.zeros(2)})
    env.step({})
    _, _, term, trunc, _ = env.step({})
    assert env.agents == [] and all(trunc.values()) and not any(term.values())


def test_exploration_team_ends_together_on_the_stop_coverage(ae):
    env = parallel_env(preset=PRESET, n_agents=2, encoder=ae, max_ticks=400)
    env.reset(seed=0)
    for _ in range(8):
        _, _, term, trunc, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        if not env.agents:
            break
    assert env.agents == [] and all(term.values()) and not any(trunc.values())
    assert all(i["coverage"] >= PRESET.episode.stop_coverage for i in infos.values())


def test_parallel_env_is_seeded(ae):
    def run():
        env = parallel_env(task="navigation", preset=PRESET, n_agents=2, encoder=ae, world_ticks=100)
        env.reset(seed=5)
        rng = np.random.default_rng(0)
        return [env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})[0] for _ in range(5)]

    for x, y in zip(run(), run()):
        for a in x:
            np.testing.assert_array_equal(x[a], y[a])


def test_package_level_parallel_env_builds_a_default_team():
    env = policies.parallel_env()
    assert isinstance(env, TeamParallelEnv) and env.possible_agents == [f"robot_{i}" for i in range(5)]
    assert env.task == "exploration" and env.observation_space("robot_0").shape == (2064,)
