"""The training worlds as the tools people already use see them: registered Gymnasium envs
with one robot, and a PettingZoo ``ParallelEnv`` with one agent per robot of a team.

Gymnasium::

    import gymnasium, policies                       # importing policies registers the ids
    env = gymnasium.make("swarm_explore/Navigation-v0", render_mode="rgb_array")
    env = gymnasium.make("swarm_explore/Exploration-v0", preset="small", max_ticks=1500)

PettingZoo::

    from policies import parallel_env
    env = parallel_env()                             # exploration, small preset, 5 robots
    obs, infos = env.reset(seed=1)

**Spaces.**  Observations are the paper's vectors (:mod:`policies.observations`: 2066 floats
for navigation, 2064 for exploration, latents of the preset's shipped autoencoder unless an
``encoder`` is given); actions are ``Box(-1, 1, (2,))`` (navigation: acceleration / amax;
exploration: the waypoint in normalised map coordinates).  Rewards are the paper's (Sec. 6).

**Episodes.**  Single-robot navigation: one target episode (arrival or collision terminates,
the target timeout or the world's end truncates).  Exploration: until the team's stop
coverage (terminated) or ``max_ticks`` (truncated).  In the ``ParallelEnv`` the episode is the
world: a navigating robot that reaches its target gets a new one (``infos[agent]["arrived"]``
says so), one that collides restarts at rest at a free spot (``infos[agent]["respawned"]``),
and every agent ends together when the world does (truncated; exploration terminates at the
stop coverage), or after ``max_cycles`` steps.

**Seeding.**  ``reset(seed=s)`` starts world 0 of seed ``s`` (same seed, same world, same
targets); ``reset()`` without a seed moves on to the next world of the current seed.

**Render.**  ``render_mode="rgb_array"``: the run animation's frame (:func:`policies.render.
render_frame`), the ground map with what the team explored, robots and targets, beside the
watched robot's four maps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from sim.config import Preset, get_preset

from .envs import ExplEnvConfig, ExplorationVecEnv, NavEnvConfig, NavigationVecEnv
from .render import render_frame

__all__ = ["SingleRobotEnv", "NavigationEnv", "ExplorationEnv", "TeamParallelEnv", "parallel_env"]

RENDER_FPS = 10

TeamVecEnv = NavigationVecEnv | ExplorationVecEnv
"""The VecEnvs these envs wrap: the robots of one world as sub-environments."""


def _preset(preset: str | Preset) -> Preset:
    return preset if isinstance(preset, Preset) else get_preset(str(preset))


def _encoder(encoder: Any, preset: Preset):
    """``None``: the preset's shipped autoencoder; ``"random"``: untrained weights (fast, for
    tests and development only); anything else is used as given."""
    if encoder is None:
        from .latent_codec import load_autoencoder

        return load_autoencoder(preset.name)
    if isinstance(encoder, str) and encoder == "random":
        from .autoencoder import MapAutoencoder

        return MapAutoencoder(preset.autoencoder).eval()
    return encoder


def _config(kind: type, config: dict[str, Any], **fixed: Any):
    """A frozen env config from keyword arguments; an unknown key is a one-line TypeError."""
    known = {f.name for f in fields(kind)}
    wrong = sorted(set(config) - known)
    if wrong:
        raise TypeError(f"unknown {kind.__name__} option(s) {', '.join(wrong)}; known: {', '.join(sorted(known))}")
    clash = sorted(set(config) & set(fixed))
    if clash:
        raise TypeError(f"{', '.join(clash)} is fixed by this env ({', '.join(f'{k}={fixed[k]!r}' for k in clash)})")
    return kind(**{**config, **fixed})


def _render(vec: TeamVecEnv, watch: int = 0) -> np.ndarray:
    team = vec.team
    if team is None:
        raise RuntimeError("render() before reset()")
    return render_frame(team.grid, team.frame(watch=watch), vec.preset.world.sensing_radius, watch, dt=vec.preset.world.dt)


class SingleRobotEnv(gym.Env):
    """One robot (N = 1) of a navigation / exploration VecEnv as a plain ``gymnasium.Env``.

    ``make_vec(seed) -> VecEnv`` builds the one-robot VecEnv.  ``step`` returns the
    sub-episode's end as ``terminated`` / ``truncated`` with the final observation, not the
    auto-reset one.  Seeding as in the module docstring.  After an episode that ended with its
    world, the VecEnv has already built the next world; an unseeded ``reset()`` starts there
    (no world is skipped), and ``render()`` already shows it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, make_vec: Callable[[int], TeamVecEnv], seed: int = 0, render_mode: str | None = None) -> None:
        super().__init__()
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.vec = make_vec(int(seed))
        if self.vec.num_envs != 1:
            raise ValueError(f"SingleRobotEnv needs a one-robot VecEnv, got {self.vec.num_envs}")
        self.observation_space = self.vec.observation_space
        self.action_space = self.vec.action_space
        self._next_world: np.ndarray | None = None
        """The first observation of the world the VecEnv built when the last episode ended."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.vec.seed(int(seed))
        elif self._next_world is not None:
            obs, self._next_world = self._next_world, None
            return obs, {}
        self._next_world = None
        return self.vec.reset()[0], {}

    def step(self, action):
        world = self.vec.episode
        obs, rew, done, infos = self.vec.step(np.asarray(action, dtype=np.float32).reshape(1, 2))
        info = dict(infos[0])
        if done[0]:
            self._next_world = obs[0] if self.vec.episode != world else None
            final = info.pop("terminal_observation")
            truncated = bool(info.get("TimeLimit.truncated", False))
            return final, float(rew[0]), not truncated, truncated, info
        return obs[0], float(rew[0]), False, False, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: pass render_mode='rgb_array' to the constructor")
            return None
        return _render(self.vec)

    def close(self) -> None:
        self.vec.close()


def _vec_maker(task: str, preset: str | Preset, encoder: Any, n_agents: int,
               config: dict[str, Any]) -> Callable[[int], TeamVecEnv]:
    """``seed -> VecEnv`` of ``n_agents`` robots for ``task``, its config from ``config``
    (checked now, so a wrong option fails before any world is built)."""
    p = _preset(preset)
    if task == "navigation":
        if int(n_agents) == 1:
            # one robot: its episode ends on a collision, so it is not moved away first (its
            # final observation is where it collided; the user's reset() starts afresh)
            config = {"respawn": False, **config}
        nav = _config(NavEnvConfig, config, n_agents=int(n_agents))
        enc = _encoder(encoder, p)
        return lambda s: NavigationVecEnv(p, enc, nav, seed=s)
    if task == "exploration":
        expl = _config(ExplEnvConfig, config, n_agents=int(n_agents))
        enc = _encoder(encoder, p)
        return lambda s: ExplorationVecEnv(p, enc, expl, seed=s)
    raise ValueError(f"task must be 'navigation' or 'exploration', got {task!r}")


class NavigationEnv(SingleRobotEnv):
    """``swarm_explore/Navigation-v0``: one robot reaching random targets (paper Sec. 6.2).

    ``preset``: a preset name or :class:`sim.config.Preset`; ``encoder``: see :func:`_encoder`;
    other keyword arguments are :class:`policies.envs.NavEnvConfig` fields (``n_agents`` is 1).
    """

    def __init__(self, preset: str | Preset = "small", encoder: Any = None, render_mode: str | None = None,
                 seed: int = 0, **config: Any) -> None:
        super().__init__(_vec_maker("navigation", preset, encoder, 1, config), seed=seed, render_mode=render_mode)


class ExplorationEnv(SingleRobotEnv):
    """``swarm_explore/Exploration-v0``: one robot exploring a world by waypoints, one step per
    macro step of the low-level navigator (paper Sec. 6.3).  Keyword arguments as
    :class:`NavigationEnv`, with :class:`policies.envs.ExplEnvConfig` fields."""

    def __init__(self, preset: str | Preset = "small", encoder: Any = None, render_mode: str | None = None,
                 seed: int = 0, **config: Any) -> None:
        super().__init__(_vec_maker("exploration", preset, encoder, 1, config), seed=seed, render_mode=render_mode)


class TeamParallelEnv(ParallelEnv):
    """A team of N robots of one world, one PettingZoo agent (``"robot_<i>"``) per robot.

    ``vec``: a :class:`policies.envs.NavigationVecEnv` or :class:`ExplorationVecEnv` whose N
    sub-environments are the robots; ``max_cycles``: truncate every agent after this many
    steps (None: the world's own end).  Episode and seeding as in the module docstring.
    """

    metadata: dict[str, Any] = {"name": "swarm_explore_team_v0", "render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, vec: TeamVecEnv, max_cycles: int | None = None, render_mode: str | None = None) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.vec = vec
        self.task = "navigation" if isinstance(vec, NavigationVecEnv) else "exploration"
        self.render_mode = render_mode
        self.max_cycles = max_cycles
        self.possible_agents = [f"robot_{i}" for i in range(vec.num_envs)]
        self.agents: list[str] = []
        self._cycles = 0
        self._obs: np.ndarray | None = None

    # Every robot has the same spaces: the VecEnv's own objects (PettingZoo wants the same
    # object on every call, so that seeding a space sticks).
    def observation_space(self, agent: str) -> gym.spaces.Space:
        return self.vec.observation_space

    def action_space(self, agent: str) -> gym.spaces.Space:
        return self.vec.action_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.vec.seed(int(seed))
        obs = self.vec.reset()
        self.agents = list(self.possible_agents)
        self._cycles = 0
        self._obs = obs
        return {a: obs[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        if not self.agents:
            raise RuntimeError("step() after the episode ended: call reset()")
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(f"actions for agents not in the episode: {', '.join(unknown)}")
        act = np.zeros((len(self.possible_agents), 2), dtype=np.float32)
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                act[i] = np.asarray(actions[a], dtype=np.float32).reshape(2)
        obs, rew, dones, infos = self.vec.step(act)
        assert isinstance(obs, np.ndarray)  # the team VecEnvs observe one array
        self._cycles += 1
        world_over = bool(dones.all()) and all(i.get("world_over", self.task == "exploration") for i in infos)
        capped = self.max_cycles is not None and self._cycles >= int(self.max_cycles)
        out_obs, rewards, terms, truncs, out_infos = {}, {}, {}, {}, {}
        for i, a in enumerate(self.possible_agents):
            info = dict(infos[i])
            final = info.pop("terminal_observation", None)
            end = world_over or capped
            out_obs[a] = final if (end and final is not None) else obs[i]
            rewards[a] = float(rew[i])
            # a navigating robot's arrival or collision is no end (a new target, or a fresh
            # spot); only the exploration team's stop coverage terminates the episode
            terminated = world_over and self.task == "exploration" and not bool(info.get("TimeLimit.truncated", False))
            terms[a] = bool(terminated)
            truncs[a] = bool(end and not terminated)
            out_infos[a] = info
        self._obs = np.stack([out_obs[a] for a in self.possible_agents])
        if world_over or capped:
            self.agents = []
        return out_obs, rewards, terms, truncs, out_infos

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: pass render_mode='rgb_array' to parallel_env()")
            return None
        return _render(self.vec)

    def close(self) -> None:
        self.vec.close()

    def state(self) -> np.ndarray:
        """The global state: every robot's latest observation, (N, obs_dim) float32."""
        if self._obs is None:
            raise RuntimeError("state() before reset()")
        return self._obs.copy()


def parallel_env(task: str = "exploration", preset: str | Preset = "small", n_agents: int = 5, encoder: Any = None,
                 render_mode: str | None = None, seed: int = 0, max_cycles: int | None = None,
                 **config: Any) -> TeamParallelEnv:
    """A :class:`TeamParallelEnv` of ``n_agents`` robots: ``task`` "exploration" (default) or
    "navigation"; other keyword arguments are that task's env config fields."""
    vec = _vec_maker(task, preset, encoder, int(n_agents), config)(int(seed))
    return TeamParallelEnv(vec, max_cycles=max_cycles, render_mode=render_mode)
