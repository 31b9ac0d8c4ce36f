"""``swarm sim``: the world and the clock of the distributed runtime (the zenoh hub).

:class:`SimWorld` is the world part of :meth:`agents.team.EmbeddedTeam.step`, without minds:
the same spawn stream, sensing, float32-rounded setpoints, kinematics and coverage (the union
of what every robot sensed, kept per robot as packed self exploration maps exactly as
:meth:`agents.mind.Minds.sense` keeps them), so a lockstep run reproduces the embedded one.

The node (:func:`run_sim`), per tick k (``docs/distributed.md``):

1. senses for every robot, publishes ``ctl/world`` (true positions of k, live robots), then per
   live robot its ``robot/<id>/sensor`` frame (exact float64 state, its window, and the robots
   its range sensor sees unless robot sensing is off) and, while anyone subscribes to it (a
   ground station, the telemetry node, an agent with ``--watch-downlink``), ``mavlink/down``
   (LOCAL_POSITION_NED every tick, HEARTBEAT every 10 ticks, signed with the robot's key);
2. lockstep: waits for every live robot's signed setpoint of tick k until the deadline; a
   missing one is a failsafe (zero acceleration), counted per robot.  Real time: waits until
   ``dt`` of wall time has passed and uses each robot's latest setpoint (a failsafe when it is
   older than ``STALE_TICKS``);
3. integrates; a robot whose liveliness token vanished is *lost*: stopped (zero velocity, zero
   acceleration) for the rest of the run, counted and reported; it rejoins if its token returns;
4. publishes ``ctl/progress``; stops at the preset's stop coverage or after ``max_steps``.

At the end it publishes ``ctl/run`` stop (tick = ticks done) until the radio and the agents
are gone, and writes ``nodes/sim.npz`` (trajectory per tick, coverage curve, collisions, frames)
and ``nodes/sim.json`` (summary, counters, lost robots, failsafes, rejects).

Restarts (``docs/distributed.md`` "Radio and sim restarts"): every ``--checkpoint-every T``
ticks (default 10, 0: never) the sim writes ``nodes/sim.ckpt`` atomically (tick, robot states and
counters, self exploration maps, coverage, its own counters and events, a fingerprint of the
run) after appending the per-tick record since the previous checkpoint to ``nodes/sim.journal``
(so a checkpoint costs what the state costs, not what the history costs).  The world draws no
random numbers after the spawn but the imperfect sensors' misreads, which are keyed by robot and
tick rather than drawn from a running generator (:func:`sim.sensing.cell_uniforms`), so no
generator state is needed: a world restored from a checkpoint and given the same setpoints continues bit for bit
(``tests/swarm/faults/test_restart_services.py``).  ``swarm sim ... --resume`` restores it and goes
on from its tick (a clear one-line error, exit code 2, for a missing, damaged or foreign file).
While the radio is gone the sim goes on (it never waits for the radio), counting
``ticks_without_radio``; when the radio's token comes back it publishes the current world again.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from sim.spawn import SpawnError

from ..keys import CTL_PROGRESS, CTL_READY, CTL_RUN, CTL_WORLD, KeyExprError
from ..keystore import KeyStore, KeyStoreError
from ..mavlink import MavlinkEncoder, MavlinkParser, Setpoint
from ..transport import AliveEvent, Received
from ..wire.control import RunCommand, decode_control, encode_control
from ..wire.rejects import RejectCounter
from ..wire.runtime import Progress, decode_ready, encode_progress, encode_world
from ..wire.sensor import encode_sensors
from .common import STOP, NodeOptions, NodeShell, load_scenario, results_dir, thread_cpu, write_json
from .downlink import DownlinkWatch
from .sim_world import Checkpointer, CheckpointError, SimWorld, load_checkpoint
from .timing import HEARTBEAT_EVERY

__all__ = ["run_sim", "STALE_TICKS", "DEFAULT_CHECKPOINT_EVERY", "RESUME_WAIT_S"]

STALE_TICKS = 10
"""Real-time mode: a setpoint older than this many ticks is not used (failsafe)."""
DEFAULT_CHECKPOINT_EVERY = 10
"""Ticks between sim checkpoints (1 s of simulated time at dt = 0.1 s)."""
RESUME_WAIT_S = 30.0
"""A resumed sim waits at most this long (s) for the robots live at its checkpoint and the radio."""
# ----------------------------------------------------------------------------------------------
# the node


class _Sim:
    def __init__(self, opts: NodeOptions, shell: NodeShell, world: SimWorld, keystore: KeyStore, log) -> None:
        self.opts, self.shell, self.world, self.log = opts, shell, world, log
        self.k = shell.keys
        n = world.n
        self.n = n
        self.rejects = RejectCounter("sim", log)
        keys = keystore.keys(range(n))
        self.parsers = [MavlinkParser(r, "robot", key=keys[r], counter=self.rejects) for r in range(n)]
        self.encoders = [MavlinkEncoder(r, "sim", key=keys[r]) for r in range(n)]
        self.up_key = {self.k.mavlink_up(r): r for r in range(n)}
        self.sensor_key = [self.k.sensor(r) for r in range(n)]
        self.down_key = [self.k.mavlink_down(r) for r in range(n)]
        self.down_wanted: Sequence[bool] = [True] * n
        """Per robot, whether to build and put its downlink (:class:`DownlinkWatch` keeps it in the node)."""
        self.alive_robot = {self.k.alive(r): r for r in range(n)}
        self.alive_service = {self.k.alive_service(s): s for s in ("radio", "telemetry", "launcher")}
        self.alive = np.zeros(n, dtype=bool)      # token present now
        self.live = np.zeros(n, dtype=bool)       # in the run (got frames) this tick
        self.radio_alive = False
        self.radio_ready: set[int] = set()
        self.latest: list[Setpoint | None] = [None] * n
        self.failsafe = np.zeros(n, dtype=np.int64)
        self.stale = np.zeros(n, dtype=np.int64)
        self.future = np.zeros(n, dtype=np.int64)
        self.heartbeats = np.zeros(n, dtype=np.int64)
        self.events: list[dict] = []
        self.stop_request: str | None = None
        self.started = False
        self.tick_wall: list[float] = []
        self.world_msg: bytes | None = None    # the current tick's ctl/world (repeated for a rejoining radio)
        self.ticks_without_radio = 0
        self.restarts = 0
        self.resumed_from: int | None = None
        self.ckpt: Checkpointer | None = None
        self.checkpoint_every = 0

    def counters(self) -> dict:
        """What a checkpoint keeps of the node (the world keeps the rest)."""
        return {"failsafe": self.failsafe.tolist(), "stale": self.stale.tolist(), "future": self.future.tolist(),
                "heartbeats": self.heartbeats.tolist(), "events": self.events, "restarts": self.restarts,
                "ticks_without_radio": self.ticks_without_radio}

    def restore_counters(self, c: dict) -> None:
        for name in ("failsafe", "stale", "future", "heartbeats"):
            getattr(self, name)[:] = np.asarray(c[name], np.int64)
        self.events = list(c.get("events", []))
        self.restarts = int(c.get("restarts", 0)) + 1
        self.ticks_without_radio = int(c.get("ticks_without_radio", 0))
        self.tick_wall = [float(v) for v in c.get("tick_wall", [])]  # load_checkpoint puts the journal's here

    # -- inputs ---------------------------------------------------------------------------
    def handle(self, item) -> None:
        if item is STOP:
            self.stop_request = self.stop_request or "terminated"
            return
        if isinstance(item, AliveEvent):
            self._alive(item)
            return
        if not isinstance(item, Received):
            return
        r = self.up_key.get(item.key)
        if r is not None:
            for msg in self.parsers[r].parse(item.payload):
                if isinstance(msg, Setpoint):
                    last = self.latest[r]
                    if last is None or msg.tick > last.tick:
                        self.latest[r] = msg
                    if msg.tick > self.world.tick:
                        self.future[r] += 1
                else:
                    self.heartbeats[r] += 1
            return
        if item.key == self.k.ctl(CTL_READY):
            with self.rejects.guard():
                ready = decode_ready(item.payload)
                if ready.role == "radio":
                    self.radio_ready = set(ready.robots)
            return
        if item.key == self.k.ctl(CTL_RUN):
            with self.rejects.guard():
                cmd = decode_control(item.payload)
                if isinstance(cmd, RunCommand) and cmd.op == "stop" and cmd.reason != "done":
                    self.log.info("stop requested on ctl/run (%s)", cmd.reason or "no reason")
                    self.stop_request = self.stop_request or f"stopped: {cmd.reason or 'ctl/run'}"
            return
        if item.key.startswith(self.k.prefix + "robot/"):
            try:
                parsed = self.k.parse(item.key)
            except KeyExprError as exc:
                self.rejects.reject(exc)
                return
            self.rejects.count("unknown_robot", f"robot {parsed.robot} on {item.key} (team of {self.n})")
            return
        # ctl/progress, ctl/world, ... are ours: ignore

    def _alive(self, ev: AliveEvent) -> None:
        r = self.alive_robot.get(ev.key)
        if r is not None:
            if ev.alive and not self.alive[r]:
                self.alive[r] = True
                if self.started:
                    self.log.warning("robot %d is back (tick %d): it rejoins", r, self.world.tick)
                    self.events.append({"tick": self.world.tick, "robot": r, "event": "rejoined", "wall": time.time()})
            elif not ev.alive and self.alive[r]:
                self.alive[r] = False
                if self.started:
                    self.log.warning("robot %d vanished at tick %d: treated as stopped", r, self.world.tick)
                    self.events.append({"tick": self.world.tick, "robot": r, "event": "lost", "wall": time.time()})
            return
        role = self.alive_service.get(ev.key)
        if role == "radio":
            if ev.alive and not self.radio_alive and self.started:
                self.log.warning("the radio is back at tick %d: repeating the world of this tick for it", self.world.tick)
                self.events.append({"tick": self.world.tick, "role": "radio", "event": "rejoined", "wall": time.time()})
                if self.world_msg is not None:
                    self.shell.put(self.k.ctl(CTL_WORLD), self.world_msg)
            self.radio_alive = ev.alive
            if not ev.alive:
                self.radio_ready = set()
                if self.started:
                    self.log.warning("the radio vanished at tick %d", self.world.tick)
                    self.events.append({"tick": self.world.tick, "role": "radio", "event": "lost", "wall": time.time()})

    async def pump(self, timeout: float | None) -> bool:
        """Handle one inbox item (waiting at most ``timeout``); False on timeout."""
        item = await self.shell.next(timeout)
        if item is None:
            return False
        self.handle(item)
        return True

    # -- startup ----------------------------------------------------------------------------
    async def startup(self) -> bool:
        opts, n = self.opts, self.n
        t0 = time.monotonic()
        last_log = t0
        need_subs = self.sensor_key + [self.k.ctl(CTL_WORLD)]
        while self.stop_request is None:
            everyone = self.alive.all() and self.radio_alive
            if everyone and self.radio_ready >= set(range(n)):
                if await self.shell.bridge.wait_subscribers(need_subs, timeout=0.5):
                    self.log.info("everyone is here (%d robots, radio): tick 0 after %.2f s", n, time.monotonic() - t0)
                    return True
            now = time.monotonic()
            if opts.startup_timeout is not None and now - t0 > opts.startup_timeout:
                self.log.error("startup timed out after %.0f s: robots %s missing, radio %s", now - t0,
                               np.flatnonzero(~self.alive).tolist(), "up" if self.radio_alive else "missing")
                self.stop_request = "startup_timeout"
                return False
            if now - last_log > 5.0:
                last_log = now
                self.log.info("waiting for robots %s%s", np.flatnonzero(~self.alive).tolist(),
                              "" if self.radio_alive else " and the radio")
            await self.pump(0.05)
        return False

    async def resume_startup(self) -> bool:
        """After ``--resume``: wait (at most ``RESUME_WAIT_S`` or the startup timeout) for the
        robots live at the checkpoint and the radio, and for their subscribers; then go on with
        whoever is there (a missing robot is lost, a missing radio is waited for by nobody)."""
        w = self.world
        want = np.asarray(w.rec["live"][-1], bool) if w.rec["live"] else np.ones(self.n, bool)
        limit = RESUME_WAIT_S if self.opts.startup_timeout is None else min(RESUME_WAIT_S, self.opts.startup_timeout)
        t0 = time.monotonic()
        while self.stop_request is None:
            if (self.alive >= want).all() and self.radio_alive:
                subs = [self.sensor_key[r] for r in np.flatnonzero(want)] + [self.k.ctl(CTL_WORLD)]
                if await self.shell.bridge.wait_subscribers(subs, timeout=0.5):
                    break
            if time.monotonic() - t0 > limit:
                self.log.warning("resume: robots %s%s missing after %.0f s: going on without them",
                                 np.flatnonzero(want & ~self.alive).tolist(), "" if self.radio_alive else " and the radio",
                                 limit)
                break
            await self.pump(0.05)
        if self.stop_request is not None:
            return False
        self.log.info("resumed at tick %d (restart %d) after %.2f s: robots %s, radio %s", w.tick, self.restarts,
                      time.monotonic() - t0, np.flatnonzero(self.alive).tolist(), "up" if self.radio_alive else "missing")
        self.events.append({"tick": w.tick, "role": "sim", "event": "resumed", "restart": self.restarts,
                            "wall": time.time()})
        return True

    # -- the loop ---------------------------------------------------------------------------
    def publish_tick(self) -> None:
        w = self.world
        k = w.tick
        origin, sensed, obstacles = w.sense()
        self.live = self.alive.copy()
        put = self.shell.put
        pos, vel = w.state.pos, w.state.vel
        live = np.flatnonzero(self.live).tolist()
        # what the agents wait for first (their frames), then the radio's world, then MAVLink
        for r, frame in zip(live, encode_sensors(k, live, pos, vel, origin, sensed, obstacles, w.robots)):
            put(self.sensor_key[r], frame)
        self.world_msg = encode_world(k, pos, self.live)
        put(self.k.ctl(CTL_WORLD), self.world_msg)
        wanted = self.down_wanted
        down = [r for r in live if wanted[r]]
        if not down:
            return
        beat = k % HEARTBEAT_EVERY == 0
        pos_l, vel_l = pos.tolist(), vel.tolist()
        for r in down:
            enc = self.encoders[r]
            # sign in the order of the payload: signing timestamps must increase along it
            frame = enc.heartbeat(k) + enc.position(k, pos_l[r], vel_l[r]) if beat else enc.position(k, pos_l[r], vel_l[r])
            put(self.down_key[r], frame)

    async def collect_lockstep(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.world.tick
        latest, alive, next_item = self.latest, self.alive, self.shell.next
        need = np.flatnonzero(self.live).tolist()
        try:
            # one timer for the whole tick (None: no deadline), not one per inbox item
            async with asyncio.timeout(self.opts.deadline):
                while self.stop_request is None:
                    need = [r for r in need if alive[r] and ((sp := latest[r]) is None or sp.tick != k)]
                    if not need:
                        break
                    self.handle(await next_item(None))
        except TimeoutError:
            pass
        return self._accel(lambda sp: sp.tick == k)

    async def collect_realtime(self, until: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        while self.stop_request is None:
            left = until - time.monotonic()
            if left <= 0:
                break
            await self.pump(left)
        k = self.world.tick
        return self._accel(lambda sp: k - STALE_TICKS <= sp.tick <= k)

    def _accel(self, usable: Callable[[Setpoint], bool]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The accelerations of the tick from each robot's latest setpoint where ``usable``:
        ``(accel (N, 2) px/s^2, live (N,) bool, failsafe (N,) bool)``."""
        k = self.world.tick
        accel = np.zeros((self.n, 2))
        failsafe = np.zeros(self.n, dtype=bool)
        live = self.live & self.alive  # a robot lost during the tick is stopped, not a failsafe
        lockstep = self.opts.clock == "lockstep"
        latest = self.latest
        for r in np.flatnonzero(live).tolist():
            sp = latest[r]
            if sp is not None and usable(sp):
                accel[r] = sp.accel
            else:
                failsafe[r] = True
                self.failsafe[r] += 1
                if self.failsafe[r] == 1 or self.failsafe[r] % 100 == 0:
                    self.log.warning("robot %d: no setpoint for tick %d (failsafe: zero acceleration; %d so far)",
                                     r, k, self.failsafe[r])
            if sp is not None and sp.tick < k and lockstep:
                self.stale[r] += 1
        return accel, live, failsafe

    async def run(self) -> str:
        w = self.world
        realtime = self.opts.clock == "realtime"
        dt = self.world.sc.preset.world.dt
        self.started = True
        self.cpu0 = sum(os.times()[:2])
        reason = None
        next_tick = time.monotonic()
        t_start = time.monotonic()
        while reason is None:
            t0 = time.monotonic()
            self.publish_tick()
            if realtime:
                next_tick += dt
                accel, live, failsafe = await self.collect_realtime(next_tick)
            else:
                accel, live, failsafe = await self.collect_lockstep()
            if self.stop_request is not None:
                reason = self.stop_request
                break
            w.step(accel, live, failsafe)
            if not self.radio_alive:
                self.ticks_without_radio += 1
            self.tick_wall.append(time.monotonic() - t0)
            reason = w.done()
            if self.ckpt is not None and reason is None and w.tick % self.checkpoint_every == 0:
                self.ckpt.write(self.counters(), self.tick_wall)
            self.shell.put(self.k.ctl(CTL_PROGRESS), encode_progress(Progress(
                tick=w.tick, coverage=w.coverage, live=tuple(np.flatnonzero(live).tolist()),
                lost=tuple(np.flatnonzero(~self.alive).tolist()), failsafe=int(self.failsafe.sum()),
                done=reason is not None)))
        self.wall_s = time.monotonic() - t_start
        return reason

    async def shutdown(self, reason: str) -> None:
        """Tell everyone to stop (until their tokens are gone, at most a few seconds)."""
        self.started = False  # tokens vanishing now are processes ending, not robots lost
        # The reason travels with the command: a run ended by a signal ends everyone's status
        # as "terminated", whichever reaches a node first, the signal or this command.
        stop = encode_control(RunCommand(op="stop", reason="terminated" if reason == "terminated" else "done",
                                         tick=self.world.tick))
        put = self.shell.put
        t0 = time.monotonic()
        last = -1.0
        while time.monotonic() - t0 < 10.0:
            if time.monotonic() - last > 0.5:
                put(self.k.ctl(CTL_RUN), stop)
                last = time.monotonic()
            if not self.alive.any() and not self.radio_alive:
                break
            await self.pump(0.1)

    def summary(self, reason: str) -> dict:
        w = self.world
        assert w.state.rejected_commands is not None  # RobotState fills its counters with zeros
        lost = sorted({e["robot"] for e in self.events if e.get("event") == "lost" and "robot" in e})
        ticks = np.asarray(self.tick_wall)
        return {
            "status": "ok" if reason in ("coverage", "max_steps") else reason,
            "stop_reason": reason, "steps": w.tick, "coverage": w.coverage, "clock": self.opts.clock,
            "deadline_s": self.opts.deadline, "n_agents": self.n,
            "failsafe_per_robot": self.failsafe.tolist(), "failsafe": int(self.failsafe.sum()),
            "stale_setpoints_per_robot": self.stale.tolist(), "future_setpoints_per_robot": self.future.tolist(),
            "heartbeats_per_robot": self.heartbeats.tolist(),
            "lost_robots": lost, "alive_at_end": np.flatnonzero(self.alive).tolist(), "events": self.events,
            "rejects": self.rejects.snapshot(), "mavlink_accepted": [p.accepted for p in self.parsers],
            "rejected_commands": int(w.state.rejected_commands.sum()),
            "wall_s": round(getattr(self, "wall_s", 0.0), 3),
            "bytes_out": self.shell.bytes_out, "msgs_out": self.shell.msgs_out,
            "cpu_s": round(sum(os.times()[:2]), 3), "cpu_startup_s": getattr(self, "cpu0", None), "thread_cpu_s": thread_cpu(),
            "ticks_per_s": float(len(ticks) / ticks.sum()) if len(ticks) and ticks.sum() > 0 else None,
            "tick_ms_median": float(np.median(ticks) * 1000) if len(ticks) else None,
            "restarts": self.restarts, "resumed_from_tick": self.resumed_from,
            "ticks_without_radio": self.ticks_without_radio,
            "checkpoints": self.ckpt.summary() if self.ckpt is not None else None,
        }


