"""How ``swarm run`` and compose start a telemetry process.

:func:`add_telemetry_run_args` adds ``--mqtt`` / ``--mavlink-udp`` to ``swarm run``;
:func:`telemetry_command` builds the process's command line the way
:func:`swarm.launcher.node_commands` builds the nodes' (compose uses it too).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from ..gcs import host_port_arg
from ..keys import check_run_id

__all__ = ["add_telemetry_run_args", "telemetry_argv", "telemetry_command"]


def add_telemetry_run_args(parser: argparse.ArgumentParser) -> None:
    """``--mqtt HOST:PORT`` and ``--mavlink-udp HOST:PORT`` for ``swarm run`` (either one makes
    the launcher start a ``swarm telemetry`` process, see :func:`telemetry_command`)."""
    g = parser.add_argument_group("telemetry (--runtime distributed)")
    g.add_argument("--mqtt", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="also start `swarm telemetry`: poses, link statistics and a swarm summary to this MQTT broker")
    g.add_argument("--mavlink-udp", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="also start `swarm telemetry`: every robot's MAVLink to a ground station (e.g. 127.0.0.1:14550)")
    g.add_argument("--mqtt-auth", default=None, metavar="FILE",
                   help="log in to the --mqtt broker as the USER:PASSWORD in FILE (one line)")


def telemetry_argv(run_id: str, mqtt: str | None = None, mavlink_udp: str | None = None,
                   transport_args: Sequence[str] = (), extra: Sequence[str] = (),
                   mqtt_auth: str | None = None) -> list[str]:
    """The ``swarm`` argument list of a telemetry process, e.g.
    ``["telemetry", "--run-id", "r1", "--mqtt", "mosquitto:1883", "--zenoh-mode", "client",
    "--connect", "tcp/router:7447"]``."""
    argv = ["telemetry", "--run-id", check_run_id(run_id)]
    if mqtt:
        argv += ["--mqtt", mqtt]
    if mqtt and mqtt_auth:
        argv += ["--mqtt-auth", str(mqtt_auth)]
    if mavlink_udp:
        argv += ["--mavlink-udp", mavlink_udp]
    return argv + list(extra) + list(transport_args)


def telemetry_command(run_id: str, *, mqtt: str | None = None, mavlink_udp: str | None = None,
                      hub: str | None = None, connect: Sequence[str] = (), mode: str | None = None,
                      supervised: bool = True, exit_on_stop: bool = True, zenoh_config: str | None = None,
                      python: str | None = None, mqtt_auth: str | None = None) -> list[str] | None:
    """The telemetry process of a run in the form of :func:`swarm.launcher.node_commands`
    (``[python, "-m", "swarm.cli", "telemetry", ...]``, the same transport flags as the
    nodes: ``--zenoh-mode MODE``, ``--connect HUB``, ``--connect EP`` ...), or None when
    neither ``mqtt`` nor ``mavlink_udp`` is given.  The launcher's copy is ``supervised`` and
    ends with the run (``exit_on_stop``); compose's is neither.  ``mqtt_auth``: the broker
    login file (``USER:PASSWORD``, see :mod:`swarm.broker`)."""
    if not mqtt and not mavlink_udp:
        return None
    import sys

    transport: list[str] = ["--zenoh-mode", mode] if mode else []
    if zenoh_config:
        transport += ["--zenoh-config", zenoh_config]
    for ep in ([hub] if hub else []) + list(connect):
        transport += ["--connect", ep]
    extra = (["--supervised"] if supervised else []) + (["--exit-on-stop"] if exit_on_stop else [])
    return [python or sys.executable, "-m", "swarm.cli"] + telemetry_argv(run_id, mqtt, mavlink_udp, transport, extra,
                                                                         mqtt_auth=mqtt_auth)
