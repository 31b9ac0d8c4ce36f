"""sim.mapgen: Algorithm 1, checked on the real code path with injected layers."""

from __future__ import annotations

import numpy as np
import pytest

from sim.mapgen import (
    OCTAVES_L,
    OCTAVES_M,
    OCTAVES_S,
    clearing_mask,
    generate_map,
    generate_map_shape,
    generate_maps,
)


class RecordingNoise:
    """Injectable noise: hands out prepared layers (or random ones) and records calls."""

    def __init__(self, layers: list[np.ndarray] | None = None, seed: int = 0) -> None:
        self.layers = list(layers) if layers is not None else None
        self.calls: list[tuple[tuple[int, int], int]] = []
        self.made: list[np.ndarray] = []
        self._rng = np.random.default_rng(seed)

    def __call__(self, shape: tuple[int, int], octaves: int, rng: np.random.Generator) -> np.ndarray:
        self.calls.append((tuple(shape), octaves))
        layer = self.layers.pop(0) if self.layers is not None else self._rng.random(shape, dtype=np.float32)
        self.made.append(layer)
        return layer


def _expected(layers: list[np.ndarray], d: float, c: int) -> np.ndarray:
    lb, lm, sb, sm, m = layers
    e = 1.0 - d
    big = (lb > e) & (lm > 0.5)
    small = (sb > e) & (sm > 0.5)
    out = (big & (m > 0.5)) | (small & ~(m > 0.5))
    out &= ~clearing_mask(out.shape, c)
    out[0, :] = out[-1, :] = out[:, 0] = out[:, -1] = True
    return out


@pytest.mark.parametrize("shape,d,c", [((64, 64), 0.3, 10), ((48, 80), 0.7, 5), ((80, 48), 0.1, 0), ((9, 9), 0.5, 3)])
def test_exact_combination_of_injected_layers(shape: tuple[int, int], d: float, c: int) -> None:
    noise = RecordingNoise(seed=int(d * 10))
    out = generate_map_shape(shape, d, np.random.default_rng(1), clearing_radius=c, noise=noise)
    assert out.dtype == np.bool_ and out.shape == shape
    np.testing.assert_array_equal(out, _expected(noise.made, d, c))
    assert [s for s, _ in noise.calls] == [shape] * 5
    (lo_l, hi_l), (lo_s, hi_s), (lo_m, hi_m) = OCTAVES_L, OCTAVES_S, OCTAVES_M
    octs = [o for _, o in noise.calls]
    assert all(lo_l <= o <= hi_l for o in octs[0:2])
    assert all(lo_s <= o <= hi_s for o in octs[2:4])
    assert lo_m <= octs[4] <= hi_m


