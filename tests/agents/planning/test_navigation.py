"""PathNavigator: reaching waypoints safely, replanning, stuck reports, robot avoidance."""

from __future__ import annotations

import numpy as np

from agents.planning.avoidance import held_positions
from agents.planning.local import braking_positions
from agents.planning.navigation import NavParams, PathNavigator
from sim import kinematics
from sim.config import WorldConfig

from .sim_loop import drive, generated_spots, make_view, row_view

CFG = WorldConfig(size=96)


def box(size: int = 96) -> np.ndarray:
    g = np.zeros((size, size), dtype=bool)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = True
    return g


def l_corridor() -> np.ndarray:
    """A 20 px wide corridor going right, then down."""
    g = np.ones((96, 96), dtype=bool)
    g[10:30, 10:80] = False
    g[10:86, 60:80] = False
    return g


def test_kinematics_mirrors_the_world() -> None:
    state = kinematics.RobotState(pos=np.array([[20.0, 20.0]]), vel=np.array([[6.0, -3.0]]))
    cmd = np.array([[[-4.0, 8.0]]])
    held = held_positions(state.pos, state.vel, cmd, 5.0, 0.1, 12)[0, 0]
    brake = braking_positions(state.pos, state.vel, cmd, 10.0, 5.0, 0.1, 30)[0, 0]
    s = state
    for k in range(12):
        s = kinematics.step(s, (cmd[0] - s.vel) / 0.1, box(), CFG).state
        assert np.allclose(s.pos[0], held[k])
    s = kinematics.step(state, (cmd[0] - state.vel) / 0.1, box(), CFG).state
    assert np.allclose(s.pos[0], brake[0])
    for k in range(1, 30):
        s = kinematics.step(s, -s.vel / 0.1, box(), CFG).state
        assert np.allclose(s.pos[0], brake[k])


def test_reaches_waypoint_round_a_corner_without_collision() -> None:
    g = l_corridor()
    nav = PathNavigator(NavParams.from_world(CFG))
    res = drive(g, np.array([[15.5, 20.5]]), np.array([[70.5, 80.5]]), nav, 400, CFG)
    assert res.obstacle_collisions == 0
    final = res.positions[-1, 0]
    assert np.hypot(*(final - [70.5, 80.5])) <= nav.params.goal_tolerance + 0.5
    assert not res.stuck.any()
    # It does not crawl: the 110 px path takes well under 400 ticks.
    arrived = np.flatnonzero(np.hypot(*(res.positions[:, 0] - [70.5, 80.5]).T) < 2.0)
    assert arrived.size and arrived[0] < 250


def test_replans_on_new_target() -> None:
    g = box()
    nav = PathNavigator(NavParams.from_world(CFG))
    nav.reset(np.arange(1), 0)
    obs = g[None].copy()
    exp = np.ones_like(obs)
    from agents.types import PeerMemory

    view = make_view(0, np.array([[20.5, 20.5]]), np.zeros((1, 2)), obs, exp, obs, exp, PeerMemory.empty(1, 1))
    nav.accelerate(view, np.array([[70.5, 20.5]]), np.array([True]))
    first = nav.path_of(0)
    assert nav.plans == 1 and np.allclose(first[-1], [70.5, 20.5])
    view.tick = 1
    nav.accelerate(view, np.array([[70.5, 20.5]]), np.array([False]))
    assert nav.plans == 1  # same target: no new search
    view.tick = 2
    nav.accelerate(view, np.array([[20.5, 70.5]]), np.array([True]))
    assert nav.plans == 2 and np.allclose(nav.path_of(0)[-1], [20.5, 70.5])


def test_replans_around_newly_seen_wall() -> None:
    g = box()
    g[5:80, 48:52] = True  # wall with a passage at the bottom, unknown at start
    nav = PathNavigator(NavParams.from_world(CFG))
    res = drive(g, np.array([[20.5, 20.5]]), np.array([[80.5, 20.5]]), nav, 700, CFG, known=False)
    assert res.obstacle_collisions == 0
    assert nav.plans >= 2
    assert np.hypot(*(res.positions[-1, 0] - [80.5, 20.5])) < 3.0


def test_stuck_when_unreachable() -> None:
    g = box()
    g[60:80, 60:80] = True
    g[64:76, 64:76] = False  # an enclosed pocket
    nav = PathNavigator(NavParams.from_world(CFG))
    res = drive(g, np.array([[20.5, 20.5]]), np.array([[70.5, 70.5]]), nav, 3, CFG)
    assert res.stuck[0, 0]


def test_stuck_without_progress() -> None:
    from agents.types import PeerMemory

    g = box()
    nav = PathNavigator(NavParams.from_world(CFG, stuck_ticks=20))
    nav.reset(np.arange(1), 0)
    obs = g[None].copy()
    exp = np.ones_like(obs)
    stuck = []
    for tick in range(30):  # the robot never moves (as if held in place)
        view = make_view(tick, np.array([[20.5, 20.5]]), np.zeros((1, 2)), obs, exp, obs, exp, PeerMemory.empty(1, 1))
        _, s = nav.accelerate(view, np.array([[70.5, 20.5]]), np.array([tick == 0]))
        stuck.append(bool(s[0]))
    assert not any(stuck[:20]) and all(stuck[20:])


