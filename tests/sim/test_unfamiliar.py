"""sim.unfamiliar: handcrafted geometric maps, their clearing and connectivity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from sim.mapgen import clearing_mask
from sim.unfamiliar import (
    UNFAMILIAR_KINDS,
    _disc,
    _rect,
    _ring,
    _stamp,
    _triangle,
    random_unfamiliar_map,
    reachable_free,
    unfamiliar_map,
)


@pytest.mark.parametrize("kind", UNFAMILIAR_KINDS)
def test_kind_structure(kind: str) -> None:
    for seed, (size, c) in enumerate([(256, 16), (512, 32)]):
        m = unfamiliar_map(kind, size, np.random.default_rng(seed), clearing_radius=c)
        assert m.shape == (size, size) and m.dtype == np.bool_
        assert m[0].all() and m[-1].all() and m[:, 0].all() and m[:, -1].all()
        assert not m[clearing_mask(m.shape, c)].any()
        assert 0.05 < m.mean() < 0.45
        # Unreachable pockets were filled: the free space is one 4-connected region,
        # and a radius-3 robot from the centre covers nearly all of it.
        assert ndimage.label(~m)[1] == 1
        assert reachable_free(m, 3).sum() >= 0.9 * (~m).sum()


def test_border_thickness_varies() -> None:
    rng = np.random.default_rng(0)
    widths = set()
    for _ in range(10):
        m = unfamiliar_map("rectangles", 256, rng, clearing_radius=16)
        row = m[m.shape[0] // 2]
        widths.add(int(np.argmin(row)) if not row.all() else m.shape[1])
    assert len(widths) >= 3 and min(widths) >= 1


@pytest.mark.parametrize("kind", UNFAMILIAR_KINDS)
def test_determinism_and_seed_dependence(kind: str) -> None:
    a = unfamiliar_map(kind, 128, np.random.default_rng(5), clearing_radius=8)
    b = unfamiliar_map(kind, 128, np.random.default_rng(5), clearing_radius=8)
    c = unfamiliar_map(kind, 128, np.random.default_rng(6), clearing_radius=8)
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()


def test_random_kind_and_global_state() -> None:
    np.random.seed(1)
    before = np.random.get_state()[1].copy()
    a = random_unfamiliar_map(128, np.random.default_rng(3), clearing_radius=8)
    b = random_unfamiliar_map(128, np.random.default_rng(3), clearing_radius=8)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_strict_connectivity_keeps_best_draw() -> None:
    m = unfamiliar_map("circles", 128, np.random.default_rng(2), clearing_radius=8, min_connected=1.0, max_tries=2)
    assert ndimage.label(~m)[1] == 1


def test_reachable_free_closes_narrow_gaps() -> None:
    grid = np.zeros((64, 64), bool)
    grid[:, 40:42] = True  # a wall with a 3-px gap, narrower than a radius-3 robot
    grid[30:33, 40:42] = False
    reach = reachable_free(grid, 3)
    assert reach[32, 10] and not reach[32, 55]
    assert reachable_free(grid, 1)[32, 55]  # a radius-1 robot fits through


def _area(pred, reach: float) -> int:  # type: ignore[no-untyped-def]
    grid = np.zeros((200, 200), bool)
    _stamp(grid, 100.0, 100.0, reach, pred)
    return int(grid.sum())


def test_rasterised_areas() -> None:
    assert abs(_area(_disc(30.0), 30.0) - math.pi * 900) < 0.02 * math.pi * 900
    assert abs(_area(_rect(40.0, 10.0, 0.7), 45.0) - 4 * 400) < 0.05 * 1600
    v = np.array([[-40.0, -30.0], [50.0, -10.0], [0.0, 45.0]])
    (ax, ay), (bx, by) = v[1] - v[0], v[2] - v[0]
    tri = 0.5 * abs(ax * by - ay * bx)
    assert abs(_area(_triangle(v), 60.0) - tri) < 0.03 * tri
    ring = _area(_ring(40.0, 5.0, np.array([0.0]), np.array([0.5])), 40.0)
    full = math.pi * (40.0**2 - 35.0**2)
    assert abs(ring - full * (1 - 1.0 / (2 * math.pi))) < 0.06 * full


def test_stamp_clips_at_edges() -> None:
    grid = np.zeros((50, 50), bool)
    _stamp(grid, 0.0, 0.0, 10.0, _disc(10.0))
    assert grid[0, 0] and grid.sum() == pytest.approx(math.pi * 100 / 4, rel=0.1)
    _stamp(grid, -100.0, -100.0, 5.0, _disc(5.0))  # fully outside: no-op


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(kind="hexagons", size=128), "unknown"),
        (dict(kind="circles", size=16), "size"),
        (dict(kind="circles", size=128.0), "size"),
        (dict(kind="circles", size=128, clearing_radius=-1), "clearing_radius"),
        (dict(kind="circles", size=128, clearing_radius=60), "does not fit"),
        (dict(kind="circles", size=128, passage_radius=-2), "passage_radius"),
        (dict(kind="circles", size=128, min_connected=1.5), "min_connected"),
    ],
)
def test_bad_input(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        unfamiliar_map(rng=np.random.default_rng(0), **kwargs)
