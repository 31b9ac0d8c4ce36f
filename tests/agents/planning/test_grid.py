"""Frontiers, configuration space and grid paths (agents.planning.grid / path)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from agents.planning.costfield import CostField
from agents.planning.grid import (
    GridParams,
    block_offsets,
    build_plan_grid,
    find_frontiers,
    frontier_mask,
    snap_targets,
)
from agents.planning.local import segment_cells
from agents.planning.path import Polyline, corner_speeds, shortcut_path
from sim.kinematics import forbidden_grid


def clearance(obstacles: np.ndarray) -> np.ndarray:
    """Centre distance of every cell to the nearest obstacle or outside cell."""
    return ndimage.distance_transform_edt(~np.pad(obstacles, 1, constant_values=True))[1:-1, 1:-1]


def path_cells(path: np.ndarray) -> np.ndarray:
    """Cells (k, 2) visited by a polyline, sampled every 0.1 px."""
    cells = [segment_cells(a, b[None, :], 0.1)[0] for a, b in zip(path[:-1], path[1:])]
    return np.concatenate(cells) if cells else np.floor(path[:, ::-1]).astype(np.int64)


# ---------------------------------------------------------------------- frontiers
def test_frontier_mask_hand_made() -> None:
    explored = np.zeros((6, 6), dtype=bool)
    explored[:, :3] = True
    obstacles = np.zeros((6, 6), dtype=bool)
    obstacles[2, 2] = True  # an obstacle on the boundary is never a frontier
    f = frontier_mask(explored, obstacles)
    expected = np.zeros((6, 6), dtype=bool)
    expected[:, 2] = True
    expected[2, 2] = False
    assert np.array_equal(f, expected)


def test_frontier_connectivity_4_vs_8() -> None:
    explored = np.ones((5, 5), dtype=bool)
    explored[0, 0] = False  # only diagonal contact with cell (1, 1)
    f8 = frontier_mask(explored, np.zeros((5, 5), bool), connectivity=8)
    f4 = frontier_mask(explored, np.zeros((5, 5), bool), connectivity=4)
    assert f8[1, 1] and not f4[1, 1]
    assert f4[0, 1] and f4[1, 0] and f4.sum() == 2 and f8.sum() == 3
    with pytest.raises(ValueError):
        frontier_mask(explored, explored, connectivity=6)


def test_map_edge_is_not_unexplored() -> None:
    explored = np.ones((8, 8), dtype=bool)
    assert not frontier_mask(explored, np.zeros((8, 8), bool)).any()


def test_find_frontiers_clusters_and_tiles() -> None:
    explored = np.zeros((100, 100), dtype=bool)
    explored[:, :50] = True  # a 100-cell frontier along column 49
    explored[90:, 60:] = True  # a second, separate explored patch
    fr = find_frontiers(explored, np.zeros_like(explored), segment_size=30)
    long_seg = fr.segment[fr.cells[:, 1] == 49]
    assert np.unique(long_seg).size == 4  # rows 0-29, 30-59, 60-89, 90-99
    assert fr.size.sum() == fr.cells.shape[0]
    # Segment of rows 0..29 along column 49: centroid (49.5, 15.0).
    first = fr.segment[(fr.cells[:, 1] == 49) & (fr.cells[:, 0] == 0)][0]
    assert np.allclose(fr.centroid[first], [49.5, 15.0])


def test_snap_targets_picks_ok_cell_nearest_centroid() -> None:
    explored = np.zeros((40, 40), dtype=bool)
    explored[:, :20] = True
    fr = find_frontiers(explored, np.zeros_like(explored), segment_size=100)
    assert fr.count == 1
    ok = fr.cells[:, 0] >= 30  # only rows 30..39 usable
    snapped = snap_targets(fr, ok)
    assert tuple(fr.cells[snapped[0]]) == (30, 19)
    assert snap_targets(fr, np.zeros(fr.cells.shape[0], bool))[0] == -1


# ---------------------------------------------------------------------- c-space
def test_block_offsets_hand_computed() -> None:
    assert len(block_offsets(1.5, 1)) == 9
    offs = {tuple(o) for o in block_offsets(4.5, 2)}
    # Block gaps for |d| = 0, 1, 2, 3 at scale 2: 0, 1, 3, 5 px.
    assert (2, 2) in offs and (2, 1) in offs and (3, 0) not in offs


def test_scale_1_cspace_equals_world_forbidden_grid() -> None:
    rng = np.random.default_rng(0)
    obs = ndimage.gaussian_filter(rng.random((64, 64)), 3) > 0.6
    params = GridParams(scale=1, safety_margin=1.5)
    grid = build_plan_grid(obs, params)
    assert np.array_equal(grid.blocked, forbidden_grid(obs, params.inflation))


@pytest.mark.parametrize("size", [64, 66])
def test_coarse_cspace_is_conservative(size: int) -> None:
    rng = np.random.default_rng(1)
    obs = ndimage.gaussian_filter(rng.random((size, size)), 3) > 0.6
    params = GridParams(scale=2)
    grid = build_plan_grid(obs, params)
    fine_blocked = np.kron(grid.blocked, np.ones((2, 2), bool))[:size, :size]
    assert np.all(fine_blocked[forbidden_grid(obs, params.inflation)])
    assert np.isinf(grid.cost[grid.blocked]).all() and np.isfinite(grid.cost[~grid.blocked]).all()


def test_auto_scale() -> None:
    p = GridParams()
    assert p.scale_for((256, 256)) == 1 and p.scale_for((512, 512)) == 2 and p.scale_for((128, 128)) == 1


# ---------------------------------------------------------------------- paths
def wall_map(gap: bool) -> np.ndarray:
    g = np.zeros((80, 80), dtype=bool)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = True
    g[:, 38:42] = True
    if gap:
        g[60:72, 38:42] = False
    return g


@pytest.mark.parametrize("scale", [1, 2])
def test_path_through_gap_avoids_inflated_obstacles(scale: int) -> None:
    g = wall_map(gap=True)
    params = GridParams(scale=scale)
    grid = build_plan_grid(g, params)
    start, goal = np.array([15.5, 15.5]), np.array([65.5, 15.5])
    field = CostField(grid, start)
    block = grid.block_of(goal)
    path = field.path_to(block, goal)
    assert path is not None
    assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
    short = shortcut_path(path, grid)
    assert short.shape[0] < path.shape[0]
    clear = clearance(g)
    for p in (path, short):
        cells = path_cells(p)
        assert clear[cells[:, 0], cells[:, 1]].min() > params.inflation
        assert cells[:, 0].max() >= 60  # went through the gap
    # The path cost is at least the straight-line detour through the gap.
    assert field.cost_at(goal[None, :])[0] >= 2 * np.hypot(25, 50) - 5


def test_no_path_without_gap() -> None:
    grid = build_plan_grid(wall_map(gap=False), GridParams(scale=1))
    field = CostField(grid, np.array([15.5, 15.5]))
    goal_block = grid.block_of(np.array([65.5, 15.5]))
    assert np.isinf(field.cost_at_blocks(goal_block[None, :])[0])
    assert field.path_to(goal_block) is None


def test_unknown_space_is_free_for_planning() -> None:
    grid = build_plan_grid(np.zeros((40, 40), bool), GridParams(scale=1))
    field = CostField(grid, np.array([10.5, 10.5]))
    assert np.isfinite(field.cost_at(np.array([[30.5, 30.5]])))[0]


def test_no_corner_cutting_around_l_obstacle() -> None:
    g = np.zeros((60, 60), dtype=bool)
    g[20:40, 30:34] = True
    g[36:40, 10:34] = True
    params = GridParams(scale=2)
    grid = build_plan_grid(g, params)
    start, goal = np.array([20.5, 30.5]), np.array([45.5, 50.5])
    field = CostField(grid, start)
    path = shortcut_path(field.path_to(grid.block_of(goal), goal), grid)
    cells = path_cells(path)
    assert clearance(g)[cells[:, 0], cells[:, 1]].min() > params.inflation


def test_start_next_to_obstacle_escapes() -> None:
    g = np.zeros((40, 40), dtype=bool)
    g[:, 20] = True
    grid = build_plan_grid(g, GridParams(scale=1))
    start = np.array([18.5, 10.5])  # 2 px from the wall: inside the inflated obstacle
    field = CostField(grid, start)
    assert field.ok and not np.array_equal(field.start_block, grid.block_of(start))
    assert np.isfinite(field.cost_at(np.array([[5.5, 30.5]])))[0]


def test_early_termination_and_bound() -> None:
    grid = build_plan_grid(np.zeros((64, 64), bool), GridParams(scale=1))
    ends = np.array([[10, 12], [50, 50]])
    field = CostField(grid, np.array([10.5, 10.5]), ends, find_all_ends=False)
    c = field.cost_at_blocks(ends)
    assert np.isfinite(c[0]) and np.isinf(c[1])
    assert c[0] == pytest.approx(2.0)
    bounded = CostField(grid, np.array([10.5, 10.5]), max_nodes=200)
    assert bounded.bounded and 150 <= np.isfinite(bounded.cum).sum() <= 260


def test_polyline_projection_and_corner_speeds() -> None:
    line = Polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 10.0, 2.5, 1.0)
    assert line.length == pytest.approx(20.0)
    assert line.advance(np.array([4.0, 1.0])) == pytest.approx(1.0)
    assert line.s == pytest.approx(4.0)
    assert np.allclose(line.points_at(np.array([15.0])), [[10.0, 5.0]])
    v = corner_speeds(line.vertices, 10.0, 2.5, 1.0)
    assert v[0] == 10.0 and v[1] == pytest.approx(2.5) and v[2] == 0.0
    # Near the 90-degree corner the profile asks for low speed, far from it full speed.
    assert line.speed_limit(3.0, 30.0, 3.0, 1.5) < 6.0


def test_cropped_frontier_search_equals_full_map_search() -> None:
    from agents.planning.grid import frontier_mask as fm

    rng = np.random.default_rng(3)
    explored = np.zeros((90, 120), dtype=bool)
    explored[20:60, 30:100] = ndimage.gaussian_filter(rng.random((40, 70)), 2) > 0.45
    explored[0:5, 0:10] = True  # touches the map edge
    obstacles = rng.random((90, 120)) < 0.05
    fr = find_frontiers(explored, obstacles, segment_size=30)
    full = fm(explored, obstacles)
    got = np.zeros_like(full)
    got[fr.cells[:, 0], fr.cells[:, 1]] = True
    assert np.array_equal(got, full)
    labels, _ = ndimage.label(full, structure=np.ones((3, 3), bool))
    # Segments never mix clusters.
    for s in range(fr.count):
        assert np.unique(labels[fr.cells[fr.segment == s, 0], fr.cells[fr.segment == s, 1]]).size == 1
