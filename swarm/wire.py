"""msgpack schemas of the distributed runtime, their validating decoders, and the reject counter.

Every message is one msgpack map ``{"v": SCHEMA_VERSION, "t": <type>, ...}``:

``t = "sensor"`` (key ``robot/<id>/sensor``, sim -> agent), one robot, one tick::

    tick: int, id: int, pos: bin(16) <f8 (x, y), vel: bin(16) <f8, origin: bin(16) <i8 (row0, col0),
    p: int (window side P), sensed: bin(ceil(P*P/8)), obst: bin(ceil(P*P/8))

  ``sensed``/``obst`` are the (P, P) windows flattened row-major and bit-packed with
  ``np.packbits(..., bitorder="little")``; padding bits are zero; ``obst`` is a subset of ``sensed``.

``t = "share"`` (key ``radio/tx/<id>``, agent -> radio), :class:`agents.types.ShareMessage`::

    id: int (sender), tick: int, pos/vel/target: bin(16) <f8, codec: str, obst: payload, expl: payload

  where a payload is either ``bin`` (a lossless codec's bytes) or an array
  ``{"dtype": "float32"|"float16"|"int8", "shape": [d, ...], "data": bin}`` (little-endian, C order).

``t = "rx"`` (key ``radio/rx/<id>``, radio -> agent), the deliveries due at one tick::

    to: int (receiver), tick: int, msgs: [bin, ...]   # each item is an encoded "share" message

  (nested as bytes, so the radio forwards an untouched message without re-encoding it).

``t = "faults"`` / ``t = "run"`` (keys ``ctl/faults`` / ``ctl/run``): see :class:`FaultCommand`
and :class:`RunCommand`.

Arrays always travel as raw little-endian bytes, never as lists of numbers.  The decoders check
everything before use: total size (before unpacking), msgpack well-formedness, schema version,
type tag, required fields and their types, integer ranges, dtypes, shapes (lengths are checked
against limits before anything is allocated), finite floats, and the id in the message against
the id in the key (``expect_id``).  Any problem raises one :class:`WireError` with a ``kind``
from :data:`REJECT_KINDS`; nodes catch it and count it with a :class:`RejectCounter`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import struct
import threading
from dataclasses import dataclass
from typing import Any, Iterator, Optional, Sequence, Union

import msgpack
import numpy as np

from agents.types import Payload, SensorPatches, ShareMessage

from .keys import MAX_ROBOT_ID, KeyExprError

__all__ = [
    "SCHEMA_VERSION",
    "REJECT_KINDS",
    "WireError",
    "RejectCounter",
    "Limits",
    "DEFAULT_LIMITS",
    "SensorFrame",
    "RadioBundle",
    "FaultCommand",
    "RunCommand",
    "encode_sensor",
    "decode_sensor",
    "encode_share",
    "decode_share",
    "encode_bundle",
    "decode_bundle",
    "encode_control",
    "decode_control",
    "PAYLOAD_DTYPES",
]

SCHEMA_VERSION = 1

REJECT_KINDS = (
    "too_large",     # over a size limit (message, array, list, string, window)
    "truncated",     # msgpack input ends early
    "extra_data",    # bytes after the message
    "not_msgpack",   # not decodable msgpack (bad byte, bad utf-8, nesting too deep, ...)
    "bad_version",   # missing or unknown schema version
    "bad_type",      # not a map, or a type tag other than the one expected
    "missing_field",
    "bad_field",     # a field of the wrong msgpack type, or an unknown field
    "bad_value",     # out of range / inconsistent (e.g. obstacle outside sensed cells)
    "bad_dtype",
    "bad_shape",
    "not_finite",    # NaN or inf in a float
    "id_mismatch",   # the id in the message is not the id in the key
    "bad_key",       # the key itself is not one of ours (from swarm.keys)
)

PAYLOAD_DTYPES = {"float32": np.dtype("<f4"), "float16": np.dtype("<f2"), "int8": np.dtype("i1")}

_MAX_TICK = 2**40
_CODEC_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:+-]{0,63}\Z")


class WireError(ValueError):
    """A message that failed validation.  ``kind`` is one of :data:`REJECT_KINDS`."""

    def __init__(self, kind: str, detail: str = "") -> None:
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind
        self.detail = detail


# --------------------------------------------------------------------------------------------
# reject counting


class RejectCounter:
    """Counts rejected inputs per kind and logs the first occurrence of each kind once.

    Shared by every node (MAVLink parser, msgpack decoders, key parsing)::

        rejects = RejectCounter("sim")
        with rejects.guard():            # swallows WireError / KeyExprError, counts them
            frame = decode_sensor(data, expect_id=robot)
            use(frame)                   # skipped when decoding raised

    Thread-safe (a zenoh callback thread may count while the event loop reads).
    """

    def __init__(self, name: str = "swarm", logger: Optional[logging.Logger] = None) -> None:
        self.name = name
        self.log = logger or logging.getLogger(f"swarm.rejects.{name}")
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def count(self, kind: str, detail: str = "", n: int = 1) -> None:
        with self._lock:
            first = kind not in self._counts
            self._counts[kind] = self._counts.get(kind, 0) + n
        if first:
            self.log.warning("%s: rejected input (%s)%s; later %r rejects are only counted",
                             self.name, kind, f": {detail}" if detail else "", kind)

    def reject(self, exc: BaseException) -> None:
        """Count a :class:`WireError` / :class:`~swarm.keys.KeyExprError` (or anything with ``kind``)."""
        self.count(getattr(exc, "kind", type(exc).__name__), getattr(exc, "detail", None) or str(exc))

    @contextlib.contextmanager
    def guard(self) -> Iterator[None]:
        try:
            yield
        except (WireError, KeyExprError) as exc:
            self.reject(exc)

    def __getitem__(self, kind: str) -> int:
        return self._counts.get(kind, 0)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def __repr__(self) -> str:
        return f"RejectCounter({self.name!r}, {self.snapshot()})"


# --------------------------------------------------------------------------------------------
# limits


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


# --------------------------------------------------------------------------------------------
# decoded messages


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


@dataclass
class RadioBundle:
    """What the radio delivers to ``receiver`` at ``tick`` (ordered by sender id by the radio)."""

    receiver: int
    tick: int
    messages: list[ShareMessage]


@dataclass(frozen=True)
class FaultCommand:
    """Fault injection (key ``ctl/faults``).

    ``op="set"``: change what is given (``None`` = unchanged): ``loss`` in [0, 1], ``noise``
    (sigma >= 0), ``latency`` (ticks >= 0), ``down`` (link down / up), scoped to ``link``
    ``(a, b)`` when given (else every link); ``partition``: groups of robot ids that can only
    talk within their group.  ``op="clear"``: back to the configured radio (only ``link``'s
    overrides when given).  ``seq``: issuer's sequence number (dedup / ordering).
    """

    op: str
    loss: Optional[float] = None
    noise: Optional[float] = None
    latency: Optional[int] = None
    down: Optional[bool] = None
    link: Optional[tuple[int, int]] = None
    partition: Optional[tuple[tuple[int, ...], ...]] = None
    seq: int = 0


@dataclass(frozen=True)
class RunCommand:
    """Run control (key ``ctl/run``): ``op`` is ``"start"`` or ``"stop"``."""

    op: str
    reason: str = ""
    tick: Optional[int] = None
    seq: int = 0


# --------------------------------------------------------------------------------------------
# helpers


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: Any, limits: Limits) -> Any:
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


def _header(obj: Any, tag: Union[str, tuple[str, ...]]) -> dict:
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


def _fields(obj: dict, required: Sequence[str], optional: Sequence[str] = ()) -> None:
    for name in required:
        if name not in obj:
            raise WireError("missing_field", name)
    allowed = set(required) | set(optional) | {"v", "t"}
    for name in obj:
        if name not in allowed:
            raise WireError("bad_field", f"unknown field {name!r}")


def _int(obj: dict, name: str, lo: int, hi: int) -> int:
    value = obj[name]
    if type(value) is not int:
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not int")
    if not lo <= value <= hi:
        raise WireError("bad_value", f"{name}={value} out of [{lo}, {hi}]")
    return value


def _robot(obj: dict, name: str) -> int:
    return _int(obj, name, 0, MAX_ROBOT_ID)


def _check_expected(name: str, got: int, expect_id: Optional[int]) -> None:
    if expect_id is not None and got != expect_id:
        raise WireError("id_mismatch", f"{name} {got} in a message on robot {expect_id}'s key")


def _bin(obj: dict, name: str, size: Optional[int] = None, limit: Optional[int] = None) -> bytes:
    value = obj[name]
    if type(value) is not bytes:
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not bin")
    if size is not None and len(value) != size:
        raise WireError("bad_shape", f"{name} has {len(value)} bytes, expected {size}")
    if limit is not None and len(value) > limit:
        raise WireError("too_large", f"{name} has {len(value)} bytes > {limit}")
    return value


_F8x2 = np.dtype("<f8")
_I8x2 = np.dtype("<i8")
_F8x2_STRUCT = struct.Struct("<2d")
_I8x2_STRUCT = struct.Struct("<2q")


def _vec2_bytes(a: Any, name: str) -> bytes:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {arr.shape}")
    return arr.astype(_F8x2, copy=False).tobytes()


def _vec2(obj: dict, name: str, limits: Limits) -> np.ndarray:
    x, y = _F8x2_STRUCT.unpack(_bin(obj, name, 16))
    if not (math.isfinite(x) and math.isfinite(y)):
        raise WireError("not_finite", f"{name}=({x}, {y})")
    if abs(x) > limits.max_abs_coord or abs(y) > limits.max_abs_coord:
        raise WireError("bad_value", f"{name}=({x}, {y}) beyond {limits.max_abs_coord}")
    return np.array((x, y), dtype=np.float64)


def _str(obj: dict, name: str, limits: Limits, pattern: Optional[re.Pattern] = None) -> str:
    value = obj[name]
    if type(value) is not str:
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not str")
    if len(value) > limits.max_string:
        raise WireError("too_large", f"{name} has {len(value)} chars > {limits.max_string}")
    if pattern is not None and not pattern.match(value):
        raise WireError("bad_value", f"{name}={value!r}")
    return value


def _tick(obj: dict) -> int:
    return _int(obj, "tick", 0, _MAX_TICK)


# --------------------------------------------------------------------------------------------
# sensor patch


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
    return _pack({
        "v": SCHEMA_VERSION,
        "t": "sensor",
        "tick": int(tick),
        "id": int(robot),
        "pos": _vec2_bytes(pos, "pos"),
        "vel": _vec2_bytes(vel, "vel"),
        "origin": org.astype(_I8x2, copy=False).tobytes(),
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


def decode_sensor(data: Any, expect_id: Optional[int] = None, window: Optional[int] = None,
                  limits: Limits = DEFAULT_LIMITS) -> SensorFrame:
    """Validate and decode a sensor message.  ``window``: the P this run uses (checked when given)."""
    obj = _header(_unpack(data, limits), "sensor")
    _fields(obj, ("tick", "id", "pos", "vel", "origin", "p", "sensed", "obst"))
    tick = _tick(obj)
    robot = _robot(obj, "id")
    _check_expected("robot id", robot, expect_id)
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
    sensed = _unbits(_bin(obj, "sensed", nbytes), p, "sensed")
    obst = _unbits(_bin(obj, "obst", nbytes), p, "obst")
    if (obst & ~sensed).any():
        raise WireError("bad_value", "obstacle bits outside the sensed cells")
    r0, c0 = _I8x2_STRUCT.unpack(_bin(obj, "origin", 16))
    if abs(r0) > 2**31 or abs(c0) > 2**31:
        raise WireError("bad_value", f"origin ({r0}, {c0})")
    origin = np.array((r0, c0), dtype=np.int64)
    pos = _vec2(obj, "pos", limits)
    vel = _vec2(obj, "vel", limits)
    patch = SensorPatches(origin=origin.reshape(1, 2), sensed=sensed[None].copy(), obstacles=obst[None].copy())
    return SensorFrame(tick=tick, robot=robot, pos=pos, vel=vel, patch=patch)


# --------------------------------------------------------------------------------------------
# share message


def _encode_payload(p: Payload) -> Any:
    if isinstance(p, (bytes, bytearray, memoryview)):
        return bytes(p)
    arr = np.asarray(p)
    little = arr.dtype.newbyteorder("<")
    for name, dt in PAYLOAD_DTYPES.items():
        if little == dt:
            break
    else:
        raise ValueError(f"payload dtype {arr.dtype} not in {list(PAYLOAD_DTYPES)}")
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
        "pos": _vec2_bytes(msg.position, "position"),
        "vel": _vec2_bytes(msg.velocity, "velocity"),
        "target": _vec2_bytes(msg.target, "target"),
        "codec": str(msg.codec),
        "obst": _encode_payload(msg.obstacles),
        "expl": _encode_payload(msg.explored),
    }


def encode_share(msg: ShareMessage) -> bytes:
    return _pack(_share_dict(msg))


def _share_from(obj: Any, expect_id: Optional[int], limits: Limits) -> ShareMessage:
    obj = _header(obj, "share")
    _fields(obj, ("id", "tick", "pos", "vel", "target", "codec", "obst", "expl"))
    sender = _robot(obj, "id")
    _check_expected("sender", sender, expect_id)
    return ShareMessage(
        sender=sender,
        tick=_tick(obj),
        position=_vec2(obj, "pos", limits),
        velocity=_vec2(obj, "vel", limits),
        target=_vec2(obj, "target", limits),
        obstacles=_decode_payload(obj["obst"], "obst", limits),
        explored=_decode_payload(obj["expl"], "expl", limits),
        codec=_str(obj, "codec", limits, _CODEC_NAME),
    )


def decode_share(data: Any, expect_id: Optional[int] = None, limits: Limits = DEFAULT_LIMITS) -> ShareMessage:
    """Validate and decode a share message; ``expect_id``: the id in its ``radio/tx/<id>`` key."""
    return _share_from(_unpack(data, limits), expect_id, limits)


# --------------------------------------------------------------------------------------------
# radio delivery bundle


def encode_bundle(receiver: int, tick: int, messages: Sequence[Union[bytes, ShareMessage]]) -> bytes:
    """Deliveries for ``receiver`` at ``tick``; each item an encoded share message or a ShareMessage."""
    msgs = [m if isinstance(m, bytes) else encode_share(m) for m in messages]
    return _pack({"v": SCHEMA_VERSION, "t": "rx", "to": int(receiver), "tick": int(tick), "msgs": msgs})


def decode_bundle(data: Any, expect_id: Optional[int] = None, limits: Limits = DEFAULT_LIMITS) -> RadioBundle:
    """Validate and decode a delivery bundle; ``expect_id``: the id in its ``radio/rx/<id>`` key.
    One bad inner message rejects the whole bundle (the radio is trusted to send whole ones)."""
    obj = _header(_unpack(data, limits), "rx")
    _fields(obj, ("to", "tick", "msgs"))
    receiver = _robot(obj, "to")
    _check_expected("receiver", receiver, expect_id)
    tick = _tick(obj)
    items = obj["msgs"]
    if type(items) is not list:
        raise WireError("bad_field", f"msgs is {type(items).__name__}, not a list")
    if len(items) > limits.max_bundle:
        raise WireError("too_large", f"{len(items)} messages > {limits.max_bundle}")
    out = []
    for item in items:
        if type(item) is not bytes:
            raise WireError("bad_field", f"a bundled message is {type(item).__name__}, not bin")
        msg = _share_from(_unpack(item, limits), None, limits)
        if msg.sender == receiver:
            raise WireError("bad_value", f"robot {receiver} delivered its own message")
        out.append(msg)
    return RadioBundle(receiver=receiver, tick=tick, messages=out)


# --------------------------------------------------------------------------------------------
# control


def _link_tuple(link: Any) -> tuple[int, int]:
    a, b = (int(x) for x in link)
    return a, b


def encode_control(cmd: Union[FaultCommand, RunCommand]) -> bytes:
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
    data = _pack(obj)
    decode_control(data)  # validate what we send
    return data


def _float(obj: dict, name: str, lo: float, hi: float) -> float:
    value = obj[name]
    if type(value) not in (int, float):
        raise WireError("bad_field", f"{name} is {type(value).__name__}, not a number")
    value = float(value)
    if not math.isfinite(value):
        raise WireError("not_finite", f"{name}={value}")
    if not lo <= value <= hi:
        raise WireError("bad_value", f"{name}={value} out of [{lo}, {hi}]")
    return value


def _robot_list(value: Any, name: str) -> tuple[int, ...]:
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


def decode_control(data: Any, limits: Limits = DEFAULT_LIMITS) -> Union[FaultCommand, RunCommand]:
    obj = _header(_unpack(data, limits), ("faults", "run"))
    seq_present = "seq" in obj
    if obj["t"] == "run":
        _fields(obj, ("op",), ("reason", "tick", "seq"))
        op = obj["op"]
        if op not in ("start", "stop"):
            raise WireError("bad_value", f"run op {op!r}")
        return RunCommand(
            op=op,
            reason=_str(obj, "reason", limits) if "reason" in obj else "",
            tick=_tick(obj) if "tick" in obj else None,
            seq=_int(obj, "seq", 0, 2**63 - 1) if seq_present else 0,
        )
    _fields(obj, ("op",), ("loss", "noise", "latency", "down", "link", "partition", "seq"))
    op = obj["op"]
    seq = _int(obj, "seq", 0, 2**63 - 1) if seq_present else 0
    link = None
    if "link" in obj:
        pair = _robot_list(obj["link"], "link")
        if len(pair) != 2:
            raise WireError("bad_shape", f"link has {len(pair)} ids, expected 2")
        if pair[0] == pair[1]:
            raise WireError("bad_value", f"link {pair[0]}:{pair[1]} joins a robot to itself")
        link = (pair[0], pair[1])
    if op == "clear":
        _fields(obj, ("op",), ("link", "seq"))
        return FaultCommand(op="clear", link=link, seq=seq)
    if op != "set":
        raise WireError("bad_value", f"faults op {op!r}")
    loss = _float(obj, "loss", 0.0, 1.0) if "loss" in obj else None
    noise = _float(obj, "noise", 0.0, limits.max_noise) if "noise" in obj else None
    latency = _int(obj, "latency", 0, limits.max_latency) if "latency" in obj else None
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
        parsed = tuple(_robot_list(g, "partition group") for g in groups)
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
    if loss is None and noise is None and latency is None and down is None and partition is None:
        raise WireError("missing_field", "faults set changes nothing")
    return FaultCommand(op="set", loss=loss, noise=noise, latency=latency, down=down, link=link,
                        partition=partition, seq=seq)


# --------------------------------------------------------------------------------------------
# runtime messages of the nodes (sim -> radio world state, readiness, progress)
#
# ``t = "world"`` (key ``ctl/world``, sim -> radio), the true state of tick k before the move::
#
#     tick: int, n: int (team size), pos: bin(16 n) <f8 (N, 2), live: bin(n) (0/1 per robot)
#
# ``t = "ready"`` (key ``ctl/ready``, a service node -> sim): ``role: str, robots: [int]`` the
# robots this node can already reach (e.g. the radio sees their ``radio/rx`` subscribers).
#
# ``t = "progress"`` (key ``ctl/progress``, sim -> launcher / watchers)::
#
#     tick: int (ticks done), coverage: float, live: [int], lost: [int], failsafe: int, done: bool
#
# (appended by the nodes' engineer; same validation rules as above.)

__all__ += ["WorldState", "Ready", "Progress", "encode_world", "decode_world", "encode_ready", "decode_ready",
            "encode_progress", "decode_progress"]


@dataclass
class WorldState:
    """Tick ``tick``'s true positions (N, 2) float64 and which robots are live (N,) bool."""

    tick: int
    pos: np.ndarray
    live: np.ndarray


