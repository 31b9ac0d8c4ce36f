import numpy as np
import pytest

from agents import bitmaps


def _per_robot(obs_map, exp_map, shape, origin, sensed, obstacles):
    """The per-robot loop the batched write must match (clip, assign, OR)."""
    h, w = shape
    p = sensed.shape[-1]
    for i in range(obs_map.shape[0]):
        r0, c0 = (int(v) for v in origin[i])
        ra, rb = max(r0, 0), min(r0 + p, h)
        ca, cb = max(c0, 0), min(c0 + p, w)
        if ra >= rb or ca >= cb:
            continue
        seen = sensed[i, ra - r0 : rb - r0, ca - c0 : cb - c0]
        obst = obstacles[i, ra - r0 : rb - r0, ca - c0 : cb - c0]
        bitmaps.assign_region(obs_map[i], ra, ca, obst, seen)
        bitmaps.or_region(exp_map[i], ra, ca, seen)


@pytest.mark.parametrize("seed", range(16))
def test_write_patches_matches_the_per_robot_regions(seed):
    rng = np.random.default_rng(seed)
    h = int(rng.integers(1, 90))
    w = int(rng.choice([1, 7, 63, 64, 65, 128, 130, 200]))
    n = int(rng.integers(1, 9))
    p = int(rng.choice([1, 5, 61, 70]))
    origin = np.stack([rng.integers(-p - 3, h + 3, n), rng.integers(-p - 3, w + 3, n)], axis=1)
    sensed = rng.random((n, p, p)) < 0.6
    obstacles = rng.random((n, p, p)) < 0.3
    start = rng.random((2, n, h, w)) < 0.3
    obs_a, exp_a = bitmaps.pack(start[0]), bitmaps.pack(start[1])
    obs_b, exp_b = obs_a.copy(), exp_a.copy()
    for _ in range(3):  # the later writes see the earlier ones' bits
        before = obs_a.copy(), exp_a.copy()
        changed = bitmaps.write_patches(obs_a, exp_a, w, origin, sensed, obstacles)
        _per_robot(obs_b, exp_b, (h, w), origin, sensed, obstacles)
        assert np.array_equal(obs_a, obs_b) and np.array_equal(exp_a, exp_b)
        assert np.array_equal(changed[0], np.any((obs_a != before[0]).reshape(n, -1), axis=1))
        assert np.array_equal(changed[1], np.any((exp_a != before[1]).reshape(n, -1), axis=1))
        origin = origin + rng.integers(-2, 3, origin.shape)
        sensed, obstacles = (~sensed, rng.random((n, p, p)) < 0.5) if seed % 2 else (sensed, obstacles)
    pad = ~np.uint64(0) << np.uint64(w % 64) if w % 64 else np.uint64(0)
    assert not np.any(exp_a[..., -1] & pad) and not np.any(obs_a[..., -1] & pad)


def test_write_patches_with_no_robot_or_empty_window():
    maps = np.zeros((0, 4, 1), dtype=np.uint64)
    bitmaps.write_patches(maps, maps.copy(), 10, np.zeros((0, 2), int), np.zeros((0, 3, 3), bool), np.zeros((0, 3, 3), bool))
    one = np.zeros((1, 4, 1), dtype=np.uint64)
    changed = bitmaps.write_patches(one, one, 10, np.array([[50, 50]]), np.ones((1, 3, 3), bool), np.ones((1, 3, 3), bool))
    assert not one.any() and changed.shape == (2, 1) and not changed.any()
