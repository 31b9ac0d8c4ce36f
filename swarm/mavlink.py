"""MAVLink 2 codec of the distributed runtime (pymavlink, ``common`` dialect), with signing.

Who is who
    Robot ``k`` is MAVLink system ``k + 1`` (system ids are one byte, 0 means broadcast, so
    ``k <= 254``).  Its agent process is the vehicle's companion computer (component
    ``MAV_COMP_ID_ONBOARD_COMPUTER`` = 191); the sim plays the vehicle's autopilot (component
    ``MAV_COMP_ID_AUTOPILOT1`` = 1) and speaks for system ``k + 1`` on ``robot/<k>/mavlink/down``,
    so a ground station that gets the downlink sees each robot as one vehicle.

What travels
    up (agent -> sim): HEARTBEAT (type ONBOARD_CONTROLLER) and SET_POSITION_TARGET_LOCAL_NED
    with ``type_mask = 3135`` (position, velocity, yaw and yaw rate ignored: only ``afx, afy,
    afz`` are used; ``afz`` is always 0 for these ground robots), ``coordinate_frame =
    MAV_FRAME_LOCAL_NED``, ``target_system = k + 1``, ``target_component = 1``.
    down (sim -> agent): HEARTBEAT (type GROUND_ROVER) and LOCAL_POSITION_NED (x, y, vx, vy; z = vz = 0).

The tick
    ``time_boot_ms = tick * 100`` (dt = 0.1 s) in SET_POSITION_TARGET_LOCAL_NED and
    LOCAL_POSITION_NED; HEARTBEAT carries the tick in ``custom_mode``.  A ``time_boot_ms`` that
    is not a multiple of 100 is rejected (``bad_tick``).  Ticks go up to ``MAX_TICK``.

Frame: map px <-> NED
    The identity: NED ``x`` (north) = map ``x`` (column, px), NED ``y`` (east) = map ``y`` (row,
    px), NED ``z`` (down) points into the map.  Looking at the map from above with row 0 at the
    top, north is screen-right and east is screen-down, which makes (north, east, down) a
    right-handed frame, so no sign flips anywhere: ``afx, afy = ax, ay`` and
    ``LOCAL_POSITION_NED.x, y, vx, vy = x, y, vx, vy`` (px, px/s, px/s^2).

Precision
    MAVLink fields are float32: a setpoint ``a`` arrives as ``float64(float32(a))`` and positions
    likewise.  The exact float64 state travels in the msgpack sensor message (:mod:`swarm.wire`);
    an embedded run that must match a distributed one bit for bit rounds accelerations through
    float32 the same way (:func:`quantize_accel`).

Signing (MAVLink 2, per-robot 32-byte key, see :mod:`swarm.keystore`)
    The encoder signs every frame when given a key (timestamp: 10 us units since 2015-01-01 from
    the wall clock, strictly increasing per encoder, so a restarted robot continues above its old
    stream).  The parser given a key verifies: an unsigned frame is ``unsigned`` (when
    ``require_signed``, the default with a key), a wrong signature is ``bad_signature``, a
    timestamp not above the last accepted one on the same ``(link_id, system, component)`` stream
    is ``replay``, and so is a new stream older than ``new_stream_window_s``.  The signature is
    checked before the stream timestamp is advanced (pymavlink's own ``check_signature`` advances
    it first, so one forged frame with a huge timestamp would lock the stream out; we don't use it).

Parsing never raises: :meth:`MavlinkParser.parse` takes one zenoh payload (one or more whole
frames), returns the good messages, and counts everything else per kind in a
:class:`~swarm.wire.RejectCounter` (kinds in :data:`REJECT_KINDS`).
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Union

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .keys import check_robot_id
from .wire import RejectCounter

__all__ = [
    "ACCEL_TYPE_MASK",
    "MAX_TICK",
    "COMP_AGENT",
    "COMP_SIM",
    "LINK_UP",
    "LINK_DOWN",
    "REJECT_KINDS",
    "sysid_of",
    "robot_of_sysid",
    "quantize_accel",
    "Heartbeat",
    "Setpoint",
    "PositionReport",
    "MavlinkEncoder",
    "MavlinkParser",
    "signing_timestamp_now",
]

ACCEL_TYPE_MASK = 3135  # 0b1100_0011_1111: ignore x y z vx vy vz yaw yaw_rate; use afx afy afz
MS_PER_TICK = 100
MAX_TICK = (2**32 - 1) // MS_PER_TICK
COMP_AGENT = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
COMP_SIM = mavlink2.MAV_COMP_ID_AUTOPILOT1  # 1
LINK_UP = 1    # signing link id of agent -> sim frames
LINK_DOWN = 2  # signing link id of sim -> agent frames

REJECT_KINDS = (
    "garbage",         # bytes that do not start a frame (skipped up to the next start marker)
    "mavlink1",        # a MAVLink 1 frame (this runtime speaks MAVLink 2 only)
    "truncated",       # a frame cut short by the end of the payload
    "bad_flags",       # unknown incompat flags
    "unknown_msg",     # a message id the dialect does not know
    "bad_crc",
    "wrong_sysid",     # sender system id is not this robot's (id + 1)
    "wrong_compid",    # sender component is not the expected side's
    "unexpected_msg",  # a known message this side does not accept
    "unsigned",
    "bad_signature",
    "replay",          # signing timestamp not increasing on its stream (or a stale new stream)
    "wrong_target",    # setpoint for another system/component
    "bad_frame",       # setpoint coordinate frame is not LOCAL_NED
    "bad_type_mask",   # setpoint type_mask is not 3135 (acceleration only)
    "bad_tick",        # time_boot_ms not a multiple of 100
    "not_finite",      # NaN / inf in a used field
)

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_HDR = 10
_SIG_LEN = 13
_IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_EPOCH_2015 = 1420070400
_MAV_MAP = mavlink2.mavlink_map


def sysid_of(robot: int) -> int:
    """MAVLink system id of robot ``robot`` (``robot + 1``)."""
    return check_robot_id(robot) + 1


def robot_of_sysid(sysid: int) -> int:
    if not 1 <= sysid <= 255:
        raise ValueError(f"system id {sysid} names no robot")
    return sysid - 1


def quantize_accel(accel: np.ndarray) -> np.ndarray:
    """What an acceleration becomes after a MAVLink setpoint: ``float64(float32(a))``."""
    return np.asarray(accel, dtype=np.float64).astype(np.float32).astype(np.float64)


def signing_timestamp_now(clock: Callable[[], float] = time.time) -> int:
    """MAVLink 2 signing timestamp of now: 10 us units since 2015-01-01 UTC."""
    return max(0, int((clock() - _EPOCH_2015) * 100_000))


# ---- CRC-16/MCRF4XX (MAVLink's "X.25") at C speed -------------------------------------------
# binascii.crc_hqx is the non-reflected CCITT CRC; the reflected one is obtained by feeding
# bit-reversed bytes and bit-reversing the 16-bit result (init 0xFFFF is its own reverse).
_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _rev16(v: int) -> int:
    return (_REV8[v & 0xFF] << 8) | _REV8[v >> 8]


def _x25(data: bytes) -> int:
    return _rev16(binascii.crc_hqx(data.translate(_REV8), 0xFFFF))


# ---- decoded messages ------------------------------------------------------------------------


@dataclass
class Heartbeat:
    robot: int
    tick: int          # from custom_mode
    component: int
    mav_type: int
    system_status: int
    signed: bool


@dataclass
class Setpoint:
    """An acceleration setpoint ``accel`` = (ax, ay) px/s^2 (float64 of the float32 fields)."""

    robot: int
    tick: int
    accel: np.ndarray
    signed: bool


@dataclass
class PositionReport:
    robot: int
    tick: int
    pos: np.ndarray    # (x, y) px
    vel: np.ndarray    # (vx, vy) px/s
    signed: bool


Message = Union[Heartbeat, Setpoint, PositionReport]


class _Sink:
    """pymavlink wants a file; we only pack."""

    def write(self, _buf: bytes) -> None:  # pragma: no cover - never called
        pass


def _check_tick(tick: int) -> int:
    tick = int(tick)
    if not 0 <= tick <= MAX_TICK:
        raise ValueError(f"tick {tick} out of 0..{MAX_TICK}")
    return tick


class MavlinkEncoder:
    """Builds one side's frames for robot ``robot``.

    ``side="robot"``: the agent (component 191) -> :meth:`heartbeat`, :meth:`setpoint`.
    ``side="sim"``: the sim speaking for the robot's autopilot (component 1) -> :meth:`heartbeat`,
    :meth:`position`.  ``key``: 32-byte signing key (sign every frame), or None (unsigned).
    Each method returns one frame as bytes; concatenate frames to send them in one payload.
    """

    def __init__(self, robot: int, side: str = "robot", key: Optional[bytes] = None,
                 link_id: Optional[int] = None, clock: Callable[[], float] = time.time) -> None:
        if side not in ("robot", "sim"):
            raise ValueError(f"side must be 'robot' or 'sim', got {side!r}")
        self.robot = check_robot_id(robot)
        self.side = side
        self.sysid = self.robot + 1
        comp = COMP_AGENT if side == "robot" else COMP_SIM
        self._mav = mavlink2.MAVLink(_Sink(), srcSystem=self.sysid, srcComponent=comp)
        self._clock = clock
        if key is not None:
            key = bytes(key)
            if len(key) != 32:
                raise ValueError(f"a MAVLink 2 signing key has 32 bytes, got {len(key)}")
            s = self._mav.signing
            s.secret_key = key
            s.sign_outgoing = True
            s.link_id = (LINK_UP if side == "robot" else LINK_DOWN) if link_id is None else int(link_id)
            s.timestamp = signing_timestamp_now(clock)
        self.signed = key is not None

    def _pack(self, msg) -> bytes:
        mav = self._mav
        if self.signed:
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp_now(self._clock))
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return bytes(buf)

    def heartbeat(self, tick: int, system_status: int = mavlink2.MAV_STATE_ACTIVE) -> bytes:
        if self.side == "robot":
            mtype, autopilot, base_mode = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0
        else:
            mtype, autopilot = mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_GENERIC
            base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        return self._pack(self._mav.heartbeat_encode(mtype, autopilot, base_mode, _check_tick(tick), int(system_status)))

    def setpoint(self, tick: int, accel: Sequence[float]) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED, acceleration only: ``afx, afy = accel`` (px/s^2)."""
        if self.side != "robot":
            raise ValueError("only the robot side sends setpoints")
        ax, ay = (float(v) for v in accel)
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise ValueError(f"setpoint must be finite, got ({ax}, {ay})")
        msg = self._mav.set_position_target_local_ned_encode(
            _check_tick(tick) * MS_PER_TICK, self.sysid, COMP_SIM, mavlink2.MAV_FRAME_LOCAL_NED,
            ACCEL_TYPE_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ax, ay, 0.0, 0.0, 0.0)
        return self._pack(msg)

    def position(self, tick: int, pos: Sequence[float], vel: Sequence[float]) -> bytes:
        """LOCAL_POSITION_NED: ``x, y = pos``, ``vx, vy = vel``, ``z = vz = 0``."""
        if self.side != "sim":
            raise ValueError("only the sim side sends positions")
        x, y = (float(v) for v in pos)
        vx, vy = (float(v) for v in vel)
        msg = self._mav.local_position_ned_encode(_check_tick(tick) * MS_PER_TICK, x, y, 0.0, vx, vy, 0.0)
        return self._pack(msg)


