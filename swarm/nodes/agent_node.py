"""``swarm agent --id K``: one robot's mind and controller as its own process.

:class:`~swarm.nodes.agent_core.AgentCore` is robot K's row of :meth:`agents.team.EmbeddedTeam.step`: a
:class:`agents.mind.Minds` batch of one and the scenario's controller reset for ``[K]`` with
the run seed, fed per tick with its sensor frame (exact float64 state from the msgpack frame,
never the float32 MAVLink one) and the radio's deliveries due at that tick:
``sense -> integrate -> view -> controller.act -> share``.  Its setpoint is the controller's
acceleration rounded to float32 (a non-finite one is sent as zero and counted, as the world
would reject it).

The node (:func:`run_agent`): lockstep, it acts on its newest sensor frame of tick k once the
radio bundle of k is in (every bundle of a tick <= k not yet used is delivered with it);
real time, it acts on the newest frame at once with the bundles that have arrived.  Its
MAVLink downlink is left to ground stations unless ``--watch-downlink`` (the sensor frame
carries the robot's exact state and tick).  It
publishes its share message on ``radio/tx/K`` and a signed SET_POSITION_TARGET_LOCAL_NED (and a
HEARTBEAT every 10 ticks) on ``robot/K/mavlink/up``.  Every input is validated by the
wire / MAVLink decoders: a malformed one is dropped, counted per kind, logged once.
At the end (``ctl/run`` stop, the sim gone, SIGTERM) it writes ``nodes/agent-K.npz`` (its
final maps, :meth:`Minds.state_dict`, plus targets per tick and frame snapshots) and
``nodes/agent-K.json`` (counters).

``--record`` appends every tick's inputs (the raw sensor frame and bundles) and outputs to
``nodes/agent-K.rec``; :func:`~swarm.nodes.agent_replay.replay` re-runs the mind offline from it and checks it gives the
same outputs (:func:`~swarm.nodes.agent_replay.verify_recording`).

Checkpoints and restart: every ``--checkpoint-every T`` ticks (default 10 = 1 s;
0: none), after the tick's outputs are out, the node writes ``nodes/agent-K.ckpt`` atomically
(:func:`~swarm.nodes.agent_checkpoint.write_checkpoint`: ``np.savez`` bytes, ``os.replace``): the mind
(:meth:`Minds.state_dict`), the tick, counters and per-tick history, tagged with
:data:`~swarm.nodes.agent_checkpoint.CHECKPOINT_FORMAT`, the run id and the robot id.  ``swarm agent --id K ... --resume``
(what the launcher's ``--restart-agents`` adds) restores it (one of another run or robot, or
a damaged file, is refused in one line, exit 2, the file left as it is), resets the controller
with :func:`~swarm.nodes.agent_checkpoint.restart_seed` (run seed, robot, restored tick), declares its liveliness token again
and rejoins at the tick the sim sends: frames older than the restored tick are stale, and the
first frame of a rejoin is acted on without waiting for a bundle (the radio bundles a tick for
the robots live at the tick before).  Without ``--resume`` an existing checkpoint is ignored
(and overwritten).  A restarted robot records to ``nodes/agent-K.restart-N.rec`` (its header
holds the checkpoint, so :func:`~swarm.nodes.agent_replay.replay` restores it first).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from agents.types import ShareMessage

from ..keys import CTL_RUN
from ..keystore import KeyStore, KeyStoreError
from ..mavlink import MavlinkEncoder, MavlinkParser, PositionReport
from ..transport import AliveEvent, Received
from ..wire.control import RunCommand, decode_control
from ..wire.rejects import RejectCounter, WireError
from ..wire.sensor import SensorFrame, decode_sensor
from ..wire.share import decode_bundle, encode_share
from .agent_checkpoint import (
    CHECKPOINT_EVERY,
    Checkpoint,
    CheckpointError,
    checkpoint_path,
    decode_checkpoint,
    restart_seed,
    write_checkpoint,
)
from .agent_core import AgentCore
from .agent_replay import Recorder
from .common import STOP, NodeOptions, NodeShell, load_scenario, results_dir, thread_cpu, write_json
from .timing import DEFAULT_SIM_GRACE_S, HEARTBEAT_EVERY

__all__ = ["run_agent", "resume_core"]



# ----------------------------------------------------------------------------------------------
# the node


class _Agent:
    # the sim vanished / came back (set after construction by run_agent; see DEFAULT_SIM_GRACE_S)
    sim_grace: float = DEFAULT_SIM_GRACE_S
    sim_lost_at: float | None = None      # monotonic time the sim's token vanished
    rewind_pending: bool = False             # the sim came back: its first frame sets the clock
    rewind_bundles: dict | None = None    # bundles of the resumed run received before that frame

    def __init__(self, opts: NodeOptions, shell: NodeShell, core: AgentCore, key: bytes, log,
                 record: bool = False, snapshot_every: int = 0, checkpoint_every: int = CHECKPOINT_EVERY,
                 resumed: Checkpoint | None = None, restarts: int = 0, checkpoint_bytes: bytes | None = None) -> None:
        """``resumed``: the checkpoint ``core`` was restored from (already loaded into it);
        ``restarts``: how many times this robot was restarted, this start included (0: a first
        start); ``checkpoint_every``: ticks between checkpoints (0: none)."""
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
        self.stop: str | None = None
        self.counts = {"ticks": 0, "skipped_frames": 0, "stale_frames": 0, "stale_bundles": 0, "missing_bundles": 0,
                       "positions": 0, "heartbeats": 0}
        self.ticks: list[int] = []
        self.targets: list[np.ndarray] = []
        self.sent: list[np.ndarray] = []
        self.snapshot_every = int(snapshot_every)
        self.snap_ticks: list[int] = []
        self.snaps: list[np.ndarray] = []
        rec_name = f"agent-{r}.rec" if not restarts else f"agent-{r}.restart-{restarts}.rec"
        self.recorder = Recorder(results_dir(opts.run_dir) / rec_name, core, checkpoint_bytes) if record else None
        self.step_s = 0.0
        self.cpu0: float | None = None
        # checkpoints and restarts
        self.checkpoint_every = int(checkpoint_every)
        self.ckpt_path = checkpoint_path(opts.run_dir, r)
        self.ckpt_tick = 0  # the first checkpoint after tick 0 is at tick checkpoint_every
        self.ckpt_s: list[float] = []
        self.ckpt_bytes = 0
        self.restarts = int(restarts)
        self.restored_tick: int | None = None
        self.restores: list[dict] = []
        self.restored_maps: dict[str, np.ndarray] = {}
        self.joining = restarts > 0  # the first frame of a rejoin comes without a bundle (see ready_tick)
        if resumed is not None:
            self.done_tick = self.ckpt_tick = self.restored_tick = int(resumed.tick)
            self.counts.update({str(k): int(v) for k, v in resumed.counters.get("counts", {}).items()})
            hist = resumed.history
            if "ticks" in hist:
                self.ticks = [int(t) for t in hist["ticks"]]
                self.targets = [np.asarray(t, np.float64) for t in hist["targets"]]
                self.sent = [np.asarray(t, np.float64) for t in hist["sent"]]
            self.restores = list(resumed.restores)
            self.restored_maps = {k: resumed.state[k] for k in ("self_obs", "self_exp", "fused_obs", "fused_exp")}
        if restarts:
            self.restores.append({"restart": self.restarts, "restored_tick": self.restored_tick, "first_tick": None,
                                  "wall": time.time()})

    def handle(self, item) -> None:
        if item is STOP:
            self.stop = self.stop or "terminated"
            return
        if isinstance(item, AliveEvent):
            if item.key == self.sim_alive_key:
                back = item.alive and self.sim_seen and not self.sim_alive
                self.sim_alive = item.alive
                self.sim_seen |= item.alive
                if back:
                    self.sim_lost_at, self.rewind_pending, self.rewind_bundles = None, True, {}
                    self.counts["sim_restarts"] = self.counts.get("sim_restarts", 0) + 1
                    self.log.warning("the sim is back (done tick %d): following its ticks", self.done_tick)
                elif not item.alive and self.stop is None:
                    if self.sim_grace <= 0:
                        self.log.warning("the sim vanished: stopping")
                        self.stop = "sim_lost"
                    else:
                        self.sim_lost_at = time.monotonic()
                        self.log.warning("the sim vanished (done tick %d): waiting %.0f s for it to come back",
                                         self.done_tick, self.sim_grace)
            elif item.key == self.radio_alive_key:
                self.radio_alive = item.alive
            return
        if not isinstance(item, Received):
            return
        key = item.key
        if key == self.sensor_key:
            try:
                frame = decode_sensor(item.payload, expect_id=self.robot, window=self.core.window,
                                      expect_robots=self.core.robot_sensing)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if self.rewind_pending:
                self.rewind(frame.tick)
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
            if self.rewind_pending and self.rewind_bundles is not None:  # the resumed run's, kept for rewind()
                self.rewind_bundles.setdefault(bundle.tick, (item.payload, bundle.messages))
                return
            if bundle.tick <= self.done_tick or bundle.tick in self.bundles:
                self.counts["stale_bundles"] += 1
                return
            self.bundles[bundle.tick] = (item.payload, bundle.messages)
        elif key == self.down_key:
            for msg in self.down_parser.parse(item.payload):
                self.counts["positions" if isinstance(msg, PositionReport) else "heartbeats"] += 1
        elif key == self.k.ctl(CTL_RUN):
            try:
                cmd = decode_control(item.payload)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if isinstance(cmd, RunCommand) and cmd.op == "stop":
                self.stop = self.stop or ("terminated" if cmd.reason == "terminated" else "stopped")

    def rewind(self, tick: int) -> None:
        """The first frame (of ``tick``) of a sim that came back.  A resumed sim restarts at its
        checkpoint, possibly before ticks this robot already did: the clock goes back to
        ``tick`` (frames and bundles of the abandoned ticks are dropped, the ones the resumed run
        sent are kept) and the mind keeps its maps, fused maps included: what the robot sensed
        and heard is true of the static world, and the robot's restored position makes it
        re-explore nothing it would not anyway.  Peer memory ticks are clamped below ``tick`` so
        the neighbours' rewound messages are taken again."""
        self.rewind_pending = False
        fresh, self.rewind_bundles = self.rewind_bundles or {}, None
        old = self.done_tick
        self.sensors = {t: v for t, v in self.sensors.items() if t < tick}  # the old sim's, not acted on
        if tick <= old:
            self.counts["rewound_ticks"] = self.counts.get("rewound_ticks", 0) + old - tick + 1
            self.done_tick = tick - 1
            self.bundles = {t: v for t, v in self.bundles.items() if t < tick}
            peers = self.core.minds.peers
            np.minimum(peers.last_tick, tick - 1, out=peers.last_tick)
            self.log.warning("the sim resumed at tick %d, this robot had done %d: rewound %d ticks", tick, old,
                             old - tick + 1)
        for t, v in fresh.items():
            if t > self.done_tick:
                self.bundles.setdefault(t, v)

    def ready_tick(self) -> tuple[int | None, float | None]:
        """(tick to act on now, None) or (None, seconds to wait for its bundle)."""
        if not self.sensors:
            return None, None
        s = max(self.sensors)
        if self.opts.clock == "realtime" or s in self.bundles or not self.radio_alive:
            return s, None
        if self.joining and s > 0:
            # rejoining mid-run: the radio bundles tick s for the robots live at s - 1 only, so
            # none comes for the first frame; the next ones come as usual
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
        frame_up = beat + self.encoder.setpoint(s, out.sent.tolist())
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
        if self.joining:
            self.joining = False
            self.restores[-1]["first_tick"] = s
            self.log.info("robot %d rejoined at tick %d (restored tick %s)", self.robot, s, self.restored_tick)
        # (s below the last checkpoint: a resumed sim rewound the clock; replace that checkpoint now)
        if self.checkpoint_every and (s - self.ckpt_tick >= self.checkpoint_every or s < self.ckpt_tick):
            self.save_checkpoint(s)

    def checkpoint(self, tick: int) -> Checkpoint:
        """The state after acting on ``tick`` (the mind, counters, per-tick history)."""
        return Checkpoint(
            run_id=self.opts.run_id, robot=self.robot, tick=int(tick), state=self.core.state_dict(),
            counters={"counts": dict(self.counts), "nonfinite_setpoints": self.core.nonfinite,
                      "mind_rejected": dict(self.core.minds.rejected)},
            history={"ticks": np.asarray(self.ticks, np.int64),
                     "targets": np.asarray(self.targets, np.float64).reshape(-1, 2),
                     "sent": np.asarray(self.sent, np.float64).reshape(-1, 2)},
            restarts=self.restarts, restores=self.restores)

    def save_checkpoint(self, tick: int) -> None:
        """Write ``nodes/agent-K.ckpt`` (after the tick's outputs are out: the world does not
        wait for it).  A failed write is logged and the run goes on with the older one."""
        t0 = time.perf_counter()
        try:
            self.ckpt_bytes = write_checkpoint(self.ckpt_path, self.checkpoint(tick))
        except OSError as exc:
            self.log.error("checkpoint of tick %d not written: %s", tick, exc)
            return
        self.ckpt_s.append(time.perf_counter() - t0)
        self.ckpt_tick = int(tick)

    async def run(self) -> str:
        while self.stop is None:
            s, wait = self.ready_tick()
            if s is not None:
                self.act(s)
                continue
            if self.sim_lost_at is not None:  # waiting for the sim to come back
                left = self.sim_lost_at + self.sim_grace - time.monotonic()
                if left <= 0:
                    self.log.warning("the sim did not come back within %.0f s: stopping", self.sim_grace)
                    self.stop = "sim_lost"
                    break
                wait = left if wait is None else min(wait, left)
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
        for name, arr in self.restored_maps.items():  # what the last restart restored
            arrays[f"restored_{name}"] = arr
        tmp = out / f"agent-{r}.tmp.npz"
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]  # numpy's stubs type **kwds against its keyword-only parameters
        tmp.replace(out / f"agent-{r}.npz")
        write_json(out / f"agent-{r}.json", {
            "robot": r, "status": status, "last_tick": self.done_tick, **self.counts,
            "nonfinite_setpoints": self.core.nonfinite, "rejects": self.rejects.snapshot(),
            "mind_rejected": dict(self.core.minds.rejected), "mavlink_down_accepted": self.down_parser.accepted,
            "step_ms_mean": 1000 * self.step_s / max(1, self.counts["ticks"]),
            "bytes_out": self.shell.bytes_out, "msgs_out": self.shell.msgs_out,
            "cpu_s": round(sum(os.times()[:2]), 3), "cpu_startup_s": self.cpu0, "thread_cpu_s": thread_cpu(),
            "recording": str(self.recorder.path) if self.recorder else None,
            "restarts": self.restarts, "restored_tick": self.restored_tick, "restores": self.restores,
            "checkpoint": {"every": self.checkpoint_every, "path": str(self.ckpt_path) if self.ckpt_s else None,
                           "written": len(self.ckpt_s), "last_tick": self.ckpt_tick if self.ckpt_s else None,
                           "bytes": self.ckpt_bytes,
                           "ms_mean": round(1000 * float(np.mean(self.ckpt_s)), 3) if self.ckpt_s else None,
                           "ms_max": round(1000 * float(np.max(self.ckpt_s)), 3) if self.ckpt_s else None},
        })


