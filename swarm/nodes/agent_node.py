"""``swarm agent --id K``: one robot's mind and controller as its own process.

:class:`AgentCore` is robot K's row of :meth:`agents.team.EmbeddedTeam.step`: a
:class:`agents.mind.Minds` batch of one and the scenario's controller reset for ``[K]`` with
the run seed, fed per tick with its sensor frame (exact float64 state from the msgpack frame,
never the float32 MAVLink one) and the radio's deliveries due at that tick:
``sense -> integrate -> view -> controller.act -> share``.  Its setpoint is the controller's
acceleration rounded to float32 (a non-finite one is sent as zero and counted, as the world
would reject it).

The node (:func:`run_agent`): lockstep, it acts on its newest sensor frame of tick k once the
radio bundle of k is in (every bundle of a tick <= k not yet used is delivered with it);
real time, it acts on the newest frame at once with the bundles that have arrived.  It
publishes its share message on ``radio/tx/K`` and a signed SET_POSITION_TARGET_LOCAL_NED (and a
HEARTBEAT every 10 ticks) on ``robot/K/mavlink/up``.  Every input is validated by the
wire / MAVLink decoders: a malformed one is dropped, counted per kind, logged once.
At the end (``ctl/run`` stop, the sim gone, SIGTERM) it writes ``nodes/agent-K.npz`` (its
final maps, :meth:`Minds.state_dict`, plus targets per tick and frame snapshots) and
``nodes/agent-K.json`` (counters).

``--record`` appends every tick's inputs (the raw sensor frame and bundles) and outputs to
``nodes/agent-K.rec``; :func:`replay` re-runs the mind offline from it and checks it gives the
same outputs (:func:`verify_recording`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import msgpack
import numpy as np

from agents.mind import Minds
from agents.types import ShareMessage

from ..keystore import KeyStore, KeyStoreError
from ..mavlink import MavlinkEncoder, MavlinkParser, PositionReport
from ..scenario import Scenario, make_codec, make_controller
from ..transport import AliveEvent, Received
from ..wire import (
    RejectCounter, RunCommand, SensorFrame, WireError, decode_bundle, decode_control, decode_sensor, encode_share,
)
from .common import thread_cpu, STOP, NodeOptions, NodeShell, grid_shape, load_scenario, results_dir, write_json

__all__ = ["AgentCore", "StepOutput", "Recorder", "read_recording", "replay", "verify_recording", "run_agent",
           "HEARTBEAT_EVERY"]

HEARTBEAT_EVERY = 10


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
                 shape: Optional[tuple[int, int]] = None) -> None:
        self.sc = sc
        self.robot = int(robot)
        if not 0 <= self.robot < sc.n_agents:
            raise ValueError(f"robot {robot} is not in a team of {sc.n_agents}")
        self.shape = tuple(shape) if shape is not None else grid_shape(sc)
        self.codec = codec if codec is not None else make_codec(sc)
        self.controller = controller if controller is not None else make_controller(sc)
        ids = np.array([self.robot], dtype=np.int64)
        self.minds = Minds(ids, sc.n_agents, self.shape, sc.preset.mind, self.codec, comm_range=None)
        self.controller.reset(ids, int(sc.seed))
        self.window = 2 * int(np.ceil(sc.preset.world.sensing_radius)) + 1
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

    def decode_inputs(self, sensor: bytes, bundles: list[bytes], rejects: Optional[RejectCounter] = None):
        """Decode one tick's raw inputs as the node does (WireError on a bad one)."""
        frame = decode_sensor(sensor, expect_id=self.robot, window=self.window)
        msgs: list[ShareMessage] = []
        for raw in bundles:
            msgs.extend(decode_bundle(raw, expect_id=self.robot).messages)
        return frame, msgs

    def state_dict(self) -> dict[str, np.ndarray]:
        return self.minds.state_dict()


# ----------------------------------------------------------------------------------------------
# recording and replay