def write_results(run_dir: Path, world: SimWorld, summary: dict, tick_wall=(), earlier: Sequence[dict] = ()) -> None:
    out = results_dir(run_dir)
    tmp = out / "sim.tmp.npz"
    # allow_pickle: the default, named so that mypy does not match **arrays against it
    np.savez_compressed(tmp, tick_wall=np.asarray(tick_wall, np.float64), **world.arrays(earlier))  # type: ignore[arg-type]  # numpy's stubs type **kwds against its keyword-only parameters
    tmp.replace(out / "sim.npz")
    write_json(out / "sim.json", summary)


async def run_sim(opts: NodeOptions, keys_dir: Path | None = None, frame_every: int = 0, log=None,
                  checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY, resume: bool = False) -> int:
    """The sim node.  ``checkpoint_every``: ticks between checkpoints (0: none); ``resume``: go on
    from ``nodes/sim.ckpt`` (exit code 2 and one line when it cannot be used)."""
    import logging

    log = log or logging.getLogger("swarm.sim")
    sc = load_scenario(opts.run_dir)
    try:
        world = SimWorld(sc, frame_every=frame_every)
    except SpawnError as exc:  # the launcher and compose check theirs; this is a hand-made run directory
        log.error("%s/scenario.json: %s", opts.run_dir, exc)
        return 2
    meta = None
    if resume:
        try:
            meta = load_checkpoint(opts.run_dir, opts.run_id, world)
        except CheckpointError as exc:
            log.error("%s", exc)
            return 2
    try:
        store = KeyStore(keys_dir or opts.run_dir / "keys")
        store.keys(range(world.n))
    except KeyStoreError as exc:
        log.error("%s", exc)
        return 2
    async with NodeShell(opts, "sim", log) as shell:
        sim = _Sim(opts, shell, world, store, log)
        if checkpoint_every:
            sim.checkpoint_every = int(checkpoint_every)
            sim.ckpt = Checkpointer(opts.run_dir, opts.run_id, world)
            sim.ckpt.start(int(meta["journal_bytes"]) if meta else 0, world.tick)
        if meta is not None:
            sim.restore_counters(meta["counters"])
            sim.resumed_from = world.tick
            log.warning("resuming from the checkpoint of tick %d (restart %d)", world.tick, sim.restarts)
        k = shell.keys
        shell.inbox.add(k.all_mavlink_up)
        shell.inbox.add(k.ctl(CTL_READY))
        shell.inbox.add(k.ctl(CTL_RUN))
        shell.inbox.add_alive(k.all_alive)
        shell.bridge.declare_alive(k.alive_service("sim"))
        write_json(results_dir(opts.run_dir) / "sim.ready", {"pid": os.getpid(), "listen": list(opts.transport.listen or ())})
        for key in sim.sensor_key + sim.down_key + [k.ctl(CTL_WORLD), k.ctl(CTL_PROGRESS), k.ctl(CTL_RUN)]:
            shell.bridge.publisher(key)
        watch = DownlinkWatch(shell.bridge, sim.down_key)
        sim.down_wanted = watch.wanted
        log.info("sim up: run %s, %d robots, %s, deadline %s, listening %s", opts.run_id, world.n, opts.clock,
                 "none" if opts.deadline is None else f"{opts.deadline:g} s", list(opts.transport.listen or ()))
        try:
            ok = await (sim.resume_startup() if meta is not None else sim.startup())
            reason = await sim.run() if ok else (sim.stop_request or "startup_failed")
            log.info("stopping after %d ticks (%s), coverage %.1f%%", world.tick, reason, 100 * world.coverage)
            summary = sim.summary(reason)
            write_results(opts.run_dir, world, summary, sim.tick_wall,
                          sim.ckpt.chunks() if sim.ckpt is not None and world.rec_from else ())
            await sim.shutdown(reason)
        finally:
            watch.close()
    return 0 if summary["status"] in ("ok", "terminated") or summary["status"].startswith("stopped") else 1
