"""Bad input on every decoder that takes bytes from the network, property-based.

The targets, mutators and the oracle live in ``bench/fuzz.py`` (the standalone harness runs the
same ones for a time budget); here hypothesis drives them: random bytes, truncations of valid
messages at every length, bit flips (wrong CRC / signature), wrong schema version, wrong shapes
and dtypes, NaN / inf, huge declared lengths, a sender id that disagrees with its key, and
decoded-but-hostile share messages into ``Minds.integrate``.  Each input must be dropped with
the right counted kind (WireError kind / MAVLink parser reject kind / codec ValueError /
``Minds.rejected`` kind), never raise anything else, and never reach the maps.
"""

import importlib.util
import logging
import random
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.codec import DecodeCache, LosslessCodec
from swarm import mavlink as M
from swarm.wire.rejects import WireError
from swarm.wire.sensor import decode_sensor
from swarm.wire.share import decode_bundle, decode_share, encode_share

_PATH = Path(__file__).resolve().parents[2] / "bench" / "fuzz.py"
_spec = importlib.util.spec_from_file_location("swarm_bench_fuzz", _PATH)
F = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = F
_spec.loader.exec_module(F)

FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                derandomize=False)
SEEDS = st.integers(0, 2**32 - 1)


@pytest.fixture(autouse=True)
def _quiet():
    logging.disable(logging.WARNING)  # every counter logs its first reject of each kind
    yield
    logging.disable(logging.NOTSET)


def _run_all(target, rng):
    for mutant in target.mutants(rng):
        F.check(target, mutant)  # raises F.Crash on a finding


# ---- msgpack decoders ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(F.WIRE_TARGETS))
@FAST
@given(seed=SEEDS)
def test_wire_decoder_mutants(name, seed):
    _run_all(F.WIRE_TARGETS[name], random.Random(seed))


@pytest.mark.parametrize("name", sorted(F.WIRE_TARGETS))
def test_wire_truncation_at_every_length(name):
    target = F.WIRE_TARGETS[name]
    data = target.valid(random.Random(7))
    assert F.check(target, F.Mutant(data, "valid")).status == "ok"
    kinds = set()
    for n in range(len(data)):
        out = F.check(target, F.Mutant(data[:n], "truncate", must_reject=True))
        kinds.add(out.kind)
    assert kinds == {"truncated"}, kinds


@pytest.mark.parametrize("name", sorted(F.WIRE_TARGETS))
@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=400))
def test_wire_random_bytes(name, data):
    F.check(F.WIRE_TARGETS[name], F.Mutant(data, "random_bytes"))


@pytest.mark.parametrize("name", sorted(F.WIRE_TARGETS))
@settings(max_examples=30, deadline=None)
@given(seed=SEEDS, data=st.data())
def test_wire_bit_flips_never_crash(name, seed, data):
    target = F.WIRE_TARGETS[name]
    valid = target.valid(random.Random(seed))
    i = data.draw(st.integers(0, len(valid) - 1))
    b = bytearray(valid)
    b[i] ^= 1 << data.draw(st.integers(0, 7))
    F.check(target, F.Mutant(bytes(b), "bit_flip"))


@pytest.mark.parametrize("decode,field,valid", [
    (lambda d: decode_share(d, expect_id=F.ROBOT), "id", F.valid_share),
    (lambda d: decode_sensor(d, expect_id=F.ROBOT), "id", F.valid_sensor),
    (lambda d: decode_bundle(d, expect_id=F.ROBOT), "to", F.valid_bundle),
])
@settings(max_examples=10, deadline=None)
@given(seed=SEEDS, other=st.integers(0, 254))
def test_sender_id_that_disagrees_with_its_key(decode, field, valid, seed, other):
    obj = F._unpack(valid(random.Random(seed)))
    obj[field] = other
    data = F._pack(obj)
    if other == F.ROBOT:
        decode(data)
        return
    with pytest.raises(WireError) as info:
        decode(data)
    assert info.value.kind == "id_mismatch"


