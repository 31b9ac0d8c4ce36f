import math

import numpy as np
import pytest

from sim.sensing import patch_offsets, patch_side, scatter_patches, sense, sensed_mask


def brute_disk(shape, p, radius):
    h, w = shape
    rr, cc = np.mgrid[0:h, 0:w]
    return (cc + 0.5 - p[0]) ** 2 + (rr + 0.5 - p[1]) ** 2 <= radius * radius


def _blocked_reference(grid, robot_cell, target):
    """Independent LOS reference: dense exact-rational sampling of the segment between cell
    centres; a cell blocks if a sample lies strictly inside it, a corner blocks if the segment
    passes through it and both off-segment cells are obstacles."""
    from fractions import Fraction as F

    (r0, c0), (r1, c1) = robot_cell, target
    h, w = grid.shape
    x0, y0 = F(2 * c0 + 1, 2), F(2 * r0 + 1, 2)
    x1, y1 = F(2 * c1 + 1, 2), F(2 * r1 + 1, 2)
    steps = 8 * (abs(r1 - r0) + abs(c1 - c0) + 1)
    for s in range(1, steps):
        t = F(s, steps)
        x, y = x0 + (x1 - x0) * t, y0 + (y1 - y0) * t
        if x.denominator == 1 and y.denominator == 1:  # a lattice corner
            a, b = int(x), int(y)
            if (c1 - c0 > 0) == (r1 - r0 > 0):
                off = [(b - 1, a), (b, a - 1)]
            else:
                off = [(b - 1, a - 1), (b, a)]
            if all(0 <= i < h and 0 <= j < w and grid[i, j] for i, j in off):
                return True
            continue
        if x.denominator == 1 or y.denominator == 1:
            continue  # on an edge: the neighbouring samples decide
        cell = (math.floor(y), math.floor(x))
        if cell in ((r0, c0), (r1, c1)):
            continue
        if 0 <= cell[0] < h and 0 <= cell[1] < w and grid[cell]:
            return True
    return False


def test_patch_shape_and_offsets():
    assert patch_side(30.0) == 61 and patch_side(2.5) == 7 and patch_side(3.0) == 7
    off = patch_offsets(2.0)
    assert off.shape == (5, 5, 2)
    assert off[2, 2].tolist() == [0, 0] and off[0, 4].tolist() == [-2, 2]


@pytest.mark.parametrize("radius", [1.0, 2.0, 2.5, 3.7])
@pytest.mark.parametrize("p", [(5.5, 5.5), (5.0, 5.0), (5.9, 4.1), (5.25, 6.75)])
def test_disk_cells_exactly_centres_within_radius(radius, p):
    grid = np.zeros((12, 12), dtype=bool)
    pos = np.array([p])
    origin, sensed, obst = sense(grid, pos, radius)
    half = math.ceil(radius)
    assert origin.tolist() == [[math.floor(p[1]) - half, math.floor(p[0]) - half]]
    assert sensed.shape == (1, 2 * half + 1, 2 * half + 1)
    full = sensed_mask(grid, pos, radius)[0]
    np.testing.assert_array_equal(full, brute_disk(grid.shape, p, radius))
    assert not obst.any()


def test_exact_radius_boundary_is_included():
    # Robot at a cell centre: the cell 2 to the right has its centre at exactly 2 px.
    _, sensed, _ = sense(np.zeros((9, 9), dtype=bool), np.array([[4.5, 4.5]]), 2.0)
    assert sensed[0, 2, 4] and sensed[0, 2, 0] and sensed[0, 0, 2]
    assert not sensed[0, 0, 0]


