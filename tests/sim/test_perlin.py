"""sim.perlin: the matrix-product Perlin layer against a per-pixel gather reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from sim.perlin import PERLIN_RANGE, perlin, perlin_raw


def _reference_raw(shape: tuple[int, int], octaves: int, rng: np.random.Generator) -> np.ndarray:
    """Textbook Perlin: per pixel, gather the 4 corner gradients and blend (float64)."""
    h, w = shape
    cell = max(h, w) / octaves
    uy = (np.arange(h) + 0.5) / cell
    ux = (np.arange(w) + 0.5) / cell
    my, mx = int(np.floor(uy[-1])) + 2, int(np.floor(ux[-1])) + 2
    ang = rng.uniform(0.0, 2.0 * np.pi, size=(my, mx))
    gx, gy = np.cos(ang), np.sin(ang)
    y, x = np.meshgrid(uy, ux, indexing="ij")
    j, i = np.floor(y).astype(int), np.floor(x).astype(int)
    ty, tx = y - j, x - i
    fade = lambda t: t * t * t * (t * (t * 6 - 15) + 10)  # noqa: E731
    out = np.zeros(shape)
    for b in (0, 1):
        for a in (0, 1):
            wy = fade(ty) if b else 1 - fade(ty)
            wx = fade(tx) if a else 1 - fade(tx)
            out += wy * wx * (gx[j + b, i + a] * (tx - a) + gy[j + b, i + a] * (ty - b))
    return out


@pytest.mark.parametrize("shape,octaves", [((64, 64), 1), ((128, 128), 7), ((40, 100), 5), ((100, 40), 20), ((33, 17), 3), ((24, 2100), 9)])
def test_matches_per_pixel_reference(shape: tuple[int, int], octaves: int) -> None:
    fast = perlin_raw(shape, octaves, np.random.default_rng(7))
    ref = _reference_raw(shape, octaves, np.random.default_rng(7))
    assert fast.shape == shape and fast.dtype == np.float32
    np.testing.assert_allclose(fast, ref, atol=2e-6)
    assert np.abs(ref).max() <= PERLIN_RANGE


@pytest.mark.parametrize("shape", [(512, 512), (64, 96), (96, 64), (8, 8)])
@pytest.mark.parametrize("octaves", [1, 3, 12, 20])
def test_range_shape_dtype(shape: tuple[int, int], octaves: int) -> None:
    layer = perlin(shape, octaves, np.random.default_rng(1))
    assert layer.shape == shape
    assert layer.dtype == np.float32
    assert np.isfinite(layer).all()
    assert layer.min() == 0.0 and layer.max() == 1.0


def test_float64_and_bad_dtype() -> None:
    layer = perlin((32, 32), 4, np.random.default_rng(1), dtype=np.float64)
    assert layer.dtype == np.float64 and layer.min() == 0.0 and layer.max() == 1.0
    with pytest.raises(ValueError, match="float"):
        perlin((32, 32), 4, np.random.default_rng(1), dtype=np.int32)


def test_median_near_half() -> None:
    rng = np.random.default_rng(3)
    medians = [np.median(perlin((256, 256), int(o), rng)) for o in rng.integers(1, 21, size=20)]
    assert 0.4 < np.mean(medians) < 0.6


def test_determinism_and_seed_dependence() -> None:
    a = perlin((128, 128), 9, np.random.default_rng(42))
    b = perlin((128, 128), 9, np.random.default_rng(42))
    c = perlin((128, 128), 9, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_uses_only_the_passed_generator() -> None:
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    perlin((64, 64), 5, rng)
    np.testing.assert_array_equal(np.random.get_state()[1], before)
    assert rng.bit_generator.state != state


@pytest.mark.parametrize("octaves", [1, 4, 12, 20])
def test_smooth(octaves: int) -> None:
    """Neighbouring pixels differ by at most a few times (cells per pixel)."""
    size = 256
    layer = perlin((size, size), octaves, np.random.default_rng(octaves))
    step = max(np.abs(np.diff(layer, axis=0)).max(), np.abs(np.diff(layer, axis=1)).max())
    assert step <= 4.0 * octaves / size
    white = np.random.default_rng(0).random((size, size))
    assert np.abs(np.diff(layer, axis=1)).mean() < 0.2 * np.abs(np.diff(white, axis=1)).mean()


def test_low_octaves_give_bigger_blobs() -> None:
    rng = np.random.default_rng(5)

    def blobs(octaves: int) -> float:
        counts = [ndimage.label(perlin((256, 256), octaves, rng) > 0.5)[1] for _ in range(6)]
        return float(np.mean(counts))

    few, mid, many = blobs(2), blobs(8), blobs(20)
    assert few < mid < many
    # Mean neighbour difference grows with the frequency too.
    diffs = [np.abs(np.diff(perlin((256, 256), o, rng), axis=1)).mean() for o in (2, 8, 20)]
    assert diffs[0] < diffs[1] < diffs[2]


@pytest.mark.parametrize("octaves", [0, -1, 2.5, True, "3"])
def test_bad_octaves(octaves: object) -> None:
    with pytest.raises(ValueError, match="octaves"):
        perlin((16, 16), octaves, np.random.default_rng(0))  # type: ignore[arg-type]


@pytest.mark.parametrize("shape", [(0, 5), (5, -1), (5,), "ab", None])
def test_bad_shape(shape: object) -> None:
    with pytest.raises(ValueError, match="shape"):
        perlin(shape, 3, np.random.default_rng(0))  # type: ignore[arg-type]
