"""Training environments of the two policies on the embedded runtime (paper Sec. 6.1-6.4).

Pooled experience (paper Sec. 6.4: "a pooled experience replay buffer that treats each
episode with N agents as N episodes from the perspective of a single agent"): the N robots of
one world are the N sub-environments of one Stable-Baselines3 :class:`VecEnv`, so one SAC
model (one shared policy) fills one replay buffer with every robot's transitions.

**Same world, same minds.**  The environments hold an :class:`agents.team.EmbeddedTeam`
(ground map, kinematics, radio model, :class:`agents.mind.Minds`) and drive its tick in two
halves (:class:`TeamTicker`): ``begin`` = sense -> radio deliveries -> Algorithm 2 + fusion ->
the :class:`MindView` the policy observes; ``end`` = share messages -> world integration ->
radio scheduling -> coverage record.  These are :meth:`EmbeddedTeam.begin_tick` and
:meth:`EmbeddedTeam.end_tick`, the two halves of :meth:`EmbeddedTeam.step` (the policy acts
between them); ``tests/policies/test_envs.py`` checks a ticker driven by a controller
reproduces ``EmbeddedTeam.step`` bit for bit.

**Randomness**: one seed (``VecEnv.seed(s)`` or the constructor's ``seed``); world episode
``e`` draws its map difficulty, map, team seed and targets from ``SeedSequence(s,
spawn_key=(e,))``; robot spawning and the radio use the team's own streams.

**Navigation** (:class:`NavigationVecEnv`): one tick per step; action in [-1, 1]^2 scaled to
``amax`` with direction-preserving clipping (norm > 1 scaled to 1); each robot gets a random
valid target (a non-forbidden cell of the free component it stands in, optionally between
``target_min_px`` and ``target_max_px`` away); a robot's sub-episode ends on arrival
(terminated), on collision (terminated, when ``end_on_collision``), after
``target_timeout`` ticks (truncated) or when the world episode ends after ``world_ticks``
(truncated, new map).  After a robot's sub-episode it gets a new target where it stands;
after a collision it first restarts at rest at a random free spot (``respawn``), so every
target episode starts from a state the robot can leave.  (Its ``terminal_observation`` is
then taken at the new spot; SAC does not bootstrap from terminated transitions.)
Collision for reward and termination = the world stopped the robot this tick, or the paper's
prediction (next-step position within the collision radius of an obstacle / within twice the
radius of another robot), see :mod:`policies.rewards`; rewards use the ground truth, the
observation never does.  With ``guide_ahead`` (route guidance, a change of design on top of
the paper) the observation's target is the point that far ahead on the robot's grid path to
its target over its own fused map, so the policy steers locally toward a point it can reach
in a straight line while a planner keeps the route; arrival and rewards keep the real target.

**Exploration** (:class:`ExplorationVecEnv`): one step = one macro step of ``macro_step``
ticks (50) of a frozen low-level navigator: the learned navigation policy when one is given
(:class:`policies.controllers.LearnedNavigator`), otherwise the classical
:class:`agents.planning.navigation.PathNavigator` (``info["navigator"]`` says which).
Action in [-1, 1]^2 -> waypoint ``(a + 1) / 2 * (W - 1, H - 1)`` px (normalised map
coordinates).  The episode ends for all robots at ``stop_coverage`` (terminated) or
``max_ticks`` (truncated).

:mod:`policies.gym_envs` shows either as a Gymnasium env (N = 1) or a PettingZoo ``ParallelEnv``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np
from scipy import ndimage
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvWrapper

from agents import bitmaps
from agents.codec import LosslessCodec
from agents.planning.controller import make_planner
from agents.planning.navigation import NavParams, PathNavigator, route_guide
from agents.planning.shield import SafetyShield, ShieldParams
from agents.team import EmbeddedTeam
from agents.types import MapCodec, MindView
from sim import kinematics, mapgen
from sim.config import Preset

from . import rewards
from .observations import ObservationBuilder, expl_bounds, nav_bounds

__all__ = ["TeamTicker", "NavEnvConfig", "ExplEnvConfig", "NavigationVecEnv", "ExplorationVecEnv",
           "ScaledReward", "scale_action", "world_streams"]


def scale_action(action: np.ndarray, amax: float) -> np.ndarray:
    """[-1, 1]^2 actions (n, 2) -> accelerations px/s^2: ``amax * a``, norm clipped to ``amax``
    keeping the direction (paper Sec. 6.2)."""
    a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1, 2), -1.0, 1.0)
    return kinematics.clip_norm(a * amax, amax)


def world_streams(seed: int, episode: int) -> np.random.Generator:
    """The generator of world episode ``episode`` under run seed ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(episode),)))


