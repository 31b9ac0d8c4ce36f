"""The nodes' own runtime messages: the sim's world state, readiness, and progress reports.

``t = "world"`` (key ``ctl/world``, sim -> radio), the true state of tick k before the move::

    tick: int, n: int (team size), pos: bin(16 n) <f8 (N, 2), live: bin(n) (0/1 per robot)

``t = "ready"`` (key ``ctl/ready``, a service node -> sim): ``role: str, robots: [int]`` the
robots this node can already reach (e.g. the radio sees their ``radio/rx`` subscribers).

``t = "progress"`` (key ``ctl/progress``, sim -> launcher / watchers)::

    tick: int (ticks done), coverage: float, live: [int], lost: [int], failsafe: int, done: bool

They are validated by the same rules as every other message (:mod:`swarm.wire.fields`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..keys import MAX_ROBOT_ID
from .fields import (
    DEFAULT_LIMITS,
    F8,
    SCHEMA_VERSION,
    Limits,
    bin_field,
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

__all__ = ["WorldState", "Ready", "Progress", "encode_world", "decode_world", "encode_ready", "decode_ready",
           "encode_progress", "decode_progress"]

_ROLE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z")


@dataclass
class WorldState:
    """Tick ``tick``'s true positions (N, 2) float64 and which robots are live (N,) bool."""

    tick: int
    pos: np.ndarray
    live: np.ndarray


@dataclass(frozen=True)
class Ready:
    """A service node (``role``) that can already reach ``robots``."""

    role: str
    robots: tuple[int, ...]


@dataclass(frozen=True)
class Progress:
    """The sim's report after ``tick`` ticks: team coverage, live and lost robots, failsafes, done."""

    tick: int
    coverage: float
    live: tuple[int, ...]
    lost: tuple[int, ...]
    failsafe: int
    done: bool


def encode_world(tick: int, pos: np.ndarray, live: np.ndarray) -> bytes:
    pos = np.ascontiguousarray(pos, dtype=F8).reshape(-1, 2)
    live = np.asarray(live, dtype=bool).reshape(-1)
    if live.shape[0] != pos.shape[0]:
        raise ValueError(f"{pos.shape[0]} positions but {live.shape[0]} live flags")
    return pack({"v": SCHEMA_VERSION, "t": "world", "tick": int(tick), "n": int(pos.shape[0]),
                 "pos": pos.tobytes(), "live": live.astype(np.uint8).tobytes()})


def decode_world(data: Any, n: int | None = None, limits: Limits = DEFAULT_LIMITS) -> WorldState:
    """Validate and decode a world message; ``n``: the team size this run has (checked when given)."""
    obj = check_header(unpack(data, limits), "world")
    check_fields(obj, ("tick", "n", "pos", "live"))
    tick = tick_field(obj)
    count = int_field(obj, "n", 1, MAX_ROBOT_ID + 1)
    if n is not None and count != n:
        raise WireError("bad_shape", f"world of {count} robots, this run has {n}")
    pos = np.frombuffer(bin_field(obj, "pos", 16 * count), dtype=F8).astype(np.float64).reshape(count, 2)
    if not np.isfinite(pos).all():
        raise WireError("not_finite", "a world position is not finite")
    if (np.abs(pos) > limits.max_abs_coord).any():
        raise WireError("bad_value", "a world position is out of range")
    raw = np.frombuffer(bin_field(obj, "live", count), dtype=np.uint8)
    if (raw > 1).any():
        raise WireError("bad_value", "live flags must be 0 or 1")
    return WorldState(tick=tick, pos=pos, live=raw.astype(bool))


def encode_ready(role: str, robots: Sequence[int]) -> bytes:
    data = pack({"v": SCHEMA_VERSION, "t": "ready", "role": str(role), "robots": [int(r) for r in robots]})
    decode_ready(data)
    return data


def decode_ready(data: Any, limits: Limits = DEFAULT_LIMITS) -> Ready:
    obj = check_header(unpack(data, limits), "ready")
    check_fields(obj, ("role", "robots"))
    return Ready(role=str_field(obj, "role", limits, _ROLE_NAME), robots=robot_list(obj["robots"], "robots"))


def encode_progress(p: Progress) -> bytes:
    return pack({"v": SCHEMA_VERSION, "t": "progress", "tick": int(p.tick), "coverage": float(p.coverage),
                 "live": [int(r) for r in p.live], "lost": [int(r) for r in p.lost],
                 "failsafe": int(p.failsafe), "done": bool(p.done)})


def decode_progress(data: Any, limits: Limits = DEFAULT_LIMITS) -> Progress:
    obj = check_header(unpack(data, limits), "progress")
    check_fields(obj, ("tick", "coverage", "live", "lost", "failsafe", "done"))
    if type(obj["done"]) is not bool:
        raise WireError("bad_field", "done is not a bool")
    return Progress(tick=tick_field(obj), coverage=float_field(obj, "coverage", 0.0, 1.0),
                    live=robot_list(obj["live"], "live"), lost=robot_list(obj["lost"], "lost"),
                    failsafe=int_field(obj, "failsafe", 0, 2**63 - 1), done=obj["done"])