def test_map_edges_not_sensed_and_obstacles_gathered():
    grid = np.zeros((6, 8), dtype=bool)
    grid[0, 0] = grid[2, 0] = grid[1, 2] = grid[5, 7] = True
    pos = np.array([[0.5, 0.5], [7.9, 5.9]])
    origin, sensed, obst = sense(grid, pos, 2.0)
    assert origin.tolist() == [[-2, -2], [3, 5]]
    full = scatter_patches(grid.shape, origin, sensed)
    for i in range(2):
        np.testing.assert_array_equal(full[i], brute_disk(grid.shape, pos[i], 2.0))
    # rows/cols of the window outside the map are never sensed
    assert not sensed[0, :2, :].any() and not sensed[0, :, :2].any()
    assert not sensed[1, 3:, :].any() and not sensed[1, :, 3:].any()
    full_obs = scatter_patches(grid.shape, origin, obst)
    np.testing.assert_array_equal(full_obs[0], grid & full[0])
    np.testing.assert_array_equal(full_obs[1], grid & full[1])
    assert full_obs[0, 0, 0] and full_obs[0, 2, 0] and not full_obs[0, 1, 2] and full_obs[1, 5, 7]


def test_disk_sees_through_walls_los_does_not():
    grid = np.zeros((15, 15), dtype=bool)
    grid[2:13, 9] = True  # vertical wall at column 9
    pos = np.array([[7.5, 7.5]])
    disk = sensed_mask(grid, pos, 5.0)[0]
    los = sensed_mask(grid, pos, 5.0, line_of_sight=True)[0]
    assert disk[7, 11] and disk[7, 12]
    assert los[7, 9], "the wall itself is seen"
    assert not los[7, 10] and not los[7, 11] and not los[5, 11]
    assert los[7, 8] and los[3, 7]
    np.testing.assert_array_equal(los[:, :9], disk[:, :9])
    _, _, obst = sense(grid, pos, 5.0, line_of_sight=True)
    assert obst.sum() == (los & grid).sum() > 0


def test_los_diagonal_wall_has_no_gaps_but_single_corner_does_not_block():
    grid = np.zeros((9, 9), dtype=bool)
    for k in range(9):
        grid[k, 8 - k] = True  # anti-diagonal wall, cells touch only at corners
    pos = np.array([[2.5, 2.5]])  # cell (2, 2), the wall passes (2, 6), (3, 5), (4, 4)...
    los = sensed_mask(grid, pos, 6.0, line_of_sight=True)[0]
    assert los[3, 5] and los[4, 4]
    assert not los[5, 5] and not los[6, 6]  # straight behind the corner of (4,5)/(5,4)
    g2 = np.zeros((9, 9), dtype=bool)
    g2[3, 4] = True  # touches the diagonal ray 2,2 -> 4,4 only at a corner
    assert sensed_mask(g2, pos, 6.0, line_of_sight=True)[0, 4, 4]


@pytest.mark.parametrize("seed", [0, 1])
def test_los_matches_brute_force_reference(seed):
    rng = np.random.default_rng(seed)
    grid = rng.random((16, 16)) < 0.25
    radius = 4.5
    pos = rng.uniform(0, 16, size=(4, 2))
    los = sensed_mask(grid, pos, radius, line_of_sight=True)
    disk = sensed_mask(grid, pos, radius)
    for i, p in enumerate(pos):
        rc = (math.floor(p[1]), math.floor(p[0]))
        for r, c in zip(*np.nonzero(disk[i])):
            expect = not _blocked_reference(grid, rc, (r, c))
            assert los[i, r, c] == expect, (i, p, (r, c))
    assert (los <= disk).all()


def test_batch_matches_single_and_random_disk():
    rng = np.random.default_rng(3)
    grid = rng.random((40, 50)) < 0.3
    pos = np.column_stack([rng.uniform(0, 50, 6), rng.uniform(0, 40, 6)])
    o, s, ob = sense(grid, pos, 7.3)
    for i in range(6):
        o1, s1, ob1 = sense(grid, pos[i : i + 1], 7.3)
        np.testing.assert_array_equal(o[i], o1[0])
        np.testing.assert_array_equal(s[i], s1[0])
        np.testing.assert_array_equal(ob[i], ob1[0])
    full = scatter_patches(grid.shape, o, s)
    for i in range(6):
        np.testing.assert_array_equal(full[i], brute_disk(grid.shape, pos[i], 7.3))


