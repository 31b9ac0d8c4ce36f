"""The sim's per-robot sensor message and its validating codec.

``t = "sensor"`` (key ``robot/<id>/sensor``, sim -> agent), one robot, one tick::

    tick: int, id: int, pos: bin(16) <f8 (x, y), vel: bin(16) <f8, origin: bin(16) <i8 (row0, col0),
    p: int (window side P), sensed: bin(ceil(P*P/8)), obst: bin(ceil(P*P/8))

``sensed``/``obst`` are the (P, P) windows flattened row-major and bit-packed with
``np.packbits(..., bitorder="little")``; padding bits are zero; ``obst`` is a subset of ``sensed``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.types import SensorPatches

from .fields import (
    DEFAULT_LIMITS,
    SCHEMA_VERSION,
    Limits,
    bin_field,
    check_expected,
    check_fields,
    check_header,
    pack,
    robot_field,
    tick_field,
    unpack,
    vec2_bytes,
    vec2_field,
)
from .rejects import WireError

__all__ = ["SensorFrame", "encode_sensor", "decode_sensor"]

_I8 = np.dtype("<i8")
_I8x2 = struct.Struct("<2q")


@dataclass
class SensorFrame:
    """One robot's inputs from the sim for one tick: true state and its sensor window.

    ``pos``/``vel``: (2,) float64 ``(x, y)``; ``patch``: :class:`SensorPatches` with n = 1.
    """

    tick: int
    robot: int
    pos: np.ndarray
    vel: np.ndarray
    patch: SensorPatches


def _bits_len(p: int) -> int:
    return (p * p + 7) // 8


def encode_sensor(tick: int, robot: int, pos: Any, vel: Any, origin: Any, sensed: np.ndarray, obstacles: np.ndarray) -> bytes:
    """One robot's sensor message; ``origin`` = ``(row0, col0)``, ``sensed``/``obstacles``: (P, P) bool."""
    sensed = np.asarray(sensed, dtype=bool)
    obstacles = np.asarray(obstacles, dtype=bool)
    if sensed.ndim != 2 or sensed.shape[0] != sensed.shape[1] or obstacles.shape != sensed.shape:
        raise ValueError(f"sensor windows must be square and equal: {sensed.shape}, {obstacles.shape}")
    org = np.asarray(origin, dtype=np.int64)
    if org.shape != (2,):
        raise ValueError(f"origin must have shape (2,), got {org.shape}")
    return pack({
        "v": SCHEMA_VERSION,
        "t": "sensor",
        "tick": int(tick),
        "id": int(robot),
        "pos": vec2_bytes(pos, "pos"),
        "vel": vec2_bytes(vel, "vel"),
        "origin": org.astype(_I8, copy=False).tobytes(),
        "p": int(sensed.shape[0]),
        "sensed": np.packbits(sensed.reshape(-1), bitorder="little").tobytes(),
        "obst": np.packbits(obstacles.reshape(-1), bitorder="little").tobytes(),
    })


def _unbits(raw: bytes, p: int, name: str) -> np.ndarray:
    packed = np.frombuffer(raw, dtype=np.uint8)
    pad = len(raw) * 8 - p * p
    if pad and packed[-1] >> (8 - pad):
        raise WireError("bad_value", f"{name}: padding bits set")
    return np.unpackbits(packed, count=p * p, bitorder="little").view(bool).reshape(p, p)


def decode_sensor(data: Any, expect_id: int | None = None, window: int | None = None,
                  limits: Limits = DEFAULT_LIMITS) -> SensorFrame:
    """Validate and decode a sensor message.  ``window``: the P this run uses (checked when given)."""
    obj = check_header(unpack(data, limits), "sensor")
    check_fields(obj, ("tick", "id", "pos", "vel", "origin", "p", "sensed", "obst"))
    tick = tick_field(obj)
    robot = robot_field(obj, "id")
    check_expected("robot id", robot, expect_id)
    p = obj["p"]
    if type(p) is not int:
        raise WireError("bad_field", f"p is {type(p).__name__}, not int")
    if p > limits.max_window:
        raise WireError("too_large", f"window side {p} > {limits.max_window}")
    if p < 1:
        raise WireError("bad_value", f"window side {p}")
    if window is not None and p != window:
        raise WireError("bad_shape", f"window side {p}, this run uses {window}")
    nbytes = _bits_len(p)
    sensed = _unbits(bin_field(obj, "sensed", nbytes), p, "sensed")
    obst = _unbits(bin_field(obj, "obst", nbytes), p, "obst")
    if (obst & ~sensed).any():
        raise WireError("bad_value", "obstacle bits outside the sensed cells")
    r0, c0 = _I8x2.unpack(bin_field(obj, "origin", 16))
    if abs(r0) > 2**31 or abs(c0) > 2**31:
        raise WireError("bad_value", f"origin ({r0}, {c0})")
    origin = np.array((r0, c0), dtype=np.int64)
    pos = vec2_field(obj, "pos", limits)
    vel = vec2_field(obj, "vel", limits)
    patch = SensorPatches(origin=origin.reshape(1, 2), sensed=sensed[None].copy(), obstacles=obst[None].copy())
    return SensorFrame(tick=tick, robot=robot, pos=pos, vel=vel, patch=patch)
