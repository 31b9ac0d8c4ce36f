import numpy as np
import pytest

from sim import kinematics
from sim.config import WorldConfig
from sim.kinematics import RobotState, clip_norm, forbidden_grid, in_forbidden, largest_component, spawn, step

CFG = WorldConfig(size=64, clearing_radius=12)


def open_map(h=64, w=64):
    return np.zeros((h, w), dtype=bool)


def test_clip_norm_keeps_direction_and_short_vectors():
    v = np.array([[3.0, 4.0], [0.3, 0.4], [-6.0, 8.0], [0.0, 0.0], [0.0, -7.0]])
    out = clip_norm(v, 5.0)
    np.testing.assert_allclose(out[0], [3.0, 4.0])
    np.testing.assert_allclose(out[1], [0.3, 0.4])
    np.testing.assert_allclose(out[2], [-3.0, 4.0])
    np.testing.assert_allclose(out[3], [0.0, 0.0])
    np.testing.assert_allclose(out[4], [0.0, -5.0])
    # direction kept: cross product zero, same sign
    assert np.all(np.abs(out[:, 0] * v[:, 1] - out[:, 1] * v[:, 0]) < 1e-12)
    assert np.all((out * v).sum(1) >= 0)


def test_clip_norm_rejects_non_finite():
    out = clip_norm(np.array([[np.nan, 1.0], [np.inf, 0.0], [1.0, 1.0]]), 5.0)
    np.testing.assert_array_equal(out, [[0, 0], [0, 0], [1, 1]])


def test_step_semi_implicit_euler_and_limits():
    rng = np.random.default_rng(0)
    state = RobotState.at_rest(np.array([[32.5, 32.5]]))
    grid = open_map()
    forb = forbidden_grid(grid, CFG.collision_radius)
    r = step(state, np.array([[100.0, 0.0]]), grid, CFG, forb)
    # a clipped to 5 -> v = 0.5, p += 0.05
    np.testing.assert_allclose(r.state.vel, [[0.5, 0.0]])
    np.testing.assert_allclose(r.state.pos, [[32.55, 32.5]])
    np.testing.assert_allclose(r.moved, [0.05])
    s = RobotState.at_rest(np.array([[32.5, 32.5], [20.5, 40.5]]))
    for _ in range(200):
        a = rng.normal(0, 50, size=(2, 2))
        res = step(s, a, grid, CFG, forb)
        speed = np.hypot(*res.state.vel.T)
        assert np.all(speed <= CFG.max_velocity * (1 + 1e-12))
        dv = np.hypot(*(res.state.vel - s.vel).T)
        free = ~(res.obstacle_hit | res.robot_hit)
        assert np.all(dv[free] <= CFG.max_acceleration * CFG.dt * (1 + 1e-9))
        s = res.state
    assert np.all(np.isfinite(s.distance)) and np.all(s.distance > 0)


def test_nan_command_counts_as_zero():
    s = RobotState(pos=np.array([[32.5, 32.5]]), vel=np.array([[1.0, 0.0]]))
    r = step(s, np.array([[np.nan, 0.0]]), open_map(), CFG)
    assert r.rejected.tolist() == [True]
    assert r.state.rejected_commands.tolist() == [1]
    np.testing.assert_allclose(r.state.vel, [[1.0, 0.0]])  # no acceleration applied


def test_forbidden_grid_dilation_and_border():
    grid = open_map(20, 20)
    grid[10, 10] = True
    f = forbidden_grid(grid, 3.0)
    assert f[10, 13] and f[10, 7] and f[13, 10] and not f[10, 14]
    assert f[12, 12] and not f[13, 13]  # sqrt(8) <= 3 < sqrt(18)
    # outside the map is an obstacle: rows/cols 0..2 forbidden, 3 free
    assert f[2, 5] and not f[3, 5] and f[5, 17] and not f[5, 16]
    assert in_forbidden(f, np.array([[-0.5, 5.0], [5.5, 25.0], [5.5, 5.5], [np.nan, 5.0]])).tolist() == [
        True, True, False, True,
    ]


def test_obstacle_collision_stops_and_counts():
    grid = open_map()
    grid[:, 40] = True  # wall at column 40: cols 37..43 forbidden
    forb = forbidden_grid(grid, CFG.collision_radius)
    s = RobotState(pos=np.array([[36.95, 30.5], [20.5, 30.5]]), vel=np.array([[10.0, 0.0], [10.0, 0.0]]))
    r = step(s, np.array([[5.0, 0.0], [5.0, 0.0]]), grid, CFG, forb)
    assert r.obstacle_hit.tolist() == [True, False]
    assert r.robot_hit.tolist() == [False, False]
    np.testing.assert_array_equal(r.state.pos[0], [36.95, 30.5])
    np.testing.assert_array_equal(r.state.vel[0], [0.0, 0.0])
    assert r.moved[0] == 0.0 and r.moved[1] > 0
    assert r.state.obstacle_collisions.tolist() == [1, 0]


def test_robot_collision_both_stop_and_chain():
    grid = open_map()
    forb = forbidden_grid(grid, CFG.collision_radius)
    # 0 and 1 approach head on and end closer than 6 px; 2 follows 1 closely and, once 1 stops,
    # would end within 6 px of 1's old position: it stops too.  3 is far and unaffected.
    pos = np.array([[20.0, 30.0], [26.05, 30.0], [32.1, 30.0], [20.0, 50.0]])
    vel = np.array([[1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0], [1.0, 0.0]])
    s = RobotState(pos=pos, vel=vel)
    r = step(s, np.zeros((4, 2)), grid, CFG, forb)
    assert r.robot_hit.tolist() == [True, True, True, False]
    np.testing.assert_array_equal(r.state.pos[:3], pos[:3])
    np.testing.assert_array_equal(r.state.vel[:3], 0.0)
    np.testing.assert_allclose(r.state.pos[3], [20.1, 50.0])
    assert r.state.robot_collisions.tolist() == [1, 1, 1, 0]
    assert r.state.obstacle_collisions.tolist() == [0, 0, 0, 0]