class Recorder:
    """Appends one msgpack record per tick to ``path`` (a header record first)."""

    def __init__(self, path: Path, core: AgentCore) -> None:
        self.path = Path(path)
        self.fh = open(self.path, "wb")
        self._write({"v": 1, "t": "agent_recording", "robot": core.robot, "scenario": core.sc.to_dict(),
                     "shape": list(core.shape)})

    def _write(self, obj: dict) -> None:
        self.fh.write(msgpack.packb(obj, use_bin_type=True))

    def tick(self, sensor: bytes, bundles: list[bytes], out: StepOutput, share: bytes) -> None:
        self._write({"tick": out.tick, "sensor": sensor, "rx": list(bundles),
                     "sent": out.sent.astype("<f8").tobytes(), "target": out.target.astype("<f8").tobytes(),
                     "share": share})
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


def read_recording(path: Path) -> tuple[dict, Iterator[dict]]:
    """(header, iterator over tick records) of a recording; a record cut off by a crash ends it."""
    fh = open(path, "rb")
    unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=64 * 1024 * 1024)
    try:
        header = next(unpacker)
    except StopIteration:
        fh.close()
        raise ValueError(f"{path} is empty") from None
    if not isinstance(header, dict) or header.get("t") != "agent_recording":
        fh.close()
        raise ValueError(f"{path} is not an agent recording")

    def records() -> Iterator[dict]:
        try:
            for rec in unpacker:
                yield rec
        except (msgpack.OutOfData, ValueError):
            return
        finally:
            fh.close()

    return header, records()


@dataclass
class ReplayResult:
    robot: int
    ticks: list[int] = field(default_factory=list)
    outputs: list[StepOutput] = field(default_factory=list)
    mismatches: list[tuple[int, str]] = field(default_factory=list)
    core: Optional[AgentCore] = None


def replay(path: Path, scenario: Optional[Scenario] = None, controller=None, codec=None) -> ReplayResult:
    """Re-run a robot's mind offline from its recording; compares every output (setpoint,
    target, share message bytes) with what the process sent and lists the mismatches.
    ``scenario`` defaults to the one stored in the recording; pass ``controller`` to debug a
    changed one against the same inputs."""
    from ..scenario import Scenario as _Sc

    header, records = read_recording(path)
    sc = scenario if scenario is not None else _Sc.from_dict(header["scenario"])
    core = AgentCore(sc, header["robot"], codec=codec, controller=controller, shape=tuple(header["shape"]))
    result = ReplayResult(robot=core.robot, core=core)
    for rec in records:
        frame, msgs = core.decode_inputs(rec["sensor"], rec["rx"])
        out = core.step(frame, msgs)
        result.ticks.append(out.tick)
        result.outputs.append(out)
        if out.sent.astype("<f8").tobytes() != rec["sent"]:
            result.mismatches.append((out.tick, "setpoint"))
        if out.target.astype("<f8").tobytes() != rec["target"]:
            result.mismatches.append((out.tick, "target"))
        if encode_share(out.share) != rec["share"]:
            result.mismatches.append((out.tick, "share"))
    return result


def verify_recording(path: Path) -> ReplayResult:
    """:func:`replay` that raises AssertionError on the first mismatch."""
    result = replay(path)
    if result.mismatches:
        raise AssertionError(f"replay of {path} differs at {result.mismatches[:5]}")
    return result


# ----------------------------------------------------------------------------------------------
# the node


