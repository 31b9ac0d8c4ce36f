"""Fault injection and run control commands, with their validating codecs.

``t = "faults"`` (key ``ctl/faults``): :class:`FaultCommand`, what the radio medium does
(loss, noise, latency, links down, partitions).  ``t = "run"`` (key ``ctl/run``):
:class:`RunCommand`, start or stop the run.  Any outside client may send them, so
:func:`encode_control` validates a command before it leaves and :func:`decode_control` checks
every field on arrival.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..keys import MAX_ROBOT_ID
from .fields import (
    DEFAULT_LIMITS,
    SCHEMA_VERSION,
    Limits,
    check_fields,
    check_header,
    float_field,
    int_field,
    pack,
    robot_list,
    str_field,
    tick_field,
    unpack,
)
from .rejects import WireError

__all__ = ["FaultCommand", "RunCommand", "encode_control", "decode_control"]

_MAX_SEQ = 2**63 - 1
_MAX_RATE = 1e12
"""Largest airtime limit (bytes/s) a command may carry; ``"off"`` (unlimited) on the wire is inf here."""


@dataclass(frozen=True)
class FaultCommand:
    """Fault injection (key ``ctl/faults``).

    ``op="set"``: change what is given (``None`` = unchanged): ``loss`` in [0, 1], ``noise``
    (sigma >= 0), ``latency`` (ticks >= 0), ``down`` (link down / up), scoped to ``link``
    ``(a, b)`` when given (else every link); ``partition``: groups of robot ids that can only
    talk within their group.  ``op="clear"``: back to the configured radio (only ``link``'s
    overrides when given).  ``bandwidth``/``channel``: airtime limits in bytes/s per robot
    (``inf``: unlimited; ``"off"`` on the wire), never scoped to a link.
    ``seq``: issuer's sequence number (dedup / ordering).
    """

    op: str
    loss: float | None = None
    noise: float | None = None
    latency: int | None = None
    down: bool | None = None
    link: tuple[int, int] | None = None
    partition: tuple[tuple[int, ...], ...] | None = None
    seq: int = 0
    bandwidth: float | None = None
    channel: float | None = None


@dataclass(frozen=True)
class RunCommand:
    """Run control (key ``ctl/run``): ``op`` is ``"start"`` or ``"stop"``."""

    op: str
    reason: str = ""
    tick: int | None = None
    seq: int = 0


def _link_tuple(link: Any) -> tuple[int, int]:
    a, b = (int(x) for x in link)
    return a, b


def encode_control(cmd: FaultCommand | RunCommand) -> bytes:
    """Encode a :class:`FaultCommand` (``ctl/faults``) or :class:`RunCommand` (``ctl/run``).
    The command is validated first (a bad one raises :class:`WireError` here, not at the radio)."""
    if isinstance(cmd, FaultCommand):
        obj: dict[str, Any] = {"v": SCHEMA_VERSION, "t": "faults", "op": cmd.op, "seq": int(cmd.seq)}
        for name in ("loss", "noise"):
            value = getattr(cmd, name)
            if value is not None:
                obj[name] = float(value)
        if cmd.latency is not None:
            obj["latency"] = int(cmd.latency)
        for name in ("bandwidth", "channel"):
            rate = getattr(cmd, name)
            if rate is not None:
                obj[name] = "off" if math.isinf(rate) else float(rate)
        if cmd.down is not None:
            obj["down"] = bool(cmd.down)
        if cmd.link is not None:
            obj["link"] = list(_link_tuple(cmd.link))
        if cmd.partition is not None:
            obj["partition"] = [[int(r) for r in group] for group in cmd.partition]
    elif isinstance(cmd, RunCommand):
        obj = {"v": SCHEMA_VERSION, "t": "run", "op": cmd.op, "reason": str(cmd.reason), "seq": int(cmd.seq)}
        if cmd.tick is not None:
            obj["tick"] = int(cmd.tick)
    else:
        raise TypeError(f"not a control command: {type(cmd).__name__}")
    data = pack(obj)
    decode_control(data)  # validate what we send
    return data


def decode_control(data: Any, limits: Limits = DEFAULT_LIMITS) -> FaultCommand | RunCommand:
    obj = check_header(unpack(data, limits), ("faults", "run"))
    seq_present = "seq" in obj
    if obj["t"] == "run":
        check_fields(obj, ("op",), ("reason", "tick", "seq"))
        op = obj["op"]
        if op not in ("start", "stop"):
            raise WireError("bad_value", f"run op {op!r}")
        return RunCommand(
            op=op,
            reason=str_field(obj, "reason", limits) if "reason" in obj else "",
            tick=tick_field(obj) if "tick" in obj else None,
            seq=int_field(obj, "seq", 0, _MAX_SEQ) if seq_present else 0,
        )
    check_fields(obj, ("op",), ("loss", "noise", "latency", "down", "link", "partition", "seq", "bandwidth", "channel"))
    op = obj["op"]
    seq = int_field(obj, "seq", 0, _MAX_SEQ) if seq_present else 0
    link = None
    if "link" in obj:
        pair = robot_list(obj["link"], "link")
        if len(pair) != 2:
            raise WireError("bad_shape", f"link has {len(pair)} ids, expected 2")
        if pair[0] == pair[1]:
            raise WireError("bad_value", f"link {pair[0]}:{pair[1]} joins a robot to itself")
        link = (pair[0], pair[1])
    if op == "clear":
        check_fields(obj, ("op",), ("link", "seq"))
        return FaultCommand(op="clear", link=link, seq=seq)
    if op != "set":
        raise WireError("bad_value", f"faults op {op!r}")
    loss = float_field(obj, "loss", 0.0, 1.0) if "loss" in obj else None
    noise = float_field(obj, "noise", 0.0, limits.max_noise) if "noise" in obj else None
    latency = int_field(obj, "latency", 0, limits.max_latency) if "latency" in obj else None
    rates: dict[str, float | None] = {"bandwidth": None, "channel": None}
    for name in rates:
        if name not in obj:
            continue
        if obj[name] == "off":
            rates[name] = math.inf
            continue
        rates[name] = float_field(obj, name, 0.0, _MAX_RATE)
        if rates[name] == 0.0:
            raise WireError("bad_value", f"{name}=0: a limit is > 0 bytes/s, or \"off\"")
        if link is not None:
            raise WireError("bad_value", f"{name} is a limit per robot, not per link")
    down = None
    if "down" in obj:
        if type(obj["down"]) is not bool:
            raise WireError("bad_field", f"down is {type(obj['down']).__name__}, not bool")
        down = obj["down"]
    partition = None
    if "partition" in obj:
        groups = obj["partition"]
        if type(groups) is not list:
            raise WireError("bad_field", f"partition is {type(groups).__name__}, not a list")
        if len(groups) > MAX_ROBOT_ID + 1:
            raise WireError("too_large", f"partition has {len(groups)} groups")
        parsed = tuple(robot_list(g, "partition group") for g in groups)
        seen: set[int] = set()
        for g in parsed:
            if not g:
                raise WireError("bad_value", "empty partition group")
            if seen.intersection(g) or len(set(g)) != len(g):
                raise WireError("bad_value", "a robot is in two partition groups")
            seen.update(g)
        if link is not None:
            raise WireError("bad_value", "a partition cannot be scoped to one link")
        partition = parsed
    if (loss is None and noise is None and latency is None and down is None and partition is None
            and rates["bandwidth"] is None and rates["channel"] is None):
        raise WireError("missing_field", "faults set changes nothing")
    return FaultCommand(op="set", loss=loss, noise=noise, latency=latency, down=down, link=link,
                        partition=partition, seq=seq, bandwidth=rates["bandwidth"], channel=rates["channel"])
