"""The envelope every message shares, the size limits, and the field validators of the codecs.

A message is one msgpack map ``{"v": SCHEMA_VERSION, "t": <type>, ...}``.  :func:`unpack`
turns untrusted bytes into that map under fixed caps, :func:`check_header` and
:func:`check_fields` check the envelope and the field names, and the ``*_field`` readers check
one field each (type, range, size, finiteness) and raise :class:`~swarm.wire.rejects.WireError`
with the kind that says what was wrong.  Each codec module is built from these, so every
message is validated by the same rules.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from ..keys import MAX_ROBOT_ID
from .rejects import WireError

__all__ = [
    "SCHEMA_VERSION",
    "MAX_TICK",
    "F8",
    "Limits",
    "DEFAULT_LIMITS",
    "pack",
    "pack_bin",
    "unpack",
    "check_header",
    "check_fields",
    "check_expected",
    "int_field",
    "robot_field",
    "tick_field",
    "float_field",
    "bin_field",
    "str_field",
    "vec2_bytes",
    "vec2_field",
    "robot_list",
]

SCHEMA_VERSION = 1

MAX_TICK = 2**40
F8 = np.dtype("<f8")
"""Little-endian float64: how every coordinate travels."""
_F8x2 = struct.Struct("<2d")


@dataclass(frozen=True)
class Limits:
    """Size limits the decoders enforce (all checked before allocating)."""

    max_message_bytes: int = 16 * 1024 * 1024
    max_payload_bytes: int = 4 * 1024 * 1024    # one map payload (bytes or array data)
    max_ndim: int = 4
    max_window: int = 1025                       # sensor window side P
    max_bundle: int = MAX_ROBOT_ID + 1           # share messages in one delivery bundle
    max_abs_coord: float = 1e9                   # |position|, |velocity|, |target| components
    max_latency: int = 10_000                    # ticks
    max_noise: float = 1e6
    max_string: int = 256


DEFAULT_LIMITS = Limits()


def pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def pack_bin(data: bytes) -> bytes:
    """``data`` as one msgpack bin: what :func:`pack` writes for a bytes value."""
    return msgpack.packb(bytes(data), use_bin_type=True)


def unpack(data: Any, limits: Limits) -> Any:
    """Untrusted bytes (or a ``zenoh.ZBytes``) -> the decoded msgpack object, within ``limits``."""
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)
    elif not isinstance(data, bytes):
        to_bytes = getattr(data, "to_bytes", None)  # zenoh.ZBytes
        if to_bytes is None:
            raise WireError("bad_type", f"payload is {type(data).__name__}, not bytes")
        data = to_bytes()
    if len(data) > limits.max_message_bytes:
        raise WireError("too_large", f"message of {len(data)} bytes > {limits.max_message_bytes}")
    try:
        # fixed caps (not the input length), so that a cut message reads as "truncated" and a
        # length beyond any sane message as "too_large"; an array header allocates at most 64 Ki slots
        return msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_bin_len=limits.max_message_bytes,
            max_str_len=1 << 16,
            max_array_len=1 << 16,
            max_map_len=64,
            max_ext_len=1 << 16,
        )
    except msgpack.ExtraData:
        raise WireError("extra_data", "bytes after the message") from None
    except ValueError as exc:
        text = str(exc)
        if "incomplete input" in text:
            raise WireError("truncated", text) from None
        if "exceeds max_" in text:
            raise WireError("too_large", text) from None
        raise WireError("not_msgpack", text or type(exc).__name__) from None
    except Exception as exc:  # anything else msgpack may throw on hostile input
        raise WireError("not_msgpack", f"{type(exc).__name__}: {exc}") from None


def check_header(obj: Any, tag: str | tuple[str, ...]) -> dict:
    """``obj`` as a map of this schema version whose type tag is ``tag`` (or one of them)."""
    if not isinstance(obj, dict):
        raise WireError("bad_type", f"top level is {type(obj).__name__}, not a map")
    v = obj.get("v")
    if type(v) is not int:
        raise WireError("bad_version", f"schema version {v!r}")
    if v != SCHEMA_VERSION:
        raise WireError("bad_version", f"schema version {v}, this build speaks {SCHEMA_VERSION}")
    t = obj.get("t")
    tags = (tag,) if isinstance(tag, str) else tag
    if t not in tags:
        raise WireError("bad_type", f"message type {t!r}, expected {'/'.join(tags)}")
    return obj


_FIELD_SETS: dict[tuple, tuple[frozenset[str], frozenset[str]]] = {}
"""(required, optional) -> (required set, allowed set) of the messages decoded so far (a few kinds)."""


def check_fields(obj: dict, required: Sequence[str], optional: Sequence[str] = ()) -> None:
    """Every name in ``required`` is in ``obj`` and every key of ``obj`` is ``v``, ``t`` or in
    ``required``/``optional``; WireError (the first missing one, else the first unknown one)."""
    key = (tuple(required), tuple(optional))
    sets = _FIELD_SETS.get(key)
    if sets is None:
        sets = _FIELD_SETS[key] = (frozenset(required), frozenset(required) | frozenset(optional) | {"v", "t"})
    keys = obj.keys()
    if keys >= sets[0] and keys <= sets[1]:
        return
    for name in required:
        if name not in obj:
            raise WireError("missing_field", name)
    allowed = set(required) | set(optional) | {"v", "t"}
    for name in obj:
        if name not in allowed:
            raise WireError("bad_field", f"unknown field {name!r}")


def int_field(obj: dict, name: str, lo: int, hi: int) -> int:
    value = obj[name]
    if type(value) is not int:
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not int")
    if not lo <= value <= hi:
        raise WireError("bad_value", f"{name}={value} out of [{lo}, {hi}]")
    return value


def robot_field(obj: dict, name: str) -> int:
    return int_field(obj, name, 0, MAX_ROBOT_ID)


def tick_field(obj: dict) -> int:
    return int_field(obj, "tick", 0, MAX_TICK)


def float_field(obj: dict, name: str, lo: float, hi: float) -> float:
    value = obj[name]
    if type(value) not in (int, float):
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not a number")
    value = float(value)
    if not math.isfinite(value):
        raise WireError("not_finite", f"{name}={value}")
    if not lo <= value <= hi:
        raise WireError("bad_value", f"{name}={value} out of [{lo}, {hi}]")
    return value


def check_expected(name: str, got: int, expect_id: int | None) -> None:
    """The id in a message must be the id in its key (``expect_id``; None: not checked)."""
    if expect_id is not None and got != expect_id:
        raise WireError("id_mismatch", f"{name} {got} in a message on robot {expect_id}'s key")


def bin_field(obj: dict, name: str, size: int | None = None, limit: int | None = None) -> bytes:
    value = obj[name]
    if type(value) is not bytes:
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not bin")
    if size is not None and len(value) != size:
        raise WireError("bad_shape", f"{name} has {len(value)} bytes, expected {size}")
    if limit is not None and len(value) > limit:
        raise WireError("too_large", f"{name} has {len(value)} bytes > {limit}")
    return value


def str_field(obj: dict, name: str, limits: Limits, pattern: re.Pattern | None = None) -> str:
    value = obj[name]
    if type(value) is not str:
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not str")
    if len(value) > limits.max_string:
        raise WireError("too_large", f"{name} has {len(value)} chars > {limits.max_string}")
    if pattern is not None and not pattern.match(value):
        raise WireError("bad_value", f"{name}={value!r}")
    return value


def vec2_bytes(a: Any, name: str) -> bytes:
    """A (2,) vector as 16 bytes of little-endian float64 (``ValueError`` on another shape)."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {arr.shape}")
    return arr.astype(F8, copy=False).tobytes()


