"""Ground-control view of a run: every robot as one MAVLink vehicle at a UDP endpoint.

The sim speaks for each robot's autopilot on ``robot/<k>/mavlink/down`` (system ``k + 1``,
component 1: HEARTBEAT of a GROUND_ROVER and LOCAL_POSITION_NED in map pixels, see
:mod:`swarm.mavlink`).  :class:`GcsForwarder` takes those zenoh payloads, keeps only the frames
that the project's own :class:`~swarm.mavlink.MavlinkParser` accepts (bad bytes are dropped and
counted, never sent on), and turns each robot's reports into the stream a ground station
expects of a vehicle (:class:`~swarm.gcs_vehicle.GcsVehicle`: HEARTBEAT with a constant mode,
SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED in metres, GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN,
HOME_POSITION), placed on Earth by :class:`~swarm.gcs_config.GeoOrigin`.  The frames of one
report go out as one UDP datagram to ``HOST:PORT``.  A ground station listening there
(``mavproxy.py --master=udpin:0.0.0.0:14550``, QGroundControl's default UDP link on 14550, or
``mavutil.mavlink_connection("udpin:127.0.0.1:14550")``) sees one vehicle per robot on its map.

The GCS link is a MAVLink link of its own: its own sequence numbers per vehicle and, with a
link key (:class:`~swarm.gcs_config.GcsLinkConfig`, e.g. ``swarm telemetry --gcs-passphrase``,
derived exactly as MAVProxy's ``signing setup PASSPHRASE`` does), its own signatures.  The run's
per-robot keys never reach the ground station.

The view is read-only: what the ground station sends back is read and answered here
(:mod:`swarm.gcs_requests`: version, an empty parameter list, no mission), never passed into
the run; bad input is counted per kind (:attr:`GcsForwarder.gcs_rejects`).  The forwarder runs
inside ``swarm telemetry --mavlink-udp HOST:PORT`` (:mod:`swarm.telemetry`), which calls
:meth:`UdpForwarder.drain_incoming` every period.
"""

from __future__ import annotations

import argparse
import logging
import socket
import time
from collections.abc import Callable

from .gcs_config import GcsLinkConfig
from .gcs_requests import GcsReader, GcsResponder
from .gcs_vehicle import GcsVehicle
from .mavframe import cut_frames
from .mavlink import Heartbeat, MavlinkParser, Message, PositionReport
from .wire.rejects import RejectCounter

__all__ = [
    "DEFAULT_GCS_PORT",
    "parse_host_port",
    "host_port_arg",
    "validated_frames",
    "UdpForwarder",
    "GcsForwarder",
]

log = logging.getLogger("swarm.gcs")

DEFAULT_GCS_PORT = 14550  # the port ground stations listen on by default
MAX_DATAGRAMS_PER_DRAIN = 1000  # a flooding ground station cannot hold the event loop longer


