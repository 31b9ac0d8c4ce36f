"""Every Zenoh key expression of the distributed runtime, in one place.

All keys live under ``swarm/<run_id>/``:

==============================  ==========  ============================================
key                             direction   payload
==============================  ==========  ============================================
``robot/<id>/mavlink/up``       agent->sim  MAVLink 2 frames (HEARTBEAT, setpoints)
``robot/<id>/mavlink/down``     sim->agent  MAVLink 2 frames (HEARTBEAT, LOCAL_POSITION_NED)
``robot/<id>/sensor``           sim->agent  msgpack sensor patch (:mod:`swarm.wire`)
``radio/tx/<id>``               agent->radio msgpack share message
``radio/rx/<id>``               radio->agent msgpack delivery bundle
``ctl/<name>[/<more>]``         any         msgpack control messages (faults, run, ...)
``alive/<id>``                  liveliness  token held by robot ``id``'s process
``alive/<role>``                liveliness  token held by a service node (``sim``, ``radio``)
==============================  ==========  ============================================

Robot ids are canonical decimal integers ``0..MAX_ROBOT_ID`` (no sign, no leading zeros), so
one robot has exactly one spelling of its keys; ``MAX_ROBOT_ID`` is 254 because a robot's
MAVLink system id is ``id + 1`` and system ids are one byte (0 is "broadcast").

Builders raise :class:`KeyExprError` (a ``ValueError``) for a bad run id / robot id / name;
:meth:`Keys.parse` raises it for any key that is not one of ours (so a node subscribed to a
wildcard can count and drop a sample on a malformed key).
"""

from __future__ import annotations

import operator
import re
from dataclasses import dataclass

__all__ = [
    "ROOT",
    "MAX_ROBOT_ID",
    "KeyExprError",
    "ParsedKey",
    "Keys",
    "check_run_id",
    "check_robot_id",
    "KINDS",
    "SERVICE_ROLES",
]

ROOT = "swarm"
MAX_ROBOT_ID = 254
SERVICE_ROLES = ("sim", "radio", "telemetry", "launcher")

# the kinds :meth:`Keys.parse` returns
KINDS = ("mavlink_up", "mavlink_down", "sensor", "radio_tx", "radio_rx", "ctl", "alive")

_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z")
_CHUNK = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z")
_ROBOT = re.compile(r"(0|[1-9][0-9]{0,2})\Z")


class KeyExprError(ValueError):
    """A key expression (or a part of one) that is not valid for this runtime."""

    kind = "bad_key"


def check_run_id(run_id: str) -> str:
    """``run_id`` if it is 1-64 chars of ``[A-Za-z0-9_.-]`` starting alphanumeric."""
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id):
        raise KeyExprError(f"bad run id {run_id!r}: want 1-64 chars of [A-Za-z0-9_.-], starting alphanumeric")
    return run_id


def check_robot_id(robot: int) -> int:
    """``robot`` as an int if it is an integer in ``0..MAX_ROBOT_ID`` (bools refused)."""
    if isinstance(robot, bool):
        raise KeyExprError("robot id must be an int, got bool")
    try:
        robot = operator.index(robot)  # int and numpy integers; floats and strings refused
    except TypeError:
        raise KeyExprError(f"robot id must be an int, got {type(robot).__name__}") from None
    if not 0 <= robot <= MAX_ROBOT_ID:
        raise KeyExprError(f"robot id {robot} out of range 0..{MAX_ROBOT_ID}")
    return robot


def _parse_robot(text: str) -> int:
    if not _ROBOT.match(text):
        raise KeyExprError(f"bad robot id {text!r} in key")
    value = int(text)
    if value > MAX_ROBOT_ID:
        raise KeyExprError(f"robot id {value} out of range 0..{MAX_ROBOT_ID}")
    return value


def _check_chunk(name: str, what: str) -> str:
    if not isinstance(name, str) or not _CHUNK.match(name):
        raise KeyExprError(f"bad {what} {name!r}: want 1-64 chars of [A-Za-z0-9_.-], starting alphanumeric")
    return name


@dataclass(frozen=True)
class ParsedKey:
    """What :meth:`Keys.parse` found: ``kind`` (one of :data:`KINDS`), the robot id where the
    key names a robot, and for ``ctl`` the path under ``ctl/`` (e.g. ``"faults"``), for
    ``alive`` of a service the role (e.g. ``"sim"``)."""

    kind: str
    robot: int | None = None
    name: str | None = None


