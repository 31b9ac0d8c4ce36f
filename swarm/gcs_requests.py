"""What a ground station sends back on the GCS link, read and answered; never passed into the run.

QGroundControl and MAVProxy, once they see a vehicle, ask it for its version
(MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, or MAV_CMD_REQUEST_MESSAGE of AUTOPILOT_VERSION), its
parameters (PARAM_REQUEST_LIST), its home (MAV_CMD_GET_HOME_POSITION / REQUEST_MESSAGE) and its
mission, fence and rally points (MISSION_REQUEST_LIST), and retry each until answered.  The
robots have no parameters and no mission, so :class:`GcsResponder` answers from each robot's
:class:`~swarm.gcs_vehicle.GcsVehicle`:

==================================  ==========================================================
request                             answer (from the targeted robots' component 1)
==================================  ==========================================================
PARAM_REQUEST_LIST                  PARAM_VALUE ``NO_PARAMS``, ``param_count = 0``
PARAM_REQUEST_READ of that one      the same PARAM_VALUE (any other name or index: nothing)
MISSION_REQUEST_LIST                MISSION_COUNT 0 of the asked ``mission_type``
COMMAND_LONG / COMMAND_INT:
  REQUEST_AUTOPILOT_CAPABILITIES    COMMAND_ACK ACCEPTED, AUTOPILOT_VERSION
  REQUEST_MESSAGE (param1 = id)     COMMAND_ACK ACCEPTED and the message; TEMPORARILY_REJECTED
                                    for a position or home not yet known; DENIED for a param1
                                    that is no message id; UNSUPPORTED otherwise
  GET_HOME_POSITION                 COMMAND_ACK ACCEPTED, HOME_POSITION (or TEMPORARILY_REJECTED)
  anything else                     COMMAND_ACK UNSUPPORTED (the GCS view is read-only)
==================================  ==========================================================

``target_system`` 0 addresses every robot seen so far; ``target_component`` must be 0 (all) or
1 (the autopilot).  Requests for other systems or components are not ours and only counted.

Reading never raises: :class:`GcsReader` takes one UDP datagram, cuts it into MAVLink 1 and 2
frames (a ground station may speak MAVLink 1 until it has seen MAVLink 2), checks each frame's
CRC and, with a link key, the signature of signed frames, and counts every bad one per kind in
a :class:`~swarm.wire.rejects.RejectCounter` (kinds in :data:`GCS_REJECT_KINDS`).  Unsigned
requests are answered even on a signed link: they are read-only and the answers go only to the
configured ground station, so a forged request can learn nothing that is not sent anyway.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from .gcs_vehicle import NO_PARAMS_ID, GcsVehicle
from .mavframe import HDR_V1, HDR_V2, IFLAG_SIGNED, MAGIC_V1, SignatureCheck, cut_frames, payload_bytes, x25
from .mavlink import COMP_SIM
from .wire.rejects import RejectCounter

__all__ = ["GCS_REJECT_KINDS", "GcsReader", "GcsResponder"]

GCS_REJECT_KINDS = (
    "garbage",        # bytes that do not start a frame
    "truncated",      # a frame cut short by the end of the datagram
    "bad_flags",      # unknown MAVLink 2 incompat flags
    "unknown_msg",    # a message id the common dialect does not know
    "bad_crc",
    "bad_payload",    # pymavlink could not decode the payload
    "bad_signature",  # signed with another key
    "replay",         # signing timestamp not increasing on its stream (or a stale new stream)
    "not_bytes",      # a datagram that is not bytes-like
    "bad_request",    # a decoded request whose fields no reply can carry
)

_M = mavlink2
_ANSWERED = {
    _M.MAVLINK_MSG_ID_HEARTBEAT: "heartbeats",
    _M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: "param_lists",
    _M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: "param_reads",
    _M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: "mission_lists",
    _M.MAVLINK_MSG_ID_COMMAND_LONG: "commands",
    _M.MAVLINK_MSG_ID_COMMAND_INT: "commands",
}
_KNOWN_LATER = {_M.MAVLINK_MSG_ID_HOME_POSITION, _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}


class GcsReader:
    """Decodes a ground station's datagrams into pymavlink messages; never raises.

    ``key``: the GCS link's 32-byte key; signed frames are verified with it (None: signed
    frames are accepted unverified, as a ground station without a key would).
    """

    def __init__(self, key: bytes | None = None, counter: RejectCounter | None = None,
                 new_stream_window_s: float | None = 60.0, clock: Callable[[], float] = time.time) -> None:
        self.rejects = counter if counter is not None else RejectCounter("gcs.in")
        self._signatures = None if key is None else SignatureCheck(key, new_stream_window_s, clock)
        self._mav = mavlink2.MAVLink(None)
        self.accepted = 0

    def read(self, datagram: bytes | bytearray | memoryview) -> list[Any]:
        """The good messages in one datagram (pymavlink message objects)."""
        buf = payload_bytes(datagram, self.rejects, "not_bytes", "datagram")
        if buf is None:
            return []
        out = []
        for cut in cut_frames(buf, mavlink1=True):
            if cut.kind is not None:
                self.rejects.count(cut.kind, cut.detail)
                continue
            msg = self._frame(cut.data)
            if msg is not None:
                out.append(msg)
                self.accepted += 1
        return out

    def _frame(self, frame: bytes) -> Any:
        rej = self.rejects.count
        v1 = frame[0] == MAGIC_V1
        hdr = HDR_V1 if v1 else HDR_V2
        iflags = 0 if v1 else frame[2]
        if iflags & ~IFLAG_SIGNED:
            rej("bad_flags", f"incompat flags 0x{iflags:02x}")
            return None
        msgid = frame[5] if v1 else frame[7] | (frame[8] << 8) | (frame[9] << 16)
        cls = mavlink2.mavlink_map.get(msgid)
        if cls is None:
            rej("unknown_msg", f"message id {msgid}")
            return None
        body_end = hdr + frame[1]
        if x25(frame[1:body_end] + bytes((cls.crc_extra,))) != frame[body_end] | (frame[body_end + 1] << 8):
            rej("bad_crc", f"message id {msgid}")
            return None
        if iflags & IFLAG_SIGNED and self._signatures is not None:
            bad = self._signatures.check(frame)
            if bad is not None:
                rej(*bad)
                return None
        try:
            return self._mav.decode(bytearray(frame))
        except Exception as exc:  # pymavlink raises MAVError, struct.error, ... on a bad payload
            rej("bad_payload", f"{cls.msgname}: {exc}")
            return None


def _targets(msg: Any, vehicles: Mapping[int, GcsVehicle]) -> list[GcsVehicle]:
    """The robots a request is for: ``target_system`` 0 is all of them; component 0 or 1 only."""
    comp = getattr(msg, "target_component", 0)
    if comp not in (0, COMP_SIM):
        return []
    system = getattr(msg, "target_system", 0)
    if system == 0:
        return list(vehicles.values())
    v = vehicles.get(system - 1)
    return [] if v is None else [v]


def _param_id(msg: Any) -> bytes:
    raw = msg.param_id
    raw = raw.encode("latin-1", "replace") if isinstance(raw, str) else bytes(raw)
    return raw.split(b"\x00", 1)[0]


class GcsResponder:
    """Answers a ground station's requests for the robots in ``vehicles`` (robot id -> vehicle).

    :meth:`answer` returns ``(robot, frames)`` pairs to send; :attr:`handled` counts requests
    by kind, :attr:`not_ours` those addressed to no robot of ours.
    """

    def __init__(self, vehicles: Mapping[int, GcsVehicle]) -> None:
        self.vehicles = vehicles
        self.handled: dict[str, int] = {}
        self.not_ours = 0
        self.ignored = 0  # messages that ask nothing of a vehicle (SYSTEM_TIME, TIMESYNC, ...)

    def answer(self, msg: Any) -> list[tuple[int, list[bytes]]]:
        msgid = msg.get_msgId()
        kind = _ANSWERED.get(msgid)
        if kind is None:
            self.ignored += 1
            return []
        self.handled[kind] = self.handled.get(kind, 0) + 1
        if msgid == _M.MAVLINK_MSG_ID_HEARTBEAT:
            return []
        targets = _targets(msg, self.vehicles)
        if not targets:
            self.not_ours += 1
            return []
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        out = []
        for v in targets:
            frames = self._one(v, msgid, msg, src)
            if frames:
                out.append((v.robot, frames))
        return out

    def _one(self, v: GcsVehicle, msgid: int, msg: Any, src: tuple[int, int]) -> list[bytes]:
        if msgid == _M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            return [v.no_params()]
        if msgid == _M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            index = msg.param_index
            wanted = _param_id(msg) == NO_PARAMS_ID if index in (-1, 0xFFFF) else index == 0
            return [v.no_params()] if wanted else []
        if msgid == _M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            return [v.mission_count(*src, getattr(msg, "mission_type", 0))]
        return self._command(v, msg, src)

    def _command(self, v: GcsVehicle, msg: Any, src: tuple[int, int]) -> list[bytes]:
        cmd = msg.command

        def ack(result: int) -> bytes:
            return v.command_ack(cmd, result, *src)

        if cmd == _M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return [ack(_M.MAV_RESULT_ACCEPTED), v.autopilot_version()]
        if cmd == _M.MAV_CMD_GET_HOME_POSITION:
            home = v.home_position()
            return [ack(_M.MAV_RESULT_TEMPORARILY_REJECTED)] if home is None else [ack(_M.MAV_RESULT_ACCEPTED), home]
        if cmd == _M.MAV_CMD_REQUEST_MESSAGE:
            p1 = msg.param1
            if not (math.isfinite(p1) and p1 == int(p1) and 0 <= p1 < 2**24):
                return [ack(_M.MAV_RESULT_DENIED)]
            frame = v.message(int(p1))
            if frame is not None:
                return [ack(_M.MAV_RESULT_ACCEPTED), frame]
            later = int(p1) in _KNOWN_LATER
            return [ack(_M.MAV_RESULT_TEMPORARILY_REJECTED if later else _M.MAV_RESULT_UNSUPPORTED)]
        return [ack(_M.MAV_RESULT_UNSUPPORTED)]