def vec2_field(obj: dict, name: str, limits: Limits) -> np.ndarray:
    """(2,) float64 from 16 bytes of little-endian float64, finite and within ``max_abs_coord``."""
    value = obj[name]
    m = limits.max_abs_coord
    if type(value) is bytes and len(value) == 16 and m < math.inf:
        x, y = _F8x2.unpack(value)
        if -m <= x <= m and -m <= y <= m:  # false for NaN, and for infinities as m is finite
            return np.array((x, y), dtype=np.float64)
    x, y = _F8x2.unpack(bin_field(obj, name, 16))
    if not (math.isfinite(x) and math.isfinite(y)):
        raise WireError("not_finite", f"{name}=({x}, {y})")
    if abs(x) > limits.max_abs_coord or abs(y) > limits.max_abs_coord:
        raise WireError("bad_value", f"{name}=({x}, {y}) beyond {limits.max_abs_coord}")
    return np.array((x, y), dtype=np.float64)


def robot_list(value: Any, name: str) -> tuple[int, ...]:
    """A msgpack list of robot ids (at most a team's worth) as a tuple."""
    if type(value) is not list:
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not a list")
    if len(value) > MAX_ROBOT_ID + 1:
        raise WireError("too_large", f"{name} has {len(value)} ids")
    for r in value:
        if type(r) is not int:
            raise WireError("bad_field", f"{name} holds a {type(r).__name__}")
        if not 0 <= r <= MAX_ROBOT_ID:
            raise WireError("bad_value", f"{name} holds robot id {r}")
    return tuple(value)