class Keys:
    """Key expressions of one run.  ``Keys("r1").sensor(3) == "swarm/r1/robot/3/sensor"``."""

    __slots__ = ("run_id", "prefix")

    def __init__(self, run_id: str) -> None:
        self.run_id = check_run_id(run_id)
        self.prefix = f"{ROOT}/{run_id}/"

    def __repr__(self) -> str:
        return f"Keys({self.run_id!r})"

    # ---- one robot -----------------------------------------------------------------
    def mavlink_up(self, robot: int) -> str:
        return f"{self.prefix}robot/{check_robot_id(robot)}/mavlink/up"

    def mavlink_down(self, robot: int) -> str:
        return f"{self.prefix}robot/{check_robot_id(robot)}/mavlink/down"

    def sensor(self, robot: int) -> str:
        return f"{self.prefix}robot/{check_robot_id(robot)}/sensor"

    def radio_tx(self, robot: int) -> str:
        return f"{self.prefix}radio/tx/{check_robot_id(robot)}"

    def radio_rx(self, robot: int) -> str:
        return f"{self.prefix}radio/rx/{check_robot_id(robot)}"

    def alive(self, robot: int) -> str:
        return f"{self.prefix}alive/{check_robot_id(robot)}"

    def alive_service(self, role: str) -> str:
        """Liveliness key of a service node (``sim``, ``radio``, ...)."""
        if role not in SERVICE_ROLES:
            raise KeyExprError(f"unknown service role {role!r} (known: {', '.join(SERVICE_ROLES)})")
        return f"{self.prefix}alive/{role}"

    def ctl(self, name: str, *more: str) -> str:
        """``ctl/<name>[/<more>...]``, e.g. ``ctl("faults")``, ``ctl("faults", "state")``."""
        parts = [_check_chunk(p, "control name") for p in (name, *more)]
        return f"{self.prefix}ctl/" + "/".join(parts)

    # ---- wildcards (for subscribers) ---------------------------------------------------
    @property
    def all_mavlink_up(self) -> str:
        return f"{self.prefix}robot/*/mavlink/up"

    @property
    def all_mavlink_down(self) -> str:
        return f"{self.prefix}robot/*/mavlink/down"

    @property
    def all_sensor(self) -> str:
        return f"{self.prefix}robot/*/sensor"

    @property
    def all_radio_tx(self) -> str:
        return f"{self.prefix}radio/tx/*"

    @property
    def all_radio_rx(self) -> str:
        return f"{self.prefix}radio/rx/*"

    @property
    def all_ctl(self) -> str:
        return f"{self.prefix}ctl/**"

    @property
    def all_alive(self) -> str:
        """Every liveliness token of the run (robots and services)."""
        return f"{self.prefix}alive/*"

    @property
    def everything(self) -> str:
        return f"{self.prefix}**"

    # ---- parsing ------------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey:
        """Classify a concrete key of this run; :class:`KeyExprError` for anything else
        (another run, a wildcard, a bad or non-canonical robot id, an unknown layout)."""
        if not isinstance(key, str):
            key = str(key)  # zenoh.KeyExpr
        if not key.startswith(self.prefix):
            raise KeyExprError(f"key {key!r} is not under {self.prefix!r}")
        parts = key[len(self.prefix):].split("/")
        n = len(parts)
        head = parts[0]
        if head == "robot" and n >= 3:
            robot = _parse_robot(parts[1])
            tail = parts[2:]
            if tail == ["sensor"]:
                return ParsedKey("sensor", robot)
            if tail == ["mavlink", "up"]:
                return ParsedKey("mavlink_up", robot)
            if tail == ["mavlink", "down"]:
                return ParsedKey("mavlink_down", robot)
        elif head == "radio" and n == 3 and parts[1] in ("tx", "rx"):
            return ParsedKey("radio_" + parts[1], _parse_robot(parts[2]))
        elif head == "alive" and n == 2:
            if parts[1] in SERVICE_ROLES:
                return ParsedKey("alive", None, parts[1])
            return ParsedKey("alive", _parse_robot(parts[1]))
        elif head == "ctl" and n >= 2:
            for p in parts[1:]:
                _check_chunk(p, "control name")
            return ParsedKey("ctl", None, "/".join(parts[1:]))
        raise KeyExprError(f"key {key!r} is not a key of this runtime")

    def robot_of(self, key: str, kind: str) -> int:
        """Robot id in ``key``, which must be of ``kind``; :class:`KeyExprError` otherwise."""
        parsed = self.parse(key)
        if parsed.kind != kind or parsed.robot is None:
            raise KeyExprError(f"key {key!r} is a {parsed.kind} key, expected {kind}")
        return parsed.robot


# ---- control keys of the nodes (run control, faults, readiness) ---------------------------
# ``ctl/world`` sim -> radio (true positions of a tick), ``ctl/ready`` service -> sim
# (readiness before tick 0), ``ctl/progress`` sim -> watchers, ``ctl/faults`` anyone -> radio,
# ``ctl/faults/state`` the radio's queryable (current faults), ``ctl/run`` run control.
CTL_WORLD = "world"
CTL_READY = "ready"
CTL_PROGRESS = "progress"
CTL_FAULTS = "faults"
CTL_FAULTS_STATE = ("faults", "state")
CTL_RUN = "run"
__all__ += ["CTL_WORLD", "CTL_READY", "CTL_PROGRESS", "CTL_FAULTS", "CTL_FAULTS_STATE", "CTL_RUN"]


def _ctl_property(*parts: str) -> property:
    return property(lambda self: self.ctl(*parts), doc=f"``ctl/{'/'.join(parts)}``")


Keys.world = _ctl_property(CTL_WORLD)  # type: ignore[attr-defined]
Keys.ready = _ctl_property(CTL_READY)  # type: ignore[attr-defined]
Keys.progress = _ctl_property(CTL_PROGRESS)  # type: ignore[attr-defined]
Keys.faults = _ctl_property(CTL_FAULTS)  # type: ignore[attr-defined]
Keys.faults_state = _ctl_property(*CTL_FAULTS_STATE)  # type: ignore[attr-defined]
Keys.run = _ctl_property(CTL_RUN)  # type: ignore[attr-defined]
