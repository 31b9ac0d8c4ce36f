"""Bit-packed binary maps: 64 cells per ``uint64`` word, so bitwise fusion works on words.

Layout: a boolean map of shape ``(..., H, W)`` packs to ``(..., H, Wq)`` ``uint64`` with
``Wq = ceil(W / 64)``; bit ``j`` of word ``q`` in a row is column ``64 * q + j``.  Padding bits
(columns ``>= W``) are always zero, so popcounts and equality need no masking.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "words_per_row",
    "pack",
    "unpack",
    "popcount",
    "unpack_region",
    "or_region",
    "assign_region",
    "write_patches",
]


def words_per_row(width: int) -> int:
    """Number of uint64 words holding ``width`` cells."""
    return (int(width) + 63) // 64


def pack(maps: np.ndarray) -> np.ndarray:
    """Pack a boolean array ``(..., H, W)`` into ``(..., H, Wq)`` uint64 words."""
    maps = np.asarray(maps, dtype=bool)
    width = maps.shape[-1]
    wq = words_per_row(width)
    pad = wq * 64 - width
    if pad:
        maps = np.concatenate([maps, np.zeros(maps.shape[:-1] + (pad,), dtype=bool)], axis=-1)
    packed = np.packbits(maps, axis=-1, bitorder="little")
    return np.ascontiguousarray(packed).view("<u8").astype(np.uint64, copy=False)


def unpack(packed: np.ndarray, width: int) -> np.ndarray:
    """Inverse of :func:`pack`: ``(..., H, Wq)`` uint64 -> ``(..., H, width)`` bool."""
    packed = np.ascontiguousarray(packed, dtype=np.uint64)
    as_bytes = packed.view(np.uint8)
    bits = np.unpackbits(as_bytes, axis=-1, count=int(width), bitorder="little")
    return bits.view(bool)


_POP8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def popcount(packed: np.ndarray, axis: tuple[int, ...] | int | None = None) -> np.ndarray:
    """Number of set bits, summed over ``axis`` of the word array (None: all)."""
    packed = np.ascontiguousarray(packed, dtype=np.uint64)
    if hasattr(np, "bitwise_count"):
        counts = np.bitwise_count(packed)
    else:  # numpy < 2.0
        counts = _POP8[packed.view(np.uint8)].reshape(packed.shape + (8,)).sum(-1)
    return counts.sum(axis=axis, dtype=np.int64)


def _word_span(col0: int, col1: int) -> tuple[int, int]:
    """Word indices ``[q0, q1)`` covering columns ``[col0, col1)``."""
    return col0 // 64, (col1 + 63) // 64


def unpack_region(packed: np.ndarray, rows: slice, col0: int, col1: int) -> np.ndarray:
    """Bool cells ``packed[rows, col0:col1]`` of one packed map ``(H, Wq)``."""
    q0, q1 = _word_span(col0, col1)
    words = np.ascontiguousarray(packed[rows, q0:q1])
    bits = np.unpackbits(words.view(np.uint8), axis=-1, bitorder="little").view(bool)
    return bits[:, col0 - 64 * q0 : col1 - 64 * q0]


def _region_words(cells: np.ndarray, col0: int) -> tuple[np.ndarray, int]:
    """Pack a bool block whose first column is ``col0`` into words aligned to the map."""
    q0 = col0 // 64
    lead = col0 - 64 * q0
    h, w = cells.shape
    total = lead + w
    wq = (total + 63) // 64
    buf = np.zeros((h, wq * 64), dtype=bool)
    buf[:, lead : lead + w] = cells
    return pack(buf), q0


def or_region(packed: np.ndarray, row0: int, col0: int, cells: np.ndarray) -> None:
    """In place: ``packed[row0:row0+h, col0:col0+w] |= cells`` on one packed map ``(H, Wq)``."""
    words, q0 = _region_words(cells, col0)
    h, wq = words.shape
    packed[row0 : row0 + h, q0 : q0 + wq] |= words


def assign_region(packed: np.ndarray, row0: int, col0: int, cells: np.ndarray, where: np.ndarray) -> None:
    """In place: set ``packed[r, c] = cells`` at the cells where ``where`` is True (one map)."""
    set_words, q0 = _region_words(cells & where, col0)
    sel_words, _ = _region_words(where, col0)
    h, wq = set_words.shape
    view = packed[row0 : row0 + h, q0 : q0 + wq]
    view &= ~sel_words
    view |= set_words


def write_patches(
    obstacles_map: np.ndarray,
    explored_map: np.ndarray,
    width: int,
    origin: np.ndarray,
    sensed: np.ndarray,
    obstacles: np.ndarray,
) -> np.ndarray:
    """In place, for every robot at once: its sensed window written into its packed maps.

    ``obstacles_map``/``explored_map``: (n, H, Wq) uint64 packed maps of n robots, ``width``
    cells wide; ``origin``: (n, 2) int, the (row, col) map cell of each window's top-left
    corner (a window may reach outside the map: only its part inside is written);
    ``sensed``/``obstacles``: (n, p, p) bool windows.  Where ``sensed[i]`` is True inside the
    map, robot i's ``obstacles_map`` takes ``obstacles[i]`` and its ``explored_map`` is set:
    the same bits as :func:`assign_region` and :func:`or_region` on each robot's clipped
    window, with no Python loop over robots (the windows are packed together, each shifted
    to its first word's bit offset, then OR-ed/assigned word by word).

    Returns (2, n) bool: whether robot i's obstacle map (row 0) and explored map (row 1)
    changed, found on the touched words only (a cheap change flag for the encoder, see
    :meth:`agents.codec.LosslessCodec.encode`).
    """
    n, h, wq = explored_map.shape
    sensed = np.asarray(sensed, dtype=bool)
    if n == 0 or sensed.size == 0:
        return np.zeros((2, n), dtype=bool)
    p = sensed.shape[-1]
    origin = np.asarray(origin).reshape(n, 2).astype(np.int64)
    rows = origin[:, :1] + np.arange(p)  # (n, p) map row of each window row
    cols = origin[:, 1:] + np.arange(p)  # (n, p) map column of each window column
    inside = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < int(width)))[:, None, :]
    seen = sensed & inside
    q0 = np.floor_divide(origin[:, 1], 64)  # (n,) first word of each window (may be < 0)
    lead = (origin[:, 1] - 64 * q0).astype(np.uint64)[None, :, None, None]  # bit offset, 0..63
    wpp = words_per_row(p)
    buf = np.zeros((2, n, p, 64 * wpp), dtype=bool)
    buf[0, :, :, :p] = seen
    buf[1, :, :, :p] = seen & np.asarray(obstacles, dtype=bool)
    packed = pack(buf)  # (2, n, p, wpp), each window from bit 0
    # shift each window to its bit offset: word k spills its high bits into word k + 1
    wp = wpp + 1
    words = np.zeros((2, n, p, wp), dtype=np.uint64)
    words[..., :wpp] = packed << lead
    spill = packed >> ((np.uint64(64) - lead) % np.uint64(64))
    words[..., 1:] |= np.where(lead == 0, np.uint64(0), spill)
    word_cols = q0[:, None] + np.arange(wp)  # (n, wp)
    ok = ((rows >= 0) & (rows < h))[:, :, None] & ((word_cols >= 0) & (word_cols < wq))[:, None, :]
    ok &= (words[0] != 0)  # words the window does not touch change nothing
    robot, r, k = np.nonzero(ok)
    # (robot, row, word) are distinct, so fancy-indexed read-modify-write is exact
    at_map = (robot, rows[robot, r], word_cols[robot, k])
    sel, val = words[0][robot, r, k], words[1][robot, r, k]
    old_exp, old_obs = explored_map[at_map], obstacles_map[at_map]
    new_exp, new_obs = old_exp | sel, (old_obs & ~sel) | val
    explored_map[at_map] = new_exp
    obstacles_map[at_map] = new_obs
    changed = np.zeros((2, n), dtype=bool)
    changed[0, robot[new_obs != old_obs]] = True
    changed[1, robot[new_exp != old_exp]] = True
    return changed
