"""Fuzz harness over every decoder that takes bytes from the network.

    python bench/fuzz.py                       # 30 s over all decoders
    python bench/fuzz.py --seconds 120 --json runs/fuzz.json
    python bench/fuzz.py --only share,mavlink.up --max 20000

Decoders: ``sensor`` / ``share`` / ``bundle`` / ``control`` / ``world`` / ``ready`` / ``progress``
(:mod:`swarm.wire`), ``mavlink.up`` (the sim's :class:`~swarm.mavlink.MavlinkParser` of robot 3,
with its key) and ``mavlink.down`` (the agent's), ``lossless`` (:meth:`agents.codec.LosslessCodec.decode`),
``latent`` (:meth:`policies.latent_codec.LatentCodec.decode`, a tiny random 32x32 model; payload
arrays as :func:`swarm.wire.share.decode_share` would hand them over) and ``minds``
(:meth:`agents.mind.Minds.integrate` fed decoded but hostile share messages).

Inputs: valid messages, then mutants: random bytes, truncations, bit flips (wrong CRC), byte
insertions / deletions, splices, and structural mutants of the decoded msgpack object (wrong
schema version, type tag, missing / unknown / mistyped fields, wrong dtypes and shapes,
NaN / inf, huge declared lengths, a sender id that disagrees with its key) or of the MAVLink
frame (unsigned, another robot's key, replayed, wrong system / component, NaN setpoint,
bad type mask / tick / target, MAVLink 1, unknown message id).

Oracle: a decoder either accepts (the result is then checked: ids, shapes, finiteness) or
rejects with a *counted kind* (:class:`~swarm.wire.rejects.WireError` kind, parser reject kind,
``ValueError`` for the codecs, ``Minds.rejected`` kind); where a mutant's kind is known it must be
that one (``misses``).  Anything else raised is a crash (saved with its input under
``--crash-dir``).  For ``minds``: after ``integrate`` the maps and radio memory must equal
those of a twin fed only the benign messages of the same batch.

The test suite (``tests/swarm/test_fuzz_decoders.py``) drives the same targets with hypothesis.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import struct
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from agents import bitmaps  # noqa: E402
from agents.codec import LosslessCodec  # noqa: E402
from agents.types import ShareMessage  # noqa: E402
from swarm import mavlink as M  # noqa: E402
from swarm.wire.control import FaultCommand, RunCommand, decode_control, encode_control  # noqa: E402
from swarm.wire.fields import DEFAULT_LIMITS  # noqa: E402
from swarm.wire.rejects import REJECT_KINDS, WireError  # noqa: E402
from swarm.wire.runtime import (  # noqa: E402
    Progress,
    decode_progress,
    decode_ready,
    decode_world,
    encode_progress,
    encode_ready,
    encode_world,
)
from swarm.wire.sensor import decode_sensor, encode_sensor  # noqa: E402
from swarm.wire.share import PAYLOAD_DTYPES, decode_bundle, decode_share, encode_bundle, encode_share  # noqa: E402

ROBOT = 3          # the robot whose keys the decoders guard
OTHER = 1          # another robot
TEAM = 5
WINDOW = 13        # sensor window side P
SHAPE = (24, 70)   # map shape of the minds / lossless codec (70 % 64 != 0: padding bits exist)
LATENT_SHAPE = (32, 32)
KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))


class Crash(Exception):
    """A decoder raised something it must not (or accepted something it must not)."""


@dataclass
class Outcome:
    status: str                  # "ok" | "reject"
    kind: str = ""               # reject kind(s), "+"-joined for the MAVLink parser


@dataclass
class Mutant:
    data: Any
    how: str                     # mutation name (for the statistics)
    expect: frozenset | None = None   # the kinds a reject must have (None: anything, or ok)
    must_reject: bool = False


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


# ---- valid messages -------------------------------------------------------------------------


def valid_sensor(rng: random.Random, robot: int = ROBOT) -> bytes:
    g = np.random.default_rng(rng.getrandbits(32))
    sensed = g.random((WINDOW, WINDOW)) < 0.7
    obst = sensed & (g.random((WINDOW, WINDOW)) < 0.3)
    k = rng.choice([None, 0, 1, 3])  # None: a run without robot sensing
    robots = None
    if k is not None:
        ids = np.sort(g.choice([r for r in range(TEAM) if r != robot], size=k, replace=False))
        robots = (ids, g.uniform(0, 200, (k, 2)), g.normal(0, 2, (k, 2)))
    return encode_sensor(rng.randrange(0, 10_000), robot, g.uniform(0, 200, 2), g.normal(0, 2, 2),
                         g.integers(-20, 200, 2), sensed, obst, robots)


def lossless_payloads(rng: random.Random, shape=SHAPE) -> tuple[bytes, bytes]:
    g = np.random.default_rng(rng.getrandbits(32))
    maps = g.random((2, *shape)) < 0.2
    return tuple(LosslessCodec().encode(bitmaps.pack(maps), shape))  # type: ignore[return-value]


def share_message(rng: random.Random, sender: int = ROBOT, codec: str = "lossless") -> ShareMessage:
    g = np.random.default_rng(rng.getrandbits(32))
    if codec == "lossless":
        obst, expl = lossless_payloads(rng)
    else:
        obst, expl = (np.tanh(g.normal(0, 1, 2048)).astype(np.float32) for _ in range(2))
    return ShareMessage(sender=sender, tick=rng.randrange(0, 10_000), position=g.uniform(0, 60, 2),
                        velocity=g.normal(0, 1, 2), target=g.uniform(0, 60, 2), obstacles=obst, explored=expl,
                        codec=codec)


def valid_share(rng: random.Random) -> bytes:
    return encode_share(share_message(rng, ROBOT, rng.choice(["lossless", "latent"])))


def valid_bundle(rng: random.Random) -> bytes:
    senders = sorted(rng.sample([r for r in range(TEAM) if r != ROBOT], rng.randrange(0, 3)))
    return encode_bundle(ROBOT, rng.randrange(0, 10_000), [share_message(rng, s) for s in senders])


def valid_control(rng: random.Random) -> bytes:
    c = rng.randrange(4)
    if c == 0:
        return encode_control(RunCommand(op="stop", reason="fuzz", tick=rng.randrange(100), seq=rng.randrange(9)))
    if c == 1:
        return encode_control(FaultCommand(op="set", loss=rng.random(), noise=rng.random() * 0.01,
                                           latency=rng.randrange(11), seq=rng.randrange(9)))
    if c == 2:
        return encode_control(FaultCommand(op="set", partition=((0, 1), (2, 3, 4)), seq=1))
    return encode_control(FaultCommand(op="clear", link=(0, 2), seq=2))


def valid_world(rng: random.Random) -> bytes:
    g = np.random.default_rng(rng.getrandbits(32))
    return encode_world(rng.randrange(1000), g.uniform(0, 100, (TEAM, 2)), g.random(TEAM) < 0.8)


def valid_ready(rng: random.Random) -> bytes:
    return encode_ready("radio", sorted(rng.sample(range(TEAM), rng.randrange(TEAM + 1))))


def valid_progress(rng: random.Random) -> bytes:
    return encode_progress(Progress(tick=rng.randrange(1000), coverage=rng.random(), live=(0, 1, 2),
                                    lost=(3,), failsafe=rng.randrange(5), done=rng.random() < 0.5))


# ---- byte-level mutants ---------------------------------------------------------------------


def random_bytes(rng: random.Random) -> bytes:
    n = rng.choice([0, 1, 2, 5, 16, 64, 300, 2000])
    return bytes(rng.getrandbits(8) for _ in range(n))


def truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(0, len(data))] if data else data


def bit_flip(data: bytes, rng: random.Random, flips: int = 0) -> bytes:
    b = bytearray(data)
    if not b:
        return bytes(b)
    for _ in range(flips or rng.choice([1, 1, 2, 3])):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def insert_delete(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    i = rng.randrange(len(b) + 1)
    if b and rng.random() < 0.5:
        del b[i: i + rng.randrange(1, 9)]
    else:
        b[i:i] = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 9)))
    return bytes(b)


def splice(a: bytes, b: bytes, rng: random.Random) -> bytes:
    return a[: rng.randrange(len(a) + 1)] + b[rng.randrange(len(b) + 1):]


BYTE_MUTATORS = ("truncate", "bit_flip", "insert_delete", "splice", "random_bytes", "trailing")


def byte_mutant(valid: bytes, other: bytes, rng: random.Random, how: str | None = None) -> Mutant:
    how = how or rng.choice(BYTE_MUTATORS)
    if how == "truncate":
        return Mutant(truncate(valid, rng), how)
    if how == "bit_flip":
        return Mutant(bit_flip(valid, rng), how)
    if how == "insert_delete":
        return Mutant(insert_delete(valid, rng), how)
    if how == "splice":
        return Mutant(splice(valid, other, rng), how)
    if how == "trailing":
        return Mutant(valid + bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 5))), how)
    return Mutant(random_bytes(rng), "random_bytes")


# ---- structural msgpack mutants -------------------------------------------------------------

OPTIONAL = {"sensor": ("rid", "rpos", "rvel"),
            "run": ("reason", "tick", "seq"), "faults": ("loss", "noise", "latency", "down", "link", "partition", "seq")}
_JUNK = [None, True, -1, 0, 2**63 - 1, -(2**63), 1.5, float("nan"), float("inf"), "", "x" * 300, b"",
         b"\x00" * 7, [], [1, 2], {}, {"a": 1}]


def _payload_fields(obj: dict) -> list[str]:
    return [k for k in ("obst", "expl") if isinstance(obj.get(k), dict)]


def _any_bin_field(obj: dict) -> list[str]:
    return [k for k, v in obj.items() if isinstance(v, bytes)]


def huge_bin_header(n: int = 0xFFFFFFF0) -> bytes:
    """A msgpack bin32 header declaring ``n`` bytes, followed by a few."""
    return b"\xc6" + struct.pack(">I", n) + b"abc"


def structural_mutants(valid: bytes, rng: random.Random, expect_id_field: str | None) -> list[Mutant]:
    """Every structural mutant of one valid msgpack message that applies, with its expected kind."""
    obj = _unpack(valid)
    out: list[Mutant] = []

    def add(how: str, o: Any, expect=None, raw: bytes | None = None) -> None:
        out.append(Mutant(raw if raw is not None else _pack(o), how,
                          frozenset(expect) if expect else None, must_reject=bool(expect)))

    for v, kind in ((0, "bad_version"), (2, "bad_version"), ("1", "bad_version"), (None, "bad_version"),
                    (1.0, "bad_version")):
        add("version", {**obj, "v": v}, {kind})
    add("version_missing", {k: x for k, x in obj.items() if k != "v"}, {"bad_version"})
    add("type_tag", {**obj, "t": rng.choice([t for t in ("sensor", "share", "rx", "world", "faults", "nope", 7)
                                              if t != obj["t"] and not (obj["t"] in ("faults", "run")
                                                                         and t in ("faults", "run"))])}, {"bad_type"})
    add("not_a_map", [obj["v"], obj["t"]], {"bad_type"})
    fields = [k for k in obj if k not in ("v", "t")]
    if fields:
        f = rng.choice(fields)
        optional = f in OPTIONAL.get(obj["t"], ())
        add("missing_field", {k: x for k, x in obj.items() if k != f}, None if optional else {"missing_field"})
        add("unknown_field", {**obj, "zz": 1}, {"bad_field"})
        add("junk_field", {**obj, f: rng.choice(_JUNK)})  # kind depends on the field
    if expect_id_field and expect_id_field in obj:
        add("id_mismatch", {**obj, expect_id_field: OTHER}, {"id_mismatch"})
        add("id_out_of_range", {**obj, expect_id_field: 255}, {"bad_value"})
    for f in ("pos", "vel", "target"):
        if isinstance(obj.get(f), bytes) and len(obj[f]) == 16:
            bad = rng.choice([float("nan"), float("inf"), -float("inf")])
            add(f"nan_{f}", {**obj, f: struct.pack("<2d", 1.0, bad)}, {"not_finite"})
            add(f"short_{f}", {**obj, f: obj[f][:8]}, {"bad_shape"})
            add(f"huge_{f}", {**obj, f: struct.pack("<2d", 1e300, 0.0)}, {"bad_value"})
    for f in _payload_fields(obj):
        arr = obj[f]
        add("payload_dtype", {**obj, f: {**arr, "dtype": rng.choice(["float64", "int32", "object", "<f4", 5])},
                              }, {"bad_dtype"})
        add("payload_shape", {**obj, f: {**arr, "shape": [len(arr["data"])]}}, {"bad_shape"})
        add("payload_shape_neg", {**obj, f: {**arr, "shape": [-1]}}, {"bad_shape"})
        add("payload_shape_huge", {**obj, f: {**arr, "shape": [2**20, 2**20, 2**20]}}, {"too_large"})
        add("payload_ndim", {**obj, f: {**arr, "shape": [1, 1, 1, 1, 1]}}, {"bad_shape"})
        if arr["dtype"] in ("float32", "float16"):
            data = bytearray(arr["data"])
            nan = b"\x00\x00\xc0\x7f" if arr["dtype"] == "float32" else b"\x00\x7e"
            i = rng.randrange(len(data) // len(nan)) * len(nan)
            data[i:i + len(nan)] = nan
            add("payload_nan", {**obj, f: {**arr, "data": bytes(data)}}, {"not_finite"})
        add("payload_missing", {**obj, f: {"dtype": arr["dtype"], "shape": arr["shape"]}}, {"missing_field"})
    for f in ("obst", "expl") if obj.get("t") == "share" else ():
        if isinstance(obj.get(f), bytes):
            add("payload_huge", {**obj, f: b"\x00" * (DEFAULT_LIMITS.max_payload_bytes + 1)}, {"too_large"})
    if obj.get("t") == "sensor":
        add("window_mismatch", {**obj, "p": obj["p"] + 1}, {"bad_shape"})
        add("window_huge", {**obj, "p": 10**6}, {"too_large"})
        add("window_zero", {**obj, "p": 0}, {"bad_value"})
        add("bits_length", {**obj, "sensed": obj["sensed"][:-1]}, {"bad_shape"})
        bits = bytearray(obj["obst"])
        bits[-1] |= 0x80  # a padding bit (P*P % 8 != 0 for P = 13)
        add("padding_bits", {**obj, "obst": bytes(bits)}, {"bad_value"})
        add("obst_outside_sensed", {**obj, "sensed": bytes(len(obj["sensed"])), "obst": b"\xff" * len(obj["obst"])},
            {"bad_value"})
        if "rid" in obj:
            k = len(obj["rid"])
            add("robots_partial", {f: x for f, x in obj.items() if f != "rvel"}, {"missing_field"})
            add("robots_self", {**obj, "rid": bytes([ROBOT]) + obj["rid"][1:]} if k else
                {**obj, "rid": bytes([ROBOT]), "rpos": bytes(16), "rvel": bytes(16)}, {"bad_value"})
            add("robots_id_range", {**obj, "rid": bytes([255]) + obj["rid"][1:]} if k else
                {**obj, "rid": bytes([255]), "rpos": bytes(16), "rvel": bytes(16)}, {"bad_value"})
            add("robots_length", {**obj, "rpos": obj["rpos"] + bytes(16)}, {"bad_shape"})
            add("robots_too_many", {**obj, "rid": bytes(range(256)) + b"\x00"}, {"too_large"})
            if k:
                nan = struct.pack("<2d", float("nan"), 0.0)
                add("robots_nan", {**obj, "rvel": nan + obj["rvel"][16:]}, {"not_finite"})
                add("robots_huge", {**obj, "rpos": struct.pack("<2d", 1e300, 0.0) + obj["rpos"][16:]}, {"bad_value"})
            if k >= 2:
                add("robots_unsorted", {**obj, "rid": obj["rid"][::-1]}, {"bad_value"})
    if obj.get("t") == "rx":
        if obj["msgs"]:
            msgs = list(obj["msgs"])
            msgs[0] = msgs[0][: len(msgs[0]) // 2]
            add("inner_truncated", {**obj, "msgs": msgs}, {"truncated"})
            inner = _unpack(obj["msgs"][0])
            add("inner_own_message", {**obj, "msgs": [_pack({**inner, "id": ROBOT})]}, {"bad_value"})
        add("bundle_too_long", {**obj, "msgs": [b"\x80"] * 300}, {"too_large"})
        add("inner_not_bin", {**obj, "msgs": [1]}, {"bad_field"})
    if obj.get("t") == "world":
        add("world_n", {**obj, "n": obj["n"] + 1}, {"bad_shape"})
        pos = bytearray(obj["pos"])
        pos[0:8] = struct.pack("<d", float("nan"))
        add("world_nan", {**obj, "pos": bytes(pos)}, {"not_finite"})
        add("world_live", {**obj, "live": b"\x02" * len(obj["live"])}, {"bad_value"})
    if obj.get("t") == "faults" and "loss" in obj:
        add("loss_nan", {**obj, "loss": float("nan")}, {"not_finite"})
        add("loss_range", {**obj, "loss": 1.5}, {"bad_value"})
        add("latency_huge", {**obj, "latency": 10**9}, {"bad_value"})
    if obj.get("t") == "progress":
        add("coverage_inf", {**obj, "coverage": float("inf")}, {"not_finite"})
    # huge declared lengths in the msgpack framing itself
    binf = _any_bin_field(obj)
    if binf:
        f = rng.choice(binf)
        body = _pack({**obj, f: b"@@MARK@@"})
        i = body.index(b"\xc4\x08@@MARK@@")
        add("huge_bin_len", None, {"too_large", "truncated"}, raw=body[:i] + huge_bin_header())
    add("huge_array_len", None, {"too_large", "truncated"}, raw=b"\xdd\xff\xff\xff\xf0" + b"\x01" * 8)
    add("huge_map_len", None, {"too_large", "truncated"}, raw=b"\xdf\xff\xff\xff\xf0" + b"\x01" * 8)
    add("huge_str_len", None, {"too_large", "truncated", "bad_type"}, raw=b"\xdb\xff\xff\xff\xf0abc")
    add("deep_nesting", None, {"not_msgpack", "too_large", "bad_type"}, raw=b"\x91" * 5000 + b"\x00")
    add("ext_type", None, {"bad_type", "not_msgpack"}, raw=b"\xd4\x01\x00")
    add("over_message_limit", None, {"too_large"}, raw=b"\x00" * (DEFAULT_LIMITS.max_message_bytes + 1))
    return out


# ---- wire targets ---------------------------------------------------------------------------


def _check_share(m: ShareMessage) -> None:
    for v in (m.position, m.velocity, m.target):
        if v.shape != (2,) or not np.isfinite(v).all():
            raise Crash(f"accepted a share message with state {v!r}")
    for p in (m.obstacles, m.explored):
        if isinstance(p, np.ndarray):
            if p.dtype not in (np.float32, np.float16, np.int8) or (p.dtype.kind == "f" and not np.isfinite(p).all()):
                raise Crash(f"accepted a payload of dtype {p.dtype}")
        elif not isinstance(p, bytes):
            raise Crash(f"accepted a payload of type {type(p).__name__}")


def _check_sensor(f) -> None:
    if f.robot != ROBOT:
        raise Crash(f"accepted a sensor frame of robot {f.robot} on robot {ROBOT}'s key")
    if f.patch.sensed.shape != (1, WINDOW, WINDOW) or (f.patch.obstacles & ~f.patch.sensed).any():
        raise Crash("accepted an inconsistent sensor window")
    if not (np.isfinite(f.pos).all() and np.isfinite(f.vel).all()):
        raise Crash("accepted a non-finite state")
    r = f.patch.robots
    if r is not None:
        ids = r.ids[0]
        if (ids == ROBOT).any() or (np.diff(ids) <= 0).any() or (ids > 254).any():
            raise Crash(f"accepted sensed robots {ids.tolist()}")
        if not (np.isfinite(r.position).all() and np.isfinite(r.velocity).all()):
            raise Crash("accepted a non-finite sensed robot")


def _check_bundle(b) -> None:
    if b.receiver != ROBOT or any(m.sender == ROBOT for m in b.messages):
        raise Crash("accepted a bundle for another robot / with its own message")
    for m in b.messages:
        _check_share(m)


@dataclass
class WireTarget:
    name: str
    valid: Callable[[random.Random], bytes]
    decode: Callable[[bytes], Any]
    check: Callable[[Any], None]
    id_field: str | None = None

    def run(self, data: Any) -> Outcome:
        try:
            value = self.decode(data)
        except WireError as exc:
            if exc.kind not in REJECT_KINDS:
                raise Crash(f"WireError with unknown kind {exc.kind!r}") from exc
            return Outcome("reject", exc.kind)
        self.check(value)
        return Outcome("ok")

    def mutants(self, rng: random.Random) -> list[Mutant]:
        a, b = self.valid(rng), self.valid(rng)
        out = [Mutant(a, "valid")]
        out += [byte_mutant(a, b, rng) for _ in range(6)]
        out.append(Mutant(a[: rng.randrange(len(a))], "truncate", frozenset({"truncated"}), must_reject=True))
        out += structural_mutants(a, rng, self.id_field)
        return out


WIRE_TARGETS = {
    "sensor": WireTarget("sensor", valid_sensor, lambda d: decode_sensor(d, expect_id=ROBOT, window=WINDOW),
                         _check_sensor, "id"),
    "share": WireTarget("share", valid_share, lambda d: decode_share(d, expect_id=ROBOT), _check_share, "id"),
    "bundle": WireTarget("bundle", valid_bundle, lambda d: decode_bundle(d, expect_id=ROBOT), _check_bundle, "to"),
    "control": WireTarget("control", valid_control, decode_control, lambda c: None),
    "world": WireTarget("world", valid_world, lambda d: decode_world(d, n=TEAM),
                        lambda w: None if w.pos.shape == (TEAM, 2) and np.isfinite(w.pos).all()
                        else (_ for _ in ()).throw(Crash("bad world accepted"))),
    "ready": WireTarget("ready", valid_ready, decode_ready, lambda r: None),
    "progress": WireTarget("progress", valid_progress, decode_progress,
                           lambda p: None if 0 <= p.coverage <= 1 else (_ for _ in ()).throw(Crash("coverage"))),
}


# ---- MAVLink targets ------------------------------------------------------------------------


def _refresh_crc(frame: bytes) -> bytes:
    b = bytearray(frame)
    mlen = b[1]
    cls = M.mavlink2.mavlink_map[b[7] | b[8] << 8 | b[9] << 16]
    crc = M._x25(bytes(b[1:10 + mlen]) + bytes([cls.crc_extra]))
    b[10 + mlen:12 + mlen] = struct.pack("<H", crc)
    return bytes(b)


def _resign(frame: bytes, key: bytes) -> bytes:
    """Recompute the CRC, then the signature with ``key`` (a well-formed frame of the attacker's choosing)."""
    import hashlib

    f = _refresh_crc(frame)
    if not f[2] & 1:
        return f
    sig = hashlib.sha256(key + f[:-6]).digest()[:6]
    return f[:-6] + sig


class MavlinkTarget:
    """One parser (kept across inputs, like a node's); ``side``: who sends what it parses."""

    def __init__(self, side: str) -> None:
        self.side = side
        self.name = f"mavlink.{'up' if side == 'robot' else 'down'}"
        self.encoder = M.MavlinkEncoder(ROBOT, side, key=KEY)
        self.parser = M.MavlinkParser(ROBOT, side, key=KEY)

    def frames(self, rng: random.Random) -> list[bytes]:
        t = rng.randrange(0, 10_000)
        if self.side == "robot":
            return [self.encoder.heartbeat(t), self.encoder.setpoint(t, (rng.uniform(-5, 5), rng.uniform(-5, 5)))]
        return [self.encoder.heartbeat(t), self.encoder.position(t, (rng.uniform(0, 99), 3.0), (0.5, -0.5))]

    def run(self, data: Any) -> Outcome:
        before = self.parser.rejects.snapshot()
        msgs = self.parser.parse(data)  # must never raise
        after = self.parser.rejects.snapshot()
        new = {k: after.get(k, 0) - before.get(k, 0) for k in after if after.get(k, 0) != before.get(k, 0)}
        for k in new:
            if k not in M.REJECT_KINDS:
                raise Crash(f"parser counted unknown kind {k!r}")
        for m in msgs:
            if m.robot != ROBOT or not m.signed:
                raise Crash(f"parser accepted {m!r}")
            if isinstance(m, M.Setpoint) and not np.isfinite(m.accel).all():
                raise Crash("non-finite setpoint accepted")
            if isinstance(m, M.Setpoint) and self.side != "robot":
                raise Crash("setpoint accepted from the sim side")
        if new:
            return Outcome("reject", "+".join(sorted(new)))
        return Outcome("ok")

    def mutants(self, rng: random.Random) -> list[Mutant]:
        hb, body = self.frames(rng)
        good = hb + body
        out = [Mutant(good, "valid")]
        hb2, body2 = self.frames(rng)
        out += [byte_mutant(hb2 + body2, good, rng, how) for how in rng.sample(BYTE_MUTATORS, 3)]
        fresh_hb, fresh = self.frames(rng)
        cut = rng.randrange(1, len(fresh))
        out.append(Mutant(fresh[:cut], "truncate", frozenset({"truncated"}) if fresh[:cut][:1] == b"\xfd" else None,
                          must_reject=True))
        b = bytearray(fresh)
        b[10] ^= 0x01  # first payload byte: CRC no longer matches
        out.append(Mutant(bytes(b), "bad_crc", frozenset({"bad_crc"}), True))
        b = bytearray(fresh)
        b[-1] ^= 0x01
        out.append(Mutant(bytes(b), "bad_signature", frozenset({"bad_signature"}), True))
        out.append(Mutant(fresh_hb, "valid"))
        out.append(Mutant(fresh_hb, "replay", frozenset({"replay"}), True))  # the same frame again
        side = self.side
        unsigned = M.MavlinkEncoder(ROBOT, side)
        t = rng.randrange(10_000)
        uns = unsigned.setpoint(t, (1.0, 1.0)) if side == "robot" else unsigned.position(t, (1.0, 1.0), (0.0, 0.0))
        out.append(Mutant(uns, "unsigned", frozenset({"unsigned"}), True))
        other = M.MavlinkEncoder(ROBOT, side, key=OTHER_KEY)
        out.append(Mutant(other.heartbeat(t), "other_key", frozenset({"bad_signature"}), True))
        impostor = M.MavlinkEncoder(OTHER, side, key=KEY)
        out.append(Mutant(impostor.heartbeat(t), "wrong_sysid", frozenset({"wrong_sysid"}), True))
        wrong_side = M.MavlinkEncoder(ROBOT, "sim" if side == "robot" else "robot", key=KEY)
        out.append(Mutant(wrong_side.heartbeat(t), "wrong_compid", frozenset({"wrong_compid"}), True))
        out.append(Mutant(b"\xfe\x09" + bytes(15), "mavlink1", frozenset({"mavlink1"}), True))
        out.append(Mutant(b"\xfd\xff\x01" + bytes(7) + b"\x00" * 20, "huge_len", frozenset({"truncated"}), True))
        b = bytearray(fresh)
        b[2] = 0x03  # an unknown incompat flag beside the signed one (so the frame keeps its size)
        out.append(Mutant(bytes(b), "bad_flags", frozenset({"bad_flags"}), True))
        b = bytearray(fresh)
        b[7:10] = b"\xff\xff\x00"
        out.append(Mutant(bytes(b), "unknown_msg", frozenset({"unknown_msg"}), True))
        if side == "robot":
            enc = self.encoder
            nan_frame = bytearray(enc.setpoint(rng.randrange(10_000), (0.0, 0.0)))
            # payload: time_boot_ms, then x y z vx vy vz afx ... (float32): afx is float 6
            nan_frame[10 + 4 + 4 * 6: 10 + 4 + 4 * 7] = struct.pack("<f", float("nan"))
            out.append(Mutant(_resign(bytes(nan_frame), KEY), "nan_setpoint", frozenset({"not_finite"}), True))
            sp = enc._mav.set_position_target_local_ned_encode(
                rng.randrange(10_000) * 100 + rng.choice([1, 50]), ROBOT + 1, M.COMP_SIM, M.mavlink2.MAV_FRAME_LOCAL_NED,
                M.ACCEL_TYPE_MASK, 0, 0, 0, 0, 0, 0, 1.0, 1.0, 0, 0, 0)
            out.append(Mutant(enc._pack(sp), "bad_tick", frozenset({"bad_tick"}), True))
            sp = enc._mav.set_position_target_local_ned_encode(
                rng.randrange(10_000) * 100, ROBOT + 1, M.COMP_SIM, M.mavlink2.MAV_FRAME_LOCAL_NED, 0, 0, 0, 0, 0, 0,
                0, 1.0, 1.0, 0, 0, 0)
            out.append(Mutant(enc._pack(sp), "bad_type_mask", frozenset({"bad_type_mask"}), True))
            sp = enc._mav.set_position_target_local_ned_encode(
                rng.randrange(10_000) * 100, OTHER + 1, M.COMP_SIM, M.mavlink2.MAV_FRAME_LOCAL_NED,
                M.ACCEL_TYPE_MASK, 0, 0, 0, 0, 0, 0, 1.0, 1.0, 0, 0, 0)
            out.append(Mutant(enc._pack(sp), "wrong_target", frozenset({"wrong_target"}), True))
        else:
            out.append(Mutant(self.encoder._pack(self.encoder._mav.attitude_encode(0, 0, 0, 0, 0, 0, 0)),
                              "unexpected_msg", frozenset({"unexpected_msg"}), True))
        out.append(Mutant(bytes(rng.getrandbits(8) for _ in range(40)).replace(b"\xfd", b"\x00"), "garbage",
                          frozenset({"garbage", "mavlink1", "truncated"}), True))
        out.append(Mutant(12345, "not_bytes", frozenset({"garbage"}), True))
        return out


# ---- codec targets --------------------------------------------------------------------------


class LosslessTarget:
    name = "lossless"

    def __init__(self) -> None:
        self.codec = LosslessCodec()

    def run(self, data: Any) -> Outcome:
        try:
            out = self.codec.decode([data], SHAPE)
        except ValueError as exc:
            return Outcome("reject", _codec_kind(exc))
        if out.shape != (1, SHAPE[0], bitmaps.words_per_row(SHAPE[1])) or out.dtype != np.uint64:
            raise Crash(f"lossless decode returned {out.shape} {out.dtype}")
        return Outcome("ok")

    def mutants(self, rng: random.Random) -> list[Mutant]:
        import zlib

        a, b = lossless_payloads(rng)
        out = [Mutant(a, "valid")]
        out += [byte_mutant(a, b, rng) for _ in range(4)]
        out.append(Mutant(a[: rng.randrange(len(a))], "truncate", frozenset({"not_zlib", "wrong_size"}), True))
        h, wq = SHAPE[0], bitmaps.words_per_row(SHAPE[1])
        out.append(Mutant(zlib.compress(bytes(h * wq * 8 - 8)), "short_map", frozenset({"wrong_size"}), True))
        out.append(Mutant(zlib.compress(bytes(h * wq * 8 + 8)), "long_map", frozenset({"wrong_size"}), True))
        out.append(Mutant(_zip_bomb(), "zip_bomb", frozenset({"wrong_size"}), True))
        out.append(Mutant(zlib.compress(b"\xff" * (h * wq * 8)), "padding_bits", frozenset({"padding_bits"}), True))
        out.append(Mutant(np.zeros(4, np.float32), "ndarray", frozenset({"not_bytes"}), True))
        out.append(Mutant("text", "str", frozenset({"not_bytes"}), True))
        out.append(Mutant(None, "none", frozenset({"not_bytes"}), True))
        return out


_BOMB: list = []


def _zip_bomb() -> bytes:
    """16 MiB of zeros in a few KiB of zlib (made once)."""
    import zlib

    if not _BOMB:
        _BOMB.append(zlib.compress(b"\x00" * (16 << 20), 1))
    return _BOMB[0]


def _codec_kind(exc: ValueError) -> str:
    t = str(exc)
    for needle, kind in (("int8 scale", "bad_scale"), ("must be bytes", "not_bytes"), ("not zlib", "not_zlib"), ("does not inflate",
        "wrong_size"),
                         ("outside the map", "padding_bits"), ("numpy array", "not_array"), ("dtype", "bad_dtype"),
                         ("shape", "bad_shape"), ("NaN", "not_finite"), ("inf values", "not_finite")):
        if needle in t:
            return kind
    return "value_error"


def tiny_latent_codec(dtype: str = "float32"):
    import torch

    from policies.autoencoder import MapAutoencoder
    from policies.latent_codec import LatentCodec
    from sim.config import AutoencoderConfig

    torch.manual_seed(0)
    torch.set_num_threads(1)
    return LatentCodec(MapAutoencoder(AutoencoderConfig(input_size=32, blocks=3, latent_dim=2048)), dtype=dtype)


def wire_array(dtype: str, shape: list, data: bytes):
    """A payload array as swarm.wire hands it over (or the WireError kind it is rejected with)."""
    obj = _pack({"v": 1, "t": "share", "id": OTHER, "tick": 0, "pos": bytes(16), "vel": bytes(16),
                 "target": bytes(16), "codec": "latent", "obst": {"dtype": dtype, "shape": shape, "data": data},
                 "expl": b""})
    return decode_share(obj).obstacles


class LatentTarget:
    name = "latent"

    def __init__(self) -> None:
        self.codecs = {d: tiny_latent_codec(d) for d in ("float32", "int8")}

    def run(self, data: Any) -> Outcome:
        dtype, payload = data
        codec = self.codecs[dtype]
        try:
            out = codec.decode([payload], LATENT_SHAPE)
        except ValueError as exc:
            return Outcome("reject", _codec_kind(exc))
        if out.shape != (1, LATENT_SHAPE[0], 1) or out.dtype != np.uint64:
            raise Crash(f"latent decode returned {out.shape} {out.dtype}")
        codec.clear_cache()
        return Outcome("ok")

    def mutants(self, rng: random.Random) -> list[Mutant]:
        g = np.random.default_rng(rng.getrandbits(32))
        z = np.tanh(g.normal(0, 1, 2048)).astype(np.float32)
        q = self.codecs["int8"]._to_payload(z)
        out = [Mutant(("float32", z), "valid"), Mutant(("int8", q), "valid"),
               Mutant(("float32", z.astype(np.float16)), "valid")]
        out.append(Mutant(("float32", z[:2047]), "bad_shape", frozenset({"bad_shape"}), True))
        out.append(Mutant(("float32", z.reshape(2, 1024)), "bad_shape_2d", frozenset({"bad_shape"}), True))
        out.append(Mutant(("float32", q), "int8_for_float", frozenset({"bad_dtype"}), True))
        out.append(Mutant(("int8", z), "float_for_int8", frozenset({"bad_dtype"}), True))
        out.append(Mutant(("int8", q[:-1]), "int8_short", frozenset({"bad_shape"}), True))
        for bad in (float("nan"), float("inf")):
            zz = z.copy()
            zz[rng.randrange(2048)] = bad
            out.append(Mutant(("float32", zz), "not_finite", frozenset({"not_finite"}), True))
        for scale in (0.0, -1.0, float("nan"), float("inf")):
            qq = q.copy()
            qq[2048:] = np.frombuffer(np.array([scale], "<f4").tobytes(), np.int8)
            out.append(Mutant(("int8", qq), "bad_scale", frozenset({"bad_scale"}), True))
        out.append(Mutant(("float32", z.tobytes()), "bytes", frozenset({"not_array"}), True))
        out.append(Mutant(("float32", np.array(["a"] * 2048)), "str_array", frozenset({"bad_dtype"}), True))
        # random arrays as the wire would deliver them
        for _ in range(2):
            dtype = rng.choice(["float32", "float16", "int8"])
            n = rng.choice([1, 2047, 2048, 2052])
            item = np.dtype(PAYLOAD_DTYPES[dtype]).itemsize
            try:
                arr = wire_array(dtype, [n], bytes(rng.getrandbits(8) for _ in range(n * item)))
            except WireError:  # NaN / inf bytes: the wire drops it before any codec sees it
                continue
            out.append(Mutant((rng.choice(["float32", "int8"]), arr), "random_array"))
        return out


# ---- minds ----------------------------------------------------------------------------------

HOSTILE = ("bad_sender", "own_message", "wrong_codec", "bad_payload", "bad_state")


class MindsTarget:
    """Minds.integrate over a batch of decoded share messages: hostile ones must be dropped with
    the right kind and change nothing (compared with a twin fed only the benign ones)."""

    own = 1

    def __init__(self, codec=None, shape=SHAPE) -> None:
        self.name = "minds" if codec is None else f"minds.{codec.name}"
        from agents.mind import Minds
        from sim.config import MindConfig

        self.codec = codec or LosslessCodec()
        self.shape = shape
        self.make = lambda: Minds([self.own], TEAM, shape, MindConfig(), self.codec, comm_range=None)
        self.pos = np.array([[10.0, 10.0]])

    def _payloads(self, rng: random.Random):
        if isinstance(self.codec, LosslessCodec):
            return lossless_payloads(rng, self.shape)
        g = np.random.default_rng(rng.getrandbits(32))
        return tuple(np.tanh(g.normal(0, 1, 2048)).astype(np.float32) for _ in range(2))

    def benign(self, rng: random.Random, sender: int) -> ShareMessage:
        obst, expl = self._payloads(rng)
        g = np.random.default_rng(rng.getrandbits(32))
        m = ShareMessage(sender=sender, tick=rng.randrange(100), position=g.uniform(0, 20, 2), velocity=g.normal(0, 1, 2),
                         target=g.uniform(0, 20, 2), obstacles=obst, explored=expl, codec=self.codec.name)
        return decode_share(encode_share(m))  # what a node hands over

    def hostile(self, rng: random.Random, sender: int) -> tuple[ShareMessage, str]:
        """A decoded share message that passes the wire but must not reach the maps, and its kind."""
        m = self.benign(rng, sender)
        how = rng.choice(HOSTILE + ("bad_payload",) * 3)
        if how == "bad_sender":
            m.sender = rng.choice([TEAM, TEAM + 7, 254])
        elif how == "own_message":
            m.sender = self.own
        elif how == "wrong_codec":
            m.codec = rng.choice([c for c in ("lossless", "latent", "latent-int8", "lossless2", "") if c != m.codec])
        elif how == "bad_state":
            setattr(m, rng.choice(["position", "velocity", "target"]),
                    rng.choice([np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.zeros(3), np.zeros(())]))
        else:
            how = "bad_payload"
            which = rng.choice(["obstacles", "explored"])
            p = getattr(m, which)
            choices = [b"", b"\x00" * 10, bytes(rng.getrandbits(8) for _ in range(50)), np.zeros(7, np.int8),
                       "text", 7, None]
            if isinstance(p, bytes):
                choices.append(np.zeros(2048, np.float32))  # a latent where lossless bytes belong
            if isinstance(p, bytes):
                choices += [p[: len(p) // 2], bit_flip(p, rng)]
            else:
                choices += [p[:100], p.astype(np.int8), np.full(2048, np.nan, np.float32)]
            new = rng.choice(choices)
            if isinstance(p, bytes) and isinstance(new, bytes) and new != p:
                # a bit flip may still inflate to a valid map (zlib's adler32 catches nearly all)
                import zlib

                try:
                    self.codec.decode([new], self.shape)
                    new = b""
                except (ValueError, zlib.error):
                    pass
            setattr(m, which, new)
        return m, how

    def run(self, data: Any) -> Outcome:
        batch, kinds, benign = data
        a, b = self.make(), self.make()
        g = np.random.default_rng(0)
        from agents.types import SensorPatches

        p = 7
        patch = SensorPatches(np.array([[5, 5]]), (g.random((1, p, p)) < 0.8), np.zeros((1, p, p), bool))
        a.sense(patch)
        b.sense(patch)
        fresh = a.state_dict()
        a.integrate(3, self.pos, [batch])  # must not raise
        b.integrate(3, self.pos, [benign])
        sa, sb = a.state_dict(), b.state_dict()
        for k in ("self_obs", "self_exp", "fused_obs", "fused_exp"):
            if not np.array_equal(sa[k], sb[k]):
                raise Crash(f"hostile messages changed {k}")
        # Radio memory: as the twin's, except that Minds decodes only the *chosen* neighbours'
        # payloads, so a message whose payload is bad but that was not chosen goes undetected and
        # its (finite, in-range) state is remembered like any other (reported, see the docstring).
        undetected = {m.sender for m, kind in zip((m for m in batch if m not in benign), kinds)
                      if kind == "bad_payload"}
        missed_payloads = sum(1 for kind in kinds if kind == "bad_payload") - a.rejected.get("bad_payload", 0)
        for k in ("peer_last_tick", "peer_position", "peer_velocity", "peer_target"):
            x, y = sa[k].copy(), sb[k].copy()
            if missed_payloads:
                for s_ in undetected:
                    x[:, s_], y[:, s_] = fresh[k][:, s_], fresh[k][:, s_]
            if not np.array_equal(x, y):
                raise Crash(f"hostile messages changed {k}")
        want = collections.Counter(kinds)
        got = collections.Counter({k: v for k, v in a.rejected.items() if v})
        if got - want or {k: v for k, v in (want - got).items() if k != "bad_payload"}:
            raise Crash(f"Minds.rejected {dict(got)} != expected {dict(want)}")
        if missed_payloads:
            return Outcome("reject", "+".join(sorted(set(kinds) - {"bad_payload"}) + ["undecoded_payload"]))
        return Outcome("reject", "+".join(sorted(set(kinds)))) if kinds else Outcome("ok")

    def mutants(self, rng: random.Random) -> list[Mutant]:
        out = []
        for _ in range(2):
            senders = [s for s in range(TEAM) if s != self.own]
            rng.shuffle(senders)
            batch, kinds, benign = [], [], []
            for s in senders[: rng.randrange(1, len(senders) + 1)]:
                if rng.random() < 0.5:
                    m = self.benign(rng, s)
                    batch.append(m)
                    benign.append(m)
                else:
                    m, kind = self.hostile(rng, s)
                    batch.append(m)
                    kinds.append(kind)
            out.append(Mutant((batch, kinds, benign), "batch",
                              frozenset(kinds) | {"undecoded_payload"} if kinds else None))
        return out


# ---- the harness ----------------------------------------------------------------------------


@dataclass
class Stats:
    tried: int = 0
    accepted: int = 0
    rejects: collections.Counter = field(default_factory=collections.Counter)
    by_mutation: collections.Counter = field(default_factory=collections.Counter)
    crashes: list = field(default_factory=list)
    misses: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"tried": self.tried, "accepted": self.accepted, "rejects": dict(sorted(self.rejects.items())),
                "mutations": dict(sorted(self.by_mutation.items())), "crashes": len(self.crashes),
                "misses": len(self.misses), "crash_examples": self.crashes[:5], "miss_examples": self.misses[:5]}


def check(target, mutant: Mutant, stats: Stats | None = None) -> Outcome:
    """Run one input through ``target`` and judge it; raises :class:`Crash` on a finding."""
    try:
        outcome = target.run(mutant.data)
    except Crash:
        raise
    except Exception as exc:  # anything but a counted reject is a crash
        raise Crash(f"{target.name} raised {type(exc).__name__}: {exc} on {mutant.how}") from exc
    if mutant.must_reject and outcome.status == "ok":
        raise Crash(f"{target.name} accepted a {mutant.how} mutant")
    if mutant.expect is not None and outcome.status == "reject":
        kinds = set(outcome.kind.split("+"))
        if not kinds <= set(mutant.expect):
            raise Crash(f"{target.name}: {mutant.how} rejected as {outcome.kind}, expected {sorted(mutant.expect)}")
    if stats is not None:
        stats.tried += 1
        stats.by_mutation[mutant.how] += 1
        if outcome.status == "ok":
            stats.accepted += 1
        else:
            for k in outcome.kind.split("+"):
                stats.rejects[k] += 1
    return outcome


def all_targets(only: set | None = None, latent: bool = True) -> dict:
    targets: dict[str, Any] = dict(WIRE_TARGETS)
    targets["mavlink.up"] = MavlinkTarget("robot")
    targets["mavlink.down"] = MavlinkTarget("sim")
    targets["lossless"] = LosslessTarget()
    targets["minds"] = MindsTarget()
    if latent:
        targets["latent"] = LatentTarget()
        targets["minds.latent"] = MindsTarget(tiny_latent_codec(), LATENT_SHAPE)
    if only:
        targets = {k: v for k, v in targets.items() if k in only}
    return targets


def _describe(data: Any) -> str:
    if isinstance(data, (bytes, bytearray)):
        return bytes(data[:200]).hex() + ("..." if len(data) > 200 else "")
    return repr(data)[:300]


def fuzz(seconds: float = 30.0, max_inputs: int = 0, seed: int = 0, only: set | None = None,
         crash_dir: Path | None = None, latent: bool = True) -> dict[str, Stats]:
    targets = all_targets(only, latent)
    per = seconds / max(1, len(targets))
    results: dict[str, Stats] = {}
    for i, (name, target) in enumerate(targets.items()):
        rng = random.Random(seed * 1000 + i)
        st = results[name] = Stats()
        end = time.monotonic() + per
        while time.monotonic() < end and (not max_inputs or st.tried < max_inputs):
            for mutant in target.mutants(rng):
                try:
                    check(target, mutant, st)
                except Crash as exc:
                    st.tried += 1
                    entry = {"mutation": mutant.how, "error": str(exc), "input": _describe(mutant.data),
                             "trace": traceback.format_exc(limit=3)}
                    (st.misses if "expected" in str(exc) or "accepted a" in str(exc) else st.crashes).append(entry)
                    if crash_dir is not None:
                        crash_dir.mkdir(parents=True, exist_ok=True)
                        (crash_dir / f"{name}-{st.tried}.json").write_text(json.dumps(entry, indent=1))
    return results


def main(argv: list | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="total time budget, split over the decoders")
    ap.add_argument("--max", type=int, default=0, help="at most this many inputs per decoder (0: time only)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="", help="comma-separated decoder names")
    ap.add_argument("--no-latent", action="store_true", help="skip the latent codec (no torch import)")
    ap.add_argument("--crash-dir", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    import logging

    logging.disable(logging.WARNING)  # each reject kind logs once per counter: not the point here
    only = {s.strip() for s in args.only.split(",") if s.strip()} or None
    t0 = time.monotonic()
    res = fuzz(args.seconds, args.max, args.seed, only, args.crash_dir, latent=not args.no_latent)
    wall = time.monotonic() - t0
    total = sum(s.tried for s in res.values())
    print(f"{'decoder':<13} {'tried':>7} {'accepted':>8} {'crashes':>7} {'misses':>6}  rejects per kind")
    for name, s in res.items():
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(s.rejects.items(), key=lambda kv: -kv[1]))
        print(f"{name:<13} {s.tried:>7} {s.accepted:>8} {len(s.crashes):>7} {len(s.misses):>6}  {kinds}")
    crashes = sum(len(s.crashes) for s in res.values())
    misses = sum(len(s.misses) for s in res.values())
    print(f"total: {total} inputs in {wall:.1f} s, {crashes} crashes, {misses} misses")
    for name, s in res.items():
        for e in (s.crashes + s.misses)[:3]:
            print(f"  {name}: {e['mutation']}: {e['error']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"seconds": wall, "total": total,
                                         "decoders": {k: v.as_dict() for k, v in res.items()}}, indent=1))
    return 1 if crashes or misses else 0


if __name__ == "__main__":
    sys.exit(main())