@dataclass(frozen=True)
class Ready:
    role: str
    robots: tuple[int, ...]


@dataclass(frozen=True)
class Progress:
    tick: int
    coverage: float
    live: tuple[int, ...]
    lost: tuple[int, ...]
    failsafe: int
    done: bool


def encode_world(tick: int, pos: np.ndarray, live: np.ndarray) -> bytes:
    pos = np.ascontiguousarray(pos, dtype=_F8x2).reshape(-1, 2)
    live = np.asarray(live, dtype=bool).reshape(-1)
    if live.shape[0] != pos.shape[0]:
        raise ValueError(f"{pos.shape[0]} positions but {live.shape[0]} live flags")
    return _pack({"v": SCHEMA_VERSION, "t": "world", "tick": int(tick), "n": int(pos.shape[0]),
                  "pos": pos.tobytes(), "live": live.astype(np.uint8).tobytes()})


def decode_world(data: Any, n: Optional[int] = None, limits: Limits = DEFAULT_LIMITS) -> WorldState:
    """Validate and decode a world message; ``n``: the team size this run has (checked when given)."""
    obj = _header(_unpack(data, limits), "world")
    _fields(obj, ("tick", "n", "pos", "live"))
    tick = _tick(obj)
    count = _int(obj, "n", 1, MAX_ROBOT_ID + 1)
    if n is not None and count != n:
        raise WireError("bad_shape", f"world of {count} robots, this run has {n}")
    pos = np.frombuffer(_bin(obj, "pos", 16 * count), dtype=_F8x2).astype(np.float64).reshape(count, 2)
    if not np.isfinite(pos).all():
        raise WireError("not_finite", "a world position is not finite")
    if (np.abs(pos) > limits.max_abs_coord).any():
        raise WireError("bad_value", "a world position is out of range")
    raw = np.frombuffer(_bin(obj, "live", count), dtype=np.uint8)
    if (raw > 1).any():
        raise WireError("bad_value", "live flags must be 0 or 1")
    return WorldState(tick=tick, pos=pos, live=raw.astype(bool))