def _collision_kind(res: kinematics.StepResult, pred_obstacle: np.ndarray, predicted: np.ndarray, i: int) -> str:
    """What ended robot ``i``'s sub-episode: the world stopping it at an obstacle / robot, the
    paper's prediction near an obstacle / robot, or ``""`` (no collision)."""
    if res.obstacle_hit[i]:
        return "world_obstacle"
    if res.robot_hit[i]:
        return "world_robot"
    if pred_obstacle[i]:
        return "predicted_obstacle"
    return "predicted_robot" if predicted[i] else ""


class _NoController:
    """The team's controller slot: the environment acts between the halves of a tick."""

    def reset(self, ids: np.ndarray, seed: int) -> None:
        pass

    def act(self, view: MindView):  # pragma: no cover - never called by the ticker
        raise RuntimeError("the environment drives this team through TeamTicker")


class TeamTicker:
    """:meth:`EmbeddedTeam.step` split around the controller call (see the module docstring)."""

    def __init__(self, team: EmbeddedTeam) -> None:
        self.team = team

    def begin(self) -> MindView:
        """First half of tick k: sensing, radio in, Algorithm 2, fusion -> the view."""
        return self.team.begin_tick()

    def end(self, accel: np.ndarray, targets: np.ndarray) -> kinematics.StepResult:
        """Second half: share, integrate, radio out, coverage; returns the world's step result."""
        return self.team.end_tick(accel, targets)


# ------------------------------------------------------------------------------ configs
@dataclass(frozen=True)
class NavEnvConfig:
    """Navigation environment settings (px, ticks)."""

    n_agents: int = 8
    """Robots per world = sub-environments of the VecEnv (paper Table 1 trains with 10)."""
    difficulty: tuple[float, float] = (0.1, 0.4)
    """Map difficulty d drawn uniformly per world (paper Table 1: 0.1 .. 0.4)."""
    world_ticks: int = 1500
    """Ticks per world before a new map (ours)."""
    target_timeout: int = 600
    """Ticks a robot has to reach one target (ours; 60 s)."""
    target_min_px: float = 20.0
    target_max_px: float | None = None
    """Optional distance band of random targets from the robot (None: anywhere reachable)."""
    end_on_collision: bool = True
    respawn: bool = True
    """After a sub-episode that ended in a collision, restart that robot at rest at a random
    free spot (``respawn_clearance`` px from obstacles, apart from the other robots) of its
    free component, as a Gymnasium reset would.  Without it the robot stays where it
    collided, often pinned against the wall, and its next target episodes end in the same
    collision within a tick or two: a chain of failures that says nothing new."""
    respawn_clearance: float = 6.0
    teacher: bool = False
    """Also compute the classical PathNavigator's action each tick (``teacher_action``); it
    keeps the paper's collision rule (``NavParams.paper_rule``)."""
    teacher_margin: float = 0.0
    """The teacher's extra obstacle clearance, px (``NavParams.obstacle_margin``)."""
    teacher_sight: int = 0
    """The teacher plans on the fused obstacles of the square window ``2 * teacher_sight + 1``
    cells around the robot only (the rest counts as free), replanning every 10 ticks: with the
    crop's half side (0.6 Rs) it sees what the policy sees, so its label is a function of the
    observation rather than of a path through walls the policy cannot see.  0: the whole map."""
    shield: bool = False
    """Filter the actions through :class:`agents.planning.shield.SafetyShield` before the world
    applies them (a change of design on top of the paper; ``info["shielded"]`` says when it
    replaced one).  The reward is that of the filtered action, which the world carried out."""
    shield_goal_pull: float = ShieldParams.goal_pull
    """The shield's :attr:`agents.planning.shield.ShieldParams.goal_pull` (the robots' targets
    are its goals)."""
    shield_slide_ticks: int = ShieldParams.slide_ticks
    """The shield's :attr:`agents.planning.shield.ShieldParams.slide_ticks`."""
    shield_stall_ticks: int = ShieldParams.stall_ticks
    """The shield's :attr:`agents.planning.shield.ShieldParams.stall_ticks`."""
    guide_ahead: float = 0.0
    """Route guidance (a change of design on top of the paper): the observation's target is
    the point this far (px) ahead on the robot's grid path to its target
    (:meth:`agents.planning.navigation.PathNavigator.points_ahead`, on the robot's fused map),
    and the shield pulls toward that point; arrival and the rewards still use the target
    itself.  0: the observation holds the target, as in the paper."""


