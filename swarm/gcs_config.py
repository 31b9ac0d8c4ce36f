"""Where the map lies on Earth, and how the ground-station link signs: the GCS view's settings.

The sim works in map pixels; a ground station draws vehicles on a world map from latitude and
longitude.  :class:`GeoOrigin` pins map pixel (0, 0) to a geographic point and gives the pixel
size, and :meth:`GeoOrigin.to_geo` turns a pixel position into latitude / longitude:

    north_m = x_px * m_per_px            (NED x = map x, see :mod:`swarm.mavlink`)
    east_m  = y_px * m_per_px            (NED y = map y)
    lat = lat0 + degrees(north_m / R)
    lon = lon0 + degrees(east_m / (R * cos(radians(lat0))))

with R = 6 378 137 m (the WGS-84 equatorial radius, the scale ArduPilot uses for such offsets).
This equirectangular projection about the origin is exact to well under a centimetre over a
few hundred metres, which is all a map of a few hundred pixels spans.

The default origin is ArduPilot SITL's default home (Canberra Model Aircraft Club), so a map
shows the robots on open ground rather than at latitude 0 / longitude 0, which QGroundControl
takes for "no position".  The default 0.1 m per pixel makes the paper's robots (collision
radius 3 px, top speed 10 px/s) 0.6 m wide and 1 m/s fast: a small ground robot.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from .mavframe import check_key

__all__ = ["EARTH_RADIUS_M", "GeoOrigin", "GcsLinkConfig", "origin_arg", "m_per_px_arg"]

EARTH_RADIUS_M = 6_378_137.0
_MAX_ABS_LAT = 89.0  # the longitude scale 1 / cos(lat) grows without bound at the poles


@dataclass(frozen=True)
class GeoOrigin:
    """Map pixel (0, 0) at ``lat_deg, lon_deg`` (degrees, WGS-84), ground at ``alt_m`` (metres
    above mean sea level); one pixel is ``m_per_px`` metres on both axes."""

    lat_deg: float = -35.363262
    lon_deg: float = 149.165237
    alt_m: float = 584.0
    m_per_px: float = 0.1

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m", "m_per_px"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")
        if not -_MAX_ABS_LAT <= self.lat_deg <= _MAX_ABS_LAT:
            raise ValueError(f"origin latitude {self.lat_deg} out of -{_MAX_ABS_LAT}..{_MAX_ABS_LAT} degrees")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"origin longitude {self.lon_deg} out of -180..180 degrees")
        if not -1000.0 <= self.alt_m <= 10_000.0:
            raise ValueError(f"origin altitude {self.alt_m} m out of -1000..10000 m")
        if not 0.0 < self.m_per_px <= 1000.0:
            raise ValueError(f"metres per pixel must be in (0, 1000], got {self.m_per_px}")

    def metres(self, px: float) -> float:
        """A length or speed in pixels (px, px/s) in metres (m, m/s)."""
        return px * self.m_per_px

    def to_geo(self, x_px: float, y_px: float) -> tuple[float, float]:
        """``(lat, lon)`` in degrees of map position ``(x_px, y_px)``; longitude wrapped to [-180, 180)."""
        north, east = x_px * self.m_per_px, y_px * self.m_per_px
        lat = self.lat_deg + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        lat = max(-90.0, min(90.0, lat))
        if not -180.0 <= lon < 180.0:
            lon = (lon + 180.0) % 360.0 - 180.0
        return lat, lon


@dataclass(frozen=True)
class GcsLinkConfig:
    """The ground-station link of ``swarm telemetry --mavlink-udp``.

    ``origin``: the map's place on Earth.  ``key``: 32-byte MAVLink 2 signing key of the link
    (every frame to the ground station is signed with it, and signed requests from it are
    verified), or None for an unsigned link.  ``link_id``: the signing link id of our frames.
    """

    origin: GeoOrigin = GeoOrigin()
    key: bytes | None = None
    link_id: int = 3

    def __post_init__(self) -> None:
        if self.key is not None:
            check_key(self.key)
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link id must be 0..255, got {self.link_id}")


def origin_arg(text: str) -> tuple[float, float, float]:
    """argparse ``type=`` of ``LAT,LON[,ALT]`` (degrees, degrees, metres AMSL; ALT defaults to 0)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected LAT,LON[,ALT], got {text!r}")
    try:
        values = [float(p) for p in parts] + ([0.0] if len(parts) == 2 else [])
        GeoOrigin(values[0], values[1], values[2])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"bad origin {text!r}: {exc}") from None
    return values[0], values[1], values[2]


def m_per_px_arg(text: str) -> float:
    """argparse ``type=`` of a pixel size in metres (> 0)."""
    try:
        value = float(text)
        GeoOrigin(m_per_px=value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"bad metres per pixel {text!r}: {exc}") from None
    return value