def _field_index(cls) -> dict[str, int]:
    """Field name -> index in the struct-unpacked wire tuple (fields are sorted by size on the wire)."""
    if sum(cls.lengths) != len(cls.lengths):  # pragma: no cover - our messages have no arrays
        raise TypeError(f"{cls.msgname} has array fields")
    return {name: cls.orders[i] for i, name in enumerate(cls.fieldnames)}


_HB = mavlink2.MAVLink_heartbeat_message
_SP = mavlink2.MAVLink_set_position_target_local_ned_message
_LP = mavlink2.MAVLink_local_position_ned_message
_IDX = {cls.id: _field_index(cls) for cls in (_HB, _SP, _LP)}


class MavlinkParser:
    """Decodes what one side sends for robot ``robot``; never raises.

    ``expect_from="robot"``: the sim reading ``robot/<k>/mavlink/up`` (accepts HEARTBEAT and
    SET_POSITION_TARGET_LOCAL_NED from system k+1, component 191).
    ``expect_from="sim"``: the agent reading ``robot/<k>/mavlink/down`` (HEARTBEAT and
    LOCAL_POSITION_NED from system k+1, component 1).
    ``key``: verify signatures with this 32-byte key; ``require_signed`` (default: ``key is not
    None``) rejects unsigned frames.  Signed frames without a key are accepted unverified.
    ``counter``: where rejects are counted (a new :class:`RejectCounter` when omitted).
    """

    def __init__(self, robot: int, expect_from: str = "robot", key: Optional[bytes] = None,
                 require_signed: Optional[bool] = None, counter: Optional[RejectCounter] = None,
                 new_stream_window_s: Optional[float] = 60.0, clock: Callable[[], float] = time.time) -> None:
        if expect_from not in ("robot", "sim"):
            raise ValueError(f"expect_from must be 'robot' or 'sim', got {expect_from!r}")
        self.robot = check_robot_id(robot)
        self.sysid = self.robot + 1
        self.expect_from = expect_from
        self.compid = COMP_AGENT if expect_from == "robot" else COMP_SIM
        self.accepted_ids = {_HB.id, _SP.id} if expect_from == "robot" else {_HB.id, _LP.id}
        if key is not None:
            key = bytes(key)
            if len(key) != 32:
                raise ValueError(f"a MAVLink 2 signing key has 32 bytes, got {len(key)}")
        self.key = key
        self.require_signed = (key is not None) if require_signed is None else bool(require_signed)
        if self.require_signed and key is None:
            raise ValueError("require_signed needs a key")
        self.rejects = counter if counter is not None else RejectCounter(f"mavlink.{expect_from}.{robot}")
        self.window = None if new_stream_window_s is None else int(new_stream_window_s * 100_000)
        self._clock = clock
        self._streams: dict[tuple[int, int, int], int] = {}
        self.accepted = 0

    # -- framing ---------------------------------------------------------------------------
    def parse(self, data: Union[bytes, bytearray, memoryview]) -> list[Message]:
        """All good messages in ``data`` (one zenoh payload: whole frames, back to back)."""
        try:
            buf = bytes(data)
        except Exception:  # not bytes-like at all
            self.rejects.count("garbage", f"payload of type {type(data).__name__}")
            return []
        out: list[Message] = []
        i, n = 0, len(buf)
        while i < n:
            b = buf[i]
            if b != _MAGIC_V2:
                if b == _MAGIC_V1 and i + 1 < n:
                    self.rejects.count("mavlink1", "MAVLink 1 frame")
                    i += min(6 + buf[i + 1] + 2, n - i)
                    continue
                j = buf.find(b"\xfd", i + 1)
                self.rejects.count("garbage", f"{(j if j >= 0 else n) - i} bytes outside any frame")
                i = j if j >= 0 else n
                continue
            if n - i < _HDR:
                self.rejects.count("truncated", f"{n - i} bytes, a header needs {_HDR}")
                break
            mlen, iflags = buf[i + 1], buf[i + 2]
            size = _HDR + mlen + 2 + (_SIG_LEN if iflags & _IFLAG_SIGNED else 0)
            if n - i < size:
                self.rejects.count("truncated", f"{n - i} bytes of a {size}-byte frame")
                break
            frame = buf[i:i + size]
            i += size
            msg = self._frame(frame, mlen, iflags)
            if msg is not None:
                out.append(msg)
                self.accepted += 1
        return out

    def _frame(self, frame: bytes, mlen: int, iflags: int) -> Optional[Message]:
        rej = self.rejects.count
        if iflags & ~_IFLAG_SIGNED:
            rej("bad_flags", f"incompat flags 0x{iflags:02x}")
            return None
        sysid, compid = frame[5], frame[6]
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        cls = _MAV_MAP.get(msgid)
        if cls is None:
            rej("unknown_msg", f"message id {msgid}")
            return None
        body_end = _HDR + mlen
        crc = frame[body_end] | (frame[body_end + 1] << 8)
        if _x25(frame[1:body_end] + bytes((cls.crc_extra,))) != crc:
            rej("bad_crc", f"message id {msgid}")
            return None
        if sysid != self.sysid:
            rej("wrong_sysid", f"system {sysid} on robot {self.robot}'s link (expects {self.sysid})")
            return None
        if compid != self.compid:
            rej("wrong_compid", f"component {compid}, expected {self.compid}")
            return None
        signed = bool(iflags & _IFLAG_SIGNED)
        if signed and self.key is not None:
            if not self._verify(frame, sysid, compid):
                return None
        elif not signed and self.require_signed:
            rej("unsigned", f"unsigned {cls.msgname}")
            return None
        if msgid not in self.accepted_ids:
            rej("unexpected_msg", f"{cls.msgname} from the {self.expect_from} side")
            return None
        payload = frame[_HDR:body_end]
        size = cls.unpacker.size
        if len(payload) < size:
            payload += bytes(size - len(payload))  # MAVLink 2 trims trailing zeros
        values = cls.unpacker.unpack(payload[:size])
        return self._message(msgid, values, signed)

    def _verify(self, frame: bytes, sysid: int, compid: int) -> bool:
        key = self.key
        assert key is not None
        sig = hashlib.sha256(key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(sig, frame[-6:]):
            self.rejects.count("bad_signature", f"system {sysid} component {compid}")
            return False
        link_id = frame[-13]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self._streams.get(stream)
        if last is not None:
            if stamp <= last:
                self.rejects.count("replay", f"timestamp {stamp} <= {last} on link {link_id}")
                return False
        elif self.window is not None and stamp + self.window < signing_timestamp_now(self._clock):
            self.rejects.count("replay", f"new stream on link {link_id} starts {stamp}, older than the window")
            return False
        self._streams[stream] = stamp
        return True

    # -- fields ------------------------------------------------------------------------------
    def _message(self, msgid: int, v: tuple, signed: bool) -> Optional[Message]:
        rej = self.rejects.count
        ix = _IDX[msgid]
        if msgid == _HB.id:
            return Heartbeat(self.robot, v[ix["custom_mode"]], self.compid, v[ix["type"]], v[ix["system_status"]], signed)
        ms = v[ix["time_boot_ms"]]
        if ms % MS_PER_TICK:
            rej("bad_tick", f"time_boot_ms {ms} is not a multiple of {MS_PER_TICK}")
            return None
        tick = ms // MS_PER_TICK
        if msgid == _SP.id:
            if v[ix["target_system"]] != self.sysid or v[ix["target_component"]] != COMP_SIM:
                rej("wrong_target", f"setpoint for {v[ix['target_system']]}/{v[ix['target_component']]}")
                return None
            if v[ix["coordinate_frame"]] != mavlink2.MAV_FRAME_LOCAL_NED:
                rej("bad_frame", f"coordinate frame {v[ix['coordinate_frame']]}")
                return None
            if v[ix["type_mask"]] != ACCEL_TYPE_MASK:
                rej("bad_type_mask", f"type_mask {v[ix['type_mask']]}, expected {ACCEL_TYPE_MASK}")
                return None
            ax, ay, az = v[ix["afx"]], v[ix["afy"]], v[ix["afz"]]
            if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
                rej("not_finite", f"acceleration ({ax}, {ay}, {az})")
                return None
            return Setpoint(self.robot, tick, np.array((ax, ay), dtype=np.float64), signed)
        x, y, vx, vy = v[ix["x"]], v[ix["y"]], v[ix["vx"]], v[ix["vy"]]
        if not all(math.isfinite(f) for f in (x, y, vx, vy)):
            rej("not_finite", f"position ({x}, {y}) velocity ({vx}, {vy})")
            return None
        return PositionReport(self.robot, tick, np.array((x, y)), np.array((vx, vy)), signed)
