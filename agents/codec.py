"""Map codecs for the radio: the lossless one (bit-packed + zlib) and the codec registry.

The latent (autoencoder) codec lives in ``policies`` and plugs in through the same
:class:`agents.types.MapCodec` protocol; ``agents`` never imports it.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from . import bitmaps
from .types import Payload

__all__ = ["LosslessCodec", "DecodeCache", "padding_mask"]


def padding_mask(width: int) -> np.ndarray:
    """(Wq,) uint64: ones at the bits of real columns, zeros at padding bits."""
    wq = bitmaps.words_per_row(width)
    mask = np.full(wq, np.uint64(0xFFFFFFFFFFFFFFFF), dtype=np.uint64)
    rem = width % 64
    if rem:
        mask[-1] = np.uint64((1 << rem) - 1)
    return mask


class LosslessCodec:
    """Self maps as their packed words compressed with zlib: exact, no noise applies.

    A payload is ``bytes``; decoding refuses anything that does not inflate to exactly
    ``H * Wq * 8`` bytes (no more is ever inflated, so a zip bomb costs nothing) or that
    sets padding bits.
    """

    name = "lossless"

    def __init__(self, level: int = 1) -> None:
        if not 0 <= level <= 9:
            raise ValueError(f"zlib level must be in 0..9, got {level}")
        self.level = level

    def encode(self, packed: np.ndarray, shape: tuple[int, int]) -> list[Payload]:
        packed = np.ascontiguousarray(packed, dtype=np.uint64)
        h, w = shape
        if packed.ndim != 3 or packed.shape[1:] != (h, bitmaps.words_per_row(w)):
            raise ValueError(f"packed maps of shape {packed.shape} do not hold {h}x{w} maps")
        return [zlib.compress(packed[i].tobytes(), self.level) for i in range(packed.shape[0])]

    def decode(self, payloads: Sequence[Payload], shape: tuple[int, int]) -> np.ndarray:
        h, w = shape
        wq = bitmaps.words_per_row(w)
        size = h * wq * 8
        out = np.empty((len(payloads), h, wq), dtype=np.uint64)
        pad = padding_mask(w)
        for i, payload in enumerate(payloads):
            if not isinstance(payload, (bytes, bytearray, memoryview)):
                raise ValueError(f"lossless payload must be bytes, got {type(payload).__name__}")
            inflater = zlib.decompressobj()
            try:
                raw = inflater.decompress(bytes(payload), size)
            except zlib.error as exc:
                raise ValueError(f"lossless payload is not zlib data ({exc})") from None
            if len(raw) != size or inflater.unconsumed_tail or not inflater.eof:
                raise ValueError(f"lossless payload does not inflate to a {h}x{w} map ({size} bytes)")
            words = np.frombuffer(raw, dtype="<u8").reshape(h, wq)
            if np.any(words & ~pad):
                raise ValueError("lossless payload sets bits outside the map")
            out[i] = words
        return out


class DecodeCache:
    """Decodes each distinct payload once per tick: with a noiseless radio every receiver of
    a sender's message gets the same bytes, so N receivers cost one decode, not N."""

    def __init__(self, codec, shape: tuple[int, int]) -> None:
        self.codec = codec
        self.shape = shape
        self._cache: dict[bytes, np.ndarray] = {}

    def clear(self) -> None:
        self._cache.clear()

    @staticmethod
    def _key(p: Payload) -> bytes:
        # tagged, so that a bytes payload can never share a key with an array's
        if isinstance(p, np.ndarray):
            return b"a" + p.dtype.str.encode() + repr(p.shape).encode() + b"|" + p.tobytes()
        if isinstance(p, (bytes, bytearray, memoryview)):
            return b"b" + bytes(p)
        # bytes(7) would allocate 7 zero bytes, bytes("x") raise TypeError: refuse like a codec does
        raise ValueError(f"a map payload must be bytes or a numpy array, got {type(p).__name__}")

    @property
    def soft(self) -> bool:
        """Whether the codec decodes to probabilities too (``decode_soft``)."""
        return callable(getattr(self.codec, "decode_soft", None))

    def _cached(self, tag: bytes, payloads: Sequence[Payload], decode, empty: np.ndarray) -> np.ndarray:
        """Each distinct payload through ``decode(payloads, shape)`` once per tick (``tag`` keeps
        packed and soft results apart); ``empty`` when there are none."""
        keys = [tag + self._key(p) for p in payloads]
        todo: dict[bytes, Payload] = {}
        for k, p in zip(keys, payloads):
            if k not in self._cache and k not in todo:
                todo[k] = p
        if todo:
            for k, m in zip(todo, decode(list(todo.values()), self.shape)):
                self._cache[k] = m
        if not keys:
            return empty
        return np.stack([self._cache[k] for k in keys])

    def decode_soft(self, payloads: Sequence[Payload]) -> np.ndarray:
        """(k,) payloads -> (k, H, W) float32 probabilities, each distinct payload decoded once
        per tick (kept apart from the packed results)."""
        return self._cached(b"s", payloads, self.codec.decode_soft, np.zeros((0, *self.shape), dtype=np.float32))

    def decode(self, payloads: Sequence[Payload]) -> np.ndarray:
        """(k,) payloads -> (k, H, Wq) packed; raises ValueError like the codec does."""
        empty = np.zeros((0, self.shape[0], bitmaps.words_per_row(self.shape[1])), dtype=np.uint64)
        return self._cached(b"", payloads, self.codec.decode, empty)
