"""The radio node's pure parts: fault commands applied to :class:`sim.radio.LinkFaults`, their
persisted state (``nodes/radio-faults.json``, reloaded by a restarted radio), and
:class:`RadioCore`, the medium of one run (the link model of ``sim`` per tick, with true
positions).  No I/O but reading the saved fault state."""

from __future__ import annotations

import json
import math
import struct
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.team import run_seeds
from agents.types import ShareMessage
from sim.radio import Delivery, LinkFaults, LinkParams, RadioModel

from ..scenario import Scenario
from ..wire.control import FaultCommand
from ..wire.share import encode_framed_bundle, encode_share, frame_bin

__all__ = ["RadioCore", "faults_after", "faults_state", "faults_from_state", "load_radio_state", "FAULTS_FILE",
           "PROGRESS_FILE", "PROGRESS_RECORD", "command_dict", "command_from_dict"]

FAULTS_FILE = "radio-faults.json"
"""``RUN_DIR/nodes/`` file with the faults in force, the pending commands and the incarnation."""
PROGRESS_FILE = "radio.progress"
"""``RUN_DIR/nodes/`` file: int64 incarnation, last scheduled tick, deliveries queued (little endian)."""
PROGRESS_RECORD = struct.Struct("<qqq")
"""The record of :data:`PROGRESS_FILE`, rewritten in place every tick by the radio node."""


def faults_after(current: LinkFaults, cmd: FaultCommand, n: int) -> LinkFaults:
    """The faults after applying ``cmd`` to ``current`` (a team of ``n`` robots).

    ``set`` without a link changes the team-wide values (``down`` without a link: every link);
    with ``link=(a, b)`` it changes the directed link a -> b only; ``partition`` replaces the
    partition (``[]`` removes it).  ``bandwidth``/``channel`` (bytes/s, ``inf``: unlimited) are
    per robot, never per link.  ``clear`` without a link restores the configured radio;
    with a link it drops that link's overrides and its ``down`` flag.
    """
    if cmd.op == "clear":
        if cmd.link is None:
            return LinkFaults()
        link = (int(cmd.link[0]), int(cmd.link[1]))
        per = dict(current.per_link)
        per.pop(link, None)
        return replace(current, per_link=per, down=current.down - {link})
    if cmd.op != "set":
        raise ValueError(f"unknown faults op {cmd.op!r}")
    f = current
    if cmd.bandwidth is not None or cmd.channel is not None:
        if cmd.link is not None:
            raise ValueError("bandwidth and channel are limits per robot, not per link")
        f = replace(f, bandwidth=f.bandwidth if cmd.bandwidth is None else cmd.bandwidth,
                    channel=f.channel if cmd.channel is None else cmd.channel)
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
        "bandwidth": _rate_state(f.bandwidth), "channel": _rate_state(f.channel),
        "down": sorted([a, b] for a, b in f.down),
        "partition": [sorted(g) for g in f.partition],
        "per_link": {f"{a}:{b}": {"loss": p.loss, "noise": p.noise_sigma, "latency": p.latency_ticks}
                     for (a, b), p in sorted(f.per_link.items())},
    }


def _rate_state(v: float | None) -> float | str | None:
    """An airtime limit as JSON: None (the configured one), ``"off"`` (unlimited) or bytes/s."""
    return "off" if v is not None and math.isinf(v) else v


def _rate_from_state(v) -> float | None:
    return math.inf if v == "off" else (None if v is None else float(v))


def faults_from_state(d: dict) -> LinkFaults:
    """Inverse of :func:`faults_state` (ValueError on a malformed one)."""
    try:
        per = {}
        for key, p in dict(d.get("per_link", {})).items():
            a, b = (int(v) for v in str(key).split(":"))
            per[(a, b)] = LinkParams(loss=p.get("loss"), latency_ticks=p.get("latency"), noise_sigma=p.get("noise"))
        return LinkFaults(loss=d.get("loss"), latency_ticks=d.get("latency"), noise_sigma=d.get("noise"),
                          bandwidth=_rate_from_state(d.get("bandwidth")), channel=_rate_from_state(d.get("channel")),
                          down=frozenset((int(a), int(b)) for a, b in d.get("down", [])),
                          partition=tuple(frozenset(int(r) for r in g) for g in d.get("partition", [])),
                          per_link=per)
    except (TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"bad faults state {d!r}: {exc}") from None


def command_from_dict(d: dict) -> FaultCommand:
    """The :class:`FaultCommand` of :func:`command_dict`'s JSON form (persisted pending commands)."""
    d = dict(d)
    if d.get("link") is not None:
        d["link"] = tuple(int(v) for v in d["link"])
    if d.get("partition") is not None:
        d["partition"] = tuple(tuple(int(r) for r in g) for g in d["partition"])
    return FaultCommand(**d)