def test_head_on_robots_pass_without_collision() -> None:
    g = box()
    nav = PathNavigator(NavParams.from_world(CFG))
    starts = np.array([[15.5, 48.0], [80.5, 48.0]])
    targets = np.array([[80.5, 48.0], [15.5, 48.0]])
    res = drive(g, starts, targets, nav, 400, CFG)
    assert res.obstacle_collisions == 0 and res.robot_collisions == 0
    d = np.hypot(*(res.positions[:, 0] - res.positions[:, 1]).T)
    assert d.min() >= 6.0
    assert np.all(np.hypot(*(res.positions[-1] - targets).T) < 3.0)


def test_narrow_corridor_no_collision_and_no_silent_deadlock() -> None:
    g = np.ones((96, 96), dtype=bool)
    g[40:52, 5:91] = False  # 12 px wide: too narrow to pass each other
    nav = PathNavigator(NavParams.from_world(CFG))
    starts = np.array([[12.5, 46.0], [84.5, 46.0]])
    targets = np.array([[84.5, 46.0], [12.5, 46.0]])
    res = drive(g, starts, targets, nav, 300, CFG)
    assert res.obstacle_collisions == 0 and res.robot_collisions == 0
    assert res.stuck.any()  # someone asks for another waypoint instead of waiting forever


def test_batch_equals_single() -> None:
    g = box()
    g[40:56, 40:56] = True
    starts = np.array([[15.5, 15.5], [80.5, 20.5], [20.5, 80.5]])
    targets = np.array([[80.5, 80.5], [15.5, 75.5], [78.5, 18.5]])
    batch = PathNavigator(NavParams.from_world(CFG))
    res = drive(g, starts, targets, batch, 120, CFG, record=True)
    for i in range(3):
        alone = PathNavigator(NavParams.from_world(CFG))
        alone.reset(np.array([i]), 0)
        for tick, view in enumerate(res.views):
            acc, stuck = alone.accelerate(row_view(view, i), targets[i : i + 1], np.array([tick == 0]))
            assert np.array_equal(acc[0], res.accel[tick, i])
            assert stuck[0] == res.stuck[tick, i]


def test_deterministic() -> None:
    g = l_corridor()
    runs = [drive(g, np.array([[15.5, 20.5]]), np.array([[70.5, 80.5]]), PathNavigator(), 100, CFG) for _ in range(2)]
    assert np.array_equal(runs[0].positions, runs[1].positions)


def _paper_rule_hits(res, grid: np.ndarray, cfg: WorldConfig) -> int:
    """Ticks at which a moving robot's position + velocity * dt lies in a forbidden cell
    (the paper's collision test, Sec. 6.2); velocity = the tick's displacement / dt."""
    forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    p = res.positions
    ahead = 2.0 * p[1:] - p[:-1]                        # (T, n, 2)
    moving = np.any(p[1:] != p[:-1], axis=2)
    hit = kinematics.in_forbidden(forbidden, ahead.reshape(-1, 2)).reshape(moving.shape)
    return int((hit & moving).sum())


def test_paper_rule_keeps_the_predicted_position_clear_too() -> None:
    # A seeded generated map (d = 0.4) where the world's rule alone lets robots skim walls.
    g, pick, _ = generated_spots(1, 8)
    cfg = WorldConfig(size=128)
    starts, goals = pick[:4], pick[4:]
    plain = drive(g, starts, goals, PathNavigator(NavParams.from_world(cfg)), 400, cfg)
    strict = drive(g, starts, goals, PathNavigator(NavParams.from_world(cfg, paper_rule=True)), 400, cfg)
    assert plain.obstacle_collisions == strict.obstacle_collisions == 0
    assert _paper_rule_hits(plain, g, cfg) > 0
    assert _paper_rule_hits(strict, g, cfg) == 0
    assert np.all(np.hypot(*(strict.positions[-1] - goals).T) <= 2.0)


def _still_view(grid: np.ndarray, pos) -> object:
    from agents.types import PeerMemory

    obs = grid[None].copy()
    return make_view(0, np.asarray(pos, dtype=float).reshape(1, 2), np.zeros((1, 2)), obs, np.ones_like(obs), obs,
                     np.ones_like(obs), PeerMemory.empty(1, 1))


def test_points_ahead_lie_on_the_path_round_a_wall_and_end_at_the_target() -> None:
    """Route guidance: the point 20 px along the path, not the straight line through the wall;
    the target itself once the path is shorter than that, and where no path exists."""
    g = box()
    g[1:70, 46:50] = True  # a wall across the straight way, open below only
    nav = PathNavigator(NavParams.from_world(CFG))
    nav.reset(np.arange(1), 0)
    start, target = np.array([30.5, 30.5]), np.array([[70.5, 30.5]])
    ahead = nav.points_ahead(_still_view(g, start), target, 20.0)[0]
    path = nav.path_of(0)
    seg = np.diff(path, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*seg.T))])
    expect = np.array([np.interp(20.0, arc, path[:, 0]), np.interp(20.0, arc, path[:, 1])])
    assert np.allclose(ahead, expect)
    assert ahead[1] > 35.0  # it heads down toward the opening, not right into the wall
    assert abs(np.hypot(*(ahead - start)) - 20.0) < 1.0  # the path's first leg is straight
    near = nav.points_ahead(_still_view(g, [66.5, 78.5]), target, 200.0)[0]
    assert np.array_equal(near, target[0])
    shut = box()
    shut[60:80, 60:80] = True
    shut[64:76, 64:76] = False  # an enclosed pocket
    nav.reset(np.arange(1), 0)
    inside = np.array([[70.5, 70.5]])
    assert np.array_equal(nav.points_ahead(_still_view(shut, [20.5, 20.5]), inside, 20.0), inside)
