"""Robot K's row of the embedded team loop, as the agent process runs it (:class:`AgentCore`),
and what it decides per tick (:class:`StepOutput`).  Pure and deterministic: no I/O."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.mind import Minds
from agents.types import ShareMessage

from ..scenario import Scenario, make_codec, make_controller
from ..wire.rejects import RejectCounter
from ..wire.sensor import SensorFrame, decode_sensor
from ..wire.share import decode_bundle
from .agent_checkpoint import Checkpoint, CheckpointError, restart_seed
from .common import grid_shape

__all__ = ["AgentCore", "StepOutput"]


@dataclass
class StepOutput:
    """What robot K decided at ``tick``: the controller's ``accel``, the setpoint ``sent``
    (float64 of float32, zero when not finite), its ``target`` and its share message."""

    tick: int
    accel: np.ndarray
    sent: np.ndarray
    target: np.ndarray
    share: ShareMessage
    nonfinite: bool


class AgentCore:
    """Robot ``robot``'s mind + controller for scenario ``sc`` (pure, deterministic)."""

    def __init__(self, sc: Scenario, robot: int, codec=None, controller=None,
                 shape: tuple[int, int] | None = None) -> None:
        self.sc = sc
        self.robot = int(robot)
        if not 0 <= self.robot < sc.n_agents:
            raise ValueError(f"robot {robot} is not in a team of {sc.n_agents}")
        h, w = shape if shape is not None else grid_shape(sc)
        self.shape = (h, w)
        self.codec = codec if codec is not None else make_codec(sc)
        self.controller = controller if controller is not None else make_controller(sc)
        ids = np.array([self.robot], dtype=np.int64)
        self.minds = Minds(ids, sc.n_agents, self.shape, sc.preset.mind, self.codec, comm_range=None)
        self.controller.reset(ids, int(sc.seed))
        self.window = 2 * int(np.ceil(sc.preset.world.sensing_radius)) + 1
        self.robot_sensing = bool(sc.preset.world.robot_sensing)
        """Whether this run's sensor frames carry the sensed robots (a frame that disagrees is rejected)."""
        self.nonfinite = 0

    def step(self, frame: SensorFrame, deliveries: list[ShareMessage]) -> StepOutput:
        if frame.robot != self.robot:
            raise ValueError(f"sensor frame of robot {frame.robot} given to robot {self.robot}")
        k = int(frame.tick)
        pos, vel = frame.pos.reshape(1, 2), frame.vel.reshape(1, 2)
        minds = self.minds
        minds.sense(frame.patch)
        nbrs = minds.integrate(k, pos, [list(deliveries)])
        view = minds.view(k, pos, vel, nbrs)
        accel, targets = self.controller.act(view)
        targets = np.asarray(targets, dtype=np.float64).reshape(1, 2)
        share = minds.share(k, pos, vel, targets)[0]
        accel = np.asarray(accel, dtype=np.float64).reshape(1, 2)[0]
        sent = accel.astype(np.float32).astype(np.float64)
        bad = not np.isfinite(sent).all()
        if bad:
            self.nonfinite += 1
            sent = np.zeros(2)
        return StepOutput(k, accel, sent, targets[0].copy(), share, bad)

    def warm_up(self) -> None:
        """Pay one-time costs (the fusion program is built on first use) before the run, on a
        scratch mind: the first tick then costs what every tick costs."""
        scratch = Minds(self.minds.ids, self.sc.n_agents, self.shape, self.sc.preset.mind, self.codec, comm_range=None)
        scratch.integrate(0, np.zeros((1, 2)), [[]])
        scratch.share(0, np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)))

    def decode_inputs(self, sensor: bytes, bundles: list[bytes], rejects: RejectCounter | None = None):
        """Decode one tick's raw inputs as the node does (WireError on a bad one)."""
        frame = decode_sensor(sensor, expect_id=self.robot, window=self.window, expect_robots=self.robot_sensing)
        msgs: list[ShareMessage] = []
        for raw in bundles:
            msgs.extend(decode_bundle(raw, expect_id=self.robot).messages)
        return frame, msgs

    def state_dict(self) -> dict[str, np.ndarray]:
        return self.minds.state_dict()

    def restore(self, ckpt: Checkpoint) -> None:
        """Continue from checkpoint ``ckpt`` (a restarted process): its maps and radio memory
        into the mind (ValueError, mind untouched, when they do not fit), and the controller
        reset again with :func:`restart_seed` of the run seed, this robot and the restored
        tick (deterministic: replaying the same checkpoint draws the same numbers)."""
        if ckpt.robot != self.robot:
            raise CheckpointError(f"checkpoint is robot {ckpt.robot}'s, not robot {self.robot}'s")
        self.minds.load_state_dict(ckpt.state)
        self.controller.reset(self.minds.ids, restart_seed(int(self.sc.seed), self.robot, ckpt.tick))
        self.nonfinite = int(ckpt.counters.get("nonfinite_setpoints", self.nonfinite))
        self.minds.rejected.clear()
        self.minds.rejected.update({str(k): int(v) for k, v in ckpt.counters.get("mind_rejected", {}).items()})