def test_hand_made_quadrants() -> None:
    """Each logic branch on its own quadrant: L where M, S elsewhere, AND with masks."""
    n = 40
    o = np.ones((n, n), np.float32)
    top = np.zeros((n, n), bool)
    top[: n // 2] = True
    left = np.zeros((n, n), bool)
    left[:, : n // 2] = True
    lb = np.where(left, 1.0, 0.0).astype(np.float32)  # L base only on the left half
    lm = o.copy()
    sb = o.copy()
    sm = np.where(left, 0.0, 1.0).astype(np.float32)  # S mask only on the right half
    m = np.where(top, 0.9, 0.1).astype(np.float32)  # M picks L on the top half
    noise = RecordingNoise([lb, lm, sb, sm, m])
    out = generate_map(n, 0.5, np.random.default_rng(0), clearing_radius=0, noise=noise)
    inner = out[1:-1, 1:-1]
    want = (top & left) | (~top & ~left)
    np.testing.assert_array_equal(inner, want[1:-1, 1:-1])
    assert out[0].all() and out[-1].all() and out[:, 0].all() and out[:, -1].all()


def test_thresholds_are_strict() -> None:
    n, d = 16, 0.25
    at = lambda v: np.full((n, n), v, np.float32)  # noqa: E731
    # Base exactly at e, masks exactly at 0.5: nothing passes.
    out = generate_map(n, d, np.random.default_rng(0), 0, noise=RecordingNoise([at(0.75), at(1), at(0.75), at(1), at(1)]))
    assert not out[1:-1, 1:-1].any()
    out = generate_map(n, d, np.random.default_rng(0), 0, noise=RecordingNoise([at(1), at(0.5), at(1), at(0.5), at(1)]))
    assert not out[1:-1, 1:-1].any()
    up = np.nextafter(np.float32(0.75), np.float32(1))
    out = generate_map(n, d, np.random.default_rng(0), 0, noise=RecordingNoise([at(up), at(0.51), at(0), at(0), at(0.51)]))
    assert out.all()
    # M exactly at 0.5 selects S (M > 0.5 is False).
    out = generate_map(n, d, np.random.default_rng(0), 0, noise=RecordingNoise([at(1), at(1), at(0), at(0), at(0.5)]))
    assert not out[1:-1, 1:-1].any()


def test_octave_ranges_are_drawn_inclusive() -> None:
    noise = RecordingNoise()
    rng = np.random.default_rng(11)
    for _ in range(200):
        generate_map(8, 0.3, rng, clearing_radius=0, noise=noise)
    octs = np.array([o for _, o in noise.calls]).reshape(-1, 5)
    assert set(octs[:, 0]) == set(octs[:, 1]) == set(range(7, 13))
    assert set(octs[:, 2]) == set(octs[:, 3]) == set(range(15, 21))
    assert set(octs[:, 4]) == {1, 2, 3}
    # Base and mask draw their own counts.
    assert (octs[:, 0] != octs[:, 1]).any() and (octs[:, 2] != octs[:, 3]).any()


def test_border_and_clearing_on_real_maps() -> None:
    rng = np.random.default_rng(2)
    for shape, c in [((128, 128), 20), ((100, 160), 12)]:
        out = generate_map_shape(shape, 1.0, rng, clearing_radius=c)
        assert out[0].all() and out[-1].all() and out[:, 0].all() and out[:, -1].all()
        disk = clearing_mask(shape, c)
        assert not out[disk].any()
        assert abs(disk.sum() - np.pi * c * c) < 2 * np.pi * c + 4
        h, w = shape
        assert disk[h // 2, w // 2] and not disk[h // 2 + c + 1, w // 2]


def test_determinism_and_seed_dependence() -> None:
    a = generate_map(256, 0.35, np.random.default_rng(9))
    b = generate_map(256, 0.35, np.random.default_rng(9))
    c = generate_map(256, 0.35, np.random.default_rng(10))
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()


def test_global_random_state_untouched() -> None:
    np.random.seed(5)
    before = np.random.get_state()[1].copy()
    generate_maps(2, 64, None, np.random.default_rng(0), clearing_radius=8)
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_density_grows_with_difficulty() -> None:
    rng = np.random.default_rng(4)
    levels = [0.0, 0.1, 0.2, 0.3, 0.4, 1.0]
    dens = [np.mean([generate_map(512, d, rng)[1:-1, 1:-1].mean() for _ in range(8)]) for d in levels]
    assert dens[0] == 0.0  # e = 1: no [0, 1] value is above it
    assert all(a < b for a, b in zip(dens, dens[1:])), dens
    # Measured (min-max layers, 512 px): ~0.004, 0.02, 0.07, 0.15 for d = 0.1 .. 0.4.
    assert dens[1] < 0.02 and 0.005 < dens[2] < 0.05 and 0.03 < dens[3] < 0.12 and 0.08 < dens[4] < 0.25
    assert 0.4 < dens[5] < 0.6  # base everywhere, masks ~ half


def test_generate_maps_batch() -> None:
    maps, ds = generate_maps(4, 64, None, np.random.default_rng(3), clearing_radius=8)
    assert maps.shape == (4, 64, 64) and maps.dtype == np.bool_
    assert ds.shape == (4,) and ds.dtype == np.float64
    assert ((ds >= 0.1) & (ds <= 0.4)).all() and len(set(ds)) == 4
    again, ds2 = generate_maps(4, 64, None, np.random.default_rng(3), clearing_radius=8)
    np.testing.assert_array_equal(maps, again)
    np.testing.assert_array_equal(ds, ds2)
    fixed, dfix = generate_maps(3, 64, 0.2, np.random.default_rng(3), clearing_radius=8)
    assert fixed.shape == (3, 64, 64) and (dfix == 0.2).all()
    _, dseq = generate_maps(2, 64, [0.1, 0.9], np.random.default_rng(3), clearing_radius=8)
    np.testing.assert_array_equal(dseq, [0.1, 0.9])
    empty, dempty = generate_maps(0, 64, None, np.random.default_rng(3), clearing_radius=8)
    assert empty.shape == (0, 64, 64) and dempty.shape == (0,)


def test_batch_equals_sequential_single_maps() -> None:
    rng = np.random.default_rng(8)
    maps, _ = generate_maps(2, 64, 0.3, rng, clearing_radius=8)
    rng = np.random.default_rng(8)
    np.testing.assert_array_equal(maps[0], generate_map(64, 0.3, rng, clearing_radius=8))
    np.testing.assert_array_equal(maps[1], generate_map(64, 0.3, rng, clearing_radius=8))


@pytest.mark.parametrize("d", [-0.1, 1.1, float("nan"), "hard", None])
def test_bad_difficulty(d: object) -> None:
    with pytest.raises(ValueError, match="difficulty"):
        generate_map(64, d, np.random.default_rng(0))  # type: ignore[arg-type]


@pytest.mark.parametrize("size", [7, 0, -5, 64.0, "64", True])
def test_bad_size(size: object) -> None:
    with pytest.raises(ValueError, match="size|sides"):
        generate_map(size, 0.3, np.random.default_rng(0), clearing_radius=2)  # type: ignore[arg-type]


def test_bad_clearing_and_batch_args() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="clearing_radius"):
        generate_map(64, 0.3, rng, clearing_radius=-1)
    with pytest.raises(ValueError, match="does not fit"):
        generate_map(64, 0.3, rng, clearing_radius=32)
    with pytest.raises(ValueError, match="clearing_radius"):
        generate_map(64, 0.3, rng, clearing_radius=2.5)  # type: ignore[arg-type]
    generate_map(8, 0.3, rng, clearing_radius=3)
    with pytest.raises(ValueError, match="sides"):
        generate_map_shape((64, 7), 0.3, rng, clearing_radius=2)
    with pytest.raises(ValueError, match="count"):
        generate_maps(-1, 64, 0.3, rng, clearing_radius=8)
    with pytest.raises(ValueError, match="shape"):
        generate_maps(3, 64, [0.1, 0.2], rng, clearing_radius=8)
    with pytest.raises(ValueError, match="difficulty"):
        generate_maps(2, 64, [0.1, 2.0], rng, clearing_radius=8)
