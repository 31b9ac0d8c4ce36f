"""Algorithm 1 of the paper: maps from masked Perlin layers.

A map is a bool (H, W) grid indexed ``[row, col]``, True = obstacle.  For each component
``comp`` in (L, S) two layers are drawn, ``base`` and ``mask``, each with its own octave
count (L: 7..12, S: 15..20, inclusive); ``Map_comp = (base > e) & (mask > 0.5)`` with the
ease ``e = 1 - d``.  A low-octave layer ``M`` (1..3) picks L where ``M > 0.5`` and S
elsewhere.  Then the centre disk of radius ``c`` is cleared and a one-pixel border is set.

Random draws, in this order, all from the passed Generator: per component and layer type
one octave count then that layer's noise; then M's octave count and noise.  Same seed ->
same map, bit for bit.

The noise function is injectable (``noise=``, see :class:`sim.perlin.NoiseFn`) so tests can
feed hand-made layers through the real code path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from .perlin import NoiseFn, perlin

__all__ = [
    "OCTAVES_L",
    "OCTAVES_S",
    "OCTAVES_M",
    "MASK_THRESHOLD",
    "RANDOM_DIFFICULTY",
    "MIN_SIZE",
    "generate_map",
    "generate_map_shape",
    "generate_maps",
    "clearing_mask",
]

OCTAVES_L: tuple[int, int] = (7, 12)
"""Inclusive octave range of the large-obstacle component L (paper Algorithm 1)."""
OCTAVES_S: tuple[int, int] = (15, 20)
"""Inclusive octave range of the small-obstacle component S (paper Algorithm 1)."""
OCTAVES_M: tuple[int, int] = (1, 3)
"""Inclusive octave range of the combination layer M (paper Algorithm 1)."""
MASK_THRESHOLD: float = 0.5
"""Threshold of the mask layers and of M (paper Algorithm 1)."""
RANDOM_DIFFICULTY: tuple[float, float] = (0.1, 0.4)
"""Range of d drawn per map when :func:`generate_maps` gets ``difficulty=None`` (the
paper's evaluation levels span it)."""
MIN_SIZE: int = 8
"""Smallest accepted side (px): below it the border and clearing leave no map."""


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be a pair of ints (H, W), got {shape!r}") from None
    if h < MIN_SIZE or w < MIN_SIZE:
        raise ValueError(f"map sides must be >= {MIN_SIZE} px, got shape {(h, w)}")
    return h, w


def _check_difficulty(difficulty: float) -> float:
    try:
        d = float(difficulty)
    except (TypeError, ValueError):
        raise ValueError(f"difficulty must be a number in [0, 1], got {difficulty!r}") from None
    if not (0.0 <= d <= 1.0):
        raise ValueError(f"difficulty must be in [0, 1], got {difficulty!r}")
    return d


def _check_clearing(clearing_radius: int, h: int, w: int) -> int:
    if isinstance(clearing_radius, bool) or not isinstance(clearing_radius, (int, np.integer)):
        raise ValueError(f"clearing_radius must be an int >= 0, got {clearing_radius!r}")
    c = int(clearing_radius)
    if c < 0:
        raise ValueError(f"clearing_radius must be >= 0, got {c}")
    if 2 * c > min(h, w) - 2:
        raise ValueError(
            f"clearing_radius {c} does not fit inside the border of a {h}x{w} map "
            f"(need 2 * c <= {min(h, w) - 2})"
        )
    return c


@lru_cache(maxsize=32)
def _clearing_window(h: int, w: int, radius: int) -> tuple[slice, slice, np.ndarray]:
    """Bounding box of the centre disk and its keep-mask (True outside the disk), read-only."""
    cy, cx = h / 2.0, w / 2.0
    r0, r1 = max(0, math.floor(cy - radius)), min(h, math.ceil(cy + radius) + 1)
    c0, c1 = max(0, math.floor(cx - radius)), min(w, math.ceil(cx + radius) + 1)
    yy = (np.arange(r0, r1) + 0.5 - cy)[:, None]
    xx = (np.arange(c0, c1) + 0.5 - cx)[None, :]
    keep = yy * yy + xx * xx > radius * radius
    keep.flags.writeable = False
    return slice(r0, r1), slice(c0, c1), keep


def clearing_mask(shape: tuple[int, int], clearing_radius: int) -> np.ndarray:
    """Bool (H, W): True on the cells of the centre disk that Algorithm 1 clears.

    A cell is in the disk when its centre ``(col + 0.5, row + 0.5)`` lies within
    ``clearing_radius`` px of the map centre ``(W / 2, H / 2)`` (x, y).
    """
    h, w = (int(s) for s in shape)
    rs, cs, keep = _clearing_window(h, w, int(clearing_radius))
    out = np.zeros((h, w), dtype=bool)
    out[rs, cs] = ~keep
    return out


def _component(
    shape: tuple[int, int], octaves: tuple[int, int], ease: float, rng: np.random.Generator, noise: NoiseFn
) -> np.ndarray:
    """One component map: (base > ease) & (mask > 0.5), bool (H, W)."""
    lo, hi = octaves
    base = noise(shape, int(rng.integers(lo, hi + 1)), rng) > ease
    mask = noise(shape, int(rng.integers(lo, hi + 1)), rng) > MASK_THRESHOLD
    np.logical_and(base, mask, out=base)
    return base


def generate_map_shape(
    shape: tuple[int, int],
    difficulty: float,
    rng: np.random.Generator,
    clearing_radius: int = 32,
    *,
    noise: NoiseFn = perlin,
) -> np.ndarray:
    """Algorithm 1 on an (H, W) grid: bool (H, W), True = obstacle.

    ``difficulty`` d in [0, 1] (higher = denser), ``clearing_radius`` c (px) of the
    obstacle-free centre disk, ``noise`` the layer generator (values in [0, 1]).
    Octave counts refer to the longer side (see :func:`sim.perlin.perlin`).
    Raises ValueError on a side < 8, d outside [0, 1], or a clearing that does not fit.
    """
    h, w = _check_shape(shape)
    d = _check_difficulty(difficulty)
    c = _check_clearing(clearing_radius, h, w)
    ease = 1.0 - d
    shp = (h, w)
    map_l = _component(shp, OCTAVES_L, ease, rng, noise)
    map_s = _component(shp, OCTAVES_S, ease, rng, noise)
    lo, hi = OCTAVES_M
    choose_l = noise(shp, int(rng.integers(lo, hi + 1)), rng) > MASK_THRESHOLD
    # (L & M) | (S & ~M), computed in place in map_s.
    np.copyto(map_s, map_l, where=choose_l)
    out = map_s
    rs, cs, keep = _clearing_window(h, w, c)
    np.logical_and(out[rs, cs], keep, out=out[rs, cs])
    out[0, :] = True
    out[-1, :] = True
    out[:, 0] = True
    out[:, -1] = True
    return out


def generate_map(
    size: int,
    difficulty: float,
    rng: np.random.Generator,
    clearing_radius: int = 32,
    *,
    noise: NoiseFn = perlin,
) -> np.ndarray:
    """Algorithm 1 on a square map: bool (size, size), True = obstacle.

    See :func:`generate_map_shape`; ``size`` is L (px), e.g. 512 for the paper preset.
    """
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)):
        raise ValueError(f"size must be an int >= {MIN_SIZE}, got {size!r}")
    return generate_map_shape((int(size), int(size)), difficulty, rng, clearing_radius, noise=noise)


