"""The fast paths of the share codec against the field-by-field validation they stand in for:
on valid messages and on structural mutants (every field replaced by values of every type,
fields missing or unknown, NaN / inf / huge coordinates, odd limits), ``_share_from`` accepts
exactly what ``_share_checked`` accepts, with the same result, and rejects with the same kind
and text; ``check_fields`` / ``vec2_field`` likewise against copies of the plain loops; framed
bundles are the very bytes of ``encode_bundle``."""

from __future__ import annotations

import math
import struct
from typing import Any

import msgpack
import numpy as np
import pytest

from agents.types import ShareMessage
from swarm.wire import fields
from swarm.wire.fields import DEFAULT_LIMITS, Limits
from swarm.wire.rejects import WireError
from swarm.wire.share import (
    _share_checked,
    _share_from,
    decode_bundle,
    encode_bundle,
    encode_framed_bundle,
    encode_share,
    frame_bin,
)

F2 = struct.Struct("<2d")
SPECIAL = [0.0, -0.0, 1.5, -1e9, 1e9, 1e9 * (1 + 1e-15), 2e9, math.inf, -math.inf, math.nan, 5e-324]
ODD_VALUES: list[Any] = [None, True, False, 0, 1, -1, 2**40, 2**40 + 1, 2**64 - 1, 1.5, math.nan, "x", "", "share",
                         b"", bytes(15), bytes(16), bytes(17), F2.pack(math.nan, 0.0), F2.pack(0.0, math.inf),
                         [1, 2], {"a": 1}, {"dtype": "float32", "shape": [2], "data": bytes(8)}]
LIMITS = [DEFAULT_LIMITS, Limits(max_abs_coord=math.inf), Limits(max_abs_coord=math.nan), Limits(max_abs_coord=-1.0),
          Limits(max_abs_coord=1.0), Limits(max_string=3), Limits(max_payload_bytes=4), Limits(max_ndim=1)]


def _valid(r: np.random.Generator) -> dict:
    def vec() -> bytes:
        return F2.pack(*(float(v) for v in r.uniform(-300, 300, 2)))

    def payload() -> Any:
        kind = int(r.integers(3))
        if kind == 0:
            return bytes(r.integers(0, 256, int(r.integers(0, 9)), dtype=np.uint8))
        dtype = ["float32", "float16", "int8"][kind % 3]
        a = r.standard_normal(int(r.integers(1, 5))).astype(dtype)
        return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}

    return {"v": 1, "t": "share", "id": int(r.integers(0, 50)), "tick": int(r.integers(0, 10**6)), "pos": vec(),
            "vel": vec(), "target": vec(), "codec": ["lossless", "latent", "ae_small:f16"][int(r.integers(3))],
            "obst": payload(), "expl": payload()}


def _mutants(r: np.random.Generator, obj: dict) -> list[dict]:
    out = []
    names = list(obj)
    for name in names:
        for value in ODD_VALUES:
            out.append({**obj, name: value})
        out.append({k: v for k, v in obj.items() if k != name})
    for name in ("pos", "vel", "target"):
        for x in SPECIAL:
            out.append({**obj, name: F2.pack(x, float(r.uniform(-5, 5)))})
            out.append({**obj, name: F2.pack(float(r.uniform(-5, 5)), x)})
    out.append({**obj, "extra": 1})
    out.append({**obj, "codec": "a" * 65})
    out.append({**obj, "codec": "-bad"})
    out.append({**obj, "obst": {"dtype": "float32", "shape": [2], "data": F2.pack(math.nan, 0.0)[:8]}})
    out.append({**obj, "expl": {"dtype": "float64", "shape": [1], "data": bytes(8)}})
    for _ in range(8):  # two faults at once: the first in field order must be the one reported
        a, b = r.choice(names, size=2, replace=False)
        out.append({**obj, str(a): ODD_VALUES[int(r.integers(len(ODD_VALUES)))],
                    str(b): ODD_VALUES[int(r.integers(len(ODD_VALUES)))]})
    return out


def _outcome(fn, obj: Any, expect_id: int | None, limits: Limits) -> Any:
    try:
        m = fn(obj, expect_id, limits)
    except WireError as exc:
        return ("reject", exc.kind, str(exc))
    assert isinstance(m, ShareMessage)
    vecs = [(v.dtype.str, v.shape, v.tobytes()) for v in (m.position, m.velocity, m.target)]
    pays = [p if isinstance(p, bytes) else (p.dtype.str, p.shape, p.tobytes(), p.flags.writeable)
            for p in (m.obstacles, m.explored)]
    return ("ok", m.sender, type(m.sender), m.tick, type(m.tick), vecs, pays, m.codec)


