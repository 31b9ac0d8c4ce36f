"""Map codecs for the radio: the lossless one (bit-packed + zlib) and the codec registry.

The latent (autoencoder) codec lives in ``policies`` and plugs in through the same
:class:`agents.types.MapCodec` protocol; ``agents`` never imports it.
"""

from __future__ import annotations

import sys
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
        # The rows of the last batch encoded (their bytes) and their payloads: a row whose
        # bytes equal the same row's last time reuses its payload (zlib is deterministic, so
        # those are the bytes it would produce again).  Self maps change only where a robot
        # sensed something new, so many rows of a batch repeat from tick to tick.
        self._last_rows: list[bytes | None] = []
        self._last_payloads: list[bytes] = []
        self._last_level = level

    def encode(self, packed: np.ndarray, shape: tuple[int, int], unchanged: np.ndarray | None = None) -> list[Payload]:
        """(k, H, Wq) uint64 packed maps -> k zlib payloads (bytes).

        A row whose bytes equal the same row's in the previous call returns the previous
        payload object (a memory comparison that stops at the first difference, far cheaper
        than deflating); the others are compressed.  ``unchanged`` (k,) bool, optional: the
        caller's own change flags (e.g. from :func:`agents.bitmaps.write_patches`), True
        where a row equals the same row of the previous call; those rows skip even the
        comparison (flags for a batch of another size are ignored).  The bytes are always
        exactly ``zlib.compress(row, level)`` (given truthful flags)."""
        packed = np.ascontiguousarray(packed, dtype=np.uint64)
        h, w = shape
        if packed.ndim != 3 or packed.shape[1:] != (h, bitmaps.words_per_row(w)):
            raise ValueError(f"packed maps of shape {packed.shape} do not hold {h}x{w} maps")
        k = packed.shape[0]
        keep = np.zeros(k, dtype=bool)
        if unchanged is not None:
            keep = np.asarray(unchanged, dtype=bool).reshape(-1)
            if keep.shape != (k,):
                raise ValueError(f"unchanged has shape {keep.shape}, expected ({k},)")
        rows, payloads = self._last_rows, self._last_payloads
        if len(rows) != k or self._last_level != self.level:
            rows, payloads, keep = [None] * k, [b""] * k, np.zeros(k, dtype=bool)
        for i in np.flatnonzero(~keep).tolist():
            raw = packed[i].tobytes()
            if raw != rows[i]:
                rows[i], payloads[i] = raw, zlib.compress(raw, self.level)
        self._last_rows, self._last_payloads, self._last_level = rows, payloads, self.level
        return list(payloads)

    def decode(self, payloads: Sequence[Payload], shape: tuple[int, int]) -> np.ndarray:
        """k payloads -> (k, H, Wq) uint64 packed maps; raises ValueError (the first bad
        payload's reason, in order) on anything that is not exactly an ``H x W`` map."""
        h, w = shape
        wq = bitmaps.words_per_row(w)
        size = h * wq * 8
        k = len(payloads)
        out = np.empty((k, h, wq), dtype=np.uint64)
        # the words as bytes, to copy each inflated map into (an empty array cannot be cast)
        flat = out.data.cast("B") if out.size else memoryview(bytearray())
        outside = ~padding_mask(w)

        def check_padding(rows: int) -> None:
            # one pass over every row inflated so far, instead of one numpy call per map
            if rows and np.any(out[:rows] & outside):
                raise ValueError("lossless payload sets bits outside the map")

        for i, payload in enumerate(payloads):
            if not isinstance(payload, (bytes, bytearray, memoryview)):
                check_padding(i)
                raise ValueError(f"lossless payload must be bytes, got {type(payload).__name__}")
            inflater = zlib.decompressobj()
            try:
                raw = inflater.decompress(bytes(payload), size)
            except zlib.error as exc:
                check_padding(i)
                raise ValueError(f"lossless payload is not zlib data ({exc})") from None
            if len(raw) != size or inflater.unconsumed_tail or not inflater.eof:
                check_padding(i)
                raise ValueError(f"lossless payload does not inflate to a {h}x{w} map ({size} bytes)")
            flat[i * size : (i + 1) * size] = raw
        check_padding(k)
        if sys.byteorder != "little":  # payloads hold little-endian words
            out.byteswap(inplace=True)
        return out


class DecodeCache:
    """Decodes each distinct payload once: with a noiseless radio every receiver of a
    sender's message gets the same bytes, so N receivers cost one decode, not N; and a
    sender whose map did not change sends the same bytes again, which the previous tick
    already decoded.

    :meth:`clear` (at each tick boundary) starts a new generation: results of the current
    and the previous generation are kept, anything older is dropped, so memory stays at two
    ticks' worth of distinct payloads.  A result depends on the payload alone (codecs are
    deterministic functions of their bytes), so a kept one is the decode it replaces.
    """

    def __init__(self, codec, shape: tuple[int, int]) -> None:
        self.codec = codec
        self.shape = shape
        self._cache: dict[tuple, np.ndarray] = {}
        self._previous: dict[tuple, np.ndarray] = {}

    def clear(self) -> None:
        """Tick boundary: this tick's results become the previous generation."""
        self._previous = self._cache
        self._cache = {}

    def forget(self) -> None:
        """Drop every kept result (both generations)."""
        self._cache = {}
        self._previous = {}

    @staticmethod
    def _key(p: Payload) -> tuple:
        # tagged, so that a bytes payload can never share a key with an array's; a bytes
        # object caches its own hash, so a payload heard by many robots is hashed once
        if isinstance(p, np.ndarray):
            return ("a", p.dtype.str, p.shape, p.tobytes())
        if isinstance(p, bytes):
            return ("b", p)
        if isinstance(p, (bytearray, memoryview)):
            return ("b", bytes(p))
        # bytes(7) would allocate 7 zero bytes, bytes("x") raise TypeError: refuse like a codec does
        raise ValueError(f"a map payload must be bytes or a numpy array, got {type(p).__name__}")

    @property
    def soft(self) -> bool:
        """Whether the codec decodes to probabilities too (``decode_soft``)."""
        return callable(getattr(self.codec, "decode_soft", None))

    def _cached(self, tag: str, payloads: Sequence[Payload], decode, empty: np.ndarray) -> np.ndarray:
        """Each distinct payload through ``decode(payloads, shape)`` once (``tag`` keeps
        packed and soft results apart); ``empty`` when there are none."""
        if not payloads:
            return empty
        cache, previous = self._cache, self._previous
        keys = [(tag, self._key(p)) for p in payloads]
        todo: dict[tuple, Payload] = {}
        for k, p in zip(keys, payloads):
            if k in cache or k in todo:
                continue
            kept = previous.get(k)
            if kept is not None:
                cache[k] = kept
            else:
                todo[k] = p
        if todo:
            for k, m in zip(todo, decode(list(todo.values()), self.shape)):
                cache[k] = m
        return np.stack([cache[k] for k in keys])

    def decode_soft(self, payloads: Sequence[Payload]) -> np.ndarray:
        """(k,) payloads -> (k, H, W) float32 probabilities, each distinct payload decoded once
        (kept apart from the packed results)."""
        return self._cached("s", payloads, self.codec.decode_soft, np.zeros((0, *self.shape), dtype=np.float32))

    def decode(self, payloads: Sequence[Payload]) -> np.ndarray:
        """(k,) payloads -> (k, H, Wq) packed; raises ValueError like the codec does."""
        empty = np.zeros((0, self.shape[0], bitmaps.words_per_row(self.shape[1])), dtype=np.uint64)
        return self._cached("", payloads, self.codec.decode, empty)
