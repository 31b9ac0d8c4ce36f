"""HierarchicalController: when waypoints are chosen, batch/single equivalence, and
end-to-end exploration with the classical planners."""

from __future__ import annotations

import numpy as np
import pytest

from agents.planning import HierarchicalController, make_controller
from agents.types import MindView, PeerMemory
from sim import kinematics
from sim.config import EpisodeConfig, WorldConfig, get_preset

from .sim_loop import make_view, room_map, row_view, run_loop

CFG = WorldConfig(size=128)


class FakePlanner:
    """Waypoint = ``offset`` from the robot, or its own position when ``stay``."""

    def __init__(self, offset=(40.0, 0.0), stay: bool = False) -> None:
        self.offset = np.array(offset)
        self.stay = stay
        self.calls: list[tuple[int, list[int]]] = []
        self.stuck: list[tuple[int, list[int], np.ndarray]] = []

    def reset(self, ids, seed) -> None:
        self.calls, self.stuck = [], []

    def choose(self, view: MindView, which: np.ndarray) -> np.ndarray:
        self.calls.append((view.tick, np.flatnonzero(which).tolist()))
        return view.pos.copy() if self.stay else view.pos + self.offset

    def notify_stuck(self, ids, targets, tick) -> None:
        self.stuck.append((tick, list(ids), np.array(targets)))


class FakeNavigator:
    def __init__(self, stuck_ticks=()) -> None:
        self.stuck_ticks = set(stuck_ticks)
        self.new: list[np.ndarray] = []

    def reset(self, ids, seed) -> None:
        self.new = []

    def accelerate(self, view, targets, new_target):
        self.new.append(np.array(new_target))
        return np.zeros((view.n, 2)), np.full(view.n, view.tick in self.stuck_ticks)


def still_view(tick: int, pos=((20.0, 20.0),)) -> MindView:
    n = len(pos)
    z = np.zeros((n, 8, 8), dtype=bool)
    return make_view(tick, np.array(pos, dtype=np.float64), np.zeros((n, 2)), z, z, z, z, PeerMemory.empty(n, n))


def run_fake(ctl: HierarchicalController, ticks: int, pos_of=lambda t: (20.0, 20.0)) -> list[np.ndarray]:
    ctl.reset(np.arange(1), 0)
    out = []
    for t in range(ticks):
        _, targets = ctl.act(still_view(t, (pos_of(t),)))
        out.append(targets[0].copy())
    return out


def test_chooses_every_macro_step() -> None:
    planner = FakePlanner()
    run_fake(HierarchicalController(planner, FakeNavigator(), macro_step=50), 160)
    assert [t for t, _ in planner.calls] == [0, 50, 100, 150]


def test_chooses_on_arrival() -> None:
    planner = FakePlanner(offset=(40.0, 0.0))
    # The robot jumps next to its waypoint (60, 20) at tick 7.
    run_fake(HierarchicalController(planner, FakeNavigator(), 50, 15.0), 20, lambda t: (20.0, 20.0) if t < 7 else (50.0, 20.0))
    assert [t for t, _ in planner.calls][:2] == [0, 7]


def test_waypoint_chosen_inside_arrival_radius_waits_for_macro_step() -> None:
    planner = FakePlanner(stay=True)
    run_fake(HierarchicalController(planner, FakeNavigator(), 50, 15.0), 120)
    assert [t for t, _ in planner.calls] == [0, 50, 100]


def test_stuck_blacklists_and_rechooses_next_tick() -> None:
    planner = FakePlanner()
    nav = FakeNavigator(stuck_ticks={10})
    targets = run_fake(HierarchicalController(planner, nav, 50, 15.0), 20)
    assert [t for t, _ in planner.calls] == [0, 11]
    assert planner.stuck[0][0] == 10 and planner.stuck[0][1] == [0]
    assert np.allclose(planner.stuck[0][2], targets[10][None, :])
    assert nav.new[11][0]  # same waypoint again, but after stuck the navigator starts over


def test_new_target_flag_only_when_waypoint_changes() -> None:
    nav = FakeNavigator()
    run_fake(HierarchicalController(FakePlanner(), nav, 5, 15.0), 12)
    flags = [bool(f[0]) for f in nav.new]
    assert flags[0] and not any(flags[1:5])
    assert not flags[5]  # re-chosen at tick 5, the same waypoint (robot did not move)


def test_first_choices_spread_over_ticks() -> None:
    planner = FakePlanner()
    ctl = HierarchicalController(planner, FakeNavigator(), 50, 15.0, first_choice_spread=3)
    ctl.reset(np.arange(4), 0)
    pos = ((20.0, 20.0), (30.0, 20.0), (40.0, 20.0), (50.0, 20.0))
    targets = [ctl.act(still_view(t, pos))[1] for t in range(4)]
    assert planner.calls[:3] == [(0, [0, 3]), (1, [1]), (2, [2])]
    assert np.allclose(targets[0][1], pos[1])  # holds its position until its first choice