@pytest.mark.parametrize("seed", range(6))
def test_share_fast_path_is_the_field_by_field_validation(seed: int) -> None:
    r = np.random.default_rng(seed)
    accepted = rejected = 0
    for _ in range(4):
        obj = _valid(r)
        for cand in [obj, *_mutants(r, obj)]:
            for limits in LIMITS:
                for expect in (None, obj["id"], obj["id"] + 1):
                    fast = _outcome(_share_from, cand, expect, limits)
                    assert fast == _outcome(_share_checked, cand, expect, limits), (cand, limits, expect)
                    accepted += fast[0] == "ok"
                    rejected += fast[0] == "reject"
    assert accepted > 100 and rejected > 1000
    tops: list[Any] = [None, [], "share", 5, {"v": 1}, {"t": "share"}]
    for top in tops:
        assert _outcome(_share_from, top, None, DEFAULT_LIMITS) == _outcome(_share_checked, top, None, DEFAULT_LIMITS)


def test_share_fast_path_arrays_are_own_float64() -> None:
    msg = ShareMessage(4, 9, np.array([1.0, -2.0]), np.array([0.5, 0.0]), np.array([3.0, 4.0]), b"o", b"e", "lossless")
    obj = msgpack.unpackb(encode_share(msg), raw=False)
    got = _share_from(obj, 4, DEFAULT_LIMITS)
    for v, want in ((got.position, msg.position), (got.velocity, msg.velocity), (got.target, msg.target)):
        assert v.dtype == np.float64 and v.flags.writeable and v.flags.owndata and v.tolist() == want.tolist()


def _check_fields_reference(obj: dict, required, optional=()) -> None:
    for name in required:
        if name not in obj:
            raise WireError("missing_field", name)
    allowed = set(required) | set(optional) | {"v", "t"}
    for name in obj:
        if name not in allowed:
            raise WireError("bad_field", f"unknown field {name!r}")


def _rejects(fn, *args) -> Any:
    try:
        return ("ok", fn(*args))
    except WireError as exc:
        return (exc.kind, str(exc))


def test_check_fields_matches_the_plain_loops() -> None:
    r = np.random.default_rng(3)
    names = ["v", "t", "a", "b", "c", "d", "e"]
    for _ in range(3000):
        obj = {n: 0 for n in names if r.random() < 0.6}
        required = tuple(n for n in names[2:] if r.random() < 0.4)
        optional = tuple(n for n in names[2:] if r.random() < 0.3)
        if r.random() < 0.2:
            obj["zz"] = 1
        args = (obj, list(required) if r.random() < 0.3 else required, optional)
        assert _rejects(fields.check_fields, *args) == _rejects(_check_fields_reference, *args)


def test_vec2_field_matches_the_field_checks() -> None:
    def reference(obj: dict, name: str, limits: Limits) -> np.ndarray:
        x, y = F2.unpack(fields.bin_field(obj, name, 16))
        if not (math.isfinite(x) and math.isfinite(y)):
            raise WireError("not_finite", f"{name}=({x}, {y})")
        if abs(x) > limits.max_abs_coord or abs(y) > limits.max_abs_coord:
            raise WireError("bad_value", f"{name}=({x}, {y}) beyond {limits.max_abs_coord}")
        return np.array((x, y), dtype=np.float64)

    def outcome(fn, obj, limits):
        try:
            v = fn(obj, "p", limits)
        except WireError as exc:
            return (exc.kind, str(exc))
        return (v.dtype.str, v.shape, v.tobytes())

    values = [F2.pack(x, y) for x in SPECIAL for y in SPECIAL] + ODD_VALUES
    for limits in LIMITS:
        for value in values:
            obj = {"p": value}
            assert outcome(fields.vec2_field, obj, limits) == outcome(reference, obj, limits), (value, limits)


@pytest.mark.parametrize("n", [0, 1, 15, 16, 17, 200])
def test_framed_bundle_is_the_packed_bundle(n: int) -> None:
    r = np.random.default_rng(n)
    sizes = [0, 1, 255, 256, 65535, 65536]
    msgs = [bytes(r.integers(0, 256, sizes[i % len(sizes)] if n < 50 else 40, dtype=np.uint8)) for i in range(n)]
    for receiver, tick in ((0, 0), (127, 128), (128, 255), (300, 65536), (2**16, 2**32), (5, 2**40)):
        want = encode_bundle(receiver, tick, msgs)
        assert encode_framed_bundle(receiver, tick, [frame_bin(m) for m in msgs]) == want
    real = [encode_share(ShareMessage(s, 3, np.zeros(2), np.zeros(2), np.ones(2), b"o", b"e", "lossless"))
            for s in range(1, 4)]
    bundle = decode_bundle(encode_framed_bundle(0, 3, [frame_bin(m) for m in real]), expect_id=0)
    assert [m.sender for m in bundle.messages] == [1, 2, 3] and bundle.tick == 3
