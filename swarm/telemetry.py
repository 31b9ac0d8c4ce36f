"""Telemetry bridge: watches one run over Zenoh and publishes it to MQTT (and to a ground station).

``swarm telemetry --mqtt HOST:PORT --run-id ID [--connect ENDPOINT ...] [--mavlink-udp HOST:PORT]``

What it reads (all under ``swarm/<run_id>/``, see :mod:`swarm.keys`)
    ``robot/*/mavlink/down``   the sim's HEARTBEAT + LOCAL_POSITION_NED per robot (validated
                               with :class:`~swarm.mavlink.MavlinkParser`; bad bytes are
                               dropped and counted per kind, never crash the bridge)
    ``alive/*``                liveliness tokens: which robots and services are up
    ``ctl/**``                 ``ctl/progress`` (the sim's tick, coverage, live / lost robots,
                               failsafes, done), fault commands, run start/stop, and any other
                               status map a node publishes there (msgpack or JSON; its
                               ``coverage`` and ``tick`` are picked up); ``ctl/world`` and
                               ``ctl/ready`` are the nodes' own business and are skipped
    ``radio/tx/*``, ``radio/rx/*``  share messages sent / delivered per robot (counts and
                               bytes only; ``--no-radio-stats`` turns this off)

What it publishes (MQTT topics under ``<prefix>/<run_id>/``, prefix ``swarm`` by default; JSON)
    ``robot/<id>/pose``        ``{tick, x, y, vx, vy}`` (px, px/s; latest per ``--period``)
    ``robot/<id>/link``        downlink and radio statistics of the robot (retained, per
                               ``--stats-period``): frames, rejects, missed ticks, heartbeats,
                               share messages sent / delivered, liveliness
    ``coverage``               ``{tick, coverage}`` whenever a status message carries one (retained)
    ``status/<name>``          each ``ctl/<name>`` status map mirrored as JSON (retained)
    ``faults``                 the last fault command seen on ``ctl/faults`` (retained)
    ``summary``                the swarm summary (retained): live robots, tick, coverage,
                               services, totals, rejects
    ``telemetry``              ``{"state": "online" | "stopped" | "offline"}`` (retained; the
                               broker publishes ``offline`` as the will if the bridge dies)

The bridge keeps only the latest state (no unbounded queue): when the broker is away it
reconnects with back-off and then republishes everything current.  SIGINT / SIGTERM end it
cleanly: a last flush, a final summary and ``telemetry: stopped``.

Launcher hooks: :func:`add_telemetry_run_args` adds ``--mqtt`` / ``--mavlink-udp`` to ``swarm run``;
:func:`telemetry_command` builds its process's command line the way
:func:`swarm.launcher.node_commands` builds the nodes' (compose uses it too).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import msgpack

from .gcs import GcsForwarder, host_port_arg, parse_host_port, validated_frames
from .keys import Keys, KeyExprError, check_run_id
from .mavlink import Heartbeat, MavlinkParser, PositionReport
from .wire import RejectCounter, WireError, decode_control, decode_progress

__all__ = [
    "DEFAULT_MQTT_PORT",
    "TelemetryConfig",
    "RobotTelemetry",
    "TelemetryState",
    "Topics",
    "run_telemetry",
    "add_telemetry_run_args",
    "telemetry_argv",
    "telemetry_command",
]

log = logging.getLogger("swarm.telemetry")

DEFAULT_MQTT_PORT = 1883
_GENERIC_MAX_BYTES = 64 * 1024  # a status map larger than this is not mirrored
# control keys that are the nodes' private business: ``ctl/world`` (the sim's per-tick truth for
# the radio), ``ctl/ready`` (start-up handshake)
_CTL_IGNORED = ("world", "ready")


def _f(v: float) -> Optional[float]:
    """A float32-born value as a short JSON number (7 significant digits); None if not finite."""
    v = float(v)
    if not math.isfinite(v):
        return None
    return float(f"{v:.7g}")


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def _jsonable(obj: Any, depth: int = 0) -> Any:
    """msgpack-decoded data -> JSON-able (bytes become their length, non-finite floats None)."""
    if depth > 8:
        return None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (bytes, bytearray)):
        return {"bytes": len(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, depth + 1) for v in obj]
    return str(obj)


class Topics:
    """MQTT topics of one run: ``Topics("r1").pose(3) == "swarm/r1/robot/3/pose"``."""

    def __init__(self, run_id: str, prefix: str = "swarm") -> None:
        check_run_id(run_id)
        prefix = prefix.strip("/")
        if not prefix or any(c in prefix for c in "+#\0"):
            raise ValueError(f"bad MQTT topic prefix {prefix!r}")
        self.base = f"{prefix}/{run_id}/"

    def pose(self, robot: int) -> str:
        return f"{self.base}robot/{int(robot)}/pose"

    def link(self, robot: int) -> str:
        return f"{self.base}robot/{int(robot)}/link"

    @property
    def summary(self) -> str:
        return self.base + "summary"

    @property
    def coverage(self) -> str:
        return self.base + "coverage"

    @property
    def faults(self) -> str:
        return self.base + "faults"

    @property
    def telemetry(self) -> str:
        return self.base + "telemetry"

    def status(self, name: str) -> str:
        return f"{self.base}status/{name}"

    @property
    def everything(self) -> str:
        return self.base + "#"


@dataclass
class RobotTelemetry:
    """What the bridge knows of one robot."""

    robot: int
    tick: Optional[int] = None
    pos: tuple[float, float] = (0.0, 0.0)
    vel: tuple[float, float] = (0.0, 0.0)
    alive: Optional[bool] = None        # None: no liveliness token seen (yet)
    frames: int = 0                     # good downlink frames
    positions: int = 0
    heartbeats: int = 0
    heartbeat_tick: Optional[int] = None
    rejects: int = 0                    # bad downlink frames / bytes on this robot's key
    missed_ticks: int = 0               # gaps in the position ticks
    stale: int = 0                      # position reports not newer than the last one
    share_sent: int = 0                 # radio/tx messages of this robot
    share_sent_bytes: int = 0
    bundles: int = 0                    # radio/rx bundles to this robot
    delivered: int = 0                  # share messages in them
    delivered_tick: Optional[int] = None
    last_seen: Optional[float] = None   # monotonic time of the last good downlink frame
    pose_dirty: bool = False
    link_dirty: bool = False

    def pose_json(self) -> dict:
        return {"tick": self.tick, "x": _f(self.pos[0]), "y": _f(self.pos[1]),
                "vx": _f(self.vel[0]), "vy": _f(self.vel[1])}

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


@dataclass
class Outgoing:
    topic: str
    payload: bytes
    retain: bool = False
    qos: int = 0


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
        self.coverage: Optional[float] = None
        self.coverage_tick: Optional[int] = None
        self.status_tick: Optional[int] = None
        self.faults: Optional[dict] = None
        self.run_state: Optional[dict] = None
        self.progress: Optional[dict] = None  # the sim's last ctl/progress
        self.run_stopped = False               # a ctl/run stop was seen
        self.statuses: dict[str, Any] = {}
        self.samples = 0
        self.frames = 0
        self.dirty: set[str] = set()          # retained topics to (re)publish
        self.urgent = False                   # liveliness / faults / run changed: flush now, not at the stats cadence
        self._last_summary: Optional[bytes] = None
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
        if parsed.kind == "mavlink_down":
            return self._downlink(parsed.robot, payload)
        if parsed.kind == "radio_tx":
            r = self.robot(parsed.robot)
            r.share_sent += 1
            r.share_sent_bytes += len(payload)
            r.link_dirty = True
        elif parsed.kind == "radio_rx":
            self._bundle(parsed.robot, payload)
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
                r.heartbeat_tick = msg.tick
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
            d = _jsonable(d)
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
        self.statuses[head] = _jsonable(obj)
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
    def tick(self) -> Optional[int]:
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

    def outgoing(self, stats: bool = True, extra: Optional[dict] = None) -> list[Outgoing]:
        """MQTT messages for what changed: poses always; link statistics when ``stats`` (the
        slower cadence); coverage, statuses and the summary then too, or at once when a
        liveliness token, a fault command or the run state changed."""
        out: list[Outgoing] = []
        for k in sorted(self.robots):
            r = self.robots[k]
            if r.pose_dirty:
                r.pose_dirty = False
                out.append(Outgoing(self.topics.pose(k), _dumps(r.pose_json())))
        if not stats and not self.urgent:
            return out
        self.urgent = False
        now = self.clock()
        if stats:
            for k in sorted(self.robots):
                r = self.robots[k]
                if r.link_dirty:
                    r.link_dirty = False
                    out.append(Outgoing(self.topics.link(k), _dumps(r.link_json(now, self.stale_s)), True, 1))
        dirty, self.dirty = self.dirty, set()
        if "coverage" in dirty and self.coverage is not None:
            out.append(Outgoing(self.topics.coverage, _dumps({"tick": self.coverage_tick, "coverage": self.coverage}), True, 1))
        if "faults" in dirty and self.faults is not None:
            out.append(Outgoing(self.topics.faults, _dumps(self.faults), True, 1))
        for d in sorted(dirty):
            if d.startswith("status/"):
                name = d[len("status/"):]
                if name in self.statuses:
                    out.append(Outgoing(self.topics.status(name), _dumps(self.statuses[name]), True, 1))
        summary = self.summary()
        if extra:
            summary.update(extra)
        payload = _dumps(summary)
        if payload != self._last_summary:
            self._last_summary = payload
            out.append(Outgoing(self.topics.summary, payload, True, 1))
        return out


# --------------------------------------------------------------------------------------------
# the process


@dataclass
class TelemetryConfig:
    run_id: str
    mqtt: Optional[str] = None              # HOST:PORT of the broker
    mavlink_udp: Optional[str] = None       # HOST:PORT of a ground station
    prefix: str = "swarm"
    period: float = 0.1                     # s between pose flushes
    stats_period: float = 1.0               # s between link-statistics / summary flushes
    radio_stats: bool = True
    duration: Optional[float] = None        # stop after this many seconds
    stale_s: float = 3.0
    shutdown_grace: float = 3.0             # s to flush to the broker at the end
    exit_on_stop: bool = False              # end (after a last flush) when the run stops (ctl/run stop)
    supervised: bool = False                # end when the parent process (the launcher) dies
    stop_linger: float = 0.5                # s between ctl/run stop and the exit (late progress)
    client_id: Optional[str] = None
    transport: Any = None                   # TransportSettings (None: from the environment)
    stats: dict = field(default_factory=dict)  # filled at the end: what was done

    def __post_init__(self) -> None:
        check_run_id(self.run_id)
        if self.mqtt is None and self.mavlink_udp is None:
            raise ValueError("nothing to do: give --mqtt HOST:PORT and/or --mavlink-udp HOST:PORT")
        if self.mqtt is not None:
            parse_host_port(self.mqtt, DEFAULT_MQTT_PORT)
        if self.mavlink_udp is not None:
            parse_host_port(self.mavlink_udp)
        if not (self.period > 0 and self.stats_period > 0):
            raise ValueError("--period and --stats-period must be > 0")


class _Bridge:
    """One running telemetry bridge (zenoh in, MQTT and UDP out)."""

    def __init__(self, cfg: TelemetryConfig, stop: asyncio.Event) -> None:
        self.cfg = cfg
        self.stop = stop
        self.state = TelemetryState(cfg.run_id, cfg.prefix, cfg.stale_s)
        self.gcs: Optional[GcsForwarder] = None
        if cfg.mavlink_udp:
            host, port = parse_host_port(cfg.mavlink_udp)
            self.gcs = GcsForwarder(host, port, counter=self.state.rejects)
        self._stopping_soon = False
        self.mqtt_published = 0
        self.mqtt_connects = 0
        self.mqtt_errors = 0

    def _extra(self) -> dict:
        extra: dict[str, Any] = {}
        if self.gcs is not None:
            extra["gcs"] = self.gcs.stats()
        return extra

    async def _pump(self, inbox) -> None:
        state, gcs = self.state, self.gcs
        while True:
            item = await inbox.get()
            frames = state.ingest(item.key, item.payload, item.kind)
            if frames and gcs is not None:
                robot = state.keys.robot_of(item.key, "mavlink_down")
                gcs.send_frames(robot, frames)
            if state.run_stopped and self.cfg.exit_on_stop and not self._stopping_soon:
                self._stopping_soon = True
                log.info("the run stopped: a last flush, then exit")
                asyncio.get_running_loop().call_later(self.cfg.stop_linger, self.stop.set)

    async def _watch_parent(self, parent: int) -> None:
        while not self.stop.is_set():
            await asyncio.sleep(0.5)
            if os.getppid() != parent:
                log.warning("the launcher (pid %d) is gone: stopping", parent)
                self.stop.set()

    async def _pump_alive(self, inbox) -> None:
        while True:
            ev = await inbox.get()
            self.state.on_alive(ev.key, ev.alive)

    async def _sleep(self, seconds: float) -> bool:
        """Sleep unless stopped; True when the stop came."""
        try:
            await asyncio.wait_for(self.stop.wait(), seconds)
            return True
        except asyncio.TimeoutError:
            return False

    async def _publish(self, client, msgs: list[Outgoing]) -> None:
        for m in msgs:
            await client.publish(m.topic, m.payload, qos=m.qos, retain=m.retain)
            self.mqtt_published += 1

    async def _mqtt(self) -> None:
        import aiomqtt

        cfg, state = self.cfg, self.state
        host, port = parse_host_port(cfg.mqtt, DEFAULT_MQTT_PORT)  # type: ignore[arg-type]
        ident = cfg.client_id or f"swarm-telemetry-{cfg.run_id}-{os.getpid()}"
        will = aiomqtt.Will(state.topics.telemetry, _dumps({"state": "offline"}), qos=1, retain=True)
        backoff = 0.2
        tried_after_stop = False  # a stop before any connection still gets one try at a final flush
        while True:
            if self.stop.is_set():
                if tried_after_stop:
                    return
                tried_after_stop = True
            try:
                async with aiomqtt.Client(host, port, identifier=ident, will=will, timeout=5.0,
                                          keepalive=10) as client:
                    self.mqtt_connects += 1
                    backoff = 0.2
                    log.info("MQTT connected to %s:%d", host, port)
                    await client.publish(state.topics.telemetry, _dumps({"state": "online", "pid": os.getpid()}),
                                         qos=1, retain=True)
                    state.mark_all_dirty()
                    next_stats = 0.0
                    loop = asyncio.get_running_loop()
                    while True:
                        stopping = self.stop.is_set()
                        now = loop.time()
                        stats = stopping or now >= next_stats
                        if stats:
                            next_stats = now + cfg.stats_period
                        if self.gcs is not None:
                            self.gcs.udp.drain_incoming()
                        if stopping:
                            state.state = "stopped"
                        await self._publish(client, state.outgoing(stats, self._extra()))
                        if stopping:
                            await client.publish(state.topics.telemetry, _dumps({"state": "stopped"}), qos=1, retain=True)
                            return
                        await self._sleep(cfg.period)
            except aiomqtt.MqttError as exc:
                self.mqtt_errors += 1
                if self.mqtt_errors == 1 or self.mqtt_errors % 50 == 0:
                    log.warning("MQTT broker %s:%d: %s (retrying)", host, port, exc)
                if not self.stop.is_set():
                    await self._sleep(backoff)
                backoff = min(backoff * 2, 5.0)

    async def _udp_only(self) -> None:
        while not await self._sleep(self.cfg.period):
            if self.gcs is not None:
                self.gcs.udp.drain_incoming()

    async def run(self) -> dict:
        from .transport import Bridge, open_session

        cfg, state = self.cfg, self.state
        loop = asyncio.get_running_loop()
        with open_session(cfg.transport) as session, Bridge(session) as bridge:
            keys = state.keys
            inboxes = [bridge.subscribe(keys.all_mavlink_down, maxsize=20_000),
                       bridge.subscribe(keys.all_ctl, maxsize=5_000)]
            if cfg.radio_stats:
                inboxes += [bridge.subscribe(keys.all_radio_tx, maxsize=5_000),
                            bridge.subscribe(keys.all_radio_rx, maxsize=5_000)]
            alive = bridge.watch_alive(keys.all_alive)
            tasks = [loop.create_task(self._pump(i)) for i in inboxes]
            tasks.append(loop.create_task(self._pump_alive(alive)))
            if cfg.supervised:
                tasks.append(loop.create_task(self._watch_parent(os.getppid())))
            if cfg.duration is not None:
                loop.call_later(cfg.duration, self.stop.set)
            out_task = loop.create_task(self._mqtt() if cfg.mqtt else self._udp_only())
            try:
                await asyncio.wait([out_task, loop.create_task(self.stop.wait())],
                                   return_when=asyncio.FIRST_COMPLETED)
                self.stop.set()
                try:  # a last flush and the final summary, unless the broker is unreachable
                    await asyncio.wait_for(asyncio.shield(out_task), self.cfg.shutdown_grace)
                except asyncio.TimeoutError:
                    log.warning("MQTT: no final flush within %.1f s", self.cfg.shutdown_grace)
            finally:
                out_task.cancel()
                tasks.append(out_task)
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                if self.gcs is not None:
                    self.gcs.close()
            dropped = sum(i.dropped for i in inboxes)
        out = {
            "samples": state.samples,
            "frames": state.frames,
            "robots": sorted(state.robots),
            "rejects": state.rejects.snapshot(),
            "inbox_dropped": dropped,
            "mqtt_published": self.mqtt_published,
            "mqtt_connects": self.mqtt_connects,
            "mqtt_errors": self.mqtt_errors,
        }
        if self.gcs is not None:
            out["gcs"] = self.gcs.stats()
        cfg.stats.update(out)
        return out


async def run_telemetry(cfg: TelemetryConfig, stop: Optional[asyncio.Event] = None) -> dict:
    """Run the bridge until ``stop`` is set (or ``cfg.duration`` passes); returns its totals.

    Opens its zenoh session inside the running process and loop (call it after any fork)."""
    stop = stop if stop is not None else asyncio.Event()
    return await _Bridge(cfg, stop).run()


# --------------------------------------------------------------------------------------------
# hooks for the launcher and compose


def add_telemetry_run_args(parser: argparse.ArgumentParser) -> None:
    """``--mqtt HOST:PORT`` and ``--mavlink-udp HOST:PORT`` for ``swarm run`` (either one makes
    the launcher start a ``swarm telemetry`` process, see :func:`telemetry_command`)."""
    g = parser.add_argument_group("telemetry (--runtime distributed)")
    g.add_argument("--mqtt", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="also start `swarm telemetry`: poses, link statistics and a swarm summary to this MQTT broker")
    g.add_argument("--mavlink-udp", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="also start `swarm telemetry`: every robot's MAVLink to a ground station (e.g. 127.0.0.1:14550)")


def telemetry_argv(run_id: str, mqtt: Optional[str] = None, mavlink_udp: Optional[str] = None,
                   transport_args: Sequence[str] = (), extra: Sequence[str] = ()) -> list[str]:
    """The ``swarm`` argument list of a telemetry process, e.g.
    ``["telemetry", "--run-id", "r1", "--mqtt", "mosquitto:1883", "--zenoh-mode", "client",
    "--connect", "tcp/router:7447"]``."""
    argv = ["telemetry", "--run-id", check_run_id(run_id)]
    if mqtt:
        argv += ["--mqtt", mqtt]
    if mavlink_udp:
        argv += ["--mavlink-udp", mavlink_udp]
    return argv + list(extra) + list(transport_args)


def telemetry_command(run_id: str, *, mqtt: Optional[str] = None, mavlink_udp: Optional[str] = None,
                      hub: Optional[str] = None, connect: Sequence[str] = (), mode: Optional[str] = None,
                      supervised: bool = True, exit_on_stop: bool = True, zenoh_config: Optional[str] = None,
                      python: Optional[str] = None) -> Optional[list[str]]:
    """The telemetry process of a run in the form of :func:`swarm.launcher.node_commands`
    (``[python, "-m", "swarm.cli", "telemetry", ...]``, the same transport flags as the
    nodes: ``--zenoh-mode MODE``, ``--connect HUB``, ``--connect EP`` ...), or None when
    neither ``mqtt`` nor ``mavlink_udp`` is given.  The launcher's copy is ``supervised`` and
    ends with the run (``exit_on_stop``); compose's is neither."""
    if not mqtt and not mavlink_udp:
        return None
    import sys

    transport: list[str] = ["--zenoh-mode", mode] if mode else []
    if zenoh_config:
        transport += ["--zenoh-config", zenoh_config]
    for ep in ([hub] if hub else []) + list(connect):
        transport += ["--connect", ep]
    extra = (["--supervised"] if supervised else []) + (["--exit-on-stop"] if exit_on_stop else [])
    return [python or sys.executable, "-m", "swarm.cli"] + telemetry_argv(run_id, mqtt, mavlink_udp, transport, extra)
