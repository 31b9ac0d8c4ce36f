"""UtilityPlanner (Burgard et al. 2005): utility discounting by announced targets."""

from __future__ import annotations

import numpy as np
import pytest

from agents.planning.frontier import FrontierParams
from agents.planning.utility import (
    UtilityParams,
    UtilityPlanner,
    claimed_targets,
    discounted_utility,
    unexplored_fraction,
)
from agents.types import MindView, NeighbourSet, PeerMemory
from sim.config import WorldConfig

from .sim_loop import make_view

CFG = WorldConfig(size=100)


def two_pockets() -> tuple[np.ndarray, np.ndarray]:
    """All explored but two unknown pockets: A near (x ~ 70), B far (x ~ 20)."""
    obs = np.zeros((100, 100), dtype=bool)
    obs[0, :] = obs[-1, :] = obs[:, 0] = obs[:, -1] = True
    exp = np.ones((100, 100), dtype=bool)
    exp[47:53, 67:73] = False  # A, ~20 px from the robot
    exp[47:53, 17:23] = False  # B, ~30 px from the robot on the other side
    return obs, exp


def view_with_peers(robot: tuple[float, float], peers: list[tuple[int, int, tuple, tuple]], tick: int, team: int = 4) -> MindView:
    """Robot 0's view; ``peers``: (id, last_tick, position, target) heard over the radio."""
    obs, exp = two_pockets()
    mem = PeerMemory.empty(1, team)
    for rid, last, pos, tgt in peers:
        mem.last_tick[0, rid] = last
        mem.position[0, rid] = pos
        mem.target[0, rid] = tgt
    return make_view(tick, np.array([robot], dtype=np.float64), np.zeros((1, 2)), obs[None], exp[None], obs[None], exp[None], mem)


def planner(**kw) -> UtilityPlanner:
    p = UtilityPlanner(UtilityParams.from_world(CFG, **kw))
    p.reset(np.arange(4), 0)
    return p


def test_discount_hand_computed() -> None:
    targets = np.array([[0.0, 0.0], [10.0, 0.0], [50.0, 0.0]])
    u = discounted_utility(np.ones(3), targets, np.array([[0.0, 0.0]]), radius=30.0)
    assert np.allclose(u, [0.0, 1.0 - (1.0 - 10.0 / 30.0), 1.0])
    two = discounted_utility(np.ones(3), targets, np.array([[0.0, 0.0], [20.0, 0.0]]), radius=30.0)
    assert np.allclose(two, [1 - 1 - (1 - 20 / 30), 1 - (1 - 10 / 30) - (1 - 10 / 30), 1 - 0 - 0])
    assert np.allclose(discounted_utility(np.ones(3), targets, np.zeros((0, 2)), 30.0), 1.0)


def test_unexplored_fraction_hand_computed() -> None:
    exp = np.ones((20, 20), dtype=bool)
    exp[:, 10:] = False
    f = unexplored_fraction(exp, np.array([[10.5, 10.5], [3.5, 10.5]]), radius=2)
    assert f[0] == pytest.approx(3 / 5) and f[1] == 0.0


def test_without_claims_the_near_frontier_wins() -> None:
    t = planner().choose(view_with_peers((50.5, 50.5), [], tick=5), np.array([True]))[0]
    assert 62 <= t[0] <= 78


def test_claimed_near_frontier_sends_robot_elsewhere() -> None:
    # Robot 2 is next to pocket A and announced it as its target.
    peers = [(2, 4, (72.0, 40.0), (70.0, 46.5))]
    t = planner().choose(view_with_peers((50.5, 50.5), peers, tick=5), np.array([True]))[0]
    assert 12 <= t[0] <= 28


def test_weaker_claim_does_not_count() -> None:
    # Robot 2 announced pocket A but is farther from it than we are: we keep it.
    peers = [(2, 4, (98.0, 95.0), (70.0, 46.5))]
    t = planner().choose(view_with_peers((50.5, 50.5), peers, tick=5), np.array([True]))[0]
    assert 62 <= t[0] <= 78


def test_tie_goes_to_the_lower_id() -> None:
    obs, exp = two_pockets()
    mem = PeerMemory.empty(1, 4)
    mem.last_tick[0, 1] = 4
    mem.position[0, 1] = (60.0, 50.0)
    mem.target[0, 1] = (70.0, 50.0)
    view = make_view(5, np.array([[80.0, 50.0]]), np.zeros((1, 2)), obs[None], exp[None], obs[None], exp[None], mem)
    view.ids = np.array([3])  # equally far as robot 1 from its target: robot 1 keeps it
    p = planner()
    assert p.active_claims(view, 0).shape == (1, 2)
    view.ids = np.array([0])
    assert p.active_claims(view, 0).shape == (0, 2)


def test_old_claims_expire() -> None:
    peers = [(2, 4, (72.0, 40.0), (70.0, 46.5))]
    t = planner(claim_window=50).choose(view_with_peers((50.5, 50.5), peers, tick=100), np.array([True]))[0]
    assert 62 <= t[0] <= 78


def test_neighbour_targets_this_tick_count() -> None:
    view = view_with_peers((50.5, 50.5), [], tick=5)
    view.neighbours = NeighbourSet(
        ids=np.array([[2, -1, -1]]), position=np.array([[[72.0, 40.0], [0, 0], [0, 0]]]),
        velocity=np.zeros((1, 3, 2)), target=np.array([[[70.0, 46.5], [0, 0], [0, 0]]]),
    )
    ids, tgt, _ = claimed_targets(view, 0, 50)
    assert ids.tolist() == [2] and np.allclose(tgt, [[70.0, 46.5]])
    t = planner().choose(view, np.array([True]))[0]
    assert 12 <= t[0] <= 28


def test_area_utility_prefers_the_bigger_unknown() -> None:
    obs, exp = two_pockets()
    exp[35:65, 1:22] = False  # B is now much bigger than A (and still farther)
    view = make_view(5, np.array([[50.5, 50.5]]), np.zeros((1, 2)), obs[None], exp[None], obs[None], exp[None], PeerMemory.empty(1, 4))
    unit = planner(utility="unit").choose(view, np.array([True]))[0]
    area = planner(utility="area", beta_u=0.2).choose(view, np.array([True]))[0]
    assert unit[0] > 60 and area[0] < 40
    with pytest.raises(ValueError):
        UtilityPlanner(UtilityParams(utility="nope"))


def test_blacklist_applies() -> None:
    p = planner()
    view = view_with_peers((50.5, 50.5), [], tick=5)
    first = p.choose(view, np.array([True]))[0]
    p.notify_stuck(np.array([0]), first[None, :], tick=5)
    second = p.choose(view_with_peers((50.5, 50.5), [], tick=6), np.array([True]))[0]
    assert np.hypot(*(second - first)) > FrontierParams().blacklist_radius


def test_deterministic() -> None:
    peers = [(2, 4, (72.0, 40.0), (70.0, 46.5))]
    a = planner().choose(view_with_peers((50.5, 50.5), peers, tick=5), np.array([True]))
    b = planner().choose(view_with_peers((50.5, 50.5), peers, tick=5), np.array([True]))
    assert np.array_equal(a, b)