class _Agent:
    def __init__(self, opts: NodeOptions, shell: NodeShell, core: AgentCore, key: bytes, log,
                 record: bool = False, snapshot_every: int = 0) -> None:
        self.opts, self.shell, self.core, self.log = opts, shell, core, log
        k = self.k = shell.keys
        r = self.robot = core.robot
        self.rejects = RejectCounter(f"agent{r}", log)
        self.encoder = MavlinkEncoder(r, "robot", key=key)
        self.down_parser = MavlinkParser(r, "sim", key=key, counter=self.rejects)
        self.sensor_key, self.rx_key, self.down_key = k.sensor(r), k.radio_rx(r), k.mavlink_down(r)
        self.up_key, self.tx_key = k.mavlink_up(r), k.radio_tx(r)
        self.sim_alive_key, self.radio_alive_key = k.alive_service("sim"), k.alive_service("radio")
        self.sensors: dict[int, tuple[bytes, SensorFrame, float]] = {}
        self.bundles: dict[int, tuple[bytes, list[ShareMessage]]] = {}
        self.done_tick = -1
        self.sim_alive = self.sim_seen = False
        self.radio_alive = False
        self.stop: Optional[str] = None
        self.counts = {"ticks": 0, "skipped_frames": 0, "stale_frames": 0, "stale_bundles": 0, "missing_bundles": 0,
                       "positions": 0, "heartbeats": 0}
        self.ticks: list[int] = []
        self.targets: list[np.ndarray] = []
        self.sent: list[np.ndarray] = []
        self.snapshot_every = int(snapshot_every)
        self.snap_ticks: list[int] = []
        self.snaps: list[np.ndarray] = []
        self.recorder = Recorder(results_dir(opts.run_dir) / f"agent-{r}.rec", core) if record else None
        self.step_s = 0.0
        self.cpu0: Optional[float] = None

    def handle(self, item) -> None:
        if item is STOP:
            self.stop = self.stop or "terminated"
            return
        if isinstance(item, AliveEvent):
            if item.key == self.sim_alive_key:
                self.sim_alive = item.alive
                self.sim_seen |= item.alive
                if not item.alive and self.stop is None:
                    self.log.warning("the sim vanished: stopping")
                    self.stop = "sim_lost"
            elif item.key == self.radio_alive_key:
                self.radio_alive = item.alive
            return
        if not isinstance(item, Received):
            return
        key = item.key
        if key == self.sensor_key:
            try:
                frame = decode_sensor(item.payload, expect_id=self.robot, window=self.core.window)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if frame.tick <= self.done_tick or frame.tick in self.sensors:
                self.counts["stale_frames"] += 1
                return
            self.sensors[frame.tick] = (item.payload, frame, time.monotonic())
        elif key == self.rx_key:
            try:
                bundle = decode_bundle(item.payload, expect_id=self.robot)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if bundle.tick <= self.done_tick or bundle.tick in self.bundles:
                self.counts["stale_bundles"] += 1
                return
            self.bundles[bundle.tick] = (item.payload, bundle.messages)
        elif key == self.down_key:
            for msg in self.down_parser.parse(item.payload):
                self.counts["positions" if isinstance(msg, PositionReport) else "heartbeats"] += 1
        elif key == self.k.run:
            try:
                cmd = decode_control(item.payload)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if isinstance(cmd, RunCommand) and cmd.op == "stop":
                self.stop = self.stop or ("terminated" if cmd.reason == "terminated" else "stopped")

    def ready_tick(self) -> tuple[Optional[int], Optional[float]]:
        """(tick to act on now, None) or (None, seconds to wait for its bundle)."""
        if not self.sensors:
            return None, None
        s = max(self.sensors)
        if self.opts.clock == "realtime" or s in self.bundles or not self.radio_alive:
            return s, None
        if self.opts.deadline is None:
            return None, None
        left = self.sensors[s][2] + self.opts.deadline - time.monotonic()
        if left <= 0:
            self.counts["missing_bundles"] += 1
            return s, None
        return None, left

    def act(self, s: int) -> None:
        if self.cpu0 is None:
            self.cpu0 = sum(os.times()[:2])
        raw, frame, _ = self.sensors.pop(s)
        self.counts["skipped_frames"] += sum(1 for t in self.sensors if t < s)
        self.sensors = {t: v for t, v in self.sensors.items() if t > s}
        use = sorted(t for t in self.bundles if t <= s)
        raws, msgs = [], []
        for t in use:
            b_raw, b_msgs = self.bundles.pop(t)
            raws.append(b_raw)
            msgs.extend(b_msgs)
        t0 = time.perf_counter()
        out = self.core.step(frame, msgs)
        share = encode_share(out.share)
        # signing timestamps must increase along the payload: heartbeat first, then the setpoint
        beat = self.encoder.heartbeat(s) if s % HEARTBEAT_EVERY == 0 else b""
        frame_up = beat + self.encoder.setpoint(s, out.sent)
        self.shell.put(self.tx_key, share)
        self.shell.put(self.up_key, frame_up)
        self.step_s += time.perf_counter() - t0
        self.done_tick = s
        self.counts["ticks"] += 1
        self.ticks.append(s)
        self.targets.append(out.target)
        self.sent.append(out.sent)
        if self.recorder is not None:
            self.recorder.tick(raw, raws, out, share)
        if self.snapshot_every and s % self.snapshot_every == 0:
            m = self.core.minds
            self.snap_ticks.append(s)
            self.snaps.append(np.stack([m.fused_obs[0], m.fused_exp[0], m.self_obs[0], m.self_exp[0]]))

    async def run(self) -> str:
        while self.stop is None:
            s, wait = self.ready_tick()
            if s is not None:
                self.act(s)
                continue
            item = await self.shell.next(wait)  # None: until something arrives (STOP included)
            if item is not None:
                self.handle(item)
        return self.stop

    def write(self, status: str) -> None:
        out = results_dir(self.opts.run_dir)
        r = self.robot
        arrays = dict(self.core.state_dict())
        arrays["ticks"] = np.asarray(self.ticks, np.int64)
        arrays["targets"] = np.asarray(self.targets, np.float64).reshape(-1, 2)
        arrays["sent"] = np.asarray(self.sent, np.float64).reshape(-1, 2)
        arrays["snap_ticks"] = np.asarray(self.snap_ticks, np.int64)
        if self.snaps:
            arrays["snaps"] = np.asarray(self.snaps)
        tmp = out / f"agent-{r}.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        tmp.replace(out / f"agent-{r}.npz")
        write_json(out / f"agent-{r}.json", {
            "robot": r, "status": status, "last_tick": self.done_tick, **self.counts,
            "nonfinite_setpoints": self.core.nonfinite, "rejects": self.rejects.snapshot(),
            "mind_rejected": dict(self.core.minds.rejected), "mavlink_down_accepted": self.down_parser.accepted,
            "step_ms_mean": 1000 * self.step_s / max(1, self.counts["ticks"]),
            "bytes_out": self.shell.bytes_out, "msgs_out": self.shell.msgs_out,
            "cpu_s": round(sum(os.times()[:2]), 3), "cpu_startup_s": self.cpu0, "thread_cpu_s": thread_cpu(),
            "recording": str(self.recorder.path) if self.recorder else None,
        })


