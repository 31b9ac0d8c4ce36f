"""Reward terms of paper Sec. 6.2 / 6.3 against hand-computed cases."""

import numpy as np
import pytest

from policies import rewards as R


def test_arrival_within_15px():
    pos = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    tgt = np.array([[15.0, 0.0], [9.0, 12.0], [15.01, 0.0]])  # 15, 15 (3-4-5), just outside
    r, arrived = R.arrival_reward(pos, tgt)
    assert arrived.tolist() == [True, True, False]
    assert r.tolist() == [1500.0, 1500.0, 0.0]


def test_progress_is_4_times_distance_gained():
    prev = np.array([[0.0, 0.0], [0.0, 0.0]])
    now = np.array([[1.0, 0.0], [-1.0, 0.0]])
    tgt = np.array([[10.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(R.progress_reward(prev, now, tgt), [4.0, -4.0])


def test_alignment_is_2_cos_cubed():
    pos = np.zeros((4, 2))
    tgt = np.array([[10.0, 0.0]] * 4)
    vel = np.array([[3.0, 0.0], [0.0, 5.0], [-1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(R.alignment_reward(pos, vel, tgt), [2.0, 0.0, -2.0, 2.0 * (1 / np.sqrt(2)) ** 3], atol=1e-12)
    # no velocity: no heading, no reward
    assert R.alignment_reward(pos[:1], np.zeros((1, 2)), tgt[:1])[0] == 0.0


def _free(n=40):
    grid = np.zeros((n, n), dtype=bool)
    grid[:, 30] = True  # a wall at column 30
    from sim.kinematics import forbidden_grid
    return forbidden_grid(grid, 3.0)


def test_collision_obstacle_next_step_and_robots():
    forb = _free()
    dt, rad = 0.1, 3.0
    # robot 0 at x=26.4 moving right at 10 px/s: next x = 27.4, cell 27 is within 3 px of the wall -> collision
    # robot 1 far away at rest: no collision
    pos = np.array([[26.4, 10.5], [10.5, 30.5]])
    vel = np.array([[10.0, 0.0], [0.0, 0.0]])
    assert R.collision_now(pos, vel, forb, dt, rad).tolist() == [True, False]
    # two robots closing in: 6.5 px apart, each moving 1 px/tick toward the other -> 4.5 < 6
    pos = np.array([[10.0, 20.5], [16.5, 20.5]])
    vel = np.array([[10.0, 0.0], [-10.0, 0.0]])
    assert R.collision_now(pos, vel, forb, dt, rad).tolist() == [True, True]
    # moving apart: no collision
    assert R.collision_now(pos, -vel, forb, dt, rad).tolist() == [False, False]
    np.testing.assert_array_equal(R.collision_reward(np.array([True, False])), [-100.0, 0.0])


def test_time_to_collision_and_predicted_penalty():
    forb = _free()
    # x = 20.5, moving right 1 px per tick; cells with col >= 27 are forbidden (centre 27.5 is 3 px
    # from the wall cell centre 30.5): first predicted position in col 27 is 27.5 -> t = 7
    pos = np.array([[20.5, 10.5], [5.5, 5.5]])
    vel = np.array([[10.0, 0.0], [0.0, 0.0]])
    t = R.time_to_collision(pos, vel, forb, 0.1, 3.0, window=15)
    assert t.tolist() == [7, 0]
    np.testing.assert_allclose(R.predicted_collision_reward(t), [-10.0 * (15 - 7 + 1) / 15, 0.0])
    # the formula at the window's ends: t=1 -> S, t=15 -> S/15; beyond the window -> 0
    np.testing.assert_allclose(R.predicted_collision_reward(np.array([1, 15, 16])), [-10.0, -10.0 / 15, 0.0])


def test_navigation_total_is_the_sum():
    prev = np.array([[0.0, 0.0]])
    pos = np.array([[1.0, 0.0]])
    vel = np.array([[10.0, 0.0]])
    tgt = np.array([[50.0, 0.0]])
    total, terms = R.navigation_reward(prev, pos, vel, tgt, np.array([True]), np.array([3]))
    expect = 0.0 + 4.0 + 2.0 - 100.0 + (-10.0 * 13 / 15)
    assert total[0] == pytest.approx(expect)
    assert terms["arrived"].tolist() == [False]


def test_exploration_terms():
    # end bonus 100 (2 f - 1): f = 0.8 -> 60; not at the end -> 0
    np.testing.assert_allclose(R.end_bonus(0.8, np.array([True, False])), [60.0, 0.0])
    # (200 + 300 f) * gain: f = 0.5, gain 0.01 -> 3.5
    np.testing.assert_allclose(R.self_exploration_reward(0.5, np.array([0.10]), np.array([0.11])), [3.5])
    # waypoint within 40 px -> -3, else +1.5 (40 exactly counts as near)
    pos = np.zeros((3, 2))
    wp = np.array([[40.0, 0.0], [24.0, 32.0], [41.0, 0.0]])
    np.testing.assert_array_equal(R.waypoint_reward(pos, wp), [-3.0, -3.0, 1.5])
    total, _ = R.exploration_reward(0.8, np.array([0.1]), np.array([0.12]), np.zeros((1, 2)), np.array([[100.0, 0.0]]), True)
    assert total[0] == pytest.approx(60.0 + 440.0 * 0.02 + 1.5)
