"""``swarm radio``: the radio medium of the distributed runtime.

:class:`RadioCore` holds :class:`sim.radio.RadioModel` with the run's radio stream
(``agents.team.run_seeds(seed)["radio"]``) and applies it exactly as
:meth:`agents.team.EmbeddedTeam._broadcast` / ``_inbox`` do: the payloads of a share message are
``[obstacles, explored, message]`` (so only float payloads, i.e. latents, get noise; the header
and lossless bytes pass untouched), the true positions are those of the tick the message was
sent, and the deliveries due at tick k go out as one ``radio/rx/<id>`` bundle per live robot
(an untouched message is forwarded as the very bytes its sender published).

The node (:func:`run_radio`), lockstep: the bundles for tick 0 go out when ``ctl/world`` of
tick 0 arrives; then for each tick k it waits for ``ctl/world`` of k and the share messages of
k from every live robot (deadline; a robot whose token vanished is not waited for), schedules
them, and publishes the bundles of tick k + 1.  Real time: whenever ``ctl/world`` of k arrives
it schedules what has arrived and publishes the bundles of k.

Faults (``ctl/faults``, :class:`swarm.wire.control.FaultCommand`) received while the world is at tick j
apply from the messages sent at tick j + 1 (before tick 0: from tick 0).  Each application is
appended to ``RUN_DIR/faults.jsonl`` (tick, command, resulting faults, counters before); the
current faults are served on the queryable ``ctl/faults/state`` (JSON).  The scenario's fault
timeline (``swarm run --faults FILE``, :mod:`swarm.faultplan`) lands exactly on its ticks: the
radio events of tick k are set just before the messages sent at tick k are scheduled (after the
commands above), as in the embedded runtime; each landing is in ``nodes/radio.json``
(``plan_applied``) and in the persisted state, so a restarted radio neither repeats nor skips one.
Results: ``nodes/radio.json`` and ``nodes/radio.npz`` (bytes per tick, per-link counters, the
counter totals after each tick: :func:`swarm.mcap_merge.radio_tick_arrays`).

Restarts (``docs/distributed.md`` "Radio and sim restarts"): the faults in force and the
pending commands are persisted in ``RUN_DIR/nodes/radio-faults.json`` (atomically, whenever they
change, and when the run's first world arrives); the last scheduled tick in
``RUN_DIR/nodes/radio.progress`` (three int64, rewritten in place every tick).  A radio started
while the run goes on (same command) finds them, restores the faults, and rejoins at the newest
world it holds once it reaches every live robot (the sim republishes the current world when the
radio's token comes back).  What the previous radio held (queued deliveries, shares of the ticks
no radio scheduled) is lost: counted in ``lost_in_flight``, not as errors.  When the sim
vanishes the radio waits ``--sim-grace`` seconds for it; a resumed sim's older ticks rewind the
radio's schedule (queued deliveries dropped, counted).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from agents.types import ShareMessage

from ..keys import CTL_FAULTS, CTL_FAULTS_STATE, CTL_READY, CTL_RUN, CTL_WORLD
from ..mcap_merge import radio_tick_arrays
from ..transport import AliveEvent, Received
from ..wire.control import FaultCommand, RunCommand, decode_control
from ..wire.rejects import RejectCounter, WireError
from ..wire.runtime import decode_world, encode_ready
from ..wire.share import decode_share
from .common import STOP, NodeOptions, NodeShell, load_scenario, results_dir, thread_cpu, write_json
from .radio_core import (
    FAULTS_FILE,
    PROGRESS_FILE,
    PROGRESS_RECORD,
    RadioCore,
    command_dict,
    command_from_dict,
    faults_from_state,
    faults_state,
    load_radio_state,
)
from .timing import DEFAULT_SIM_GRACE_S

__all__ = ["run_radio", "REJOIN_WAIT_S", "REJOIN_SHARE_WAIT_S"]

REJOIN_WAIT_S = 5.0
"""A restarted radio waits at most this long (s) to see every live robot's token and ``radio/rx``
subscriber (their zenoh sessions dial it again, 0.1-1 s apart) before it schedules."""
REJOIN_SHARE_WAIT_S = 1.0
"""A restarted radio waits at most this long (s) for the share messages of its first tick: a robot
that acted before it saw the radio sent its message to nobody."""


# ----------------------------------------------------------------------------------------------
# the node


class _Radio:
    def __init__(self, opts: NodeOptions, shell: NodeShell, core: RadioCore, log, sim_grace: float = DEFAULT_SIM_GRACE_S,
                 previous: dict | None = None) -> None:
        self.opts, self.shell, self.core, self.log = opts, shell, core, log
        self.sim_grace = float(sim_grace)
        self.k = shell.keys
        n = self.n = core.n
        self.rejects = RejectCounter("radio", log)
        self.tx_key = {self.k.radio_tx(r): r for r in range(n)}
        self.rx_key = [self.k.radio_rx(r) for r in range(n)]
        self.alive_robot = {self.k.alive(r): r for r in range(n)}
        self.alive = np.zeros(n, dtype=bool)
        self.sim_alive = False
        self.sim_seen = False
        self.worlds: dict[int, tuple] = {}          # tick -> (WorldState, arrival monotonic)
        self.shares: dict[int, dict[int, tuple[bytes, ShareMessage]]] = {}
        self.next_sched: int | None = None
        self.bundled = -1
        self.latest_world = -1
        self.last_pos: np.ndarray | None = None
        self.pos_hist: dict[int, np.ndarray] = {}
        self.pending: list[tuple[int, FaultCommand, float]] = []
        self.applied: list[dict] = []
        self.plan_applied: list[dict] = []
        self.bytes_per_tick: dict[int, int] = {}
        self.totals_per_tick: dict[int, dict[str, int]] = {}  # after scheduling each tick (MCAP recordings)
        self.missing = np.zeros(n, dtype=np.int64)
        self.stale = np.zeros(n, dtype=np.int64)
        self.duplicate = np.zeros(n, dtype=np.int64)
        self.stop_tick: int | None = None
        self.stop_since: float | None = None
        self.terminated = False
        self.cpu0: float | None = None
        self.faults_log = Path(opts.run_dir) / "faults.jsonl"
        self.state_path = results_dir(opts.run_dir) / FAULTS_FILE
        self.progress_path = results_dir(opts.run_dir) / PROGRESS_FILE
        self._progress_fd: int | None = None
        # restarts: this radio's incarnation (0: the run's first radio) and what it inherited
        self.previous = previous
        self.restarts = int(previous.get("incarnation", 0)) + 1 if previous else 0
        self.previous_last_tick: int | None = None
        self.resumed_at_tick: int | None = None
        self.rejoin_since: float | None = None   # monotonic: first world seen, waiting to reach everyone
        self.first_tick: int | None = None       # the first tick this radio scheduled (its shares: short wait)
        self.last_world_raw: bytes | None = None
        self.lost_in_flight = {"queued_by_previous": 0, "unscheduled_ticks": 0, "unscheduled_shares": 0,
                               "late_shares": 0, "first_tick_missing": 0, "rewound_queued": 0, "rewound_shares": 0}
        self.world_repeats = 0
        self.sim_lost_at: float | None = None
        self.sim_restarts = 0
        self._expected_cache: tuple | None = None  # (world, alive bytes, robots expected): see _expected
        self.rewind_pending = False
        self.rewound_early = False
        self.rewinds: list[dict] = []
        if previous:
            self.core.faults = faults_from_state(previous.get("faults", {}))
            self.core.model.set_faults(self.core.faults)
            self.core.plan_tick = int(previous.get("plan_tick", -1))
            self.plan_applied = list(previous.get("plan_applied", []))
            self.pending = [(int(p["received_at_tick"]), command_from_dict(p["command"]), float(p.get("wall", 0.0)))
                            for p in previous.get("pending", [])]
            self.applied_before = int(previous.get("applied", 0))
            prog = previous.get("progress") or {}
            self.previous_last_tick = prog.get("last_tick")
            self.lost_in_flight["queued_by_previous"] = int(prog.get("queued", 0) or 0)
            log.warning("radio restart %d: faults restored %s, %d pending command(s); the previous radio scheduled "
                        "up to tick %s", self.restarts, faults_state(self.core.faults), len(self.pending),
                        self.previous_last_tick)
        else:
            self.applied_before = 0
        self._state_bytes = b"{}"
        self._refresh_state()

    # -- persistence (restarts) -------------------------------------------------------------
    def persist(self) -> None:
        """Write the faults in force and the pending commands (atomically) for a restarted radio."""
        write_json(self.state_path, {
            "v": 1, "t": "radio_state", "run_id": self.opts.run_id, "incarnation": self.restarts, "pid": os.getpid(),
            "faults": faults_state(self.core.faults), "applied": self.applied_before + len(self.applied),
            "last_seq": self.applied[-1]["seq"] if self.applied else (self.previous or {}).get("last_seq"),
            "pending": [{"received_at_tick": t, "command": command_dict(c), "wall": w} for t, c, w in self.pending],
            "plan_tick": self.core.plan_tick, "plan_applied": self.plan_applied,
            "tick": self.latest_world, "wall": time.time()})

    def mark_progress(self, tick: int) -> None:
        """Record the last scheduled tick (16-byte in-place write, ~us: survives SIGKILL)."""
        if self._progress_fd is None:
            self._progress_fd = os.open(self.progress_path, os.O_RDWR | os.O_CREAT, 0o644)
        os.pwrite(self._progress_fd, PROGRESS_RECORD.pack(self.restarts, tick, self.core.model.pending()), 0)

    def close(self) -> None:
        if self._progress_fd is not None:
            os.close(self._progress_fd)
            self._progress_fd = None

    # -- fault state ----------------------------------------------------------------------
    def _refresh_state(self) -> None:
        state = faults_state(self.core.faults)
        state["applied"] = len(self.applied)
        state["last_seq"] = self.applied[-1]["seq"] if self.applied else None
        state["pending"] = [{"seq": c.seq, "received_at_tick": t} for t, c, _ in self.pending]
        state["tick"] = self.latest_world
        state["restarts"] = self.restarts
        self._state_bytes = json.dumps(state).encode()

    def on_query(self, query) -> None:  # zenoh thread: reply with the last snapshot only
        try:
            query.reply(self.k.ctl(*CTL_FAULTS_STATE), self._state_bytes)
        except Exception as exc:  # pragma: no cover - the querier went away
            self.log.debug("faults state query: %s", exc)

    def apply_pending(self, from_tick: int) -> None:
        keep = []
        for stamp, cmd, wall in self.pending:
            if stamp >= from_tick:
                keep.append((stamp, cmd, wall))
                continue
            counts = self.core.model.totals()
            record = {"applied_from_tick": from_tick, "received_at_tick": stamp, "seq": cmd.seq,
                      "received_wall": wall, "applied_wall": time.time(), "command": command_dict(cmd),
                      "counts_before": counts}
            try:
                self.core.apply(cmd)
                record["faults"] = faults_state(self.core.faults)
                self.log.info("faults from tick %d: %s", from_tick, record["faults"])
            except ValueError as exc:
                record["error"] = str(exc)
                self.rejects.count("bad_fault", str(exc))
            self.applied.append(record)
            with open(self.faults_log, "a") as fh:
                fh.write(json.dumps(record, default=str) + "\n")
        changed = len(keep) != len(self.pending)
        self.pending = keep
        if changed:
            self.persist()
        self._refresh_state()

    # -- inputs ------------------------------------------------------------------------------
    def handle(self, item) -> None:
        if item is STOP:
            self.terminated = True
            return
        if isinstance(item, AliveEvent):
            r = self.alive_robot.get(item.key)
            if r is not None:
                self.alive[r] = item.alive
            elif item.key == self.k.alive_service("sim"):
                if item.alive and self.sim_seen and not self.sim_alive:
                    self.sim_restarts += 1
                    # the resumed sim's first world may have come before its token: rewound already
                    self.rewind_pending = not self.rewound_early
                    self.rewound_early = False
                    self.log.warning("the sim is back (restart %d) after %.1f s: following its ticks", self.sim_restarts,
                                     time.monotonic() - (self.sim_lost_at or time.monotonic()))
                    self.sim_lost_at = None
                elif not item.alive and self.sim_alive:
                    self.sim_lost_at = time.monotonic()
                    self.log.warning("the sim vanished (world at tick %d): waiting %.0f s for it", self.latest_world,
                                     self.sim_grace)
                self.sim_alive = item.alive
                self.sim_seen |= item.alive
            return
        if not isinstance(item, Received):
            return
        r = self.tx_key.get(item.key)
        if r is not None:
            try:
                msg = decode_share(item.payload, expect_id=r)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if self.restarts and (self.next_sched is None or (self.first_tick is None and msg.tick < self.next_sched)
                                  or (self.resumed_at_tick is not None and msg.tick < self.resumed_at_tick)):
                self.lost_in_flight["late_shares"] += 1  # sent before this radio was scheduling: lost
                return
            floor = self.next_sched if self.next_sched is not None else 0
            if self.opts.clock == "realtime":
                floor -= 50  # late messages still go out (late), very old ones do not
            if msg.tick < floor:
                self.stale[r] += 1
                return
            if msg.tick > self.latest_world + 2:
                self.rejects.count("future_tick", f"share of tick {msg.tick} while the world is at {self.latest_world}")
                return
            slot = self.shares.setdefault(msg.tick, {})
            if r in slot:
                self.duplicate[r] += 1
                return
            slot[r] = (item.payload, msg)
            return
        if item.key == self.k.ctl(CTL_WORLD):
            try:
                w = decode_world(item.payload, n=self.n)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            sim_gone = self.sim_seen and not self.sim_alive  # its token's return may still be on the way
            if (self.rewind_pending or sim_gone) and self.next_sched is not None:
                self.rewind(w.tick)  # the first world of a resumed sim
                self.rewound_early = sim_gone
            self.rewind_pending = False
            if item.payload == self.last_world_raw:
                self.world_repeats += 1  # the sim repeats its world for a radio that (re)joined
                return
            if w.tick in self.worlds or (self.next_sched is not None and w.tick < self.next_sched):
                self.rejects.count("stale_world", f"world of tick {w.tick} again")
                return
            self.last_world_raw = item.payload
            self.worlds[w.tick] = (w, time.monotonic())
            self.latest_world = max(self.latest_world, w.tick)
            self.last_pos = w.pos
            if self.next_sched is None:
                self.next_sched = w.tick
                self.cpu0 = sum(os.times()[:2])
                if self.restarts or w.tick > 0:
                    self.restarts = max(self.restarts, 1)  # a tick > 0 first: the run went on without a radio
                    if self.opts.clock == "lockstep":
                        self.rejoin_since = time.monotonic()
                    self.log.warning("radio restart %d: first world is tick %d; rejoining", self.restarts, w.tick)
                    self.persist()
                else:
                    self.persist()  # the run started: a radio started later is a restart
            return
        if item.key == self.k.ctl(CTL_FAULTS):
            try:
                cmd = decode_control(item.payload)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if not isinstance(cmd, FaultCommand):
                self.rejects.count("bad_type", "a run command on ctl/faults")
                return
            self.log.info("fault command seq %d received at tick %d: %s", cmd.seq, self.latest_world, command_dict(cmd))
            self.pending.append((self.latest_world, cmd, time.time()))
            self.persist()  # before the state says it holds the command: `faults set` returns on that
            self._refresh_state()
            return
        if item.key == self.k.ctl(CTL_RUN):
            try:
                cmd = decode_control(item.payload)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if isinstance(cmd, RunCommand) and cmd.op == "stop":
                self.terminated = self.terminated or cmd.reason == "terminated"
                if self.stop_tick is None:
                    self.stop_tick = cmd.tick if cmd.tick is not None else self.latest_world + 1
                    self.stop_since = time.monotonic()
            return

    # -- restarts -------------------------------------------------------------------------------
    def rewind(self, tick: int) -> None:
        """A resumed sim publishes ``tick`` (its checkpoint, possibly older than what was
        scheduled): drop what belongs to the abandoned ticks >= ``tick`` (worlds, shares and,
        when the schedule was past ``tick``, every queued delivery), and publish the bundles of
        ``tick`` again (a robot that rewinds waits for them)."""
        old = self.next_sched if self.next_sched is not None else tick
        queued = self.core.drop_queued() if tick < old else 0
        shares = sum(len(v) for t, v in self.shares.items() if t >= tick)
        self.lost_in_flight["rewound_queued"] += queued
        self.lost_in_flight["rewound_shares"] += shares
        self.shares = {t: v for t, v in self.shares.items() if t < tick}
        self.worlds = {t: v for t, v in self.worlds.items() if t < tick}
        self.last_world_raw = None
        self.next_sched = min(old, tick)
        self.bundled = min(self.bundled, tick - 1)
        self.latest_world = max(self.worlds) if self.worlds else tick - 1
        self.pending = [(min(t, tick - 1), c, w) for t, c, w in self.pending]
        self.rewinds.append({"from_tick": old, "to_tick": tick, "dropped_queued": queued, "dropped_shares": shares,
                             "wall": time.time()})
        self.log.warning("the sim resumed at tick %d (the radio was at %d): %d queued deliveries and %d shares dropped",
                         tick, old, queued, shares)

    def rejoin_wait(self, w) -> float | None:
        """A restarted radio: seconds to wait until it reaches every live robot of ``w`` (None:
        go).  Then it resumes at the newest world it holds; older ones are skipped (lost)."""
        if self.rejoin_since is None:
            return None
        need = np.flatnonzero(w.live)
        missing = [int(r) for r in need if not (self.alive[r] and self.shell.bridge.has_subscribers(self.rx_key[r]))]
        left = self.rejoin_since + REJOIN_WAIT_S - time.monotonic()
        if missing and left > 0:
            return min(left, 0.05)
        if missing:
            self.log.warning("radio restart: robots %s unreachable after %.0f s; going on", missing, REJOIN_WAIT_S)
        self.rejoin_since = None
        newest = max(self.worlds)
        for t in [t for t in self.worlds if t < newest]:
            del self.worlds[t]
        self.lost_in_flight["late_shares"] += sum(len(v) for t, v in self.shares.items() if t < newest)
        self.shares = {t: v for t, v in self.shares.items() if t >= newest}
        self.next_sched = self.resumed_at_tick = newest
        prev = self.previous_last_tick
        gap_from = (prev + 1) if prev is not None and prev >= 0 else newest
        self.lost_in_flight["unscheduled_ticks"] = max(0, newest - gap_from)
        self.lost_in_flight["unscheduled_shares"] = max(0, newest - gap_from) * int(self.worlds[newest][0].live.sum())
        self.log.warning("radio restart %d: resuming at tick %d (previous radio scheduled up to %s)", self.restarts,
                         newest, prev)
        return None

    # -- advancing --------------------------------------------------------------------------------
    def publish_bundles(self, tick: int, receivers: np.ndarray) -> None:
        for r, data in self.core.bundles(tick, receivers).items():
            self.shell.put(self.rx_key[r], data)
        self.bundled = max(self.bundled, tick)

    def schedule(self, tick: int, pos: np.ndarray, live: np.ndarray) -> None:
        self.apply_pending(tick)
        landed = self.core.apply_plan(tick)
        if landed:
            for record in landed:
                self.log.info("fault plan at tick %d: %s", record["tick"], record["applied"])
            self.plan_applied.extend(landed)
            self.persist()
            self._refresh_state()
        got = self.shares.pop(tick, {})
        self.bytes_per_tick[tick] = self.core.schedule(tick, pos, got, receivers=live)
        self.totals_per_tick[tick] = self.core.model.totals()
        if self.first_tick is None:
            self.first_tick = tick
        self.mark_progress(tick)

    def _expected(self, w) -> frozenset[int]:
        """The robots whose share message of world ``w``'s tick the radio waits for (live and
        alive); cached, as each arrival of a share asks again."""
        alive = self.alive.tobytes()
        cached = self._expected_cache
        if cached is None or cached[0] is not w or cached[1] != alive:
            cached = self._expected_cache = (w, alive, frozenset(np.flatnonzero(w.live & self.alive).tolist()))
        return cached[2]

    def advance_lockstep(self) -> float | None:
        """Do what can be done now; returns seconds until the current deadline (None: none)."""
        while self.next_sched is not None:
            if self.rejoin_since is not None and self.worlds:
                wait = self.rejoin_wait(self.worlds[max(self.worlds)][0])
                if wait is not None:
                    return wait
            k = self.next_sched
            if self.bundled < k and k in self.worlds:
                w = self.worlds[k][0]
                self.publish_bundles(k, w.live & self.alive)  # tick 0 (or the first tick seen)
            if k not in self.worlds:
                return None
            w, arrived = self.worlds[k]
            got = self.shares.get(k, {})
            expected = self._expected(w)
            if not got.keys() >= expected:
                first = self.restarts and self.first_tick is None  # shares sent before it could hear them
                limit = self.opts.deadline
                if first:
                    limit = REJOIN_SHARE_WAIT_S if limit is None else min(limit, REJOIN_SHARE_WAIT_S)
                left = None if limit is None else arrived + limit - time.monotonic()
                if left is None or left > 0:
                    return left
                for r in sorted(expected - got.keys()):
                    if first:
                        self.lost_in_flight["first_tick_missing"] += 1
                        continue
                    self.missing[r] += 1
                    if self.missing[r] == 1:
                        self.log.warning("robot %d sent no share message for tick %d (deadline)", r, k)
            self.schedule(k, w.pos, w.live)
            self.publish_bundles(k + 1, w.live & self.alive)
            del self.worlds[k]
            self.next_sched = k + 1
        return None

    def advance_realtime(self) -> None:
        while self.worlds:
            k = min(self.worlds)
            w, _ = self.worlds.pop(k)
            self.pos_hist[k] = w.pos
            for t in sorted(t for t in self.shares if t < k):
                # positions of the tick the message was sent (the latest known if long gone)
                self.schedule(t, self.pos_hist.get(t, w.pos), w.live)
            for t in [t for t in self.pos_hist if t < k - 100]:
                del self.pos_hist[t]
            self.publish_bundles(k, w.live & self.alive)
            self.next_sched = k

    def sim_gone(self) -> bool:
        """The sim vanished and did not come back within ``sim_grace`` seconds."""
        if not self.sim_seen or self.sim_alive:
            return False
        return self.sim_lost_at is None or time.monotonic() - self.sim_lost_at >= self.sim_grace

    def finished(self) -> bool:
        if self.terminated:
            return True
        if self.sim_gone():
            return True
        if self.stop_tick is not None:
            if self.next_sched is None or self.next_sched >= self.stop_tick or self.opts.clock == "realtime":
                return True
            grace = self.opts.deadline if self.opts.deadline is not None else 5.0
            if time.monotonic() - (self.stop_since or 0) > grace + 1.0:
                return True
        return False

    async def run(self) -> str:
        last_ready = 0.0
        while True:
            if self.opts.clock == "lockstep":
                left = self.advance_lockstep()
            else:
                self.advance_realtime()
                left = None
            if self.finished():
                break
            if self.next_sched is None:  # before tick 0: tell the sim whom we can reach
                now = time.monotonic()
                if now - last_ready > 0.2:
                    last_ready = now
                    reach = [r for r in range(self.n) if self.shell.bridge.has_subscribers(self.rx_key[r])]
                    self.shell.put(self.k.ctl(CTL_READY), encode_ready("radio", reach))
                left = 0.05 if left is None else min(left, 0.05)
            elif left is None or left > 0.5:
                left = 0.5  # look at stop conditions now and then
            item = await self.shell.next(max(left, 0.0))
            if item is not None:
                self.handle(item)
                for item in self.shell.inbox.drain_nowait():  # everything already queued, before advancing again
                    self.handle(item)
        if self.terminated:
            return "terminated"
        if self.sim_gone() and self.stop_tick is None:
            return "sim_lost"
        return "ok"

    def summary(self, status: str) -> dict:
        ticks = sorted(self.bytes_per_tick)
        return {
            "status": status, "ticks_scheduled": len(ticks), "last_tick": ticks[-1] if ticks else None,
            "totals": self.core.model.totals(), "bytes_sent": int(sum(self.bytes_per_tick.values())),
            "missing_shares_per_robot": self.missing.tolist(), "stale_shares_per_robot": self.stale.tolist(),
            "duplicate_shares_per_robot": self.duplicate.tolist(), "rejects": self.rejects.snapshot(),
            "faults": faults_state(self.core.faults), "faults_applied": self.applied, "plan_applied": self.plan_applied,
            "faults_pending": [command_dict(c) for _, c, _ in self.pending],
            "bytes_out": self.shell.bytes_out, "msgs_out": self.shell.msgs_out,
            "cpu_s": round(sum(os.times()[:2]), 3), "cpu_startup_s": self.cpu0, "thread_cpu_s": thread_cpu(),
            "restarts": self.restarts, "resumed_at_tick": self.resumed_at_tick, "first_tick": self.first_tick,
            "previous_last_tick": self.previous_last_tick, "lost_in_flight": dict(self.lost_in_flight),
            "world_repeats": self.world_repeats, "sim_restarts": self.sim_restarts, "rewinds": self.rewinds,
        }


def write_results(run_dir: Path, radio: _Radio, summary: dict) -> None:
    out = results_dir(run_dir)
    ticks = sorted(radio.bytes_per_tick)
    arrays = {"tick": np.asarray(ticks, np.int64),
              "bytes": np.asarray([radio.bytes_per_tick[t] for t in ticks], np.int64)}
    arrays.update({f"count_{k}": v for k, v in radio.core.model.counts.items()})
    arrays.update(radio_tick_arrays(radio.totals_per_tick))
    tmp = out / "radio.tmp.npz"
    np.savez(tmp, **arrays)  # type: ignore[arg-type]  # numpy's stubs type **kwds against its keyword-only parameters
    tmp.replace(out / "radio.npz")
    write_json(out / "radio.json", summary)


async def run_radio(opts: NodeOptions, log=None, sim_grace: float = DEFAULT_SIM_GRACE_S) -> int:
    """The radio node; ``sim_grace``: seconds to wait for a vanished sim (0: stop at once).
    A radio started while its run goes on (``nodes/radio-faults.json`` present) rejoins it."""
    import logging

    log = log or logging.getLogger("swarm.radio")
    sc = load_scenario(opts.run_dir)
    core = RadioCore(sc)
    try:
        previous = load_radio_state(opts.run_dir, opts.run_id)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    async with NodeShell(opts, "radio", log) as shell:
        radio = _Radio(opts, shell, core, log, sim_grace=sim_grace, previous=previous)
        k = shell.keys
        inbox = shell.inbox
        inbox.add(k.all_radio_tx)
        inbox.add(k.ctl(CTL_WORLD))
        inbox.add(k.ctl(CTL_FAULTS))
        inbox.add(k.ctl(CTL_RUN))
        inbox.add_alive(k.all_alive)
        queryable = shell.session.declare_queryable(k.ctl(*CTL_FAULTS_STATE), radio.on_query)
        for key in radio.rx_key + [k.ctl(CTL_READY)]:
            shell.bridge.publisher(key)
        shell.bridge.declare_alive(k.alive_service("radio"))
        write_json(results_dir(opts.run_dir) / "radio.ready", {"pid": os.getpid(), "listen": list(opts.transport.listen or ())})
        log.info("radio up: run %s, %d robots, range %.0f px, %s", opts.run_id, core.n, sc.preset.radio_range, opts.clock)
        try:
            status = await radio.run()
        finally:
            queryable.undeclare()
            radio.close()
        log.info("radio done (%s): %s", status, core.model.totals())
        write_results(opts.run_dir, radio, radio.summary(status))
    return 0
