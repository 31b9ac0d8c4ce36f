"""The robots' share messages and the radio's delivery bundles, with their validating codecs.

``t = "share"`` (key ``radio/tx/<id>``, agent -> radio), :class:`agents.types.ShareMessage`::

    id: int (sender), tick: int, pos/vel/target: bin(16) <f8, codec: str, obst: payload, expl: payload

where a payload is either ``bin`` (a lossless codec's bytes) or an array
``{"dtype": "float32"|"float16"|"int8", "shape": [d, ...], "data": bin}`` (little-endian, C order).

``t = "rx"`` (key ``radio/rx/<id>``, radio -> agent), the deliveries due at one tick::

    to: int (receiver), tick: int, msgs: [bin, ...]   # each item is an encoded "share" message

(nested as bytes, so the radio forwards an untouched message without re-encoding it).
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

from agents.types import Payload, ShareMessage

from ..keys import MAX_ROBOT_ID
from .fields import (
    DEFAULT_LIMITS,
    MAX_TICK,
    SCHEMA_VERSION,
    Limits,
    check_expected,
    check_fields,
    check_header,
    pack,
    pack_bin,
    robot_field,
    str_field,
    tick_field,
    unpack,
    vec2_bytes,
    vec2_field,
)
from .rejects import WireError

__all__ = ["PAYLOAD_DTYPES", "RadioBundle", "encode_share", "decode_share", "encode_bundle", "decode_bundle", "frame_bin",
           "encode_framed_bundle"]

PAYLOAD_DTYPES: dict[str, np.dtype] = {"float32": np.dtype("<f4"), "float16": np.dtype("<f2"), "int8": np.dtype("i1")}

_CODEC_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:+-]{0,63}\Z")


@dataclass
class RadioBundle:
    """What the radio delivers to ``receiver`` at ``tick`` (ordered by sender id by the radio)."""

    receiver: int
    tick: int
    messages: list[ShareMessage]


def _encode_payload(p: Payload) -> Any:
    if isinstance(p, (bytes, bytearray, memoryview)):
        return bytes(p)
    arr = np.asarray(p)
    little = arr.dtype.newbyteorder("<")
    name = next((n for n, dt in PAYLOAD_DTYPES.items() if little == dt), None)
    if name is None:
        raise ValueError(f"payload dtype {arr.dtype} not in {list(PAYLOAD_DTYPES)}")
    dt = PAYLOAD_DTYPES[name]
    if not 1 <= arr.ndim <= DEFAULT_LIMITS.max_ndim:
        raise ValueError(f"payload must have 1..{DEFAULT_LIMITS.max_ndim} dims, got {arr.shape}")
    return {"dtype": name, "shape": list(arr.shape), "data": np.ascontiguousarray(arr, dtype=dt).tobytes()}


def _decode_payload(value: Any, name: str, limits: Limits) -> Payload:
    if type(value) is bytes:
        if len(value) > limits.max_payload_bytes:
            raise WireError("too_large", f"{name}: {len(value)} bytes > {limits.max_payload_bytes}")
        return value
    if not isinstance(value, dict):
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not bin or array")
    if set(value) != {"dtype", "shape", "data"}:
        raise WireError("missing_field" if not {"dtype", "shape", "data"} <= set(value) else "bad_field",
                        f"{name}: array fields {sorted(value)}")
    dt = PAYLOAD_DTYPES.get(value["dtype"]) if type(value["dtype"]) is str else None
    if dt is None:
        raise WireError("bad_dtype", f"{name}: dtype {value['dtype']!r} not in {list(PAYLOAD_DTYPES)}")
    shape = value["shape"]
    if type(shape) is not list or not 1 <= len(shape) <= limits.max_ndim:
        raise WireError("bad_shape", f"{name}: shape {shape!r}")
    count = 1
    for d in shape:
        if type(d) is not int or d < 1:
            raise WireError("bad_shape", f"{name}: shape {shape!r}")
        count *= d
        if count * dt.itemsize > limits.max_payload_bytes:  # before any allocation
            raise WireError("too_large", f"{name}: shape {shape!r} > {limits.max_payload_bytes} bytes")
    raw = value["data"]
    if type(raw) is not bytes:
        raise WireError("bad_field", f"{name}: data is {type(raw).__name__}, not bin")
    if len(raw) != count * dt.itemsize:
        raise WireError("bad_shape", f"{name}: {len(raw)} bytes for shape {shape} of {value['dtype']}")
    arr = np.frombuffer(raw, dtype=dt).astype(dt.newbyteorder("="), copy=True).reshape(shape)
    # a float64 sum of float16/32 values cannot overflow, so it is finite iff every value is
    if dt.kind == "f" and not _finite_sum(arr):
        raise WireError("not_finite", f"{name}: NaN or inf in the array")
    return arr


def _finite_sum(arr: np.ndarray) -> bool:
    # inf + -inf in the sum is NaN: quietly (hostile input must not print a RuntimeWarning)
    with np.errstate(invalid="ignore", over="ignore"):
        return math.isfinite(float(arr.sum(dtype=np.float64)))


def _share_dict(msg: ShareMessage) -> dict:
    return {
        "v": SCHEMA_VERSION,
        "t": "share",
        "id": int(msg.sender),
        "tick": int(msg.tick),
        "pos": vec2_bytes(msg.position, "position"),
        "vel": vec2_bytes(msg.velocity, "velocity"),
        "target": vec2_bytes(msg.target, "target"),
        "codec": str(msg.codec),
        "obst": _encode_payload(msg.obstacles),
        "expl": _encode_payload(msg.explored),
    }


def encode_share(msg: ShareMessage) -> bytes:
    return pack(_share_dict(msg))


_SHARE_KEYS = frozenset(("v", "t", "id", "tick", "pos", "vel", "target", "codec", "obst", "expl"))
_F8x2 = struct.Struct("<2d")
_CODECS_SEEN: set[str] = set()
"""Codec names that matched :data:`_CODEC_NAME` (the few a run uses; capped, hostile input may send many)."""
_CODECS_SEEN_MAX = 64


def _share_from(obj: Any, expect_id: int | None, limits: Limits) -> ShareMessage:
    """The share message in the msgpack map ``obj``; WireError (the first problem, in the
    order of :func:`_share_checked`) when it is not one.

    One pass of plain comparisons accepts a well-formed message; anything it does not accept
    goes through :func:`_share_checked`, so what is accepted, and the kind of every reject, is
    the field-by-field validation's.  The comparisons only ever accept what that validation
    accepts: ``-m <= x <= m`` is false for NaN, and for infinities while ``m`` is finite."""
    if type(obj) is dict and obj.keys() == _SHARE_KEYS and obj["t"] == "share":
        v, sender, tick = obj["v"], obj["id"], obj["tick"]
        pos, vel, target = obj["pos"], obj["vel"], obj["target"]
        m = limits.max_abs_coord
        if (type(v) is int and v == SCHEMA_VERSION and type(sender) is int and 0 <= sender <= MAX_ROBOT_ID
                and (expect_id is None or sender == expect_id) and type(tick) is int and 0 <= tick <= MAX_TICK
                and type(pos) is bytes and len(pos) == 16 and type(vel) is bytes and len(vel) == 16
                and type(target) is bytes and len(target) == 16 and m < math.inf):
            px, py = _F8x2.unpack(pos)
            vx, vy = _F8x2.unpack(vel)
            tx, ty = _F8x2.unpack(target)
            if (-m <= px <= m and -m <= py <= m and -m <= vx <= m and -m <= vy <= m and -m <= tx <= m
                    and -m <= ty <= m):
                # everything before the payloads is valid: from here the field-by-field checks
                # raise what _share_checked would
                obst, expl = obj["obst"], obj["expl"]
                cap = limits.max_payload_bytes
                obstacles = obst if type(obst) is bytes and len(obst) <= cap else _decode_payload(obst, "obst", limits)
                explored = expl if type(expl) is bytes and len(expl) <= cap else _decode_payload(expl, "expl", limits)
                codec = obj["codec"]
                if not (type(codec) is str and codec in _CODECS_SEEN and len(codec) <= limits.max_string):
                    codec = str_field(obj, "codec", limits, _CODEC_NAME)
                    if len(_CODECS_SEEN) < _CODECS_SEEN_MAX:
                        _CODECS_SEEN.add(codec)
                # (2,) float64 each, as vec2_field makes them (a tuple of Python floats)
                return ShareMessage(
                    sender=sender, tick=tick, position=np.array((px, py)),
                    velocity=np.array((vx, vy)), target=np.array((tx, ty)),
                    obstacles=obstacles, explored=explored, codec=codec)
    return _share_checked(obj, expect_id, limits)


def _share_checked(obj: Any, expect_id: int | None, limits: Limits) -> ShareMessage:
    """:func:`_share_from` field by field, in order: header, fields, id, tick, pos, vel,
    target, obst, expl, codec."""
    obj = check_header(obj, "share")
    check_fields(obj, ("id", "tick", "pos", "vel", "target", "codec", "obst", "expl"))
    sender = robot_field(obj, "id")
    check_expected("sender", sender, expect_id)
    return ShareMessage(
        sender=sender,
        tick=tick_field(obj),
        position=vec2_field(obj, "pos", limits),
        velocity=vec2_field(obj, "vel", limits),
        target=vec2_field(obj, "target", limits),
        obstacles=_decode_payload(obj["obst"], "obst", limits),
        explored=_decode_payload(obj["expl"], "expl", limits),
        codec=str_field(obj, "codec", limits, _CODEC_NAME),
    )


def decode_share(data: Any, expect_id: int | None = None, limits: Limits = DEFAULT_LIMITS) -> ShareMessage:
    """Validate and decode a share message; ``expect_id``: the id in its ``radio/tx/<id>`` key."""
    return _share_from(unpack(data, limits), expect_id, limits)


def encode_bundle(receiver: int, tick: int, messages: Sequence[bytes | ShareMessage]) -> bytes:
    """Deliveries for ``receiver`` at ``tick``; each item an encoded share message or a ShareMessage."""
    msgs = [m if isinstance(m, bytes) else encode_share(m) for m in messages]
    return pack({"v": SCHEMA_VERSION, "t": "rx", "to": int(receiver), "tick": int(tick), "msgs": msgs})


def frame_bin(data: bytes) -> bytes:
    """``data`` as one msgpack bin (header + the bytes): an item of :func:`encode_framed_bundle`,
    framed once however many bundles carry it."""
    return pack_bin(data)


def _array_header(n: int) -> bytes:
    """The msgpack header of an array of ``n`` items (fixarray, array 16 or array 32)."""
    if n < 16:
        return bytes((0x90 | n,))
    if n < 1 << 16:
        return b"\xdc" + n.to_bytes(2, "big")
    return b"\xdd" + n.to_bytes(4, "big")


# the map of encode_bundle, packed by hand around its two variable ints: a map of 5 entries
# (0x85), then key, value, ... in the order of the dict literal there
_RX_HEAD = b"".join((b"\x85", msgpack.packb("v"), msgpack.packb(SCHEMA_VERSION), msgpack.packb("t"),
                     msgpack.packb("rx"), msgpack.packb("to")))
_RX_TICK = msgpack.packb("tick")
_RX_MSGS = msgpack.packb("msgs")


def encode_framed_bundle(receiver: int, tick: int, framed: Sequence[bytes]) -> bytes:
    """:func:`encode_bundle` (the very bytes) of messages already framed by :func:`frame_bin`:
    the items are joined, not packed again."""
    return b"".join((_RX_HEAD, msgpack.packb(int(receiver)), _RX_TICK, msgpack.packb(int(tick)), _RX_MSGS,
                     _array_header(len(framed)), *framed))


def decode_bundle(data: Any, expect_id: int | None = None, limits: Limits = DEFAULT_LIMITS) -> RadioBundle:
    """Validate and decode a delivery bundle; ``expect_id``: the id in its ``radio/rx/<id>`` key.
    One bad inner message rejects the whole bundle (the radio is trusted to send whole ones)."""
    obj = check_header(unpack(data, limits), "rx")
    check_fields(obj, ("to", "tick", "msgs"))
    receiver = robot_field(obj, "to")
    check_expected("receiver", receiver, expect_id)
    tick = tick_field(obj)
    items = obj["msgs"]
    if type(items) is not list:
        raise WireError("bad_field", f"msgs is {type(items).__name__}, not a list")
    if len(items) > limits.max_bundle:
        raise WireError("too_large", f"{len(items)} messages > {limits.max_bundle}")
    out = []
    for item in items:
        if type(item) is not bytes:
            raise WireError("bad_field", f"a bundled message is {type(item).__name__}, not bin")
        msg = _share_from(unpack(item, limits), None, limits)
        if msg.sender == receiver:
            raise WireError("bad_value", f"robot {receiver} delivered its own message")
        out.append(msg)
    return RadioBundle(receiver=receiver, tick=tick, messages=out)