def resume_core(core: AgentCore, run_dir: Path, run_id: str, log) -> tuple[Checkpoint | None, bytes | None, int]:
    """``--resume``: restore ``core`` from ``RUN_DIR/nodes/agent-K.ckpt`` of run ``run_id``.

    Returns (checkpoint, its bytes, restarts including this one).  No checkpoint (the robot
    died before its first one): a fresh mind, the controller reset with :func:`restart_seed`
    of tick -1.  Raises :class:`CheckpointError` (the file is left as it is) for one that is
    unreadable, of another run or robot, or does not fit this mind."""
    path = checkpoint_path(run_dir, core.robot)
    if not path.is_file():
        log.warning("--resume: no checkpoint %s (the robot had none yet): starting with a fresh mind", path)
        core.controller.reset(core.minds.ids, restart_seed(int(core.sc.seed), core.robot, -1))
        return None, None, 1
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc.strerror or exc}") from None
    ckpt = decode_checkpoint(data, run_id, core.robot, where=f"checkpoint {path}")
    try:
        core.restore(ckpt)
    except CheckpointError:
        raise
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path} does not fit robot {core.robot}'s mind: {exc}") from None
    return ckpt, data, ckpt.restarts + 1


async def run_agent(opts: NodeOptions, robot: int, keys_dir: Path | None = None, record: bool = False,
                    snapshot_every: int = 0, log=None, checkpoint_every: int = CHECKPOINT_EVERY,
                    resume: bool = False, sim_grace: float = DEFAULT_SIM_GRACE_S, watch_downlink: bool = False) -> int:
    """The agent process (see the module docstring).  ``checkpoint_every``: ticks between
    checkpoints (0: none); ``resume``: continue from this robot's checkpoint of this run
    (:func:`resume_core`); ``watch_downlink``: also subscribe to the robot's MAVLink downlink
    and count its frames (off by default: the sensor frame carries the exact state, and a
    subscription the mind does not need costs a delivery and a signed-frame parse per tick).
    Returns the exit code (2: bad robot, key or checkpoint)."""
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
    ckpt, ckpt_bytes, restarts = None, None, 0
    if resume:
        try:
            ckpt, ckpt_bytes, restarts = resume_core(core, opts.run_dir, opts.run_id, log)
        except CheckpointError as exc:
            log.error("%s", exc)
            return 2
        if ckpt is not None:
            log.info("robot %d restored from its checkpoint of tick %d (restart %d)", robot, ckpt.tick, restarts)
    elif checkpoint_path(opts.run_dir, robot).is_file():
        log.warning("a checkpoint of robot %d exists (%s): starting fresh; pass --resume to continue from it", robot,
                    checkpoint_path(opts.run_dir, robot))
    core.warm_up()
    async with NodeShell(opts, f"agent{robot}", log) as shell:
        agent = _Agent(opts, shell, core, key, log, record=record, snapshot_every=snapshot_every,
                       checkpoint_every=checkpoint_every, resumed=ckpt, restarts=restarts, checkpoint_bytes=ckpt_bytes)
        agent.sim_grace = float(sim_grace)
        if ckpt is not None and checkpoint_every:
            agent.save_checkpoint(ckpt.tick)  # the same state, counting this restart
        k = shell.keys
        inbox = shell.inbox
        for key_expr in (agent.sensor_key, agent.rx_key, k.ctl(CTL_RUN)) + ((agent.down_key,) if watch_downlink else ()):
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
