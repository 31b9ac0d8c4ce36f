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
