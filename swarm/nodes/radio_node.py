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

Faults (``ctl/faults``, :class:`swarm.wire.FaultCommand`) received while the world is at tick j
apply from the messages sent at tick j + 1 (before tick 0: from tick 0).  Each application is
appended to ``RUN_DIR/faults.jsonl`` (tick, command, resulting faults, counters before); the
current faults are served on the queryable ``ctl/faults/state`` (JSON).
Results: ``nodes/radio.json`` and ``nodes/radio.npz`` (bytes per tick, per-link counters).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Optional

import numpy as np

from agents.team import run_seeds
from agents.types import ShareMessage
from sim.radio import Delivery, LinkFaults, LinkParams, RadioModel

from ..scenario import Scenario
from ..transport import AliveEvent, Received
from ..wire import (
    FaultCommand, RejectCounter, RunCommand, WireError, decode_control, decode_share, decode_world, encode_bundle,
    encode_ready, encode_share,
)
from .common import thread_cpu, STOP, NodeOptions, NodeShell, load_scenario, results_dir, write_json

__all__ = ["RadioCore", "faults_after", "faults_state", "run_radio"]


def faults_after(current: LinkFaults, cmd: FaultCommand, n: int) -> LinkFaults:
    """The faults after applying ``cmd`` to ``current`` (a team of ``n`` robots).

    ``set`` without a link changes the team-wide values (``down`` without a link: every link);
    with ``link=(a, b)`` it changes the directed link a -> b only; ``partition`` replaces the
    partition (``[]`` removes it).  ``clear`` without a link restores the configured radio;
    with a link it drops that link's overrides and its ``down`` flag.
    """
    if cmd.op == "clear":
        if cmd.link is None:
            return LinkFaults()
        per = dict(current.per_link)
        per.pop(tuple(cmd.link), None)
        return replace(current, per_link=per, down=current.down - {tuple(cmd.link)})
    if cmd.op != "set":
        raise ValueError(f"unknown faults op {cmd.op!r}")
    f = current
    if cmd.link is None:
        f = replace(f, loss=f.loss if cmd.loss is None else cmd.loss,
                    noise_sigma=f.noise_sigma if cmd.noise is None else cmd.noise,
                    latency_ticks=f.latency_ticks if cmd.latency is None else cmd.latency)
        if cmd.down is not None:
            f = replace(f, down=frozenset((a, b) for a in range(n) for b in range(n) if a != b) if cmd.down else frozenset())
    else:
        link = (int(cmd.link[0]), int(cmd.link[1]))
        old = f.per_link.get(link, LinkParams())
        new = LinkParams(loss=old.loss if cmd.loss is None else cmd.loss,
                         latency_ticks=old.latency_ticks if cmd.latency is None else cmd.latency,
                         noise_sigma=old.noise_sigma if cmd.noise is None else cmd.noise)
        per = dict(f.per_link)
        per[link] = new
        down = f.down
        if cmd.down is not None:
            down = (down | {link}) if cmd.down else (down - {link})
        f = replace(f, per_link=per, down=frozenset(down))
    if cmd.partition is not None:
        f = replace(f, partition=tuple(frozenset(g) for g in cmd.partition))
    return f


def faults_state(f: LinkFaults) -> dict:
    """JSON-able view of the active faults (what ``swarm faults show`` prints)."""
    return {
        "loss": f.loss, "noise": f.noise_sigma, "latency": f.latency_ticks,
        "down": sorted([a, b] for a, b in f.down),
        "partition": [sorted(g) for g in f.partition],
        "per_link": {f"{a}:{b}": {"loss": p.loss, "noise": p.noise_sigma, "latency": p.latency_ticks}
                     for (a, b), p in sorted(f.per_link.items())},
    }


