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


def test_decode_cache_decodes_each_payload_once():
    calls = []

    class Counting(LosslessCodec):
        def decode(self, payloads, shape):
            calls.append(len(payloads))
            return super().decode(payloads, shape)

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