def _role(obj: dict, limits: Limits) -> str:
    return _str(obj, "role", limits, _CHUNK_NAME)


_CHUNK_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z")


def encode_ready(role: str, robots: Sequence[int]) -> bytes:
    data = _pack({"v": SCHEMA_VERSION, "t": "ready", "role": str(role), "robots": [int(r) for r in robots]})
    decode_ready(data)
    return data


def decode_ready(data: Any, limits: Limits = DEFAULT_LIMITS) -> Ready:
    obj = _header(_unpack(data, limits), "ready")
    _fields(obj, ("role", "robots"))
    return Ready(role=_role(obj, limits), robots=_robot_list(obj["robots"], "robots"))


def encode_progress(p: Progress) -> bytes:
    return _pack({"v": SCHEMA_VERSION, "t": "progress", "tick": int(p.tick), "coverage": float(p.coverage),
                  "live": [int(r) for r in p.live], "lost": [int(r) for r in p.lost],
                  "failsafe": int(p.failsafe), "done": bool(p.done)})


def decode_progress(data: Any, limits: Limits = DEFAULT_LIMITS) -> Progress:
    obj = _header(_unpack(data, limits), "progress")
    _fields(obj, ("tick", "coverage", "live", "lost", "failsafe", "done"))
    if type(obj["done"]) is not bool:
        raise WireError("bad_field", "done is not a bool")
    return Progress(tick=_tick(obj), coverage=_float(obj, "coverage", 0.0, 1.0),
                    live=_robot_list(obj["live"], "live"), lost=_robot_list(obj["lost"], "lost"),
                    failsafe=_int(obj, "failsafe", 0, 2**63 - 1), done=obj["done"])