def load_radio_state(run_dir: Path, run_id: str) -> dict | None:
    """The persisted radio state of this run (``nodes/radio-faults.json``), or None when there is
    none (a fresh run).  ValueError (one line) when it is unreadable or from another run."""
    path = Path(run_dir) / "nodes" / FAULTS_FILE
    if not path.is_file():
        return None
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path} is not readable radio state: {exc}") from None
    if not isinstance(state, dict) or state.get("v") != 1 or state.get("t") != "radio_state":
        raise ValueError(f"{path} is not radio state (v 1)")
    if state.get("run_id") != run_id:
        raise ValueError(f"{path} is from run {state.get('run_id')!r}, not {run_id!r}")
    faults_from_state(state.get("faults", {}))  # validates
    state["progress"] = None
    prog = Path(run_dir) / "nodes" / PROGRESS_FILE
    try:
        raw = prog.read_bytes()
        if len(raw) == PROGRESS_RECORD.size:
            inc, last, queued = PROGRESS_RECORD.unpack(raw)
            state["progress"] = {"incarnation": inc, "last_tick": last, "queued": queued}
    except OSError:
        pass
    return state


class RadioCore:
    """The medium of one run: pure (no I/O), deterministic given the order of calls.

    ``plan``: the scenario's fault timeline; :meth:`apply_plan` sets its radio events of a tick
    just before that tick's messages are scheduled, as :class:`agents.team.EmbeddedTeam` does;
    ``plan_tick``: the last tick whose events were applied (-1: none yet)."""

    def __init__(self, sc: Scenario) -> None:
        cfg = sc.preset
        self.n = int(sc.n_agents)
        self.model = RadioModel(self.n, cfg.radio, cfg.radio_range, run_seeds(sc.seed)["radio"], dt=cfg.world.dt)
        self.faults = LinkFaults()
        self.plan = sc.faults
        self.plan_tick = -1
        # id(Delivery) -> (its message's bytes, the same framed as a msgpack bin), until it is due
        self._encoded: dict[int, tuple[bytes, bytes]] = {}

    def apply_plan(self, tick: int) -> list[dict]:
        """Set the plan's radio events with ``plan_tick < tick' <= tick`` (in order, the radio set
        once); returns their :func:`swarm.faultplan.timeline_record` s (one per event tick)."""
        if self.plan is None or tick <= self.plan_tick:
            return []
        from ..faultplan import apply_events, timeline_record

        records = []
        for t, events in self.plan.radio_between(self.plan_tick, tick):
            counts = self.model.totals()
            new = apply_events(self.faults, events)
            self.model.set_faults(new)
            self.faults = new
            records.append(timeline_record(t, events, new, counts))
        self.plan_tick = int(tick)
        return records

    def apply(self, cmd: FaultCommand) -> LinkFaults:
        """Apply a fault command (ValueError when it names robots outside the team)."""
        new = faults_after(self.faults, cmd, self.n)
        self.model.set_faults(new)
        self.faults = new
        return new

    def schedule(self, tick: int, positions: np.ndarray, shares: dict[int, tuple[bytes, ShareMessage]],
                 receivers: np.ndarray | None = None) -> int:
        """Put the share messages of ``tick`` (sender -> (its bytes, decoded)) on the air with
        the true ``positions`` (N, 2) of that tick; returns their radio bytes (payload_bytes)."""
        senders = sorted(shares)
        if not senders:
            return 0
        msgs = [shares[s][1] for s in senders]
        sizes = [m.payload_bytes() for m in msgs]
        out = self.model.schedule(tick, senders, positions, [[m.obstacles, m.explored, m] for m in msgs],
                                  receivers=None if receivers is None else np.flatnonzero(receivers), sizes=sizes)
        # the receivers of a noiseless message share one payload tuple (and come one after the
        # other): check and frame it once
        pairs: list[tuple[bytes, bytes]] = []
        last: Any = None
        last_sender = -1
        pair = (b"", b"")
        for d in out:
            if d.payloads is not last or d.sender != last_sender:
                last, last_sender = d.payloads, d.sender
                raw, msg = shares[d.sender]
                if not self._untouched(d, msg):
                    raw = encode_share(replace(msg, obstacles=last[0], explored=last[1]))
                pair = (raw, frame_bin(raw))
            pairs.append(pair)
        self._encoded.update(zip(map(id, out), pairs))
        return int(sum(sizes))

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
        return {r: [raw for raw, _ in pairs] for r, pairs in self._due(tick).items()}

    def _due(self, tick: int) -> dict[int, list[tuple[bytes, bytes]]]:
        """:meth:`deliveries`, each message as (its bytes, the same framed as a msgpack bin)."""
        due = self.model.pop_due(tick)
        encoded = self._encoded
        return {r: [encoded.pop(id(d)) for d in ds] for r, ds in due.items()}

    def drop_queued(self) -> int:
        """Forget every queued delivery (a rewind of the clock); returns how many there were."""
        dropped = self.model.pop_due(2 ** 62)
        self._encoded.clear()
        return int(sum(len(v) for v in dropped.values()))

    def bundles(self, tick: int, receivers: np.ndarray) -> dict[int, bytes]:
        """One bundle per receiver in ``receivers`` (N,) bool, empty ones included."""
        due = self._due(tick)
        return {r: encode_framed_bundle(r, tick, [framed for _, framed in due.get(r, ())])
                for r in np.flatnonzero(receivers).tolist()}


def command_dict(cmd: FaultCommand) -> dict:
    """A fault command as JSON (its set fields; tuples as lists): logs, results, persisted state."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in cmd.__dict__.items() if v is not None}
