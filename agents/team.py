"""The embedded runtime: N robots' minds against the world in one process, batched.

One tick (docs/design.md "One clock"): the world senses -> every robot reads its inputs for tick k
(state, sensor patch, radio deliveries due at k) -> every robot returns an acceleration and a
share message -> the world integrates -> the radio schedules deliveries for k + 1 + latency.

The team holds the ground truth (the world); the minds only get what a robot would.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from sim import kinematics, metrics, sensing
from sim.config import Preset
from sim.radio import LinkFaults, RadioModel
from sim.spawn import SpawnConfig, start_positions

from . import bitmaps
from .mind import Minds
from .types import Controller, MapCodec, MindView, SensedRobots, SensorPatches, ShareMessage

__all__ = ["EmbeddedTeam", "Frame", "TickInputs", "run_seeds"]


def run_seeds(seed: int) -> dict[str, np.random.SeedSequence]:
    """The named random streams of a run, all derived from one seed (both runtimes).

    ``sensor`` keys the imperfect sensors' draws (:func:`sim.sensing.cell_uniforms`); the
    children of ``SeedSequence.spawn`` are numbered, so adding it left the others unchanged."""
    root = np.random.SeedSequence(int(seed))
    spawn, radio, world, sensor = root.spawn(4)
    return {"spawn": spawn, "radio": radio, "world": world, "sensor": sensor}


@dataclass
class Frame:
    """A snapshot for the animation: what the team knew at one tick.

    ``explored``: (H, W) bool collective fused exploration; ``pos``: (N, 2); ``targets``:
    (N, 2); ``robot_maps``: the watched robot's (fused_obs, fused_exp, self_obs, self_exp).
    """

    tick: int
    explored: np.ndarray
    pos: np.ndarray
    targets: np.ndarray
    robot_maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class TickInputs:
    """What robot row i reads at tick k (also what an agent process records per tick)."""

    tick: int
    pos: np.ndarray
    vel: np.ndarray
    patches: SensorPatches
    deliveries: list[list[ShareMessage]]


@dataclass
class EmbeddedTeam:
    """N robots exploring ``grid`` (H, W) bool, True = obstacle.

    ``controller``: anything with ``reset(ids, seed)`` and ``act(view) -> (accel, targets)``
    (see :class:`agents.planning.controller.HierarchicalController`).
    ``codec``: how self maps travel on the radio.  ``watch``: robot whose maps are recorded
    in frames.  ``frame_every``: ticks between frames (0: none).  ``spawn``: where the robots
    start (:class:`sim.spawn.SpawnConfig`; default the centre clearing), drawn from the run's
    ``spawn`` stream; an impossible one raises :class:`sim.spawn.SpawnError` here, before tick 0.
    ``fault_schedule``: tick -> the radio faults in force from that tick on, set just before
    the radio schedules the messages sent at that tick (as the distributed radio does);
    ``faults_applied`` lists ``(tick, radio totals just before)`` for each one set.
    """

    grid: np.ndarray
    preset: Preset
    n_agents: int
    controller: Controller
    codec: MapCodec
    seed: int = 0
    frame_every: int = 0
    watch: int = 0
    on_inputs: Callable[[TickInputs], None] | None = None
    spawn: SpawnConfig = SpawnConfig()
    fault_schedule: Mapping[int, LinkFaults] | None = None
    frames: list[Frame] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        if self.n_agents < 1:
            raise ValueError(f"need at least one robot, got {self.n_agents}")
        self.grid = np.asarray(self.grid, dtype=bool)
        if self.grid.ndim != 2:
            raise ValueError(f"grid must be 2-D, got shape {self.grid.shape}")
        self.reset()

    # ------------------------------------------------------------------ setup
    def reset(self) -> None:
        cfg = self.preset
        streams = run_seeds(self.seed)
        self._sensor_seed = streams["sensor"]
        self.ids = np.arange(self.n_agents, dtype=np.int64)
        self.forbidden = kinematics.forbidden_grid(self.grid, cfg.world.collision_radius)
        pos = start_positions(self.spawn, self.n_agents, self.grid, cfg.world, np.random.default_rng(streams["spawn"]),
                              forbidden=self.forbidden)
        self.state = kinematics.RobotState.at_rest(pos)
        self.radio = RadioModel(self.n_agents, cfg.radio, cfg.radio_range, streams["radio"], dt=cfg.world.dt)
        self.faults_applied: list[tuple[int, dict[str, int]]] = []
        self.minds = Minds(self.ids, self.n_agents, self.grid.shape, cfg.mind, self.codec, comm_range=None)
        self.controller.reset(self.ids, int(self.seed))
        self.targets = pos.copy()
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self.tick = 0
        self.recorder = metrics.EpisodeRecorder(self.n_agents, cfg.world.dt, horizon_s=cfg.episode.max_steps * cfg.world.dt)
        self.coverage = 0.0
        self.frames = []

    # ------------------------------------------------------------------ loop
    def step(self) -> dict[str, float]:
        """Advance one tick; returns this tick's record (tick, coverage)."""
        view = self.begin_tick()
        accel, targets = self.controller.act(view)
        self.end_tick(accel, targets)
        return {"tick": view.tick, "coverage": self.coverage}

    def begin_tick(self) -> MindView:
        """First half of tick k: the world senses, every robot reads its inputs (state,
        sensor patch, radio deliveries due at k), Algorithm 2 and fusion -> the view a
        controller acts on.  Training environments call this, act, then :meth:`end_tick`."""
        cfg, k = self.preset, self.tick
        pos, vel = self.state.pos.copy(), self.state.vel.copy()
        seen = sensing.observe(self.grid, pos, vel, cfg.world, k, self._sensor_seed)
        robots = None if seen.robots is None else SensedRobots(*seen.robots)
        patches = SensorPatches(seen.origin, seen.sensed, seen.obstacles, robots)
        inbox = self._inbox(k)
        if self.on_inputs is not None:
            self.on_inputs(TickInputs(k, pos, vel, patches, inbox))
        self.minds.sense(patches)
        nbrs = self.minds.integrate(k, pos, inbox)
        self._pending = (pos, vel)
        return self.minds.view(k, pos, vel, nbrs)

    def end_tick(self, accel: np.ndarray, targets: np.ndarray) -> kinematics.StepResult:
        """Second half of tick k: share messages out, the world integrates ``accel`` (N, 2)
        px/s^2, the radio schedules deliveries, coverage and metrics are recorded."""
        if self._pending is None:
            raise RuntimeError("end_tick() without begin_tick()")
        (pos, vel), self._pending = self._pending, None
        cfg, k = self.preset, self.tick
        self.targets = np.asarray(targets, dtype=np.float64)
        messages = self.minds.share(k, pos, vel, self.targets, encode=self._audible(pos))
        # Setpoints travel as MAVLink float32 in the distributed runtime; rounding them here
        # too makes both runtimes integrate identical commands (bit-for-bit equivalence).
        accel = np.asarray(accel, dtype=np.float64).astype(np.float32).astype(np.float64)
        result = kinematics.step(self.state, accel, self.grid, cfg.world, self.forbidden)
        self.state = result.state
        if self.fault_schedule is not None and k in self.fault_schedule:
            self.faults_applied.append((k, self.radio.totals()))
            self.radio.set_faults(self.fault_schedule[k])
        self._broadcast(k, messages, pos)
        # Collective coverage = union of what the robots really sensed (their self maps).
        # With the lossless codec it equals the paper's union of fused maps; with latents it
        # does not count decoding artefacts as explored, and the sim process can compute it.
        union = np.bitwise_or.reduce(self.minds.self_exp, axis=0)
        self.coverage = float(bitmaps.popcount(union)) / self.grid.size
        self.recorder.record(self.coverage, result.moved, result.obstacle_hit, result.robot_hit,
                             bytes_sent=sum(self._message_bytes(m) for m in messages))
        if self.frame_every and k % self.frame_every == 0:
            self._snapshot(bitmaps.unpack(union, self.grid.shape[1]))
        self.tick += 1
        return result

    def _audible(self, pos: np.ndarray) -> np.ndarray | None:
        """(N,) bool: robots that some other robot is within radio range of (a superset of
        those whose message the radio can deliver).  Only codecs whose payload size does not
        depend on the map (latents, with ``payload_nbytes()``) skip the others, so bytes-sent
        figures stay exact."""
        if not callable(getattr(self.codec, "payload_nbytes", None)):
            return None
        d = pos[:, None, :] - pos[None, :, :]
        near = (d[..., 0] ** 2 + d[..., 1] ** 2) <= self.preset.radio_range ** 2
        np.fill_diagonal(near, False)
        return near.any(axis=1)

    def _message_bytes(self, m: ShareMessage) -> int:
        if m.obstacles is None:  # not encoded (nobody in range): same size as any latent
            return 8 + 8 + 6 * 8 + 2 * int(self.codec.payload_nbytes())
        return m.payload_bytes()

    def _broadcast(self, tick: int, messages: list[ShareMessage], pos: np.ndarray) -> None:
        """Hand this tick's share messages to the radio (true positions at send time)."""
        # The message itself rides along as a third, opaque payload: the radio only noises
        # float vectors, so the header reaches the receiver unchanged.
        self.radio.schedule(tick, [m.sender for m in messages], pos, [[m.obstacles, m.explored, m] for m in messages],
                            sizes=[self._message_bytes(m) for m in messages])

    def _inbox(self, tick: int) -> list[list[ShareMessage]]:
        """Messages delivered at ``tick``, per robot, with the radio's (noisy) payloads."""
        due = self.radio.pop_due(tick)
        inbox: list[list[ShareMessage]] = [[] for _ in self.ids]
        for receiver, deliveries in due.items():
            for d in deliveries:
                msg = d.payloads[2]
                if d.payloads[0] is msg.obstacles and d.payloads[1] is msg.explored:
                    inbox[receiver].append(msg)  # payloads as sent (bytes always are): no copy per delivery
                else:
                    inbox[receiver].append(replace(msg, obstacles=d.payloads[0], explored=d.payloads[1]))
        return inbox

    def frame(self, watch: int | None = None, explored: np.ndarray | None = None) -> Frame:
        """What the team knows now: ``explored`` (H, W) bool (default: the union of the robots'
        self exploration maps, the collective coverage), positions, targets, and robot
        ``watch``'s four maps (default: the team's ``watch``)."""
        w = self.grid.shape[1]
        if explored is None:
            explored = bitmaps.unpack(np.bitwise_or.reduce(self.minds.self_exp, axis=0), w)
        i = int(np.clip(self.watch if watch is None else watch, 0, self.n_agents - 1))
        m = self.minds
        maps = (bitmaps.unpack(m.fused_obs[i], w), bitmaps.unpack(m.fused_exp[i], w), bitmaps.unpack(m.self_obs[i], w),
                bitmaps.unpack(m.self_exp[i], w))
        return Frame(self.tick, explored, self.state.pos.copy(), self.targets.copy(), maps)

    def _snapshot(self, explored: np.ndarray) -> None:
        self.frames.append(self.frame(explored=explored))

    def done(self) -> bool:
        ep = self.preset.episode
        return self.tick >= ep.max_steps or self.coverage >= ep.stop_coverage

    def run(self, max_steps: int | None = None, progress: Callable[[int, float], None] | None = None) -> dict:
        """Run until the stop coverage or ``max_steps`` (default: the preset's limit)."""
        limit = self.preset.episode.max_steps if max_steps is None else int(max_steps)
        while self.tick < limit and self.coverage < self.preset.episode.stop_coverage:
            rec = self.step()
            if progress is not None:
                progress(self.tick, rec["coverage"])
        if self.frame_every:
            self._snapshot(bitmaps.unpack(np.bitwise_or.reduce(self.minds.fused_exp, axis=0), self.grid.shape[1]))
        return self.summary()

    def summary(self) -> dict:
        """The episode's metrics (JSON-serialisable), including map accuracy."""
        w = self.grid.shape[1]
        obs = bitmaps.unpack(np.bitwise_or.reduce(self.minds.fused_obs, axis=0), w)
        exp = bitmaps.unpack(np.bitwise_or.reduce(self.minds.fused_exp, axis=0), w)
        self_exp = bitmaps.unpack(self.minds.self_exp, w)
        out = self.recorder.summary(ground=self.grid, obstacles=obs, explored=exp, self_exp=self_exp)
        out["rejected_messages"] = int(sum(self.minds.rejected.values()))
        out["radio"] = self.radio.totals()
        assert self.state.rejected_commands is not None
        out["rejected_commands"] = int(self.state.rejected_commands.sum())
        return out
