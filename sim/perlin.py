"""Vectorised 2D Perlin (gradient) noise, the layers of Algorithm 1.

"Octaves" follows the paper's meaning: the number of lattice cells across the map's
longer side (low octaves = big blobs), not the number of summed fractal octaves.

Why matrix products: inside a lattice cell the Perlin value at pixel (y, x) is

    sum over corners (j, i) of  wy(y, j) * wx(x, i) * (gx[j, i] * dx(x, i) + gy[j, i] * dy(y, j))

where ``w`` are the fade weights of the two neighbouring lattice lines (zero for all
other lines) and ``d`` the signed offsets to them.  Both factors are separable, so with
the sparse weight matrices ``Ay, By`` of shape (H, m_y) and ``Ax, Bx`` of shape (W, m_x)
(``B = w * d``) a whole layer is

    Ay @ Gx @ Bx.T  +  By @ Gy @ Ax.T   ==   [Ay | By] @ [[Gx @ Bx.T], [Gy @ Ax.T]]

The row factor ``[Ay | By]`` has only four non-zeros per row, all in the columns of
the row's lattice band j (``Ay[:, j], Ay[:, j + 1], By[:, j], By[:, j + 1]``), so the
rows of band j are the (rows, 4) @ (4, W) product of those weights with rows
``Gx @ Bx.T [j, j + 1]`` and ``Gy @ Ax.T [j, j + 1]``: 4 multiply-adds per pixel instead
of 2 m_y.  Bands are cut into chunks of at most ``_CHUNK_ELEMS / W`` rows, which keeps
every product under OpenBLAS's multithreading threshold (m * n * k <= 262144): on the
shared 2-core machines a threaded BLAS call collapses when another process holds a
core (measured 8-49 ms per 512 px map vs 2-3 ms single-threaded).  The weights depend
only on (side length, cell size) and are cached; only the gradients are random.

Mapping to [0, 1]: min-max per layer, ``(raw - min) / (max - min)``.  The theoretical
range of 2D Perlin noise (+-sqrt(2)/2) is almost never approached, so mapping it
would squeeze every layer into roughly [0.2, 0.8] and leave Algorithm 1's base
thresholds (e = 1 - d >= 0.6 for d <= 0.4) with nearly empty maps.  Min-max uses the
whole [0, 1] range, keeps 0.5 at (about) the median, so the mask threshold 0.5 keeps
about half of each component, and gives a density that grows smoothly with d
(measured figures in ``tests/sim/test_mapgen.py`` and ``bench/mapgen.py``).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Protocol

import numpy as np
from numpy.typing import DTypeLike

__all__ = ["NoiseFn", "perlin", "perlin_raw", "PERLIN_RANGE"]

PERLIN_RANGE: float = float(np.sqrt(0.5))
"""Theoretical bound of the raw 2D noise with unit gradients: raw is in [-R, R]."""


class NoiseFn(Protocol):
    """Anything that makes one [0, 1] layer like :func:`perlin` (injectable in mapgen)."""

    def __call__(self, shape: tuple[int, int], octaves: int, rng: np.random.Generator) -> np.ndarray:
        ...


def _fade(t: np.ndarray) -> np.ndarray:
    """Perlin's improved quintic fade 6t^5 - 15t^4 + 10t^3 (C2-smooth across cells)."""
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


@lru_cache(maxsize=128)
def _axis_weights(n: int, cell: float, dtype_str: str) -> tuple[np.ndarray, np.ndarray]:
    """Weight matrices of one axis: ``A`` (fade weights) and ``B`` (weights * offsets).

    ``n``: pixels along the axis; ``cell``: lattice cell size (px).  Both results have
    shape (n, m) with m = number of lattice lines touched; read-only (cached).
    Pixel p is sampled at its centre, lattice coordinate u = (p + 0.5) / cell.
    """
    u = (np.arange(n, dtype=np.float64) + 0.5) / cell
    i = np.floor(u).astype(np.int64)
    t = u - i
    f = _fade(t)
    m = int(i[-1]) + 2
    rows = np.arange(n)
    a = np.zeros((n, m), dtype=np.float64)
    b = np.zeros((n, m), dtype=np.float64)
    a[rows, i] = 1.0 - f
    a[rows, i + 1] = f
    b[rows, i] = (1.0 - f) * t
    b[rows, i + 1] = f * (t - 1.0)
    a = a.astype(dtype_str)
    b = b.astype(dtype_str)
    a.flags.writeable = False
    b.flags.writeable = False
    return a, b