def test_paper_radius_los_runs():
    grid = np.zeros((128, 128), dtype=bool)
    grid[60:70, 60:70] = True
    pos = np.array([[30.5, 64.5], [100.2, 20.7]])
    o, s, ob = sense(grid, pos, 30.0, line_of_sight=True)
    assert s.shape == (2, 61, 61)
    full = scatter_patches(grid.shape, o, s)
    assert full[0, 64, 59] and full[0, 64, 60] and not full[0, 64, 61]


def test_rejects_non_finite_positions():
    with pytest.raises(ValueError):
        sense(np.zeros((4, 4), dtype=bool), np.array([[np.nan, 1.0]]), 1.0)


# ---------------------------------------------------------------- other robots, imperfect sensors

from dataclasses import replace as _replace  # noqa: E402

from sim.config import WorldConfig  # noqa: E402
from sim.sensing import cell_uniforms, check_rate, corrupt, observe, sense_robots  # noqa: E402


def test_sensed_robots_are_the_ground_truth_within_rs():
    # robot 0 at the origin of a cluster: 1 at exactly Rs (seen), 2 just beyond, 3 close, 4 far
    pos = np.array([[50.0, 50.0], [80.0, 50.0], [50.0, 80.0001], [55.5, 47.25], [200.0, 10.0]])
    vel = np.array([[1.0, 0.0], [0.0, -2.0], [3.0, 3.0], [-1.5, 0.25], [0.0, 0.0]])
    ids, rpos, rvel = sense_robots(pos, vel, 30.0)
    d = np.hypot(*(pos[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
    for i in range(len(pos)):
        want = [j for j in range(len(pos)) if j != i and d[i, j] <= 30.0]
        k = len(want)
        assert ids[i, :k].tolist() == want and (ids[i, k:] == -1).all()
        assert np.array_equal(rpos[i, :k], pos[want]) and np.array_equal(rvel[i, :k], vel[want])
        assert (rpos[i, k:] == 0).all() and (rvel[i, k:] == 0).all()
    assert ids[0].tolist()[:2] == [1, 3] and 2 not in ids[0]
    assert ids.shape[1] == 2  # the widest row: robots 0 and 3 see two each


def test_robots_behind_a_wall_are_seen_only_without_line_of_sight():
    grid = np.zeros((64, 64), bool)
    grid[10:50, 30] = True  # a wall between x = 20 and x = 40
    pos = np.array([[20.5, 30.5], [40.5, 30.5], [20.5, 45.5]])
    vel = np.zeros_like(pos)
    ids, _, _ = sense_robots(pos, vel, 30.0)
    assert ids[0].tolist() == [1, 2]
    ids, _, _ = sense_robots(pos, vel, 30.0, grid, line_of_sight=True)
    assert ids[0].tolist() == [2] and ids[1].tolist() == [-1]  # 0 <-> 1 blocked; 0 and 2 share the west side
    assert ids[2].tolist() == [0]


def test_sensed_robots_with_line_of_sight_agree_with_the_cells_visible():
    rng = np.random.default_rng(4)
    grid = rng.random((80, 80)) < 0.15
    pos = rng.uniform(5, 75, (12, 2))
    ids, _, _ = sense_robots(pos, np.zeros_like(pos), 30.0, grid, line_of_sight=True)
    for i in range(len(pos)):
        for j in range(len(pos)):
            if i == j or np.hypot(*(pos[i] - pos[j])) > 30.0:
                continue
            ci, cj = np.floor(pos[i][::-1]).astype(int), np.floor(pos[j][::-1]).astype(int)
            visible = not _blocked_reference(grid, tuple(ci), tuple(cj))
            assert (j in ids[i]) == visible, (i, j)


def test_rates_must_lie_in_zero_one():
    assert check_rate("x", 0.0) == 0.0 and check_rate("x", 0.5) == 0.5
    for bad in (1.0, -0.01, float("nan"), 2):
        with pytest.raises(ValueError, match="x must be a rate in"):
            check_rate("x", bad)


def _noise_world(fp, fn, **kw):
    return _replace(WorldConfig(), sensor_fp=fp, sensor_fn=fn, **kw)


def test_exact_sensors_draw_nothing_and_equal_sense():
    rng = np.random.default_rng(1)
    grid = rng.random((120, 120)) < 0.3
    pos = rng.uniform(0, 120, (6, 2))
    vel = rng.normal(0, 2, (6, 2))
    origin, sensed, obst = sense(grid, pos, 30.0)
    # no noise stream given: exact sensors need none, so nothing can have been drawn
    got = observe(grid, pos, vel, _noise_world(0.0, 0.0, robot_sensing=False), tick=7, noise=None)
    assert np.array_equal(got.origin, origin) and np.array_equal(got.sensed, sensed) and np.array_equal(got.obstacles, obst)
    assert got.robots is None
    with pytest.raises(ValueError, match="noise stream"):
        observe(grid, pos, vel, _noise_world(0.1, 0.0), tick=7, noise=None)


def test_misreads_are_seeded_per_robot_and_tick():
    seq = np.random.SeedSequence(11).spawn(4)[3]
    a = cell_uniforms(seq, np.array([0, 1, 2]), 5, 9)
    assert np.array_equal(a, cell_uniforms(seq, np.array([0, 1, 2]), 5, 9))   # same seed, same draws
    assert np.array_equal(a[2], cell_uniforms(seq, np.array([2]), 5, 9)[0])   # a robot alone draws the same
    assert not np.array_equal(a, cell_uniforms(seq, np.array([0, 1, 2]), 6, 9))  # another tick, other draws
    assert not np.array_equal(a[0], a[1])


def test_measured_flip_rates_are_near_the_configured_ones():
    rng = np.random.default_rng(2)
    grid = rng.random((400, 400)) < 0.4
    pos = np.stack(np.meshgrid(np.arange(30.5, 380, 45.0), np.arange(30.5, 380, 45.0)), -1).reshape(-1, 2)  # 64 robots
    seq = np.random.SeedSequence(3)
    fp, fn = 0.05, 0.2
    truth = sense(grid, pos, 30.0)
    flips = np.zeros(2)
    totals = np.zeros(2)
    for tick in range(3):
        got = observe(grid, pos, np.zeros_like(pos), _noise_world(fp, fn, robot_sensing=False), tick, seq)
        assert not (got.obstacles & ~truth[1]).any()  # only sensed cells are ever reported
        free, obst = truth[1] & ~truth[2], truth[2]
        flips += [(got.obstacles & free).sum(), (~got.obstacles & obst).sum()]
        totals += [free.sum(), obst.sum()]
    rate = flips / totals  # about 5e5 free and 3e5 obstacle samples: 4 sigma is < 0.0015
    assert abs(rate[0] - fp) < 0.002 and abs(rate[1] - fn) < 0.004
    again = observe(grid, pos, np.zeros_like(pos), _noise_world(fp, fn, robot_sensing=False), 2, seq)
    assert np.array_equal(again.obstacles, got.obstacles)


def test_corrupt_flips_only_sensed_cells():
    obst = np.array([[[True, False, True, False]]])
    sensed = np.array([[[True, True, False, False]]])
    u = np.zeros((1, 1, 4))  # every draw below any positive rate
    assert corrupt(obst & sensed, sensed, u, 0.5, 0.5).tolist() == [[[False, True, False, False]]]
    assert corrupt(obst & sensed, sensed, u, 0.0, 0.0).tolist() == [[[True, False, False, False]]]
