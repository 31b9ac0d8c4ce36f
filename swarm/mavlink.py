"""MAVLink 2 codec of the distributed runtime (pymavlink, ``common`` dialect), with signing.

Who is who
    Robot ``k`` is MAVLink system ``k + 1`` (system ids are one byte, 0 means broadcast, so
    ``k <= 254``).  Its agent process is the vehicle's companion computer (component
    ``MAV_COMP_ID_ONBOARD_COMPUTER`` = 191); the sim plays the vehicle's autopilot (component
    ``MAV_COMP_ID_AUTOPILOT1`` = 1) and speaks for system ``k + 1`` on ``robot/<k>/mavlink/down``.

What travels
    up (agent -> sim): HEARTBEAT (type ONBOARD_CONTROLLER) and SET_POSITION_TARGET_LOCAL_NED
    with ``type_mask = 3135`` (position, velocity, yaw and yaw rate ignored: only ``afx, afy,
    afz`` are used; ``afz`` is always 0 for these ground robots), ``coordinate_frame =
    MAV_FRAME_LOCAL_NED``, ``target_system = k + 1``, ``target_component = 1``.
    down (sim -> agent): HEARTBEAT (type GROUND_ROVER) and LOCAL_POSITION_NED (x, y, vx, vy; z = vz = 0).
    A ground station gets its own view of the downlink from :mod:`swarm.gcs`.

The tick and the mode
    ``time_boot_ms = tick * 100`` (dt = 0.1 s) in SET_POSITION_TARGET_LOCAL_NED and
    LOCAL_POSITION_NED: the tick travels only there.  A ``time_boot_ms`` that is not a multiple
    of 100 is rejected (``bad_tick``).  Ticks go up to ``MAX_TICK``.  HEARTBEAT has no time
    field; its ``custom_mode`` is a constant (:data:`SIM_CUSTOM_MODE` from the sim, 0 from an
    agent), so a ground station that names modes from it reports one mode, not a change per beat.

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
    stream).  The parser given a key verifies (:class:`~swarm.mavframe.SignatureCheck`): an
    unsigned frame is ``unsigned`` (when ``require_signed``, the default with a key), a wrong
    signature is ``bad_signature``, a timestamp not above the last accepted one on the same
    ``(link_id, system, component)`` stream is ``replay``, and so is a new stream older than
    ``new_stream_window_s``.

Parsing never raises: :meth:`MavlinkParser.parse` takes one zenoh payload (one or more whole
frames), returns the good messages, and counts everything else per kind in a
:class:`~swarm.wire.rejects.RejectCounter` (kinds in :data:`REJECT_KINDS`).
"""

from __future__ import annotations

import functools
import hashlib
import math
import operator
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .keys import check_robot_id
from .mavframe import HDR_V2 as _HDR
from .mavframe import IFLAG_SIGNED, MAGIC_V2, SIG_LEN, SignatureCheck, check_key, cut_frames, payload_bytes, signing_timestamp_now
from .mavframe import x25 as _x25
from .wire.rejects import RejectCounter

