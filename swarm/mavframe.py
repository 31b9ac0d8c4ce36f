"""MAVLink framing, CRC and signature checks shared by every MAVLink reader of the runtime.

The robot/sim codec (:mod:`swarm.mavlink`), the ground-station forwarder (:mod:`swarm.gcs`) and
the reader of what a ground station sends back (:mod:`swarm.gcs_requests`) cut a payload into
frames the same way, so a given run of bad bytes is counted under the same kind everywhere.

Framing
    :func:`cut_frames` walks a buffer and yields :class:`Cut` pieces in order: whole frames,
    and rejected spans named by kind -- ``garbage`` (bytes before the next start marker),
    ``mavlink1`` (a whole MAVLink 1 frame, when the reader speaks MAVLink 2 only),
    ``truncated`` (a frame cut short by the end of the buffer).

CRC
    MAVLink's "X.25" checksum is CRC-16/MCRF4XX; :func:`x25` computes it at C speed with
    ``fastcrc`` (which pymavlink itself depends on), or, without it, with
    :func:`binascii.crc_hqx` (the non-reflected CCITT CRC) on bit-reversed bytes.

Signing (MAVLink 2)
    :class:`SignatureCheck` verifies ``sha256(key + header + payload + crc + link_id +
    timestamp)[:6]`` and keeps the last accepted timestamp per ``(link_id, system, component)``
    stream.  The signature is checked before the stream's timestamp moves (pymavlink's own
    ``check_signature`` advances it first, so one forged frame with a huge timestamp would
    lock the stream out).  Timestamps are 10 us units since 2015-01-01 UTC.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

__all__ = [
    "payload_bytes",
    "MAGIC_V1",
    "MAGIC_V2",
    "HDR_V1",
    "HDR_V2",
    "SIG_LEN",
    "IFLAG_SIGNED",
    "KEY_BYTES",
    "Cut",
    "cut_frames",
    "x25",
    "x25_hqx",
    "check_key",
    "signing_timestamp_now",
    "SignatureCheck",
]

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HDR_V2 = 10         # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
HDR_V1 = 6          # magic, len, seq, sysid, compid, msgid (1 byte)
SIG_LEN = 13        # link id (1), timestamp (6), signature (6)
IFLAG_SIGNED = 0x01
KEY_BYTES = 32
_EPOCH_2015 = 1420070400  # 2015-01-01 00:00:00 UTC, the origin of signing timestamps

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def x25_hqx(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` (init 0xFFFF, reflected, no final xor), from the
    standard library alone."""
    v = binascii.crc_hqx(data.translate(_REV8), 0xFFFF)
    return (_REV8[v & 0xFF] << 8) | _REV8[v >> 8]


try:
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - pymavlink installs fastcrc
    _mcrf4xx = None  # type: ignore[assignment]


def x25(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` (init 0xFFFF, reflected, no final xor)."""
    return _mcrf4xx(data) if _mcrf4xx is not None else x25_hqx(data)


def check_key(key: bytes) -> bytes:
    """``key`` as bytes if it is a 32-byte MAVLink 2 signing key; ``ValueError`` otherwise."""
    key = bytes(key)
    if len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink 2 signing key has {KEY_BYTES} bytes, got {len(key)}")
    return key


def signing_timestamp_now(clock: Callable[[], float] = time.time) -> int:
    """MAVLink 2 signing timestamp of now: 10 us units since 2015-01-01 UTC."""
    return max(0, int((clock() - _EPOCH_2015) * 100_000))


@dataclass(frozen=True)
class Cut:
    """One piece of a buffer: a whole frame (``kind is None``) or a rejected span (``kind`` says why)."""

    data: bytes
    kind: str | None = None
    detail: str = ""


def payload_bytes(data: object, rejects: Any, kind: str, what: str) -> bytes | None:
    """``data`` as bytes, or None after counting it in ``rejects`` (a RejectCounter) as
    ``kind`` when it is not bytes-like at all (``what`` names it in the reject's detail)."""
    try:
        return bytes(data)  # type: ignore[call-overload]
    except Exception:  # noqa: BLE001 - anything that is not a buffer is the same reject
        rejects.count(kind, f"{what} of type {type(data).__name__}")
        return None


def cut_frames(buf: bytes, mavlink1: bool = False) -> Iterator[Cut]:
    """The frames and rejected spans of ``buf``, in order; never raises.

    ``mavlink1``: yield MAVLink 1 frames as frames (a ground station may speak it before it
    has seen MAVLink 2); otherwise each one is a ``mavlink1`` reject, skipped whole.
    """
    i, n = 0, len(buf)
    while i < n:
        b = buf[i]
        if b == MAGIC_V2:
            if n - i < HDR_V2:
                yield Cut(buf[i:], "truncated", f"{n - i} bytes, a header needs {HDR_V2}")
                return
            size = HDR_V2 + buf[i + 1] + 2 + (SIG_LEN if buf[i + 2] & IFLAG_SIGNED else 0)
            if n - i < size:
                yield Cut(buf[i:], "truncated", f"{n - i} bytes of a {size}-byte frame")
                return
            yield Cut(buf[i:i + size])
            i += size
            continue
        if b == MAGIC_V1 and i + 1 < n:
            size = HDR_V1 + buf[i + 1] + 2
            if not mavlink1:
                yield Cut(buf[i:i + size], "mavlink1", "MAVLink 1 frame")
                i += min(size, n - i)
                continue
            if n - i < size:
                yield Cut(buf[i:], "truncated", f"{n - i} bytes of a {size}-byte MAVLink 1 frame")
                return
            yield Cut(buf[i:i + size])
            i += size
            continue
        j = buf.find(bytes((MAGIC_V2,)), i + 1)
        if mavlink1:
            k = buf.find(bytes((MAGIC_V1,)), i + 1)
            j = k if k >= 0 and (j < 0 or k < j) else j
        end = j if j >= 0 else n
        yield Cut(buf[i:end], "garbage", f"{end - i} bytes outside any frame")
        i = end


class SignatureCheck:
    """Verifies MAVLink 2 signatures made with one key and rejects replays, per stream.

    ``new_stream_window_s``: a stream not seen before is accepted only if its first timestamp
    is at most this old (None: any age), so a recorded frame cannot open a stream later.
    """

    def __init__(self, key: bytes, new_stream_window_s: float | None = 60.0,
                 clock: Callable[[], float] = time.time) -> None:
        self.key = check_key(key)
        self._keyed = hashlib.sha256(self.key)  # copied per frame: the key is hashed once
        self.window = None if new_stream_window_s is None else int(new_stream_window_s * 100_000)
        self._clock = clock
        self.streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes) -> tuple[str, str] | None:
        """None when the signed MAVLink 2 ``frame`` is genuine and new; else ``(kind, detail)``
        with kind ``bad_signature`` or ``replay``.  Only a genuine frame advances its stream."""
        sysid, compid = frame[5], frame[6]
        h = self._keyed.copy()
        h.update(frame[:-6])
        if not hmac.compare_digest(h.digest()[:6], frame[-6:]):
            return "bad_signature", f"system {sysid} component {compid}"
        link_id = frame[-SIG_LEN]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self.streams.get(stream)
        if last is not None:
            if stamp <= last:
                return "replay", f"timestamp {stamp} <= {last} on link {link_id}"
        elif self.window is not None and stamp + self.window < signing_timestamp_now(self._clock):
            return "replay", f"new stream on link {link_id} starts {stamp}, older than the window"
        self.streams[stream] = stamp
        return None