def test_make_controller() -> None:
    from agents.planning import NearestFrontierPlanner, UtilityPlanner, make_planner

    for name, kind in (("frontier", NearestFrontierPlanner), ("utility", UtilityPlanner)):
        ctl = make_controller(name, CFG, EpisodeConfig())
        assert ctl.macro_step == 50 and ctl.arrival_radius == 15.0
        assert type(ctl.planner) is kind and type(make_planner(name, CFG)) is kind
    tuned = make_planner("utility", CFG, {"beta_u": 2.0, "search_nodes": 77})
    assert tuned.uparams.beta_u == 2.0 and tuned.params.search_nodes == 77
    with pytest.raises(ValueError, match="unknown controller 'random'"):
        make_controller("random", CFG, EpisodeConfig())
    with pytest.raises(ValueError, match="unknown controller 'random'"):
        make_planner("random", CFG)


@pytest.mark.parametrize("name", ["frontier", "utility"])
def test_batch_equals_single_in_closed_loop(name: str) -> None:
    grid = room_map(128)
    starts = np.array([[60.0, 60.0], [70.0, 64.0], [64.0, 72.0]])
    record: list[tuple[MindView, np.ndarray, np.ndarray]] = []
    batch = make_controller(name, CFG, EpisodeConfig())
    run_loop(grid, starts, batch, 90, CFG, on_tick=lambda v, a, t: record.append((v, a, t)))
    for i in range(3):
        alone = make_controller(name, CFG, EpisodeConfig())
        alone.reset(np.array([i]), 0)
        for view, acc, tgt in record:
            a, t = alone.act(row_view(view, i))
            assert np.array_equal(a[0], acc[i]) and np.array_equal(t[0], tgt[i])


def test_deterministic() -> None:
    grid = room_map(128)
    starts = np.array([[60.0, 60.0], [70.0, 64.0]])
    a = run_loop(grid, starts, make_controller("utility", CFG, EpisodeConfig()), 150, CFG)
    b = run_loop(grid, starts, make_controller("utility", CFG, EpisodeConfig()), 150, CFG)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.targets, b.targets)


@pytest.mark.parametrize("name", ["frontier", "utility"])
def test_single_robot_explores_room_map_without_collision(name: str) -> None:
    grid = room_map(128)
    ctl = make_controller(name, CFG, EpisodeConfig())
    res = run_loop(grid, np.array([[64.0, 64.0]]), ctl, 1500, CFG, shared=False, stop_coverage=0.9)
    assert res.coverage > 0.5
    assert res.obstacle_collisions == 0


@pytest.mark.parametrize("name", ["frontier", "utility"])
def test_team_explores_generated_map_without_collision(name: str) -> None:
    from sim.mapgen import generate_map

    grid = generate_map(128, 0.3, np.random.default_rng(4), clearing_radius=20)
    starts = kinematics.spawn(6, grid, CFG, np.random.default_rng(5))
    res = run_loop(grid, starts, make_controller(name, CFG, EpisodeConfig()), 800, CFG, stop_coverage=0.8)
    assert res.coverage >= 0.8
    assert res.obstacle_collisions == 0 and res.robot_collisions == 0


@pytest.mark.parametrize("name", ["frontier", "utility"])
def test_with_embedded_team_loop(name: str) -> None:
    """The project's own team loop (radio, fusion, minds) driving the classical controller."""
    from agents.codec import LosslessCodec
    from agents.team import EmbeddedTeam

    preset = get_preset("small").with_overrides(world={"size": 128, "clearing_radius": 20}, episode={"max_steps": 1200})
    ctl = make_controller(name, preset.world, preset.episode)
    team = EmbeddedTeam(grid=room_map(128), preset=preset, n_agents=3, controller=ctl, codec=LosslessCodec(), seed=1)
    team.run()
    assert team.coverage >= preset.episode.stop_coverage
    assert team.state.obstacle_collisions.sum() == 0 and team.state.robot_collisions.sum() == 0


def test_planners_and_navigator_follow_the_protocols() -> None:
    from agents.planning import NearestFrontierPlanner, PathNavigator, UtilityPlanner
    from agents.types import Navigator, WaypointPlanner

    assert isinstance(NearestFrontierPlanner(), WaypointPlanner) and isinstance(UtilityPlanner(), WaypointPlanner)
    assert isinstance(PathNavigator(), Navigator)
