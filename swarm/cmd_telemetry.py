"""``swarm telemetry``: publish a running swarm to MQTT and/or a MAVLink ground station.

    swarm telemetry --mqtt 127.0.0.1:1883 --run-id RUN [--connect tcp/127.0.0.1:7447 ...]
    swarm telemetry --mavlink-udp 127.0.0.1:14550 --run-id RUN --connect ...

Per-robot pose (``swarm/RUN/robot/ID/pose``), link statistics (``.../link``), coverage and a
retained swarm summary (``swarm/RUN/summary``); with ``--mavlink-udp`` every robot's MAVLink
downlink goes to a ground station as one vehicle per robot (system id = robot id + 1), placed
on its map by ``--gcs-origin LAT,LON[,ALT]`` and ``--gcs-m-per-px M``, on a link signed with
``--gcs-passphrase TEXT`` (MAVProxy: ``signing setup TEXT``) or ``--gcs-key FILE`` if given.
``--endpoints DIR/endpoints.json`` (written by ``swarm run --runtime distributed``) supplies the
run id and the endpoints to connect to.  A ``--secure`` run (the endpoints file says so, or
``--secure``) is joined with the read-only ``telemetry`` credential from ``--keys DIR``
(default: ``keys/`` beside the endpoints file).  Ends cleanly on SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path

from .errors import UsageError
from .gcs import host_port_arg
from .gcs_config import GcsLinkConfig, GeoOrigin, m_per_px_arg, origin_arg

_ORIGIN = GeoOrigin()

__all__ = ["register", "main", "config_from_args"]


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    from .transport import add_transport_args

    p = sub.add_parser("telemetry", help="bridge a running swarm to MQTT / a MAVLink ground station",
                       description=__doc__)
    p.add_argument("--mqtt", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="MQTT broker to publish to (aiomqtt)")
    p.add_argument("--mavlink-udp", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="forward every robot's MAVLink downlink to this UDP endpoint (a ground station)")
    g = p.add_argument_group("ground station (--mavlink-udp)")
    g.add_argument("--gcs-origin", type=origin_arg, default=None, metavar="LAT,LON[,ALT]",
                   help=f"where map pixel (0, 0) lies: degrees, degrees, metres above sea level (default "
                        f"{_ORIGIN.lat_deg},{_ORIGIN.lon_deg},{_ORIGIN.alt_m:g}: ArduPilot SITL's home)")
    g.add_argument("--gcs-m-per-px", type=m_per_px_arg, default=_ORIGIN.m_per_px, metavar="M",
                   help="metres per map pixel")
    key = g.add_mutually_exclusive_group()
    key.add_argument("--gcs-passphrase", default=None, metavar="TEXT",
                     help="sign the ground-station link with the key MAVProxy's `signing setup TEXT` makes "
                          "(visible in ps; prefer --gcs-key)")
    key.add_argument("--gcs-key", default=None, metavar="FILE",
                     help="sign the ground-station link with the key in FILE (a `swarm keys` key file)")
    p.add_argument("--mqtt-auth", default=None, metavar="FILE",
                   help="log in to the broker as the USER:PASSWORD in FILE (one line; e.g. a compose run's "
                        "keys/mqtt-telemetry.auth)")
    p.add_argument("--run-id", default=None, help="the run to watch (keys swarm/RUN/...)")
    p.add_argument("--endpoints", default=None, metavar="FILE",
                   help="a run's endpoints.json: run id and zenoh endpoints to connect to")
    p.add_argument("--prefix", default="swarm", help="MQTT topic prefix (default: swarm)")
    p.add_argument("--period", type=_positive_float, default=0.1, help="seconds between pose updates (default 0.1)")
    p.add_argument("--stats-period", type=_positive_float, default=1.0,
                   help="seconds between link-statistics / summary updates (default 1)")
    p.add_argument("--no-radio-stats", action="store_true",
                   help="do not subscribe to the radio's share traffic (saves copying every share message)")
    p.add_argument("--duration", type=_positive_float, default=None, help="stop after this many seconds")
    p.add_argument("--client-id", default=None, help="MQTT client id (default: swarm-telemetry-RUN-PID)")
    p.add_argument("--exit-on-stop", action="store_true",
                   help="end (after a last flush) when the run stops (the sim's ctl/run stop)")
    p.add_argument("--supervised", action="store_true", help="exit when the parent process (the launcher) dies")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    p.add_argument("--secure", action="store_true",
                   help="the run uses zenoh authentication (implied when the endpoints file says secure)")
    p.add_argument("--keys", default=None, metavar="DIR",
                   help="the run's key directory for --secure (default: keys/ beside the endpoints file)")
    add_transport_args(p)
    p.set_defaults(func=main)


def _read_endpoints(path: str) -> dict:
    f = Path(path)
    if f.is_dir():
        f = f / "endpoints.json"
    try:
        data = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read endpoints file {f}: {exc}") from None
    if not isinstance(data, dict):
        raise UsageError(f"endpoints file {f} is not a JSON object")
    return data


def _endpoint_list(data: dict) -> list[str]:
    """Endpoints to connect to, from the launcher's endpoints.json (a few spellings accepted)."""
    for key in ("connect", "endpoints", "listen"):
        v = data.get(key)
        if isinstance(v, str):
            return [v]
        if isinstance(v, list) and all(isinstance(e, str) for e in v):
            return list(v)
        if isinstance(v, dict):  # {"sim": "tcp/...", "radio": [...]} or similar
            out: list[str] = []
            for e in v.values():
                out += [e] if isinstance(e, str) else [x for x in e if isinstance(x, str)] if isinstance(e, list) else []
            if out:
                return out
    zenoh = data.get("zenoh")
    return _endpoint_list(zenoh) if isinstance(zenoh, dict) else []


