"""What the telemetry bridge knows of a run: its state machine, free of I/O.

:class:`TelemetryState` is fed zenoh samples (downlink MAVLink, radio traffic, ``ctl/**``
status) and liveliness events, and hands out the MQTT messages of what changed
(:meth:`TelemetryState.outgoing`).  It keeps only the latest state, so a broker that was away
gets everything current again after a reconnect (:meth:`TelemetryState.mark_all_dirty`).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

from ..gcs import validated_frames
from ..keys import KeyExprError, Keys
from ..mavlink import Heartbeat, MavlinkParser, PositionReport
from ..wire.control import decode_control
from ..wire.rejects import RejectCounter, WireError
from ..wire.runtime import decode_progress
from .topics import Outgoing, Topics, dumps, json_number, jsonable

__all__ = ["RobotTelemetry", "TelemetryState"]

_GENERIC_MAX_BYTES = 64 * 1024  # a status map larger than this is not mirrored
# control keys that are the nodes' private business: ``ctl/world`` (the sim's per-tick truth for
# the radio), ``ctl/ready`` (start-up handshake)
_CTL_IGNORED = ("world", "ready")


@dataclass
class RobotTelemetry:
    """What the bridge knows of one robot."""

    robot: int
    tick: int | None = None
    pos: tuple[float, float] = (0.0, 0.0)
    vel: tuple[float, float] = (0.0, 0.0)
    alive: bool | None = None        # None: no liveliness token seen (yet)
    frames: int = 0                     # good downlink frames
    positions: int = 0
    heartbeats: int = 0
    heartbeat_tick: int | None = None
    rejects: int = 0                    # bad downlink frames / bytes on this robot's key
    missed_ticks: int = 0               # gaps in the position ticks
    stale: int = 0                      # position reports not newer than the last one
    share_sent: int = 0                 # radio/tx messages of this robot
    share_sent_bytes: int = 0
    bundles: int = 0                    # radio/rx bundles to this robot
    delivered: int = 0                  # share messages in them
    delivered_tick: int | None = None
    last_seen: float | None = None   # monotonic time of the last good downlink frame
    pose_dirty: bool = False
    link_dirty: bool = False

    def pose_json(self) -> dict:
        return {"tick": self.tick, "x": json_number(self.pos[0]), "y": json_number(self.pos[1]),
                "vx": json_number(self.vel[0]), "vy": json_number(self.vel[1])}

    def link_json(self, now: float, stale_s: float) -> dict:
        return {
            "alive": self.alive,
            "reporting": self.last_seen is not None and now - self.last_seen <= stale_s,
            "sysid": self.robot + 1,
            "tick": self.tick,
            "frames": self.frames,
            "positions": self.positions,
            "heartbeats": self.heartbeats,
            "heartbeat_tick": self.heartbeat_tick,
            "rejects": self.rejects,
            "missed_ticks": self.missed_ticks,
            "stale": self.stale,
            "share_sent": self.share_sent,
            "share_sent_bytes": self.share_sent_bytes,
            "bundles": self.bundles,
            "delivered": self.delivered,
            "delivered_tick": self.delivered_tick,
        }


class TelemetryState:
    """The bridge's state machine, free of I/O: feed it zenoh samples and liveliness events,
    take MQTT messages out with :meth:`outgoing`.  Good downlink frames are returned by
    :meth:`ingest` so that a ground-station forwarder can send them on untouched."""

    def __init__(self, run_id: str, prefix: str = "swarm", stale_s: float = 3.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.keys = Keys(run_id)
        self.topics = Topics(run_id, prefix)
        self.run_id = run_id
        self.stale_s = stale_s
        self.clock = clock
        self.rejects = RejectCounter("telemetry", logging.getLogger("swarm.rejects.telemetry"))
        self.robots: dict[int, RobotTelemetry] = {}
        self.services: dict[str, bool] = {}
        self._parsers: dict[int, MavlinkParser] = {}
        self.coverage: float | None = None
        self.coverage_tick: int | None = None
        self.status_tick: int | None = None
        self.faults: dict | None = None
        self.run_state: dict | None = None
        self.progress: dict | None = None  # the sim's last ctl/progress
        self.run_stopped = False               # a ctl/run stop was seen
        self.statuses: dict[str, Any] = {}
        self.samples = 0
        self.frames = 0
        self.dirty: set[str] = set()          # retained topics to (re)publish
        self.urgent = False                   # liveliness / faults / run changed: flush now, not at the stats cadence
        self._last_summary: bytes | None = None
        self.state = "online"

    # ---- input --------------------------------------------------------------------------------
    def robot(self, robot: int) -> RobotTelemetry:
        r = self.robots.get(robot)
        if r is None:
            r = self.robots[robot] = RobotTelemetry(robot)
        return r

    def parser(self, robot: int) -> MavlinkParser:
        p = self._parsers.get(robot)
        if p is None:
            p = self._parsers[robot] = MavlinkParser(robot, expect_from="sim", counter=self.rejects)
        return p

    def ingest(self, key: str, payload: bytes, kind: str = "put") -> list[bytes]:
        """One zenoh sample; returns the good MAVLink frames it held (for forwarding)."""
        self.samples += 1
        if kind != "put":
            return []
        try:
            parsed = self.keys.parse(key)
        except KeyExprError as exc:
            self.rejects.reject(exc)
            return []
        if parsed.kind in ("mavlink_down", "radio_tx", "radio_rx"):
            robot = parsed.robot
            assert robot is not None  # Keys.parse gives every robot key its robot id
            if parsed.kind == "mavlink_down":
                return self._downlink(robot, payload)
            if parsed.kind == "radio_tx":
                r = self.robot(robot)
                r.share_sent += 1
                r.share_sent_bytes += len(payload)
                r.link_dirty = True
            else:
                self._bundle(robot, payload)
        elif parsed.kind == "ctl":
            self._control(parsed.name or "", payload)
        return []

    def _downlink(self, robot: int, payload: bytes) -> list[bytes]:
        r = self.robot(robot)
        before = self.rejects.total
        good = validated_frames(self.parser(robot), payload)
        bad = self.rejects.total - before
        if bad:
            r.rejects += bad
            r.link_dirty = True
        beat = False
        for _, msg in good:
            r.frames += 1
            if isinstance(msg, PositionReport):
                r.positions += 1
                if r.tick is not None and msg.tick <= r.tick:
                    r.stale += 1
                    if msg.tick < r.tick:
                        continue  # an older report must not move the robot back
                elif r.tick is not None and msg.tick > r.tick + 1:
                    r.missed_ticks += msg.tick - r.tick - 1
                r.tick = msg.tick
                r.pos = (float(msg.pos[0]), float(msg.pos[1]))
                r.vel = (float(msg.vel[0]), float(msg.vel[1]))
                r.pose_dirty = True
            elif isinstance(msg, Heartbeat):
                r.heartbeats += 1
                beat = True
        if beat:  # HEARTBEAT carries no tick: it beats at the latest position tick of its payload
            r.heartbeat_tick = r.tick
        if good:
            self.frames += len(good)
            r.last_seen = self.clock()
            r.link_dirty = True
        return [f for f, _ in good]

    def _bundle(self, robot: int, payload: bytes) -> None:
        """Counts a radio/rx bundle without decoding the share messages inside it."""
        try:
            obj = msgpack.unpackb(payload, raw=False, max_bin_len=len(payload), max_str_len=1 << 12,
                                  max_array_len=1 << 12, max_map_len=64)
        except Exception as exc:
            self.rejects.count("not_msgpack", f"radio bundle for robot {robot}: {type(exc).__name__}")
            return
        if not isinstance(obj, dict) or obj.get("t") != "rx" or not isinstance(obj.get("msgs"), list):
            self.rejects.count("bad_type", f"radio bundle for robot {robot} is not an rx bundle")
            return
        if obj.get("to") != robot:
            self.rejects.count("id_mismatch", f"radio bundle for {obj.get('to')!r} on robot {robot}'s key")
            return
        r = self.robot(robot)
        r.bundles += 1
        r.delivered += len(obj["msgs"])
        tick = obj.get("tick")
        if type(tick) is int:
            r.delivered_tick = tick
        r.link_dirty = True

    def _control(self, name: str, payload: bytes) -> None:
        head = name.split("/", 1)[0]
        if head in _CTL_IGNORED:
            return
        if name == "progress":
            try:
                p = decode_progress(payload)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            if self.coverage_tick is not None and p.tick < self.coverage_tick:
                return  # an older report
            self.coverage, self.coverage_tick = float(p.coverage), p.tick
            self.status_tick = p.tick if self.status_tick is None else max(self.status_tick, p.tick)
            self.progress = {"tick": p.tick, "coverage": p.coverage, "live": list(p.live), "lost": list(p.lost),
                             "failsafe": p.failsafe, "done": p.done}
            self.statuses["progress"] = self.progress
            self.dirty.update(("coverage", "status/progress"))
            return
        if name in ("faults", "run"):
            try:
                cmd = decode_control(payload)
            except WireError as exc:
                self.rejects.reject(exc)
                return
            d = {k: getattr(cmd, k) for k in cmd.__dataclass_fields__}
            d = jsonable(d)
            if name == "faults":
                self.faults = d
                self.dirty.add("faults")
            else:
                self.run_state = d
                if d.get("op") == "stop":
                    self.run_stopped = True
            self.urgent = True
            return
        if len(payload) > _GENERIC_MAX_BYTES:
            return
        try:
            obj = msgpack.unpackb(payload, raw=False, max_bin_len=_GENERIC_MAX_BYTES, max_str_len=1 << 12,
                                  max_array_len=1 << 12, max_map_len=256)
        except Exception:
            try:
                obj = json.loads(payload)
            except Exception:
                return  # some other node's private control payload: not ours to judge
        if not isinstance(obj, dict):
            return
        cov = obj.get("coverage", obj.get("explored"))
        tick = obj.get("tick")
        if isinstance(cov, (int, float)) and not isinstance(cov, bool) and math.isfinite(cov) and 0 <= cov <= 1:
            if type(tick) is int:
                if self.coverage_tick is not None and tick < self.coverage_tick:
                    return  # an older report
                self.coverage_tick = tick
            self.coverage = float(cov)
            self.dirty.add("coverage")
        if type(tick) is int:
            self.status_tick = tick if self.status_tick is None else max(self.status_tick, tick)
        self.statuses[head] = jsonable(obj)
        self.dirty.add("status/" + head)

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = self.keys.parse(key)
        except KeyExprError as exc:
            self.rejects.reject(exc)
            return
        if parsed.kind != "alive":
            return
        if parsed.robot is not None:
            r = self.robot(parsed.robot)
            if r.alive != alive:
                r.alive = alive
                r.link_dirty = True
        elif parsed.name:
            self.services[parsed.name] = alive
        self.urgent = True

    # ---- output -------------------------------------------------------------------------------
    @property
    def tick(self) -> int | None:
        ticks = [r.tick for r in self.robots.values() if r.tick is not None]
        if self.status_tick is not None:
            ticks.append(self.status_tick)
        return max(ticks) if ticks else None

    def summary(self) -> dict:
        now = self.clock()
        live = sorted(k for k, r in self.robots.items() if r.alive)
        reporting = sorted(k for k, r in self.robots.items()
                           if r.last_seen is not None and now - r.last_seen <= self.stale_s)
        rs = self.robots.values()
        return {
            "run": self.run_id,
            "tick": self.tick,
            "live_robots": live,
            "n_live": len(live),
            "reporting_robots": reporting,
            "robots": sorted(self.robots),
            "services": dict(sorted(self.services.items())),
            "coverage": self.coverage,
            "coverage_tick": self.coverage_tick,
            "frames": self.frames,
            "rejects": dict(sorted(self.rejects.snapshot().items())),
            "rejects_total": self.rejects.total,
            "share_sent": sum(r.share_sent for r in rs),
            "delivered": sum(r.delivered for r in rs),
            "missed_ticks": sum(r.missed_ticks for r in rs),
            "sim_live": None if self.progress is None else self.progress["live"],
            "lost_robots": None if self.progress is None else self.progress["lost"],
            "failsafe": None if self.progress is None else self.progress["failsafe"],
            "done": None if self.progress is None else self.progress["done"],
            "faults": self.faults,
            "run_state": self.run_state,
            "telemetry": self.state,
        }

    def mark_all_dirty(self) -> None:
        """After an MQTT (re)connect: publish everything current again."""
        for r in self.robots.values():
            r.pose_dirty = r.tick is not None
            r.link_dirty = True
        self.urgent = True
        self._last_summary = None
        if self.coverage is not None:
            self.dirty.add("coverage")
        if self.faults is not None:
            self.dirty.add("faults")
        self.dirty.update("status/" + k for k in self.statuses)

    def outgoing(self, stats: bool = True, extra: dict | None = None) -> list[Outgoing]:
        """MQTT messages for what changed: poses always; link statistics when ``stats`` (the
        slower cadence); coverage, statuses and the summary then too, or at once when a
        liveliness token, a fault command or the run state changed."""
        out: list[Outgoing] = []
        for k in sorted(self.robots):
            r = self.robots[k]
            if r.pose_dirty:
                r.pose_dirty = False
                out.append(Outgoing(self.topics.pose(k), dumps(r.pose_json())))
        if not stats and not self.urgent:
            return out
        self.urgent = False
        now = self.clock()
        if stats:
            for k in sorted(self.robots):
                r = self.robots[k]
                if r.link_dirty:
                    r.link_dirty = False
                    out.append(Outgoing(self.topics.link(k), dumps(r.link_json(now, self.stale_s)), True, 1))
        dirty, self.dirty = self.dirty, set()
        if "coverage" in dirty and self.coverage is not None:
            out.append(Outgoing(self.topics.coverage, dumps({"tick": self.coverage_tick, "coverage": self.coverage}), True, 1))
        if "faults" in dirty and self.faults is not None:
            out.append(Outgoing(self.topics.faults, dumps(self.faults), True, 1))
        for d in sorted(dirty):
            if d.startswith("status/"):
                name = d[len("status/"):]
                if name in self.statuses:
                    out.append(Outgoing(self.topics.status(name), dumps(self.statuses[name]), True, 1))
        summary = self.summary()
        if extra:
            summary.update(extra)
        payload = dumps(summary)
        if payload != self._last_summary:
            self._last_summary = payload
            out.append(Outgoing(self.topics.summary, payload, True, 1))
        return out