__all__ = [
    "ACCEL_TYPE_MASK",
    "MAX_TICK",
    "COMP_AGENT",
    "COMP_SIM",
    "SIM_CUSTOM_MODE",
    "SIM_BASE_MODE",
    "LINK_UP",
    "LINK_DOWN",
    "REJECT_KINDS",
    "sysid_of",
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

SIM_CUSTOM_MODE = 10
"""``custom_mode`` of the sim's HEARTBEAT: the robot explores on its own, which is ArduPilot
Rover's AUTO (10); MAVProxy and pymavlink name a GROUND_ROVER's custom modes from Rover's table,
so they print ``AUTO``."""
SIM_BASE_MODE = (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
                 | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
"""``base_mode`` of the sim's HEARTBEAT: armed (the robot moves), driven by its own planner."""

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

_MAV_MAP = mavlink2.mavlink_map


def sysid_of(robot: int) -> int:
    """MAVLink system id of robot ``robot`` (``robot + 1``)."""
    return check_robot_id(robot) + 1


def quantize_accel(accel: np.ndarray) -> np.ndarray:
    """What an acceleration becomes after a MAVLink setpoint: ``float64(float32(a))``."""
    return np.asarray(accel, dtype=np.float64).astype(np.float32).astype(np.float64)


# ---- decoded messages ------------------------------------------------------------------------


@dataclass
class Heartbeat:
    """A HEARTBEAT: who is alive and in which state.  It carries no tick (see the module doc)."""

    robot: int
    component: int
    mav_type: int
    system_status: int   # MAV_STATE
    custom_mode: int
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


Message = Heartbeat | Setpoint | PositionReport


def _check_tick(tick: int) -> int:
    tick = int(tick)
    if not 0 <= tick <= MAX_TICK:
        raise ValueError(f"tick {tick} out of 0..{MAX_TICK}")
    return tick


class _Layout:
    """What packing one message type takes, from pymavlink's class for it: the struct of its
    fields in wire order, its id's three bytes and its CRC extra byte."""

    __slots__ = ("pack", "msgid", "extra")

    def __init__(self, cls) -> None:
        self.pack = cls.unpacker.pack
        self.msgid = cls.id.to_bytes(3, "little")
        self.extra = bytes((cls.crc_extra,))


_HB = mavlink2.MAVLink_heartbeat_message
_SP = mavlink2.MAVLink_set_position_target_local_ned_message
_LP = mavlink2.MAVLink_local_position_ned_message
_HB_LAYOUT, _SP_LAYOUT, _LP_LAYOUT = _Layout(_HB), _Layout(_SP), _Layout(_LP)
_STAMP_MASK = (1 << 48) - 1  # a signing timestamp travels in 6 bytes
_MAVLINK_VERSION = 3         # HEARTBEAT.mavlink_version, what pymavlink's heartbeat_encode puts


class MavlinkEncoder:
    """Builds one side's frames for robot ``robot``.

    ``side="robot"``: the agent (component 191) -> :meth:`heartbeat`, :meth:`setpoint`.
    ``side="sim"``: the sim speaking for the robot's autopilot (component 1) -> :meth:`heartbeat`,
    :meth:`position`.  ``key``: 32-byte signing key (sign every frame), or None (unsigned).
    Each method returns one frame as bytes; concatenate frames to send them in one payload.

    The frames are pymavlink's, byte for byte (``tests/swarm/test_mavlink.py`` compares them),
    packed with the struct formats and CRC extras of pymavlink's message classes but without a
    message object per frame.  :attr:`seq` counts the frames built (mod 256); a frame's signing
    timestamp is ``max(previous + 1, now)``, so it increases along the stream however many
    frames the caller builds and then drops.
    """

    def __init__(self, robot: int, side: str = "robot", key: bytes | None = None,
                 link_id: int | None = None, clock: Callable[[], float] = time.time) -> None:
        if side not in ("robot", "sim"):
            raise ValueError(f"side must be 'robot' or 'sim', got {side!r}")
        self.robot = check_robot_id(robot)
        self.side = side
        self.sysid = self.robot + 1
        self.compid = COMP_AGENT if side == "robot" else COMP_SIM
        self._clock = clock
        self.seq = 0
        """Sequence number of the next frame (0..255)."""
        self.signed = key is not None
        self._key = None if key is None else check_key(key)
        self._keyed = None if self._key is None else hashlib.sha256(self._key)  # copied per frame
        link = (LINK_UP if side == "robot" else LINK_DOWN) if link_id is None else int(link_id)
        self._link_id = link
        self._link = bytes((link,)) if key is not None else b""
        self.timestamp = signing_timestamp_now(clock) if key is not None else 0
        """Signing: the next frame's timestamp is at least this (10 us units since 2015-01-01)."""
        self._iflags = IFLAG_SIGNED if key is not None else 0
        if side == "robot":
            beat = (mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0)
        else:
            beat = (mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_GENERIC, SIM_BASE_MODE, SIM_CUSTOM_MODE)
        self._beat = beat
        self._beat_payload: dict[int, bytes] = {}

    @functools.cached_property
    def _mav(self) -> mavlink2.MAVLink:
        """A pymavlink endpoint of this encoder's system, component and key: the factory of the
        messages this class has no method for (``bench/fuzz.py`` builds its odd frames with it)."""
        mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        if self._key is not None:
            mav.signing.secret_key = self._key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = self._link_id
        return mav

    def _pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Any pymavlink message (from :attr:`_mav`) as the next frame of this encoder's stream:
        its sequence number and signing timestamp go on from this encoder's."""
        mav = self._mav
        mav.seq = self.seq
        if self._key is not None:
            mav.signing.timestamp = max(self.timestamp, signing_timestamp_now(self._clock))
        frame = bytes(msg.pack(mav))
        self.seq = (self.seq + 1) & 0xFF
        if self._key is not None:
            self.timestamp = mav.signing.timestamp  # pymavlink moved it past the one it signed with
        return frame

    def _frame(self, layout: _Layout, payload: bytes) -> bytes:
        """One MAVLink 2 frame of ``payload`` (the struct-packed fields), as pymavlink packs it."""
        body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 trims trailing zeros, keeping one byte
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        frame = bytes((MAGIC_V2, len(body), self._iflags, 0, seq, self.sysid, self.compid)) + layout.msgid + body
        frame += _x25(frame[1:] + layout.extra).to_bytes(2, "little")
        if self._keyed is None:
            return frame
        stamp = max(self.timestamp, signing_timestamp_now(self._clock))
        self.timestamp = stamp + 1
        frame += self._link + (stamp & _STAMP_MASK).to_bytes(6, "little")
        h = self._keyed.copy()
        h.update(frame)
        return frame + h.digest()[:6]

    def heartbeat(self, tick: int | None = None, system_status: int = mavlink2.MAV_STATE_ACTIVE) -> bytes:
        """HEARTBEAT with a constant mode.

        ``tick``: the tick this beat goes with, range-checked so a caller's bad tick still fails
        here, but not sent: HEARTBEAT has no time field, and ``custom_mode`` holds the mode.
        """
        if tick is not None:
            _check_tick(tick)
        status = int(system_status)
        payload = self._beat_payload.get(status)
        if payload is None:
            mtype, autopilot, base_mode, mode = self._beat
            payload = _HB_LAYOUT.pack(mode, mtype, autopilot, base_mode, status, _MAVLINK_VERSION)
            self._beat_payload[status] = payload
        return self._frame(_HB_LAYOUT, payload)

    def setpoint(self, tick: int, accel: Sequence[float]) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED, acceleration only: ``afx, afy = accel`` (px/s^2)."""
        if self.side != "robot":
            raise ValueError("only the robot side sends setpoints")
        ax, ay = (float(v) for v in accel)
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise ValueError(f"setpoint must be finite, got ({ax}, {ay})")
        return self._frame(_SP_LAYOUT, _SP_LAYOUT.pack(
            _check_tick(tick) * MS_PER_TICK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ax, ay, 0.0, 0.0, 0.0,
            ACCEL_TYPE_MASK, self.sysid, COMP_SIM, mavlink2.MAV_FRAME_LOCAL_NED))

    def position(self, tick: int, pos: Sequence[float], vel: Sequence[float]) -> bytes:
        """LOCAL_POSITION_NED: ``x, y = pos``, ``vx, vy = vel``, ``z = vz = 0`` (px, px/s)."""
        if self.side != "sim":
            raise ValueError("only the sim side sends positions")
        x, y = pos
        vx, vy = vel
        return self._frame(_LP_LAYOUT, _LP_LAYOUT.pack(_check_tick(tick) * MS_PER_TICK, float(x), float(y), 0.0,
                                                       float(vx), float(vy), 0.0))


def _field_index(cls) -> dict[str, int]:
    """Field name -> index in the struct-unpacked wire tuple (fields are sorted by size on the wire)."""
    if sum(cls.lengths) != len(cls.lengths):  # pragma: no cover - our messages have no arrays
        raise TypeError(f"{cls.msgname} has array fields")
    return {name: cls.orders[i] for i, name in enumerate(cls.fieldnames)}


_IDX = {cls.id: _field_index(cls) for cls in (_HB, _SP, _LP)}
_HB_TYPE, _HB_STATUS, _HB_MODE = (_IDX[_HB.id][f] for f in ("type", "system_status", "custom_mode"))
_SP_USED = operator.itemgetter(*(_IDX[_SP.id][f] for f in ("time_boot_ms", "target_system", "target_component",
                                                             "coordinate_frame", "type_mask", "afx", "afy", "afz")))
_LP_USED = operator.itemgetter(*(_IDX[_LP.id][f] for f in ("time_boot_ms", "x", "y", "vx", "vy")))
_CRC_EXTRA = {msgid: bytes((cls.crc_extra,)) for msgid, cls in _MAV_MAP.items()}
"""Message id -> its CRC extra byte, for every message of the dialect (an id not here is unknown)."""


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

    def __init__(self, robot: int, expect_from: str = "robot", key: bytes | None = None,
                 require_signed: bool | None = None, counter: RejectCounter | None = None,
                 new_stream_window_s: float | None = 60.0, clock: Callable[[], float] = time.time) -> None:
        if expect_from not in ("robot", "sim"):
            raise ValueError(f"expect_from must be 'robot' or 'sim', got {expect_from!r}")
        self.robot = check_robot_id(robot)
        self.sysid = self.robot + 1
        self.expect_from = expect_from
        self.compid = COMP_AGENT if expect_from == "robot" else COMP_SIM
        self.accepted_ids = {_HB.id, _SP.id} if expect_from == "robot" else {_HB.id, _LP.id}
        self.key = None if key is None else check_key(key)
        self.require_signed = (key is not None) if require_signed is None else bool(require_signed)
        if self.require_signed and key is None:
            raise ValueError("require_signed needs a key")
        self.rejects = counter if counter is not None else RejectCounter(f"mavlink.{expect_from}.{robot}")
        self._signatures = None if self.key is None else SignatureCheck(self.key, new_stream_window_s, clock)
        self.accepted = 0

    # -- framing ---------------------------------------------------------------------------
    def parse(self, data: bytes | bytearray | memoryview) -> list[Message]:
        """All good messages in ``data`` (one zenoh payload: whole frames, back to back)."""
        buf = payload_bytes(data, self.rejects, "garbage", "payload")
        if buf is None:
            return []
        n = len(buf)
        # one whole MAVLink 2 frame, the usual payload: what cut_frames would yield, without the walk
        if n > _HDR and buf[0] == MAGIC_V2 and n == _HDR + 2 + buf[1] + (SIG_LEN if buf[2] & IFLAG_SIGNED else 0):
            msg = self._frame(buf)
            if msg is None:
                return []
            self.accepted += 1
            return [msg]
        out: list[Message] = []
        for cut in cut_frames(buf):
            if cut.kind is not None:
                self.rejects.count(cut.kind, cut.detail)
                continue
            msg = self._frame(cut.data)
            if msg is not None:
                out.append(msg)
                self.accepted += 1
        return out

    def _frame(self, frame: bytes) -> Message | None:
        rej = self.rejects.count
        mlen, iflags = frame[1], frame[2]
        if iflags & ~IFLAG_SIGNED:
            rej("bad_flags", f"incompat flags 0x{iflags:02x}")
            return None
        sysid, compid = frame[5], frame[6]
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        extra = _CRC_EXTRA.get(msgid)
        if extra is None:
            rej("unknown_msg", f"message id {msgid}")
            return None
        body_end = _HDR + mlen
        crc = frame[body_end] | (frame[body_end + 1] << 8)
        if _x25(frame[1:body_end] + extra) != crc:
            rej("bad_crc", f"message id {msgid}")
            return None
        if sysid != self.sysid:
            rej("wrong_sysid", f"system {sysid} on robot {self.robot}'s link (expects {self.sysid})")
            return None
        if compid != self.compid:
            rej("wrong_compid", f"component {compid}, expected {self.compid}")
            return None
        signed = bool(iflags & IFLAG_SIGNED)
        if signed and self._signatures is not None:
            bad = self._signatures.check(frame)
            if bad is not None:
                rej(*bad)
                return None
        elif not signed and self.require_signed:
            rej("unsigned", f"unsigned {_MAV_MAP[msgid].msgname}")
            return None
        if msgid not in self.accepted_ids:
            rej("unexpected_msg", f"{_MAV_MAP[msgid].msgname} from the {self.expect_from} side")
            return None
        unpacker = _MAV_MAP[msgid].unpacker
        size = unpacker.size
        if mlen < size:
            payload = frame[_HDR:body_end] + bytes(size - mlen)  # MAVLink 2 trims trailing zeros
        else:
            payload = frame[_HDR:_HDR + size]
        values = unpacker.unpack(payload)
        return self._message(msgid, values, signed)

    # -- fields ------------------------------------------------------------------------------
    def _message(self, msgid: int, v: tuple, signed: bool) -> Message | None:
        rej = self.rejects.count
        if msgid == _HB.id:
            return Heartbeat(self.robot, self.compid, v[_HB_TYPE], v[_HB_STATUS], v[_HB_MODE], signed)
        if msgid == _SP.id:
            ms, target, target_comp, frame, mask, ax, ay, az = _SP_USED(v)
        else:
            ms, x, y, vx, vy = _LP_USED(v)
        if ms % MS_PER_TICK:
            rej("bad_tick", f"time_boot_ms {ms} is not a multiple of {MS_PER_TICK}")
            return None
        tick = ms // MS_PER_TICK
        if msgid == _SP.id:
            if target != self.sysid or target_comp != COMP_SIM:
                rej("wrong_target", f"setpoint for {target}/{target_comp}")
                return None
            if frame != mavlink2.MAV_FRAME_LOCAL_NED:
                rej("bad_frame", f"coordinate frame {frame}")
                return None
            if mask != ACCEL_TYPE_MASK:
                rej("bad_type_mask", f"type_mask {mask}, expected {ACCEL_TYPE_MASK}")
                return None
            if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
                rej("not_finite", f"acceleration ({ax}, {ay}, {az})")
                return None
            return Setpoint(self.robot, tick, np.array((ax, ay), dtype=np.float64), signed)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(vx) and math.isfinite(vy)):
            rej("not_finite", f"position ({x}, {y}) velocity ({vx}, {vy})")
            return None
        return PositionReport(self.robot, tick, np.array((x, y)), np.array((vx, vy)), signed)
