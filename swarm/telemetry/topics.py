"""MQTT topic names of a run and the JSON form of what the telemetry bridge publishes.

Every payload is compact, key-sorted JSON without NaN (:func:`dumps`); values born as float32
are cut to 7 significant digits (:func:`json_number`) and msgpack data a node published is made
JSON-able (:func:`jsonable`), so a dashboard never sees bytes or non-finite numbers.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from ..keys import check_run_id

__all__ = ["Topics", "Outgoing", "json_number", "dumps", "jsonable"]


def json_number(v: float) -> float | None:
    """A float32-born value as a short JSON number (7 significant digits); None if not finite."""
    v = float(v)
    if not math.isfinite(v):
        return None
    return float(f"{v:.7g}")


def dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def jsonable(obj: Any, depth: int = 0) -> Any:
    """msgpack-decoded data -> JSON-able (bytes become their length, non-finite floats None)."""
    if depth > 8:
        return None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (bytes, bytearray)):
        return {"bytes": len(obj)}
    if isinstance(obj, dict):
        return {str(k): jsonable(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, depth + 1) for v in obj]
    return str(obj)


class Topics:
    """MQTT topics of one run: ``Topics("r1").pose(3) == "swarm/r1/robot/3/pose"``."""

    def __init__(self, run_id: str, prefix: str = "swarm") -> None:
        check_run_id(run_id)
        prefix = prefix.strip("/")
        if not prefix or any(c in prefix for c in "+#\0"):
            raise ValueError(f"bad MQTT topic prefix {prefix!r}")
        self.base = f"{prefix}/{run_id}/"

    def pose(self, robot: int) -> str:
        return f"{self.base}robot/{int(robot)}/pose"

    def link(self, robot: int) -> str:
        return f"{self.base}robot/{int(robot)}/link"

    @property
    def summary(self) -> str:
        return self.base + "summary"

    @property
    def coverage(self) -> str:
        return self.base + "coverage"

    @property
    def faults(self) -> str:
        return self.base + "faults"

    @property
    def telemetry(self) -> str:
        return self.base + "telemetry"

    def status(self, name: str) -> str:
        return f"{self.base}status/{name}"

    @property
    def everything(self) -> str:
        return self.base + "#"



@dataclass
class Outgoing:
    """One MQTT message to publish."""

    topic: str
    payload: bytes
    retain: bool = False
    qos: int = 0