class RadioCore:
    """The medium of one run: pure (no I/O), deterministic given the order of calls."""

    def __init__(self, sc: Scenario) -> None:
        cfg = sc.preset
        self.n = int(sc.n_agents)
        self.model = RadioModel(self.n, cfg.radio, cfg.radio_range, run_seeds(sc.seed)["radio"])
        self.faults = LinkFaults()
        self._encoded: dict[int, bytes] = {}

    def apply(self, cmd: FaultCommand) -> LinkFaults:
        """Apply a fault command (ValueError when it names robots outside the team)."""
        new = faults_after(self.faults, cmd, self.n)
        self.model.set_faults(new)
        self.faults = new
        return new

    def schedule(self, tick: int, positions: np.ndarray, shares: dict[int, tuple[bytes, ShareMessage]],
                 receivers: Optional[np.ndarray] = None) -> int:
        """Put the share messages of ``tick`` (sender -> (its bytes, decoded)) on the air with
        the true ``positions`` (N, 2) of that tick; returns their radio bytes (payload_bytes)."""
        senders = sorted(shares)
        if not senders:
            return 0
        msgs = [shares[s][1] for s in senders]
        out = self.model.schedule(tick, senders, positions, [[m.obstacles, m.explored, m] for m in msgs],
                                  receivers=None if receivers is None else np.flatnonzero(receivers))
        for d in out:
            raw, msg = shares[d.sender]
            self._encoded[id(d)] = raw if self._untouched(d, msg) else encode_share(
                replace(msg, obstacles=d.payloads[0], explored=d.payloads[1]))
        return int(sum(m.payload_bytes() for m in msgs))

    @staticmethod
    def _untouched(d: Delivery, msg: ShareMessage) -> bool:
        for got, sent in zip(d.payloads[:2], (msg.obstacles, msg.explored)):
            if got is sent:
                continue
            if isinstance(got, np.ndarray) and isinstance(sent, np.ndarray) and np.array_equal(got, sent):
                continue
            return False
        return True

    def deliveries(self, tick: int) -> dict[int, list[bytes]]:
        """The encoded share messages due at ``tick`` per receiver (pop_due order)."""
        due = self.model.pop_due(tick)
        return {r: [self._encoded.pop(id(d)) for d in ds] for r, ds in due.items()}

    def bundles(self, tick: int, receivers: np.ndarray) -> dict[int, bytes]:
        """One bundle per receiver in ``receivers`` (N,) bool, empty ones included."""
        due = self.deliveries(tick)
        return {int(r): encode_bundle(int(r), tick, due.get(int(r), [])) for r in np.flatnonzero(receivers)}


# ----------------------------------------------------------------------------------------------
# the node


class _Radio:
    def __init__(self, opts: NodeOptions, shell: NodeShell, core: RadioCore, log) -> None:
        self.opts, self.shell, self.core, self.log = opts, shell, core, log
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
        self.next_sched: Optional[int] = None
        self.bundled = -1
        self.latest_world = -1
        self.last_pos: Optional[np.ndarray] = None
        self.pos_hist: dict[int, np.ndarray] = {}
        self.pending: list[tuple[int, FaultCommand, float]] = []
        self.applied: list[dict] = []
        self.bytes_per_tick: dict[int, int] = {}
        self.missing = np.zeros(n, dtype=np.int64)
        self.stale = np.zeros(n, dtype=np.int64)
        self.duplicate = np.zeros(n, dtype=np.int64)
        self.stop_tick: Optional[int] = None
        self.stop_since: Optional[float] = None
        self.terminated = False
        self.cpu0: Optional[float] = None
        self.faults_log = Path(opts.run_dir) / "faults.jsonl"
        self._state_bytes = b"{}"
        self._refresh_state()

    # -- fault state ----------------------------------------------------------------------
    def _refresh_state(self) -> None:
        state = faults_state(self.core.faults)
        state["applied"] = len(self.applied)
        state["last_seq"] = self.applied[-1]["seq"] if self.applied else None
        state["pending"] = [{"seq": c.seq, "received_at_tick": t} for t, c, _ in self.pending]
        state["tick"] = self.latest_world
        self._state_bytes = json.dumps(state).encode()

    def on_query(self, query) -> None:  # zenoh thread: reply with the last snapshot only
        try:
            query.reply(self.k.faults_state, self._state_bytes)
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
                      "received_wall": wall, "applied_wall": time.time(), "command": _command_dict(cmd),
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
        self.pending = keep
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
        if item.key == self.k.world:
            try:
                w = decode_world(item.payload, n=self.n)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if w.tick in self.worlds or (self.next_sched is not None and w.tick < self.next_sched):
                self.rejects.count("stale_world", f"world of tick {w.tick} again")
                return
            self.worlds[w.tick] = (w, time.monotonic())
            self.latest_world = max(self.latest_world, w.tick)
            self.last_pos = w.pos
            if self.next_sched is None:
                self.next_sched = w.tick
                self.cpu0 = sum(os.times()[:2])
            return
        if item.key == self.k.faults:
            try:
                cmd = decode_control(item.payload)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if not isinstance(cmd, FaultCommand):
                self.rejects.count("bad_type", "a run command on ctl/faults")
                return
            self.log.info("fault command seq %d received at tick %d: %s", cmd.seq, self.latest_world, _command_dict(cmd))
            self.pending.append((self.latest_world, cmd, time.time()))
            self._refresh_state()
            return
        if item.key == self.k.run:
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

    # -- advancing --------------------------------------------------------------------------------
    def publish_bundles(self, tick: int, receivers: np.ndarray) -> None:
        for r, data in self.core.bundles(tick, receivers).items():
            self.shell.put(self.rx_key[r], data)
        self.bundled = max(self.bundled, tick)

    def schedule(self, tick: int, pos: np.ndarray, live: np.ndarray) -> None:
        self.apply_pending(tick)
        got = self.shares.pop(tick, {})
        self.bytes_per_tick[tick] = self.core.schedule(tick, pos, got, receivers=live)

    def advance_lockstep(self) -> Optional[float]:
        """Do what can be done now; returns seconds until the current deadline (None: none)."""
        while self.next_sched is not None:
            k = self.next_sched
            if self.bundled < k and k in self.worlds:
                w = self.worlds[k][0]
                self.publish_bundles(k, w.live & self.alive)  # tick 0 (or the first tick seen)
            if k not in self.worlds:
                return None
            w, arrived = self.worlds[k]
            expected = w.live & self.alive
            got = self.shares.get(k, {})
            missing = [r for r in np.flatnonzero(expected) if int(r) not in got]
            if missing:
                left = None if self.opts.deadline is None else arrived + self.opts.deadline - time.monotonic()
                if left is None or left > 0:
                    return left
                for r in missing:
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

    def finished(self) -> bool:
        if self.terminated:
            return True
        if self.sim_seen and not self.sim_alive:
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
                    self.shell.put(self.k.ready, encode_ready("radio", reach))
                left = 0.05 if left is None else min(left, 0.05)
            elif left is None or left > 0.5:
                left = 0.5  # look at stop conditions now and then
            item = await self.shell.next(max(left, 0.0))
            if item is not None:
                self.handle(item)
                while True:  # everything already queued, before advancing again
                    item = await self.shell.next(0)
                    if item is None:
                        break
                    self.handle(item)
        if self.terminated:
            return "terminated"
        if self.sim_seen and not self.sim_alive and self.stop_tick is None:
            return "sim_lost"
        return "ok"

    def summary(self, status: str) -> dict:
        ticks = sorted(self.bytes_per_tick)
        return {
            "status": status, "ticks_scheduled": len(ticks), "last_tick": ticks[-1] if ticks else None,
            "totals": self.core.model.totals(), "bytes_sent": int(sum(self.bytes_per_tick.values())),
            "missing_shares_per_robot": self.missing.tolist(), "stale_shares_per_robot": self.stale.tolist(),
            "duplicate_shares_per_robot": self.duplicate.tolist(), "rejects": self.rejects.snapshot(),
            "faults": faults_state(self.core.faults), "faults_applied": self.applied,
            "faults_pending": [_command_dict(c) for _, c, _ in self.pending],
            "bytes_out": self.shell.bytes_out, "msgs_out": self.shell.msgs_out,
            "cpu_s": round(sum(os.times()[:2]), 3), "cpu_startup_s": self.cpu0, "thread_cpu_s": thread_cpu(),
        }


