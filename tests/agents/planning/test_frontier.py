"""NearestFrontierPlanner: nearest by path cost, valid targets, blacklisting, fallbacks."""

from __future__ import annotations

import numpy as np

from agents.planning.frontier import FrontierParams, NearestFrontierPlanner
from agents.planning.grid import frontier_mask
from agents.types import MindView, PeerMemory
from sim.config import WorldConfig
from sim.kinematics import forbidden_grid

from .sim_loop import make_view

CFG = WorldConfig(size=100)


def view_of(obs: np.ndarray, exp: np.ndarray, pos: tuple[float, float], tick: int = 0) -> MindView:
    o, e = obs[None], exp[None]
    return make_view(tick, np.array([pos], dtype=np.float64), np.zeros((1, 2)), o & e, e, o & e, e, PeerMemory.empty(1, 1))


def planner(**kw) -> NearestFrontierPlanner:
    p = NearestFrontierPlanner(FrontierParams.from_world(CFG, **kw))
    p.reset(np.arange(1), 0)
    return p


def walled_scene() -> tuple[np.ndarray, np.ndarray]:
    """Explored left part; a wall separates the robot from the Euclidean-near frontier."""
    obs = np.zeros((100, 100), dtype=bool)
    obs[0, :] = obs[-1, :] = obs[:, 0] = obs[:, -1] = True
    exp = np.zeros((100, 100), dtype=bool)
    exp[:, :60] = True  # frontier along column 59
    obs[:, 40:44] = True
    obs[85:95, 40:44] = False  # the wall's only gap, far down
    exp[2:20, 0:40] = True
    return obs, exp


def test_target_is_a_reachable_frontier_cell() -> None:
    obs, exp = walled_scene()
    t = planner().choose(view_of(obs, exp, (20.5, 50.5)), np.array([True]))[0]
    cell = (int(np.floor(t[1])), int(np.floor(t[0])))
    assert frontier_mask(exp, obs & exp)[cell]
    assert not forbidden_grid(obs & exp, 4.5)[cell]


def test_nearest_by_path_cost_not_euclid() -> None:
    obs = np.zeros((100, 100), dtype=bool)
    obs[0, :] = obs[-1, :] = obs[:, 0] = obs[:, -1] = True
    obs[:, 48:52] = True
    obs[2:12, 48:52] = False  # the wall's only gap, at the top
    exp = np.ones((100, 100), dtype=bool)
    exp[48:54, 36:42] = False  # pocket A: behind the wall, ~20 px in a straight line
    exp[48:54, 84:90] = False  # pocket B: robot's side, ~24 px away
    t = planner().choose(view_of(obs, exp, (60.5, 50.5)), np.array([True]))[0]
    assert 80 <= t[0] <= 92 and 46 <= t[1] <= 56


def test_rows_not_chosen_keep_position() -> None:
    obs, exp = walled_scene()
    view = view_of(obs, exp, (20.5, 50.5))
    assert np.array_equal(planner().choose(view, np.array([False])), view.pos)


def test_blacklist_and_retry() -> None:
    obs, exp = walled_scene()
    p = planner(blacklist_ticks=300)
    first = p.choose(view_of(obs, exp, (20.5, 50.5), tick=10), np.array([True]))[0]
    p.notify_stuck(np.array([0]), first[None, :], tick=10)
    second = p.choose(view_of(obs, exp, (20.5, 50.5), tick=11), np.array([True]))[0]
    assert np.hypot(*(second - first)) > p.params.blacklist_radius
    assert p.blacklisted(0, 11).shape == (1, 2)
    again = p.choose(view_of(obs, exp, (20.5, 50.5), tick=310), np.array([True]))[0]
    assert np.array_equal(again, first)  # expired: retried
    assert p.blacklisted(0, 310).shape == (0, 2)


def test_blacklist_is_per_robot() -> None:
    obs, exp = walled_scene()
    p = NearestFrontierPlanner(FrontierParams.from_world(CFG))
    p.reset(np.arange(2), 0)
    p.notify_stuck(np.array([1]), np.array([[5.0, 5.0]]), tick=0)
    assert p.blacklisted(0, 1).shape == (0, 2) and p.blacklisted(1, 1).shape == (1, 2)


def test_far_frontier_preferred_over_one_within_min_distance() -> None:
    obs = np.zeros((100, 100), dtype=bool)
    exp = np.zeros((100, 100), dtype=bool)
    exp[10:90, 10:90] = True
    exp[48:51, 60:63] = False  # small hole 10 px from the robot
    view = view_of(obs, exp, (50.5, 49.5))
    t = planner(min_segment=1).choose(view, np.array([True]))[0]
    assert np.hypot(*(t - [50.5, 49.5])) >= 16.0


def test_no_frontier_goes_to_least_explored_reachable_area() -> None:
    obs = np.zeros((100, 100), dtype=bool)
    obs[0, :] = obs[-1, :] = obs[:, 0] = obs[:, -1] = True
    obs[60:80, 60:80] = True  # a solid block...
    exp = np.ones((100, 100), dtype=bool)
    exp[64:76, 64:76] = False  # ...whose inside was never seen: no frontier cell exists
    view = view_of(obs, exp, (20.5, 20.5))
    t = planner().choose(view, np.array([True]))[0]
    assert np.hypot(*(t - [70.0, 70.0])) < 40
    assert not forbidden_grid(obs, 4.5)[int(t[1]), int(t[0])]


def test_everything_explored_stays() -> None:
    obs = np.zeros((100, 100), dtype=bool)
    exp = np.ones((100, 100), dtype=bool)
    view = view_of(obs, exp, (20.5, 20.5))
    assert np.array_equal(planner().choose(view, np.array([True]))[0], [20.5, 20.5])


def test_deterministic() -> None:
    obs, exp = walled_scene()
    a = planner().choose(view_of(obs, exp, (20.5, 50.5)), np.array([True]))
    b = planner().choose(view_of(obs, exp, (20.5, 50.5)), np.array([True]))
    assert np.array_equal(a, b)
