"""The telemetry process: zenoh in, MQTT and a ground station's UDP out.

:func:`run_telemetry` subscribes to the run's downlink, ``ctl/**``, radio traffic and
liveliness, feeds :class:`~swarm.telemetry.state.TelemetryState`, and publishes what changed
to the broker at two cadences (poses every ``period``, statistics every ``stats_period``).
When the broker is away it reconnects with back-off; SIGINT / SIGTERM end it with a last
flush, a final summary and ``telemetry: stopped``.
"""

from __future__ import annotations

import asyncio
import logging
import os
from dataclasses import dataclass, field
from typing import Any

from ..gcs import GcsForwarder, parse_host_port
from ..gcs_config import GcsLinkConfig
from ..keys import check_run_id
from .state import TelemetryState
from .topics import Outgoing, dumps

__all__ = ["DEFAULT_MQTT_PORT", "TelemetryConfig", "run_telemetry"]

log = logging.getLogger("swarm.telemetry")

DEFAULT_MQTT_PORT = 1883


@dataclass
class TelemetryConfig:
    run_id: str
    mqtt: str | None = None              # HOST:PORT of the broker
    mavlink_udp: str | None = None       # HOST:PORT of a ground station
    gcs_link: GcsLinkConfig | None = None  # the ground-station link's origin and key (None: defaults)
    prefix: str = "swarm"
    period: float = 0.1                     # s between pose flushes
    stats_period: float = 1.0               # s between link-statistics / summary flushes
    radio_stats: bool = True
    duration: float | None = None        # stop after this many seconds
    stale_s: float = 3.0
    shutdown_grace: float = 3.0             # s to flush to the broker at the end
    exit_on_stop: bool = False              # end (after a last flush) when the run stops (ctl/run stop)
    supervised: bool = False                # end when the parent process (the launcher) dies
    stop_linger: float = 0.5                # s between ctl/run stop and the exit (late progress)
    client_id: str | None = None
    mqtt_auth: tuple[str, str] | None = None  # (user, password) for a broker that takes no anonymous clients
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
        self.gcs: GcsForwarder | None = None
        if cfg.mavlink_udp:
            host, port = parse_host_port(cfg.mavlink_udp)
            self.gcs = GcsForwarder(host, port, counter=self.state.rejects, config=cfg.gcs_link)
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
        except TimeoutError:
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
        will = aiomqtt.Will(state.topics.telemetry, dumps({"state": "offline"}), qos=1, retain=True)
        backoff = 0.2
        tried_after_stop = False  # a stop before any connection still gets one try at a final flush
        while True:
            if self.stop.is_set():
                if tried_after_stop:
                    return
                tried_after_stop = True
            try:
                user, password = cfg.mqtt_auth or (None, None)
                async with aiomqtt.Client(host, port, identifier=ident, will=will, timeout=5.0,
                                          keepalive=10, username=user, password=password) as client:
                    self.mqtt_connects += 1
                    backoff = 0.2
                    log.info("MQTT connected to %s:%d", host, port)
                    await client.publish(state.topics.telemetry, dumps({"state": "online", "pid": os.getpid()}),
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
                            await client.publish(state.topics.telemetry, dumps({"state": "stopped"}), qos=1, retain=True)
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
        from ..transport import Bridge, open_session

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
                except TimeoutError:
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


async def run_telemetry(cfg: TelemetryConfig, stop: asyncio.Event | None = None) -> dict:
    """Run the bridge until ``stop`` is set (or ``cfg.duration`` passes); returns its totals.

    Opens its zenoh session inside the running process and loop (call it after any fork)."""
    stop = stop if stop is not None else asyncio.Event()
    return await _Bridge(cfg, stop).run()