async def run_agent(opts: NodeOptions, robot: int, keys_dir: Optional[Path] = None, record: bool = False,
                    snapshot_every: int = 0, log=None) -> int:
    import logging

    log = log or logging.getLogger(f"swarm.agent{robot}")
    sc = load_scenario(opts.run_dir)
    if not 0 <= robot < sc.n_agents:
        log.error("robot %d is not in this run (robots 0..%d)", robot, sc.n_agents - 1)
        return 2
    try:
        key = KeyStore(keys_dir or opts.run_dir / "keys").key(robot)
    except KeyStoreError as exc:
        log.error("%s", exc)
        return 2
    core = AgentCore(sc, robot)
    core.warm_up()
    async with NodeShell(opts, f"agent{robot}", log) as shell:
        agent = _Agent(opts, shell, core, key, log, record=record, snapshot_every=snapshot_every)
        k = shell.keys
        inbox = shell.inbox
        for key_expr in (agent.sensor_key, agent.rx_key, agent.down_key, k.run):
            inbox.add(key_expr)
        inbox.add_alive(agent.sim_alive_key)
        inbox.add_alive(agent.radio_alive_key)
        shell.bridge.publisher(agent.up_key)
        shell.bridge.publisher(agent.tx_key)
        log.info("robot %d up (run %s, %s, planner %s): waiting for the sim and the radio", robot, opts.run_id,
                 opts.clock, sc.planner)
        ok = await shell.wait_subscribers_forever([agent.up_key, agent.tx_key], "the sim's and the radio's subscribers",
                                                  opts.startup_timeout)
        if ok:
            shell.bridge.declare_alive(k.alive(robot))
            status = await agent.run()
        else:
            status = "terminated" if shell.stopping else "startup_timeout"
        log.info("robot %d done (%s) after %d ticks", robot, status, agent.counts["ticks"])
        if agent.recorder is not None:
            agent.recorder.close()
        agent.write(status)
    return 0 if status in ("stopped", "terminated", "sim_lost") else 1