@dataclass(frozen=True)
class ExplEnvConfig:
    n_agents: int = 5
    difficulty: tuple[float, float] = (0.1, 0.4)
    max_ticks: int | None = None
    """Tick limit of a world episode (default: the preset's 9000)."""
    teacher: bool = False
    """Also compute a classical planner's waypoint each macro step, as an action in [-1, 1]^2
    (``teacher_action``)."""
    teacher_planner: str = "frontier"
    """That planner: ``"frontier"`` (NearestFrontierPlanner) or ``"utility"`` (the coordinated
    cost-utility UtilityPlanner), with the world's default tuning."""
    label_every: int = 0
    """With ``teacher``: also label every ``label_every``-th tick inside a macro step (the
    observation then and the teacher's action for it), collected in ``extra_labels``; 0: off.
    A macro step costs 50 ticks, so this gives behaviour cloning several labels per step."""


def sight_limited(view: MindView, half: int) -> MindView:
    """``view`` with each row's fused obstacles cleared outside the square of half side
    ``half`` cells around the robot (its own derived-data cache)."""
    h, w = view.shape
    cell = np.floor(view.pos).astype(np.int64)  # (n, 2) (col, row)
    rows = np.abs(np.arange(h)[None, :] - cell[:, 1:2]) <= half  # (n, H)
    cols = np.abs(np.arange(w)[None, :] - cell[:, 0:1]) <= half  # (n, W)
    obs = bitmaps.unpack(view.fused_obs, w) & rows[:, :, None] & cols[:, None, :]
    return replace(view, fused_obs=bitmaps.pack(obs), _cache={})


def _new_grid(preset: Preset, rng: np.random.Generator, difficulty: tuple[float, float]) -> np.ndarray:
    d = float(rng.uniform(*difficulty)) if difficulty[1] > difficulty[0] else float(difficulty[0])
    size = preset.world.size
    return mapgen.generate_map(size, d, rng, clearing_radius=int(preset.world.clearing_radius))


