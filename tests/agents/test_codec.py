import zlib

import numpy as np
import pytest

from agents import bitmaps
from agents.codec import DecodeCache, LosslessCodec


@pytest.mark.parametrize("shape", [(16, 16), (20, 70), (64, 128)])
def test_lossless_round_trip(shape):
    rng = np.random.default_rng(0)
    maps = rng.random((3,) + shape) < 0.3
    codec = LosslessCodec()
    payloads = codec.encode(bitmaps.pack(maps), shape)
    assert all(isinstance(p, bytes) for p in payloads)
    back = bitmaps.unpack(codec.decode(payloads, shape), shape[1])
    assert np.array_equal(back, maps)


def test_lossless_compresses_sparse_maps():
    maps = np.zeros((1, 256, 256), dtype=bool)
    maps[0, 100:160, 100:160] = True
    payload = LosslessCodec().encode(bitmaps.pack(maps), (256, 256))[0]
    assert len(payload) < 256 * 256 // 8 // 10


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"not zlib at all", "not zlib"),
        (zlib.compress(b"\x00" * 10), "does not inflate"),
        (zlib.compress(b"\x00" * 100000), "does not inflate"),
        (np.zeros(4, dtype=np.float32), "must be bytes"),
    ],
)
def test_lossless_rejects_bad_payloads(payload, match):
    with pytest.raises(ValueError, match=match):
        LosslessCodec().decode([payload], (16, 16))


def test_lossless_rejects_padding_bits():
    words = np.zeros((16, 1), dtype=np.uint64)
    words[3, 0] = np.uint64(1) << np.uint64(40)  # column 40 of a 16-wide map
    with pytest.raises(ValueError, match="outside the map"):
        LosslessCodec().decode([zlib.compress(words.tobytes())], (16, 16))


def _counting_codec(calls: list[int]) -> type[LosslessCodec]:
    """A lossless codec class that appends the batch size of every real decode to ``calls``."""

    class Counting(LosslessCodec):
        def decode(self, payloads, shape):
            calls.append(len(payloads))
            return super().decode(payloads, shape)

    return Counting


def test_decode_cache_decodes_each_payload_once():
    calls: list[int] = []
    Counting = _counting_codec(calls)

    shape = (16, 16)
    maps = np.random.default_rng(1).random((2,) + shape) < 0.5
    codec = Counting()
    a, b = codec.encode(bitmaps.pack(maps), shape)
    cache = DecodeCache(codec, shape)
    out = cache.decode([a, b, a, a])
    out2 = cache.decode([b])
    assert calls == [2]
    assert np.array_equal(bitmaps.unpack(out[2], 16), maps[0])
    assert np.array_equal(out2[0], out[1])


def test_lossless_encode_reuses_unchanged_rows_and_reencodes_changed_ones():
    shape = (40, 70)
    rng = np.random.default_rng(2)
    maps = rng.random((4,) + shape) < 0.2
    codec = LosslessCodec(level=1)
    first = codec.encode(bitmaps.pack(maps), shape)
    maps[2, 5, 66] = ~maps[2, 5, 66]  # one cell of row 2, in its last word
    second = codec.encode(bitmaps.pack(maps), shape)
    for i in range(4):
        assert second[i] == zlib.compress(bitmaps.pack(maps[i]).tobytes(), 1)
    assert second[2] != first[2]
    assert all(second[i] is first[i] for i in (0, 1, 3))  # unchanged rows: not deflated again
    third = codec.encode(bitmaps.pack(maps), shape)
    assert all(a is b for a, b in zip(third, second))


def test_lossless_encode_cache_follows_any_sequence_of_batches():
    rng = np.random.default_rng(3)
    codec = LosslessCodec(level=6)
    for step in range(12):
        shape = (16, 16) if step < 6 else (16, 80)
        k = 3 if step % 4 else 2  # the batch size changes too
        maps = rng.random((k,) + shape) < (0.1 if step % 3 else 0.0)
        packed = bitmaps.pack(maps)
        out = codec.encode(packed, shape)
        packed[:] = 0  # the caller may reuse its buffer: the cache keeps its own copy
        assert out == [zlib.compress(bitmaps.pack(m).tobytes(), 6) for m in maps]


def test_lossless_decode_reports_the_first_bad_payload_in_order():
    shape = (16, 16)
    words = np.zeros((16, 1), dtype=np.uint64)
    words[3, 0] = np.uint64(1) << np.uint64(40)
    padded = zlib.compress(words.tobytes())
    good = LosslessCodec().encode(np.zeros((1, 16, 1), dtype=np.uint64), shape)[0]
    with pytest.raises(ValueError, match="outside the map"):
        LosslessCodec().decode([good, padded, b"not zlib"], shape)
    with pytest.raises(ValueError, match="not zlib"):
        LosslessCodec().decode([good, b"not zlib", padded], shape)
    assert LosslessCodec().decode([], shape).shape == (0, 16, 1)


def test_decode_cache_keeps_the_previous_tick_only():
    calls: list[int] = []
    Counting = _counting_codec(calls)

    shape = (16, 16)
    maps = np.random.default_rng(4).random((3,) + shape) < 0.5
    codec = Counting()
    a, b, c = codec.encode(bitmaps.pack(maps), shape)
    cache = DecodeCache(codec, shape)
    cache.decode([a, b])
    cache.clear()
    out = cache.decode([a, c, bytearray(b)])  # a and b: from the previous tick
    assert calls == [2, 1]
    assert np.array_equal(bitmaps.unpack(out, 16), maps[[0, 2, 1]])
    cache.clear()
    cache.clear()  # two boundaries later nothing is kept
    cache.decode([a])
    assert calls == [2, 1, 1]
    cache.forget()
    cache.decode([a])
    assert calls == [2, 1, 1, 1]


def test_lossless_encode_with_change_flags():
    shape = (24, 70)
    rng = np.random.default_rng(5)
    maps = rng.random((3,) + shape) < 0.2
    codec = LosslessCodec()
    first = codec.encode(bitmaps.pack(maps), shape, unchanged=np.zeros(3, bool))
    maps[1, 0, 0] = ~maps[1, 0, 0]
    second = codec.encode(bitmaps.pack(maps), shape, unchanged=np.array([True, False, True]))
    assert second[0] is first[0] and second[2] is first[2]
    assert second == [zlib.compress(bitmaps.pack(m).tobytes(), 1) for m in maps]
    # flags about another batch size cannot be honoured: everything is compressed
    fewer = codec.encode(bitmaps.pack(maps[:2]), shape, unchanged=np.ones(2, bool))
    assert fewer == second[:2]
    # and a call without flags after flagged ones compares nothing stale
    maps[0, 3, 3] = ~maps[0, 3, 3]
    third = codec.encode(bitmaps.pack(maps), shape)
    assert third == [zlib.compress(bitmaps.pack(m).tobytes(), 1) for m in maps]
    with pytest.raises(ValueError, match="unchanged"):
        codec.encode(bitmaps.pack(maps), shape, unchanged=np.ones(2, bool))


def test_lossless_encode_of_empty_maps_and_a_new_level():
    codec = LosslessCodec()
    empty = np.zeros((2, 0, 1), dtype=np.uint64)
    assert codec.encode(empty, (0, 10)) == [zlib.compress(b"", 1)] * 2
    maps = np.zeros((1, 4, 1), dtype=np.uint64)
    codec.encode(maps, (4, 10))
    codec.level = 9  # a changed level is not served from the cache
    assert codec.encode(maps, (4, 10)) == [zlib.compress(maps[0].tobytes(), 9)]