def _command_dict(cmd: FaultCommand) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in cmd.__dict__.items() if v is not None}


def write_results(run_dir: Path, radio: _Radio, summary: dict) -> None:
    out = results_dir(run_dir)
    ticks = sorted(radio.bytes_per_tick)
    arrays = {"tick": np.asarray(ticks, np.int64),
              "bytes": np.asarray([radio.bytes_per_tick[t] for t in ticks], np.int64)}
    arrays.update({f"count_{k}": v for k, v in radio.core.model.counts.items()})
    tmp = out / "radio.tmp.npz"
    np.savez(tmp, **arrays)
    tmp.replace(out / "radio.npz")
    write_json(out / "radio.json", summary)


async def run_radio(opts: NodeOptions, log=None) -> int:
    import logging

    log = log or logging.getLogger("swarm.radio")
    sc = load_scenario(opts.run_dir)
    core = RadioCore(sc)
    async with NodeShell(opts, "radio", log) as shell:
        radio = _Radio(opts, shell, core, log)
        k = shell.keys
        inbox = shell.inbox
        inbox.add(k.all_radio_tx)
        inbox.add(k.world)
        inbox.add(k.faults)
        inbox.add(k.run)
        inbox.add_alive(k.all_alive)
        queryable = shell.session.declare_queryable(k.faults_state, radio.on_query)
        for key in radio.rx_key + [k.ready]:
            shell.bridge.publisher(key)
        shell.bridge.declare_alive(k.alive_service("radio"))
        write_json(results_dir(opts.run_dir) / "radio.ready", {"pid": os.getpid(), "listen": list(opts.transport.listen or ())})
        log.info("radio up: run %s, %d robots, range %.0f px, %s", opts.run_id, core.n, sc.preset.radio_range, opts.clock)
        try:
            status = await radio.run()
        finally:
            queryable.undeclare()
        log.info("radio done (%s): %s", status, core.model.totals())
        write_results(opts.run_dir, radio, radio.summary(status))
    return 0