def generate_maps(
    count: int,
    size: int,
    difficulty: float | Sequence[float] | np.ndarray | None,
    rng: np.random.Generator,
    clearing_radius: int = 32,
    *,
    noise: NoiseFn = perlin,
) -> tuple[np.ndarray, np.ndarray]:
    """A batch of Algorithm 1 maps: ``(maps, difficulties)``.

    ``maps``: bool (count, size, size); ``difficulties``: float64 (count,), the d of each map.
    ``difficulty``: one d for all, a (count,) sequence of them, or None to draw each map's
    d uniformly from [0.1, 0.4] (all d are drawn first, then the maps in order).
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ValueError(f"count must be an int >= 0, got {count!r}")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)):
        raise ValueError(f"size must be an int >= {MIN_SIZE}, got {size!r}")
    h, w = _check_shape((size, size))
    _check_clearing(clearing_radius, h, w)
    count = int(count)
    if difficulty is None:
        ds = rng.uniform(*RANDOM_DIFFICULTY, size=count)
    elif np.ndim(difficulty) == 0:
        ds = np.full(count, _check_difficulty(difficulty))  # type: ignore[arg-type]
    else:
        ds = np.asarray(difficulty, dtype=np.float64)
        if ds.shape != (count,):
            raise ValueError(f"difficulty sequence must have shape ({count},), got {ds.shape}")
        for d in ds:
            _check_difficulty(d)
    maps = np.empty((count, h, w), dtype=bool)
    for k in range(count):
        maps[k] = generate_map_shape((h, w), float(ds[k]), rng, clearing_radius, noise=noise)
    return maps, ds
