"""One robot as a ground station sees it: the frames of system ``k + 1`` on the GCS link.

A ground station (QGroundControl, MAVProxy) draws a vehicle on a map from GLOBAL_POSITION_INT,
points it with ATTITUDE, shows its health from SYS_STATUS, its home from HOME_POSITION and the
local frame's origin from GPS_GLOBAL_ORIGIN.  The sim sends only HEARTBEAT and
LOCAL_POSITION_NED (in map pixels), so :class:`GcsVehicle` builds the whole GCS-facing stream of
one robot from what the sim reported:

- on each sim HEARTBEAT: HEARTBEAT (constant mode, see :data:`~swarm.mavlink.SIM_CUSTOM_MODE`),
  SYS_STATUS, GPS_GLOBAL_ORIGIN and, once the robot has been seen, HOME_POSITION;
- on each position report: LOCAL_POSITION_NED in metres, ATTITUDE and GLOBAL_POSITION_INT.

All of them come from component 1 with one sequence counter per robot: QGroundControl takes
ATTITUDE only from the component that sent the autopilot's HEARTBEAT and counts lost frames
from that component's sequence numbers, so an interleaved second stream would look like loss.
The same encoder answers the ground station's requests (:mod:`swarm.gcs_requests`).

Units on the GCS link are MAVLink's: metres, m/s, radians, degrees * 1e7, millimetres.  Times
are time since boot from the tick (``time_boot_ms = tick * 100``).  Heading is the direction
of travel, ``atan2(vy, vx)`` (NED: x north, y east); a robot at rest keeps its last heading.
Home is the robot's first reported position.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from importlib import metadata

from pymavlink.dialects.v20 import common as mavlink2

from .gcs_config import GcsLinkConfig
from .keys import check_robot_id
from .mavframe import signing_timestamp_now
from .mavlink import (
    COMP_SIM,
    MS_PER_TICK,
    SIM_BASE_MODE,
    SIM_CUSTOM_MODE,
    Heartbeat,
    PositionReport,
)

__all__ = ["GcsVehicle", "NO_PARAMS_ID", "sw_version"]

NO_PARAMS_ID = b"NO_PARAMS"
"""The one PARAM_VALUE a vehicle answers PARAM_REQUEST_LIST with: ``param_count = 0``, index 0.
Index 0 rather than 65535 ("not an indexed parameter"): MAVProxy keeps re-requesting the list
every second while it holds no indexed parameter, and QGroundControl ignores index 65535 until
its list request is answered; with index 0 and a count of 0 both finish loading at once."""

_SENSORS = mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_LASER_POSITION
_UINT16_MAX = 0xFFFF
_AT_REST = 1e-9  # px/s: below this speed the heading stays what it was


def sw_version() -> int:
    """This package's version as AUTOPILOT_VERSION's ``flight_sw_version``:
    ``major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_DEV``."""
    try:
        text = metadata.version("swarm-explore")
    except metadata.PackageNotFoundError:
        return 0
    parts = [int(p) for p in re.findall(r"\d+", text)[:3]] + [0, 0, 0]
    major, minor, patch = (min(p, 255) for p in parts[:3])
    return (major << 24) | (minor << 16) | (patch << 8) | mavlink2.FIRMWARE_VERSION_TYPE_DEV


def _i16(v: float) -> int:
    return max(-32768, min(32767, round(v)))


def _i32(v: float) -> int:
    return max(-(2**31), min(2**31 - 1, round(v)))


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class GcsVehicle:
    """The GCS-facing frames of robot ``robot`` (system ``robot + 1``, component 1).

    Each method returns whole frames (bytes); concatenate them into one datagram.  ``clock``
    (seconds, wall time) only stamps signatures.
    """

    def __init__(self, robot: int, cfg: GcsLinkConfig | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.robot = check_robot_id(robot)
        self.sysid = self.robot + 1
        self.cfg = cfg if cfg is not None else GcsLinkConfig()
        self.origin = self.cfg.origin
        self._clock = clock
        self._mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=COMP_SIM)
        if self.cfg.key is not None:
            s = self._mav.signing
            s.secret_key = bytes(self.cfg.key)
            s.sign_outgoing = True
            s.link_id = self.cfg.link_id
            s.timestamp = signing_timestamp_now(clock)
        self.tick: int | None = None           # tick of the last position report
        self.pos = (0.0, 0.0)                  # px
        self.vel = (0.0, 0.0)                  # px/s
        self.yaw = 0.0                         # rad, 0 = north, pi/2 = east
        self.yaw_rate = 0.0                    # rad/s
        self.heading_known = False
        self.home: tuple[float, float] | None = None  # px
        self.system_status = mavlink2.MAV_STATE_ACTIVE
        self.positions = 0
        self.missed_ticks = 0

    # -- input from the sim --------------------------------------------------------------------
    def on_heartbeat(self, hb: Heartbeat) -> list[bytes]:
        """The sim's HEARTBEAT arrived: HEARTBEAT, SYS_STATUS, GPS_GLOBAL_ORIGIN, HOME_POSITION."""
        self.system_status = int(hb.system_status)
        out = [self.heartbeat(), self.sys_status(), self.gps_global_origin()]
        home = self.home_position()
        if home is not None:
            out.append(home)
        return out

    def on_position(self, rep: PositionReport) -> list[bytes]:
        """A position report arrived: LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT.

        A report older than the last one is dropped (it must not move the vehicle back)."""
        tick = int(rep.tick)
        if self.tick is not None and tick < self.tick:
            return []
        x, y = float(rep.pos[0]), float(rep.pos[1])
        vx, vy = float(rep.vel[0]), float(rep.vel[1])
        yaw = math.atan2(vy, vx) if math.hypot(vx, vy) > _AT_REST else self.yaw
        if self.tick is not None and tick > self.tick:
            self.missed_ticks += tick - self.tick - 1
            self.yaw_rate = _wrap_pi(yaw - self.yaw) / ((tick - self.tick) * MS_PER_TICK / 1000)
        elif self.tick is None:
            self.yaw_rate = 0.0
        self.heading_known = self.heading_known or math.hypot(vx, vy) > _AT_REST
        self.tick, self.pos, self.vel, self.yaw = tick, (x, y), (vx, vy), yaw
        self.positions += 1
        if self.home is None:
            self.home = (x, y)
        return [self.local_position(), self.attitude(), self.global_position()]

    # -- frames ------------------------------------------------------------------------------------
    def _pack(self, msg) -> bytes:
        mav = self._mav
        if mav.signing.sign_outgoing:
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp_now(self._clock))
        buf = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    @property
    def time_boot_ms(self) -> int:
        return 0 if self.tick is None else (self.tick * MS_PER_TICK) & 0xFFFFFFFF

    def heartbeat(self) -> bytes:
        return self._pack(self._mav.heartbeat_encode(
            mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_GENERIC, SIM_BASE_MODE, SIM_CUSTOM_MODE,
            self.system_status))

    def sys_status(self) -> bytes:
        """SYS_STATUS: position (GPS) and range sensing present and healthy; no battery
        (voltage UINT16_MAX, current and remaining -1 = unknown); ``drop_rate_comm`` from the
        ticks missing between position reports (centi-percent)."""
        seen = self.positions + self.missed_ticks
        drop = 0 if seen == 0 else min(10_000, round(10_000 * self.missed_ticks / seen))
        return self._pack(self._mav.sys_status_encode(
            _SENSORS, _SENSORS, _SENSORS, 0, _UINT16_MAX, -1, -1, drop, 0, 0, 0, 0, 0))

    def local_position(self) -> bytes:
        o = self.origin
        return self._pack(self._mav.local_position_ned_encode(
            self.time_boot_ms, o.metres(self.pos[0]), o.metres(self.pos[1]), 0.0,
            o.metres(self.vel[0]), o.metres(self.vel[1]), 0.0))

    def attitude(self) -> bytes:
        """ATTITUDE: level (roll = pitch = 0), yaw = heading of travel (rad), yawspeed (rad/s)."""
        return self._pack(self._mav.attitude_encode(self.time_boot_ms, 0.0, 0.0, self.yaw, 0.0, 0.0,
                                                    self.yaw_rate))

    def global_position(self) -> bytes:
        """GLOBAL_POSITION_INT: lat/lon (degE7) of the map position, altitude the origin's (mm
        AMSL, 0 mm above home), ground velocity (cm/s, NED), heading (cdeg; UINT16_MAX until
        the robot has moved)."""
        o = self.origin
        lat, lon = o.to_geo(*self.pos)
        hdg = round(math.degrees(self.yaw) * 100) % 36_000 if self.heading_known else _UINT16_MAX
        return self._pack(self._mav.global_position_int_encode(
            self.time_boot_ms, _i32(lat * 1e7), _i32(lon * 1e7), _i32(o.alt_m * 1000), 0,
            _i16(o.metres(self.vel[0]) * 100), _i16(o.metres(self.vel[1]) * 100), 0, hdg))

    def gps_global_origin(self) -> bytes:
        """GPS_GLOBAL_ORIGIN: map pixel (0, 0), the origin of the local NED frame."""
        o = self.origin
        return self._pack(self._mav.gps_global_origin_encode(
            _i32(o.lat_deg * 1e7), _i32(o.lon_deg * 1e7), _i32(o.alt_m * 1000), self.time_boot_ms * 1000))

    def home_position(self) -> bytes | None:
        """HOME_POSITION at the robot's first reported position (None before it was seen)."""
        if self.home is None:
            return None
        o = self.origin
        lat, lon = o.to_geo(*self.home)
        return self._pack(self._mav.home_position_encode(
            _i32(lat * 1e7), _i32(lon * 1e7), _i32(o.alt_m * 1000), o.metres(self.home[0]), o.metres(self.home[1]),
            0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.time_boot_ms * 1000))

    def autopilot_version(self) -> bytes:
        """AUTOPILOT_VERSION: MAVLink 2 capable; this package's version; uid = system id."""
        caps = mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        return self._pack(self._mav.autopilot_version_encode(
            caps, sw_version(), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid))

    def no_params(self) -> bytes:
        """The answer to PARAM_REQUEST_LIST: this vehicle has no parameters (see :data:`NO_PARAMS_ID`)."""
        return self._pack(self._mav.param_value_encode(NO_PARAMS_ID, 0.0, mavlink2.MAV_PARAM_TYPE_REAL32, 0, 0))

    def command_ack(self, command: int, result: int, target_system: int, target_component: int) -> bytes:
        return self._pack(self._mav.command_ack_encode(int(command) & 0xFFFF, int(result), 0, 0,
                                                       int(target_system) & 0xFF, int(target_component) & 0xFF))

    def mission_count(self, target_system: int, target_component: int, mission_type: int) -> bytes:
        """MISSION_COUNT 0: no mission, fence or rally points (the robots plan for themselves)."""
        return self._pack(self._mav.mission_count_encode(int(target_system) & 0xFF, int(target_component) & 0xFF,
                                                         0, int(mission_type) & 0xFF))

    def message(self, msgid: int) -> bytes | None:
        """The message ``msgid`` for MAV_CMD_REQUEST_MESSAGE, or None if this vehicle has none to give."""
        m = mavlink2
        if msgid in (m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) and self.tick is None:
            return None
        builders: dict[int, Callable[[], bytes | None]] = {
            m.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            m.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            m.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position,
            m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position,
            m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self.gps_global_origin,
            m.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            m.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
        }
        build = builders.get(int(msgid))
        return None if build is None else build()
