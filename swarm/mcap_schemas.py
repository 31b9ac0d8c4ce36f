"""The JSON schemas of a run's MCAP recording (``swarm run --mcap FILE``).

Robot poses, velocities, waypoints, maps and fault events use Foxglove's well-known schemas
(``foxglove.PoseInFrame``, ``foxglove.Vector3``, ``foxglove.Grid``, ``foxglove.Log``; the
structure of https://github.com/foxglove/schemas, ``schemas/jsonschema``), so Foxglove's 3D,
Plot, Log and Raw Messages panels display them without a message definition of ours.  The
run's own series (coverage, radio counters) have small ``swarm.*`` schemas.

Every schema is JSON text (schema encoding ``jsonschema``); messages are JSON (message encoding
``json``).  :data:`SCHEMAS` maps a schema name to its document.
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["SCHEMAS", "schema_bytes", "NUMERIC_UINT8", "LOG_INFO", "OCCUPIED", "FREE", "UNKNOWN"]

NUMERIC_UINT8 = 1
"""``foxglove.NumericType.UINT8``: the type of a grid's one packed field."""
LOG_INFO = 2
"""``foxglove.Log.level`` INFO."""
FREE, OCCUPIED, UNKNOWN = 0, 100, 255
"""Grid cell values, the ROS occupancy convention Foxglove's "map" colour mode reads
(0 free, 100 occupied, 255 = int8 -1 unknown)."""


def _time(what: str) -> dict[str, Any]:
    return {"type": "object", "title": "time", "description": what,
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _numbers(title: str, names: str, what: str) -> dict[str, Any]:
    return {"title": title, "description": what, "type": "object",
            "properties": {n: {"type": "number"} for n in names}}


def _pose(what: str) -> dict[str, Any]:
    return {"title": "foxglove.Pose", "description": what, "type": "object",
            "properties": {"position": _numbers("foxglove.Vector3", "xyz", "Point denoting position in 3D space"),
                           "orientation": _numbers("foxglove.Quaternion", "xyzw",
                                                   "Quaternion denoting orientation in 3D space")}}


def _doc(title: str, what: str, properties: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {"title": title, "description": what, "type": "object", "properties": properties, **extra}


_NUMERIC_TYPES = ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64")
_COUNT = {"type": "integer", "minimum": 0}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _doc(
        "foxglove.PoseInFrame", "A timestamped pose for an object or reference frame in 3D space",
        {"timestamp": _time("Timestamp of pose"),
         "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
         "pose": _pose("Pose in 3D space")}),
    "foxglove.Vector3": _numbers("foxglove.Vector3", "xyz", "A vector in 3D space that represents a direction only"),
    "foxglove.Grid": _doc(
        "foxglove.Grid", "A 2D grid of data",
        {"timestamp": _time("Timestamp of grid"),
         "frame_id": {"type": "string", "description": "Frame of reference"},
         "pose": _pose("Origin of grid's corner relative to frame of reference"),
         "column_count": {"type": "integer", "minimum": 0, "description": "Number of grid columns"},
         "cell_size": _numbers("foxglove.Vector2", "xy", "Size of single grid cell along x and y axes"),
         "row_stride": {"type": "integer", "minimum": 0, "description": "Number of bytes between rows in `data`"},
         "cell_stride": {"type": "integer", "minimum": 0, "description": "Number of bytes between cells in `data`"},
         "fields": {"type": "array", "description": "Fields in `data`", "items": _doc(
             "foxglove.PackedElementField", "A field present within each element in a byte array of packed elements.",
             {"name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0},
              "type": {"title": "foxglove.NumericType",
                       "oneOf": [{"title": t, "const": i} for i, t in enumerate(_NUMERIC_TYPES)]}})},
         "data": {"type": "string", "contentEncoding": "base64",
                  "description": "Grid cell data, interpreted using `fields`, in row-major (y-major) order"}}),
    "foxglove.Log": _doc(
        "foxglove.Log", "A log message",
        {"timestamp": _time("Timestamp of log message"),
         "level": {"title": "foxglove.LogLevel", "oneOf": [{"title": t, "const": i} for i, t in enumerate(
             ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
         "message": {"type": "string"}, "name": {"type": "string", "description": "Process or node name"},
         "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}),
    "swarm.Coverage": _doc(
        "swarm.Coverage", "Collective coverage after tick `tick`: the share of the map some robot has sensed",
        {"timestamp": _time("Simulated time of the tick"), "tick": _COUNT,
         "coverage": {"type": "number", "minimum": 0, "maximum": 1}}),
    "swarm.RadioStats": _doc(
        "swarm.RadioStats", "Radio link outcomes of the messages sent at tick `tick` (one count per directed "
        "link offered a message), and the run's totals after it",
        {"timestamp": _time("Simulated time of the tick"), "tick": _COUNT,
         "total": {"type": "object", "additionalProperties": _COUNT}},
        additionalProperties=_COUNT),
}


def schema_bytes(name: str) -> bytes:
    """The schema ``name`` as the JSON bytes an MCAP schema record holds."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()