def config_from_args(args: argparse.Namespace):
    from .telemetry.bridge import TelemetryConfig
    from .transport import TransportError, settings_from

    run_id, connect = args.run_id, None
    secure, keys_dir = bool(getattr(args, "secure", False)), getattr(args, "keys", None)
    if args.endpoints:
        data = _read_endpoints(args.endpoints)
        secure = secure or bool(data.get("secure"))
        if keys_dir is None:
            f = Path(args.endpoints)
            keys_dir = (f if f.is_dir() else f.parent) / "keys"
        run_id = run_id or data.get("run_id") or data.get("run")
        if not getattr(args, "connect", None):
            connect = tuple(_endpoint_list(data)) or None
    if not run_id:
        raise UsageError("give --run-id ID (or --endpoints DIR/endpoints.json)")
    try:
        transport = settings_from(args, connect=connect) if connect else settings_from(args)
        if secure:
            transport = _secured(transport, keys_dir)
        return TelemetryConfig(run_id=run_id, mqtt=args.mqtt, mavlink_udp=args.mavlink_udp, prefix=args.prefix,
                               period=args.period, stats_period=args.stats_period,
                               radio_stats=not args.no_radio_stats, duration=args.duration,
                               client_id=args.client_id, transport=transport, mqtt_auth=_mqtt_auth(args),
                               gcs_link=_gcs_link(args),
                               exit_on_stop=args.exit_on_stop, supervised=args.supervised)
    except (ValueError, TransportError) as exc:
        raise UsageError(str(exc)) from None


def _gcs_link(args: argparse.Namespace) -> GcsLinkConfig:
    """The ground-station link from ``--gcs-*`` (a bad key file or passphrase: one usage error)."""
    from .keystore import KeyStoreError, load_key, passphrase_key

    lat, lon, alt = getattr(args, "gcs_origin", None) or (_ORIGIN.lat_deg, _ORIGIN.lon_deg, _ORIGIN.alt_m)
    origin = GeoOrigin(lat, lon, alt, getattr(args, "gcs_m_per_px", _ORIGIN.m_per_px))
    try:
        if getattr(args, "gcs_passphrase", None) is not None:
            key = passphrase_key(args.gcs_passphrase)
        elif getattr(args, "gcs_key", None):
            key = load_key(args.gcs_key)
        else:
            key = None
    except KeyStoreError as exc:
        raise UsageError(str(exc)) from None
    return GcsLinkConfig(origin=origin, key=key)


def _mqtt_auth(args: argparse.Namespace) -> tuple[str, str] | None:
    """``--mqtt-auth FILE`` read (a ValueError names the file: one usage error)."""
    if not getattr(args, "mqtt_auth", None):
        return None
    from .broker import read_auth_file

    return read_auth_file(args.mqtt_auth)


def _secured(transport, keys_dir):
    """A zenoh config with the ``telemetry`` credential (read-only in the run's ACL)."""
    from .acl import outside_connector

    return outside_connector(transport, keys_dir, "telemetry",
                             "--secure needs --keys DIR (the run's key directory) or --endpoints")


def main(args: argparse.Namespace) -> int:
    from .telemetry.bridge import run_telemetry
    from .transport import TransportError

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = config_from_args(args)

    async def go() -> dict:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):  # pragma: no cover - not the main thread
                pass
        return await run_telemetry(cfg, stop)

    targets = ", ".join(t for t in (f"mqtt {cfg.mqtt}" if cfg.mqtt else "",
                                    f"mavlink udp {cfg.mavlink_udp}" if cfg.mavlink_udp else "") if t)
    print(f"swarm telemetry: run {cfg.run_id} -> {targets}", file=sys.stderr, flush=True)
    try:
        stats = asyncio.run(go())
    except TransportError as exc:
        raise UsageError(str(exc)) from None
    rej = stats["rejects"]
    rej_text = ", ".join(f"{k} {v}" for k, v in sorted(rej.items())) or "none"
    gcs = stats.get("gcs")
    gcs_text = f", {gcs['frames']} MAVLink frames in {gcs['sent']} UDP datagrams to {gcs['target']}" if gcs else ""
    print(f"swarm telemetry: stopped: {stats['frames']} frames from {len(stats['robots'])} robots, "
          f"rejected: {rej_text}, {stats['mqtt_published']} MQTT messages{gcs_text}", file=sys.stderr, flush=True)
    return 0