def parse_host_port(text: str, default_port: int | None = None) -> tuple[str, int]:
    """``"HOST:PORT"`` (``"[::1]:PORT"`` for IPv6) -> ``(host, port)``; ``ValueError`` if bad."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError("expected HOST:PORT, got nothing")
    text = text.strip()
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        port_text = rest[1:] if rest.startswith(":") else ""
        if not sep or (rest and not rest.startswith(":")):
            raise ValueError(f"expected [HOST]:PORT, got {text!r}")
    else:
        host, sep, port_text = text.rpartition(":")
        if not sep:
            host, port_text = text, ""
        if ":" in host:
            raise ValueError(f"write an IPv6 address as [ADDR]:PORT, got {text!r}")
    if not host:
        raise ValueError(f"expected HOST:PORT, got {text!r} (no host)")
    if not port_text:
        if default_port is None:
            raise ValueError(f"expected HOST:PORT, got {text!r} (no port)")
        return host, int(default_port)
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(f"bad port {port_text!r} in {text!r} (want 1..65535)")
    return host, int(port_text)


def host_port_arg(text: str) -> str:
    """argparse ``type=``: checks ``HOST:PORT`` and returns it unchanged (one-line error if bad)."""
    try:
        parse_host_port(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def validated_frames(parser: MavlinkParser, payload: bytes | bytearray | memoryview) -> list[tuple[bytes, Message]]:
    """The good frames of one zenoh payload, each as ``(raw frame bytes, decoded message)``.

    Frames are cut with MAVLink 2 framing (:func:`~swarm.mavframe.cut_frames`) and each one is
    handed to ``parser`` alone, so what the parser rejects (garbage between frames, MAVLink 1, a
    truncated tail, bad CRC, wrong system id, ...) is counted in ``parser.rejects`` exactly as
    :meth:`MavlinkParser.parse` would, and never reaches the output.
    """
    try:
        buf = bytes(payload)
    except Exception:
        parser.parse(payload)  # counts it as garbage
        return []
    out: list[tuple[bytes, Message]] = []
    for cut in cut_frames(buf):
        if cut.kind is not None:
            parser.rejects.count(cut.kind, cut.detail)
            continue
        msgs = parser.parse(cut.data)
        if msgs:
            out.append((cut.data, msgs[0]))
    return out


class UdpForwarder:
    """Sends datagrams to one ``HOST:PORT`` from an ephemeral, non-blocking UDP socket.

    Never raises on send: a full socket buffer or an unreachable host is counted in
    :attr:`send_errors` (UDP is lossy by nature; the next report follows within a tick).
    ``on_datagram``: called with each datagram the ground station sends back (its heartbeats
    and requests) when :meth:`drain_incoming` reads it.
    """

    def __init__(self, host: str, port: int, on_datagram: Callable[[bytes], None] | None = None) -> None:
        try:
            infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise ValueError(f"cannot resolve the MAVLink UDP host {host!r}: {exc}") from None
        family, _, _, _, addr = infos[0]
        self.target = addr
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.on_datagram = on_datagram
        self.sent = 0
        self.sent_bytes = 0
        self.send_errors = 0
        self.received = 0  # datagrams the ground station sent back
        self._warned = False

    def send(self, datagram: bytes) -> bool:
        try:
            self.sock.sendto(datagram, self.target)
        except OSError as exc:  # BlockingIOError, ENETUNREACH, ...
            self.send_errors += 1
            if not self._warned:
                self._warned = True
                log.warning("MAVLink UDP to %s: %s (later send errors are only counted)", self.target, exc)
            return False
        self.sent += 1
        self.sent_bytes += len(datagram)
        return True

    def drain_incoming(self, limit: int = MAX_DATAGRAMS_PER_DRAIN) -> int:
        """Read what the ground station sent (at most ``limit`` datagrams), hand each to
        :attr:`on_datagram`; returns how many datagrams."""
        n = 0
        while n < limit:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. an ICMP error queued on the socket: nothing more to read now
                break
            n += 1
            if self.on_datagram is not None:
                self.on_datagram(data)
        self.received += n
        return n

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:  # pragma: no cover
            pass

    def stats(self) -> dict:
        host, port = str(self.target[0]), int(self.target[1])
        return {"target": f"{host}:{port}", "sent": self.sent, "sent_bytes": self.sent_bytes,
                "send_errors": self.send_errors, "gcs_datagrams": self.received}


class GcsForwarder:
    """Validates robots' downlink payloads and sends each robot's GCS view over UDP.

    ``forward(robot, payload)`` returns the decoded good messages (so a caller such as the
    telemetry bridge parses each payload once); :meth:`send_frames` takes frames the caller
    already validated.  Downlink rejects go to ``counter`` (shared with the caller when
    given); what the ground station sends is counted apart, in :attr:`gcs_rejects`.
    """

    def __init__(self, host: str, port: int, counter: RejectCounter | None = None,
                 config: GcsLinkConfig | None = None, clock: Callable[[], float] = time.time) -> None:
        self.config = config if config is not None else GcsLinkConfig()
        self.udp = UdpForwarder(host, port, on_datagram=self._on_datagram)
        self.rejects = counter if counter is not None else RejectCounter("gcs")
        self.gcs_rejects = RejectCounter("gcs.in")
        self._clock = clock
        self._parsers: dict[int, MavlinkParser] = {}
        self.vehicles: dict[int, GcsVehicle] = {}
        self.reader = GcsReader(self.config.key, self.gcs_rejects, clock=clock)
        self.responder = GcsResponder(self.vehicles)
        self.forwarded = 0  # frames sent to the ground station
        self.systems: set[int] = set()

    def parser(self, robot: int) -> MavlinkParser:
        p = self._parsers.get(robot)
        if p is None:
            p = self._parsers[robot] = MavlinkParser(robot, expect_from="sim", counter=self.rejects)
        return p

    def vehicle(self, robot: int) -> GcsVehicle:
        v = self.vehicles.get(robot)
        if v is None:
            v = self.vehicles[robot] = GcsVehicle(robot, self.config, clock=self._clock)
        return v

    def _send(self, robot: int, frames: list[bytes]) -> int:
        if not frames or not self.udp.send(b"".join(frames)):
            return 0
        self.systems.add(robot + 1)
        self.forwarded += len(frames)
        return len(frames)

    def send_messages(self, robot: int, msgs: list[Message]) -> int:
        """Send robot ``robot``'s GCS view of these decoded downlink messages; returns frames sent."""
        v = self.vehicle(robot)
        frames: list[bytes] = []
        for m in msgs:
            if isinstance(m, Heartbeat):
                frames += v.on_heartbeat(m)
            elif isinstance(m, PositionReport):
                frames += v.on_position(m)
        return self._send(robot, frames)

    def send_frames(self, robot: int, frames: list[bytes]) -> int:
        """Like :meth:`send_messages`, from raw downlink frames the caller already validated."""
        p = self.parser(robot)
        return self.send_messages(robot, [m for f in frames for m in p.parse(f)])

    def forward(self, robot: int, payload: bytes | bytearray | memoryview) -> list[Message]:
        msgs = [m for _, m in validated_frames(self.parser(robot), payload)]
        self.send_messages(robot, msgs)
        return msgs

    def _on_datagram(self, data: bytes) -> None:
        for msg in self.reader.read(data):
            try:
                answers = self.responder.answer(msg)
            except Exception as exc:  # a request whose fields a reply cannot carry
                self.gcs_rejects.count("bad_request", f"{msg.get_type()}: {exc}")
                continue
            for robot, frames in answers:
                self._send(robot, frames)

    def stats(self) -> dict:
        out = self.udp.stats()
        out["frames"] = self.forwarded
        out["systems"] = sorted(self.systems)
        out["requests"] = dict(self.responder.handled)
        out["gcs_rejects"] = self.gcs_rejects.snapshot()
        return out

    def close(self) -> None:
        self.udp.close()