class _TeamVecEnv(VecEnv):
    """Shared plumbing: the world episode, the ticker, VecEnv boilerplate."""

    render_mode = None
    difficulty: tuple[float, float]
    """Map difficulty range of the worlds (the task's config, set before ``__init__`` runs)."""

    def __init__(self, preset: Preset, encoder, n_agents: int, seed: int, codec: MapCodec | None,
                 obs_bounds: tuple[np.ndarray, np.ndarray]) -> None:
        self.preset = preset
        self.builder = ObservationBuilder(encoder, preset)
        self.codec = codec if codec is not None else LosslessCodec()
        lo, hi = obs_bounds
        super().__init__(int(n_agents), gym.spaces.Box(lo, hi, dtype=np.float32),
                         gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32))
        self._seed = int(seed)
        self.episode = -1
        self._actions: np.ndarray | None = None
        self.team: EmbeddedTeam | None = None

    @property
    def current_team(self) -> EmbeddedTeam:
        """The team of the current world (between ``reset()`` and ``close()``)."""
        if self.team is None:
            raise RuntimeError("no world: call reset() first")
        return self.team

    # --- world
    def _new_world(self) -> None:
        self.episode += 1
        self.rng = world_streams(self._seed, self.episode)
        grid = _new_grid(self.preset, self.rng, self.difficulty)
        team_seed = int(self.rng.integers(0, 2**31 - 1))
        self.team = EmbeddedTeam(grid, self.preset, self.num_envs, _NoController(), self.codec, seed=team_seed)
        self.ticker = TeamTicker(self.team)
        labels, _ = ndimage.label(~self.team.forbidden)
        self.labels = labels
        self.clearance = ndimage.distance_transform_edt(~self.team.grid)

    # --- VecEnv boilerplate
    def seed(self, seed: int | None = None) -> list[int | None]:
        if seed is not None:
            self._seed = int(seed)
            self.episode = -1
        return [self._seed] * self.num_envs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2)

    def close(self) -> None:
        self.team = None

    # The N sub-environments are the robots of one world: one shared object.  Reading an
    # attribute gives each robot the shared value; writing one or calling a method acts on
    # the world once, so it must address every robot, never a subset.
    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        self._whole_team(indices, f"set_attr({attr_name!r})")
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        idx = self._whole_team(indices, f"env_method({method_name!r})")
        result = getattr(self, method_name)(*args, **kwargs)
        return [result for _ in idx]

    def _whole_team(self, indices, what: str) -> Sequence[int]:
        idx = self._get_indices(indices)
        if sorted(int(i) for i in idx) != list(range(self.num_envs)):
            raise ValueError(f"{what}: the {self.num_envs} robots share one world, so it applies to all of them "
                             f"(indices=None), not to {list(idx)}")
        return idx

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def _get_indices(self, indices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices


class NavigationVecEnv(_TeamVecEnv):
    """N robots of one world as N sub-environments of the navigation task (module docstring).

    ``encoder``: the map autoencoder (random weights are fine for tests).  ``info`` per robot
    carries ``arrived``, ``collided``, ``is_success`` at the end of a sub-episode, the reward
    ``terms`` every step, and SB3's ``terminal_observation`` / ``TimeLimit.truncated``.
    """

    def __init__(self, preset: Preset, encoder, cfg: NavEnvConfig = NavEnvConfig(), seed: int = 0,
                 codec: MapCodec | None = None) -> None:
        self.cfg = cfg
        self.difficulty = cfg.difficulty
        super().__init__(preset, encoder, cfg.n_agents, seed, codec,
                         nav_bounds(int(encoder.latent_dim), preset.mind.max_neighbours))
        tune = dict(paper_rule=True, obstacle_margin=cfg.teacher_margin)
        if cfg.teacher_sight:
            tune["replan_every"] = 10
        self.teacher = PathNavigator(NavParams.from_world(preset.world, **tune)) if cfg.teacher else None
        self.teacher_action: np.ndarray | None = None
        self.shield = SafetyShield(ShieldParams.from_world(preset.world, goal_pull=cfg.shield_goal_pull,
                                                             slide_ticks=cfg.shield_slide_ticks,
                                                             stall_ticks=cfg.shield_stall_ticks)) if cfg.shield else None
        self.guide = route_guide(preset.world) if cfg.guide_ahead > 0 else None
        self.goals: np.ndarray | None = None
        """(n, 2) px: what the observation holds as each robot's target (``guide_ahead``)."""

    def _guided(self, latents: np.ndarray) -> np.ndarray:
        """Observations for the current targets, through the route guide if there is one."""
        self.goals = self.targets if self.guide is None else self.guide.points_ahead(self.view, self.targets, self.cfg.guide_ahead)
        return self.builder.navigation(self.view, self.goals, latents)

    # --- targets
    def _draw_targets(self, which: np.ndarray) -> None:
        pos = self.current_team.state.pos
        h, w = self.current_team.grid.shape
        for i in np.flatnonzero(which):
            row, col = int(np.floor(pos[i, 1])), int(np.floor(pos[i, 0]))
            lab = self.labels[min(max(row, 0), h - 1), min(max(col, 0), w - 1)]
            cells = np.argwhere(self.labels == lab) if lab > 0 else np.argwhere(self.labels > 0)
            xy = cells[:, ::-1] + 0.5
            d = np.hypot(xy[:, 0] - pos[i, 0], xy[:, 1] - pos[i, 1])
            ok = d >= self.cfg.target_min_px
            if self.cfg.target_max_px is not None:
                ok &= d <= self.cfg.target_max_px
            if not ok.any():
                ok = d >= min(self.cfg.target_min_px, float(d.max()))
            pick = xy[ok]
            self.targets[i] = pick[int(self.rng.integers(0, len(pick)))]
        self.target_ticks[which] = 0
        self.new_target[which] = True

    def _respawn(self, which: np.ndarray) -> None:
        """Robots ``which`` (n,) bool restart at rest at random free spots of their component."""
        st = self.current_team.state
        h, w = self.current_team.grid.shape
        apart = 2.0 * self.preset.world.collision_radius + 2.0
        for i in np.flatnonzero(which):
            row, col = int(np.floor(st.pos[i, 1])), int(np.floor(st.pos[i, 0]))
            lab = self.labels[min(max(row, 0), h - 1), min(max(col, 0), w - 1)]
            ok = (self.labels == lab) if lab > 0 else (self.labels > 0)
            cells = np.argwhere(ok & (self.clearance >= self.cfg.respawn_clearance))
            if len(cells) == 0:
                cells = np.argwhere(ok)
            xy = cells[:, ::-1] + 0.5
            others = np.delete(st.pos, i, axis=0)
            if len(others):
                gap = np.hypot(xy[:, None, 0] - others[None, :, 0], xy[:, None, 1] - others[None, :, 1]).min(axis=1)
                if (gap >= apart).any():
                    xy = xy[gap >= apart]
            st.pos[i] = xy[int(self.rng.integers(0, len(xy)))]
            st.vel[i] = 0.0

    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        """Begin the next tick; returns (latents, obs) for the current targets."""
        self.view = self.ticker.begin()
        latents = self.builder.crop_latents(self.view)
        return latents, self._guided(latents)

    def _teach(self) -> None:
        if self.teacher is not None:
            view = sight_limited(self.view, self.cfg.teacher_sight) if self.cfg.teacher_sight else self.view
            accel, _ = self.teacher.accelerate(view, self.targets, self.new_target)
            a = kinematics.clip_norm(accel, self.preset.world.max_acceleration) / self.preset.world.max_acceleration
            self.teacher_action = a.astype(np.float32)
        self.new_target[:] = False

    def _start_world(self) -> np.ndarray:
        self._new_world()
        n = self.num_envs
        self.targets = self.current_team.state.pos.copy()
        self.target_ticks = np.zeros(n, dtype=np.int64)
        self.new_target = np.zeros(n, dtype=bool)
        self._draw_targets(np.ones(n, dtype=bool))
        if self.teacher is not None:
            self.teacher.reset(self.current_team.ids, 0)
        if self.shield is not None:
            self.shield.reset()
        if self.guide is not None:
            self.guide.reset(self.current_team.ids, 0)
        _, obs = self._observe()
        self._teach()
        return obs

    def reset(self) -> np.ndarray:
        obs = self._start_world()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_wait(self):
        w = self.preset.world
        n = self.num_envs
        accel = scale_action(self._actions, w.max_acceleration)
        shielded = np.zeros(n, dtype=bool)
        if self.shield is not None:
            accel, shielded = self.shield.filter(self.view, accel, goals=self.goals)
        prev = self.team.state.pos.copy()
        res = self.ticker.end(accel, self.targets)
        pos, vel = res.state.pos, res.state.vel
        self.target_ticks += 1
        predicted = rewards.collision_now(pos, vel, self.team.forbidden, w.dt, w.collision_radius)
        collided = res.obstacle_hit | res.robot_hit | predicted
        moving = np.hypot(vel[:, 0], vel[:, 1]) > 0.0
        pred_obstacle = predicted & moving & kinematics.in_forbidden(self.team.forbidden, pos + vel * w.dt)
        t_coll = rewards.time_to_collision(pos, vel, self.team.forbidden, w.dt, w.collision_radius)
        rew, terms = rewards.navigation_reward(prev, pos, vel, self.targets, collided, t_coll)
        arrived = terms["arrived"]
        terminated = arrived | (collided & self.cfg.end_on_collision)
        timeout = ~terminated & (self.target_ticks >= self.cfg.target_timeout)
        world_over = self.team.tick >= self.cfg.world_ticks
        truncated = timeout | (~terminated & world_over)
        dones = terminated | truncated | world_over
        infos: list[dict[str, Any]] = [
            {"terms": {k: float(v[i]) for k, v in terms.items()}, "world_hit": bool(res.obstacle_hit[i] | res.robot_hit[i]),
             "shielded": bool(shielded[i])}
            for i in range(n)
        ]
        respawn = terminated & ~arrived if self.cfg.respawn and not world_over else np.zeros(n, dtype=bool)
        if respawn.any():
            self._respawn(respawn)
        latents, obs = self._observe()
        if dones.any():
            for i in np.flatnonzero(dones):
                infos[i].update(terminal_observation=obs[i].copy(), **{"TimeLimit.truncated": bool(truncated[i])},
                                arrived=bool(arrived[i]), collided=bool(collided[i]), is_success=bool(arrived[i]),
                                world_collision=bool(res.obstacle_hit[i] | res.robot_hit[i]),
                                ticks=int(self.target_ticks[i]), respawned=bool(respawn[i]), world_over=bool(world_over),
                                collision_kind=_collision_kind(res, pred_obstacle, predicted, i))
            if world_over:
                obs = self._start_world()
            else:
                self._draw_targets(dones)
                obs = self._guided(latents)
                self._teach()
        else:
            self._teach()
        return obs, rew.astype(np.float32), dones, infos


class ExplorationVecEnv(_TeamVecEnv):
    """N robots of one world as N sub-environments of the exploration task (module docstring).

    ``navigator``: a frozen low-level :class:`agents.types.Navigator` (e.g.
    :class:`policies.controllers.LearnedNavigator`); None -> the classical PathNavigator.
    """

    def __init__(self, preset: Preset, encoder, cfg: ExplEnvConfig = ExplEnvConfig(), seed: int = 0,
                 codec: MapCodec | None = None, navigator=None) -> None:
        self.cfg = cfg
        self.difficulty = cfg.difficulty
        super().__init__(preset, encoder, cfg.n_agents, seed, codec,
                         expl_bounds(int(encoder.latent_dim), preset.mind.max_neighbours))
        self.navigator_name = "classical PathNavigator" if navigator is None else type(navigator).__name__
        self.navigator = navigator if navigator is not None else PathNavigator(NavParams.from_world(preset.world))
        self.max_ticks = int(cfg.max_ticks or preset.episode.max_steps)
        self.teacher = make_planner(cfg.teacher_planner, preset.world) if cfg.teacher else None
        self.teacher_action: np.ndarray | None = None
        self.extra_labels: list[tuple[np.ndarray, np.ndarray]] = []
        """(obs (n, D), teacher action (n, 2)) pairs from inside macro steps (``label_every``)."""

    def _teach(self) -> None:
        """The teacher's waypoint for the current view, as the action that picks it."""
        if self.teacher is not None:
            h, w = self.current_team.grid.shape
            wp = self.teacher.choose(self.view, np.ones(self.num_envs, dtype=bool))
            a = 2.0 * np.asarray(wp, dtype=np.float64) / np.array([w - 1.0, h - 1.0]) - 1.0
            self.teacher_action = np.clip(a, -1.0, 1.0).astype(np.float32)

    def _self_fraction(self) -> np.ndarray:
        team = self.current_team
        return bitmaps.popcount(team.minds.self_exp, axis=(1, 2)) / float(team.grid.size)

    def _start_world(self) -> np.ndarray:
        self._new_world()
        team = self.current_team
        self.navigator.reset(team.ids, int(team.seed))
        if self.teacher is not None:
            self.teacher.reset(team.ids, int(team.seed))
        self.waypoints = team.state.pos.copy()
        self.view = self.ticker.begin()
        self._teach()
        return self.builder.exploration(self.view)

    def reset(self) -> np.ndarray:
        obs = self._start_world()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_wait(self):
        n = self.num_envs
        h, w = self.team.grid.shape
        a = np.clip(self._actions, -1.0, 1.0)
        self.waypoints = (a + 1.0) / 2.0 * np.array([w - 1.0, h - 1.0])
        start_pos = self.view.pos.copy()
        self_prev = self._self_fraction()
        new = np.ones(n, dtype=bool)
        ep = self.preset.episode
        every = int(self.cfg.label_every) if self.teacher is not None else 0
        for k in range(ep.macro_step):
            accel, _stuck = self.navigator.accelerate(self.view, self.waypoints, new)
            new[:] = False
            self.ticker.end(accel, self.waypoints)
            self.view = self.ticker.begin()
            if self.team.coverage >= ep.stop_coverage or self.team.tick >= self.max_ticks:
                break
            if every and (k + 1) % every == 0 and k + 1 < ep.macro_step:
                self._teach()
                self.extra_labels.append((self.builder.exploration(self.view), self.teacher_action.copy()))
        f_exp = self.team.coverage
        terminated = f_exp >= ep.stop_coverage
        done = terminated or self.team.tick >= self.max_ticks
        rew, terms = rewards.exploration_reward(f_exp, self_prev, self._self_fraction(), start_pos, self.waypoints, done)
        obs = self.builder.exploration(self.view)
        infos = [{"terms": {k: float(v[i]) for k, v in terms.items()}, "coverage": f_exp, "navigator": self.navigator_name}
                 for i in range(n)]
        dones = np.full(n, done)
        if done:
            for i in range(n):
                infos[i].update(terminal_observation=obs[i].copy(), **{"TimeLimit.truncated": not terminated},
                                is_success=bool(terminated), ticks=int(self.team.tick))
            obs = self._start_world()
        else:
            self._teach()
        return obs, rew.astype(np.float32), dones, infos


class ScaledReward(VecEnvWrapper):
    """Rewards times ``scale`` (what the learner's replay buffer sees); observations, dones,
    infos and attributes such as ``teacher_action`` pass through unchanged."""

    def __init__(self, venv: VecEnv, scale: float) -> None:
        super().__init__(venv)
        self.scale = float(scale)

    def reset(self) -> VecEnvObs:
        return self.venv.reset()

    def step_wait(self):
        obs, rew, dones, infos = self.venv.step_wait()
        return obs, (np.asarray(rew) * self.scale).astype(np.float32), dones, infos