_CHUNK_ELEMS: int = 32768
"""Upper bound of rows * W per product chunk: m * n * k <= 4 * 32768 = 131072, half of
OpenBLAS's single-thread limit (262144), so BLAS never spawns threads for a chunk."""


@lru_cache(maxsize=128)
def _row_chunks(n: int, width: int, cell: float, dtype_str: str) -> tuple[tuple[int, int, int, np.ndarray], ...]:
    """Row chunks ``(row0, row1, band j, weights (row1 - row0, 4))`` covering rows 0..n.

    ``weights`` columns: ``Ay[:, j], Ay[:, j + 1], By[:, j], By[:, j + 1]`` (read-only).
    """
    a, b = _axis_weights(n, cell, dtype_str)
    band = np.floor((np.arange(n) + 0.5) / cell).astype(np.int64)
    rows = np.arange(n)
    packed = np.stack([a[rows, band], a[rows, band + 1], b[rows, band], b[rows, band + 1]], axis=1)
    step = max(1, _CHUNK_ELEMS // max(1, width))
    starts = np.flatnonzero(np.r_[True, band[1:] != band[:-1]])
    ends = np.r_[starts[1:], n]
    chunks = []
    for s0, e0 in zip(starts.tolist(), ends.tolist()):
        for r0 in range(s0, e0, step):
            r1 = min(e0, r0 + step)
            wts = np.ascontiguousarray(packed[r0:r1])
            wts.flags.writeable = False
            chunks.append((r0, r1, int(band[s0]), wts))
    return tuple(chunks)


def _check(shape: tuple[int, int], octaves: int) -> tuple[int, int, int]:
    try:
        h, w = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be a pair of ints (H, W), got {shape!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"shape must be positive, got {(h, w)}")
    if isinstance(octaves, bool) or not isinstance(octaves, (int, np.integer)):
        raise ValueError(f"octaves must be an int >= 1, got {octaves!r}")
    if octaves < 1:
        raise ValueError(f"octaves must be >= 1, got {octaves}")
    return h, w, int(octaves)


def perlin_raw(
    shape: tuple[int, int],
    octaves: int,
    rng: np.random.Generator,
    dtype: DTypeLike = np.float32,
) -> np.ndarray:
    """Raw Perlin noise, (H, W) of ``dtype``, values in [-PERLIN_RANGE, PERLIN_RANGE].

    ``octaves``: lattice cells across the longer side; cells are square (cell size
    ``max(H, W) / octaves`` px), so the shorter side holds proportionally fewer.
    Draws exactly one array of ``(m_y, m_x)`` gradient angles from ``rng``.
    """
    h, w, octaves = _check(shape, octaves)
    dt = np.dtype(dtype)
    if dt.kind != "f":
        raise ValueError(f"dtype must be a float type, got {dt}")
    key = dt.str
    cell = max(h, w) / octaves
    chunks = _row_chunks(h, w, cell, key)
    ax, bx = _axis_weights(w, cell, key)
    my = chunks[-1][2] + 2
    angle = rng.uniform(0.0, 2.0 * np.pi, size=(my, ax.shape[1]))
    gx = np.cos(angle).astype(dt)
    gy = np.sin(angle).astype(dt)
    cols_x = gx @ bx.T  # (my, W): the x-offset term per lattice row
    cols_y = gy @ ax.T  # (my, W): the y-offset term (times By) per lattice row
    # per band j the 4 right-hand rows, matching the weight columns of _row_chunks
    right = np.stack([cols_x[:-1], cols_x[1:], cols_y[:-1], cols_y[1:]], axis=1)
    out = np.empty((h, w), dtype=dt)
    for r0, r1, j, wts in chunks:
        np.matmul(wts, right[j], out=out[r0:r1])
    return out


def perlin(
    shape: tuple[int, int],
    octaves: int,
    rng: np.random.Generator,
    dtype: DTypeLike = np.float32,
) -> np.ndarray:
    """One Perlin layer min-max mapped to [0, 1]: (H, W) array of ``dtype``.

    ``octaves`` (int >= 1): lattice cells across the longer side of the map.
    A constant layer (only possible for degenerate 1-pixel shapes) maps to 0.5.
    """
    out = perlin_raw(shape, octaves, rng, dtype)
    lo = out.min()
    span = out.max() - lo
    if not span > 0:
        out.fill(0.5)
        return out
    out -= lo
    # Divide (not multiply by 1/span): rounding is monotone, so the max maps to exactly 1.
    out /= span
    return out