def test_robot_moving_into_stationary_robot():
    grid = open_map()
    s = RobotState(pos=np.array([[20.0, 30.0], [26.05, 30.0]]), vel=np.array([[1.0, 0.0], [0.0, 0.0]]))
    r = step(s, np.zeros((2, 2)), grid, CFG)
    assert r.robot_hit.tolist() == [True, True]
    np.testing.assert_array_equal(r.state.pos, s.pos)


def test_stationary_too_close_pair_is_not_a_collision():
    s = RobotState.at_rest(np.array([[20.0, 30.0], [22.0, 30.0]]))
    r = step(s, np.zeros((2, 2)), open_map(), CFG)
    assert not r.robot_hit.any()


def test_spawn_in_clearing_non_overlapping_deterministic():
    cfg = WorldConfig(size=128)  # the default clearing radius, 32 px
    grid = open_map(128, 128)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    forb = forbidden_grid(grid, cfg.collision_radius)
    a = spawn(20, grid, cfg, np.random.default_rng(7))
    b = spawn(20, grid, cfg, np.random.default_rng(7))
    c = spawn(20, grid, cfg, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (20, 2)
    d = np.hypot(*(a[:, None] - a[None]).transpose(2, 0, 1))
    d[np.eye(20, dtype=bool)] = np.inf
    assert d.min() >= 2 * cfg.collision_radius + 1.0
    assert np.all(np.hypot(*(a - 64.0).T) <= cfg.clearing_radius)
    assert not in_forbidden(forb, a).any()


def test_spawn_avoids_obstacles_in_clearing():
    grid = open_map()
    grid[20:44, 30:34] = True  # a pillar through the centre
    forb = forbidden_grid(grid, CFG.collision_radius)
    p = spawn(5, grid, CFG, np.random.default_rng(1), centre=np.array([20.0, 32.0]))
    assert not in_forbidden(forb, p).any()


def test_spawn_blocked_centre_falls_back_to_largest_component():
    grid = open_map()
    grid[:, 20:44] = True  # centre blocked; free strips left (cols 0..19) and right (44..63)
    grid[:, 60:] = True  # right strip narrower
    forb = forbidden_grid(grid, CFG.collision_radius)
    p = spawn(4, grid, CFG, np.random.default_rng(2))
    assert not in_forbidden(forb, p).any()
    assert np.all(p[:, 0] < 20)


def test_spawn_errors():
    grid = open_map()
    with pytest.raises(ValueError, match="cannot spawn"):
        spawn(200, grid, CFG, np.random.default_rng(0))
    tiny = WorldConfig(size=64, clearing_radius=4)
    with pytest.raises(ValueError, match="cannot spawn"):
        spawn(6, grid, tiny, np.random.default_rng(0), max_rounds=20)
    with pytest.raises(ValueError, match="no cell"):
        spawn(1, np.ones((10, 10), dtype=bool), CFG, np.random.default_rng(0))
    assert spawn(0, grid, CFG, np.random.default_rng(0)).shape == (0, 2)


def test_largest_component_is_4_connected_and_refuses_an_empty_mask():
    allowed = np.zeros((6, 6), dtype=bool)
    allowed[0, 0:2] = True  # 2 cells
    allowed[2:5, 3:6] = True  # 9 cells
    allowed[1, 2] = True  # touches the first block only diagonally
    comp = largest_component(allowed)
    assert comp.sum() == 9 and comp[2:5, 3:6].all()
    with pytest.raises(ValueError, match="no cell where a robot fits"):
        largest_component(np.zeros((4, 4), dtype=bool))


def _all_pairs_conflicts(old, new, stopped, min_dist):
    """The rule of step 5 over every pair, every round (what the candidate pairs must match)."""
    n = old.shape[0]
    stopped = stopped.copy()
    hit = np.zeros(n, dtype=bool)
    upper = np.triu(np.ones((n, n), dtype=bool), k=1)
    changed = np.any(new != old, axis=1)
    for _ in range(n + 1):
        p = np.where(stopped[:, None], old, new)
        moving = changed & ~stopped
        d = p[:, None, :] - p[None, :, :]
        close = (d[..., 0] ** 2 + d[..., 1] ** 2) < min_dist * min_dist
        conflict = close & upper & (moving[:, None] | moving[None, :])
        if not conflict.any():
            break
        involved = conflict.any(axis=0) | conflict.any(axis=1)
        hit |= involved
        stopped |= involved
    return hit, stopped


@pytest.mark.parametrize("seed", range(40))
def test_robot_conflicts_on_candidate_pairs_match_all_pairs(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 120))
    spread = float(rng.choice([5.0, 20.0, 60.0, 300.0]))  # from one dense cluster to sparse
    old = rng.random((n, 2)) * spread
    if seed % 5 == 0:
        old = np.round(old)  # many exact ties in x and in distance
    step = rng.normal(0.0, float(rng.choice([0.3, 1.0, 3.0])), (n, 2)) * (rng.random((n, 1)) < 0.8)
    new = old + step
    min_dist = float(rng.choice([1.0, 2.0, 7.0]))
    stopped = rng.random(n) < 0.1
    hit, stop = kinematics._robot_conflicts(old, new, stopped, min_dist)
    ref_hit, ref_stop = _all_pairs_conflicts(old, new, stopped, min_dist)
    assert np.array_equal(hit, ref_hit) and np.array_equal(stop, ref_stop)
