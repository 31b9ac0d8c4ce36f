"""Ground-control view of a run: every robot's MAVLink downlink forwarded to a UDP endpoint.

The sim speaks for each robot's autopilot on ``robot/<k>/mavlink/down`` (system ``k + 1``,
component 1: HEARTBEAT of a GROUND_ROVER and LOCAL_POSITION_NED, see :mod:`swarm.mavlink`).
:class:`GcsForwarder` takes those zenoh payloads, keeps only the frames that the project's own
:class:`~swarm.mavlink.MavlinkParser` accepts (bad bytes are dropped and counted, never sent
on), and sends each good frame untouched -- same system id, sequence number and, when the sim
signs, signature -- as one UDP datagram to ``HOST:PORT``.  A ground station listening there
(``mavproxy.py --master=udpin:0.0.0.0:14550``, QGroundControl's default UDP link on 14550, or
``mavutil.mavlink_connection("udpin:127.0.0.1:14550")``) sees one vehicle per robot.

Positions are the map's pixels in the local NED frame (north = map x, east = map y); there is
no GPS origin, so a ground station shows them in its local-position / MAVLink-inspector views.

The forwarder is view-only: what the ground station sends back (its own heartbeats) is read
and counted (:attr:`UdpForwarder.received`), never passed into the run.  It runs inside
``swarm telemetry --mavlink-udp HOST:PORT`` (:mod:`swarm.telemetry`).
"""

from __future__ import annotations

import argparse
import logging
import socket
from typing import Optional, Union

from .mavlink import Message, MavlinkParser
from .wire import RejectCounter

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

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_HDR = 10
_SIG_LEN = 13


def parse_host_port(text: str, default_port: Optional[int] = None) -> tuple[str, int]:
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


def validated_frames(parser: MavlinkParser, payload: Union[bytes, bytearray, memoryview]) -> list[tuple[bytes, Message]]:
    """The good frames of one zenoh payload, each as ``(raw frame bytes, decoded message)``.

    Frames are cut with MAVLink 2 framing and each one is handed to ``parser`` alone, so what
    the parser rejects (garbage between frames, MAVLink 1, a truncated tail, bad CRC, wrong
    system id, ...) is counted in ``parser.rejects`` exactly as :meth:`MavlinkParser.parse`
    would, and never reaches the output.
    """
    try:
        buf = bytes(payload)
    except Exception:
        parser.parse(payload)  # counts it as garbage
        return []
    out: list[tuple[bytes, Message]] = []
    i, n = 0, len(buf)
    while i < n:
        b = buf[i]
        if b == _MAGIC_V2:
            if n - i < _HDR:
                parser.parse(buf[i:])  # "truncated"
                break
            size = _HDR + buf[i + 1] + 2 + (_SIG_LEN if buf[i + 2] & 0x01 else 0)
            if n - i < size:
                parser.parse(buf[i:])  # "truncated"
                break
            frame = buf[i:i + size]
            i += size
            msgs = parser.parse(frame)
            if msgs:
                out.append((frame, msgs[0]))
            continue
        if b == _MAGIC_V1 and i + 1 < n:
            end = min(i + 8 + buf[i + 1], n)  # the parser skips a whole MAVLink 1 frame
        else:
            end = buf.find(b"\xfd", i + 1)
            end = n if end < 0 else end
        parser.parse(buf[i:end])  # "mavlink1" / "garbage"
        i = end
    return out


class UdpForwarder:
    """Sends datagrams to one ``HOST:PORT`` from an ephemeral, non-blocking UDP socket.

    Never raises on send: a full socket buffer or an unreachable host is counted in
    :attr:`send_errors` (UDP is lossy by nature; the next heartbeat follows within a tick).
    """

    def __init__(self, host: str, port: int) -> None:
        try:
            infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise ValueError(f"cannot resolve the MAVLink UDP host {host!r}: {exc}") from None
        family, _, _, _, addr = infos[0]
        self.target = addr
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = 0
        self.sent_bytes = 0
        self.send_errors = 0
        self.received = 0  # datagrams the ground station sent back (its heartbeats)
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

    def drain_incoming(self) -> int:
        """Read and discard what the ground station sent; returns how many datagrams."""
        n = 0
        while True:
            try:
                self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. an ICMP error queued on the socket: nothing more to read now
                break
            n += 1
        self.received += n
        return n

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:  # pragma: no cover
            pass

    def stats(self) -> dict:
        host, port = self.target[0], self.target[1]
        return {"target": f"{host}:{port}", "sent": self.sent, "sent_bytes": self.sent_bytes,
                "send_errors": self.send_errors, "gcs_datagrams": self.received}


class GcsForwarder:
    """Validates robots' downlink payloads and forwards their good frames over UDP.

    ``forward(robot, payload)`` returns the decoded good messages (so a caller such as the
    telemetry bridge parses each payload once).  Rejects go to ``counter`` (shared with the
    caller when given).  Use :meth:`send_frames` when the caller already validated.
    """

    def __init__(self, host: str, port: int, counter: Optional[RejectCounter] = None) -> None:
        self.udp = UdpForwarder(host, port)
        self.rejects = counter if counter is not None else RejectCounter("gcs")
        self._parsers: dict[int, MavlinkParser] = {}
        self.forwarded = 0
        self.systems: set[int] = set()

    def parser(self, robot: int) -> MavlinkParser:
        p = self._parsers.get(robot)
        if p is None:
            p = self._parsers[robot] = MavlinkParser(robot, expect_from="sim", counter=self.rejects)
        return p

    def send_frames(self, robot: int, frames: list[bytes]) -> int:
        sent = 0
        for frame in frames:
            if self.udp.send(frame):
                sent += 1
        if sent:
            self.systems.add(robot + 1)
        self.forwarded += sent
        return sent

    def forward(self, robot: int, payload: Union[bytes, bytearray, memoryview]) -> list[Message]:
        good = validated_frames(self.parser(robot), payload)
        self.send_frames(robot, [f for f, _ in good])
        return [m for _, m in good]

    def stats(self) -> dict:
        out = self.udp.stats()
        out["frames"] = self.forwarded
        out["systems"] = sorted(self.systems)
        return out

    def close(self) -> None:
        self.udp.close()