def test_huge_declared_lengths_allocate_nothing():
    # a bin32 header declaring 4 GiB, an array32 of 4 G items, a payload shape of 2**60 elements
    for raw in (F.huge_bin_header(), b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff"):
        with pytest.raises(WireError) as info:
            decode_share(raw)
        assert info.value.kind in ("too_large", "truncated")
    obj = F._unpack(encode_share(F.share_message(random.Random(1), codec="latent")))
    obj["obst"]["shape"] = [2**30, 2**30]
    with pytest.raises(WireError) as info:
        decode_share(F._pack(obj))
    assert info.value.kind == "too_large"


# ---- MAVLink ------------------------------------------------------------------------------------


@pytest.mark.parametrize("side", ["robot", "sim"])
@FAST
@given(seed=SEEDS)
def test_mavlink_mutants(side, seed):
    _run_all(F.MavlinkTarget(side), random.Random(seed))


@pytest.mark.parametrize("side", ["robot", "sim"])
def test_mavlink_truncation_at_every_length(side):
    t = F.MavlinkTarget(side)
    hb, body = t.frames(random.Random(3))
    for n in range(1, len(body)):
        before = t.parser.rejects.snapshot()
        assert t.parser.parse(body[:n]) == []
        new = {k for k, v in t.parser.rejects.snapshot().items() if v != before.get(k, 0)}
        assert new == {"truncated"}, (n, new)
    assert len(t.parser.parse(body)) == 1  # the whole frame still goes through afterwards


@pytest.mark.parametrize("side", ["robot", "sim"])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_mavlink_single_bit_flip_is_never_accepted(side, data):
    """Every bit of a signed frame is covered by the CRC or the signature."""
    t = F.MavlinkTarget(side)
    frame = t.frames(random.Random(data.draw(SEEDS)))[1]
    i = data.draw(st.integers(0, len(frame) - 1))
    b = bytearray(frame)
    b[i] ^= 1 << data.draw(st.integers(0, 7))
    out = F.check(t, F.Mutant(bytes(b), "bit_flip", must_reject=True))
    assert out.status == "reject"


@pytest.mark.parametrize("side", ["robot", "sim"])
@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=600))
def test_mavlink_random_bytes(side, data):
    t = F.MavlinkTarget(side)
    F.check(t, F.Mutant(data, "random_bytes"))
    assert t.parser.accepted == 0


# ---- codecs -------------------------------------------------------------------------------------


@FAST
@given(seed=SEEDS)
def test_lossless_codec_mutants(seed):
    _run_all(F.LosslessTarget(), random.Random(seed))


@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=400))
def test_lossless_codec_random_bytes(data):
    F.check(F.LosslessTarget(), F.Mutant(data, "random_bytes"))


@pytest.fixture(scope="module")
def latent_target():
    import torch  # noqa: F401
    return F.LatentTarget()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=SEEDS)
def test_latent_codec_mutants(latent_target, seed):
    _run_all(latent_target, random.Random(seed))


def test_decode_cache_refuses_what_is_not_a_payload():
    """Regression (found by this fuzzer): DecodeCache keyed payloads with ``bytes(p)``, so a str
    payload raised TypeError out of Minds.integrate, an int ``n`` allocated n zero bytes, and a
    bytes payload could share a key with an array's."""
    cache = DecodeCache(LosslessCodec(), F.SHAPE)
    for bad in ("text", 10**12, None, 3.5, [1, 2]):
        with pytest.raises(ValueError):
            cache.decode([bad])
    arr = np.zeros(4, np.float32)
    assert DecodeCache._key(arr) != DecodeCache._key(arr.dtype.str.encode() + arr.tobytes())
    assert DecodeCache._key(arr) != DecodeCache._key(arr.reshape(2, 2))


# ---- minds --------------------------------------------------------------------------------------


@FAST
@given(seed=SEEDS)
def test_minds_drop_hostile_share_messages(seed):
    _run_all(F.MindsTarget(), random.Random(seed))


@pytest.fixture(scope="module")
def latent_minds():
    import torch  # noqa: F401
    return F.MindsTarget(F.tiny_latent_codec(), F.LATENT_SHAPE)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=SEEDS)
def test_minds_drop_hostile_latent_share_messages(latent_minds, seed):
    _run_all(latent_minds, random.Random(seed))


def test_minds_every_hostile_kind_is_counted_and_leaves_the_maps_alone():
    t = F.MindsTarget()
    rng = random.Random(5)
    seen = set()
    for _ in range(60):
        m, kind = t.hostile(rng, 2)
        F.check(t, F.Mutant(([m], [kind], []), "one", frozenset({kind, "undecoded_payload"})))
        seen.add(kind)
    assert seen == set(F.HOSTILE)


def test_harness_smoke():
    """bench/fuzz.py end to end for a moment (no latent: torch is covered above)."""
    res = F.fuzz(seconds=1.0, max_inputs=50, seed=3, latent=False)
    assert set(res) >= set(F.WIRE_TARGETS) | {"mavlink.up", "mavlink.down", "lossless", "minds"}
    for name, s in res.items():
        assert s.tried > 0 and not s.crashes and not s.misses, (name, s.crashes[:1], s.misses[:1])
        assert sum(s.rejects.values()) > 0
    assert M.REJECT_KINDS  # imported for the parser kinds


def test_int8_latent_with_a_huge_scale_is_refused(latent_target):
    q = np.full(2048 + 4, 127, np.int8)
    q[2048:] = np.frombuffer(np.array([3e38], "<f4").tobytes(), np.int8)
    with np.errstate(over="ignore"):
        with pytest.raises(ValueError):
            latent_target.codecs["int8"].latent_of(q)
