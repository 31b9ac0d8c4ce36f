"""Robots see robots: the range sensor's robots reach the mind and every navigator avoids them;
``robot_sensing=False`` is the paper's radio-only model exactly; imperfect sensors are seeded."""

from dataclasses import replace

import numpy as np
import pytest

from agents.codec import LosslessCodec
from agents.neighbours import virtual_neighbours, with_sensed
from agents.planning.avoidance import known_others
from agents.planning.controller import make_controller
from agents.team import EmbeddedTeam
from agents.types import MindView, NeighbourSet, PeerMemory, SensedRobots, SensorPatches
from sim import sensing
from sim.config import get_preset
from sim.mapgen import generate_map


def _preset(steps=250, **world):
    return get_preset("small").with_overrides(episode={"max_steps": steps}, radio={"loss": 1.0}, world=world)


def _run_classical(planner, n, ticks, **world):
    preset = _preset(ticks, **world)
    grid = generate_map(256, 0.3, np.random.default_rng(5), clearing_radius=preset.world.clearing_radius)
    team = EmbeddedTeam(grid, preset, n, make_controller(planner, preset.world, preset.episode), LosslessCodec(), seed=5)
    return team.run()


def test_without_a_radio_robots_that_see_each_other_never_collide():
    # 8 robots spawned in the centre clearing (close together), the radio silent (loss 1.0)
    blind = _run_classical("utility", 8, 250, robot_sensing=False)
    assert blind["collisions_robot"] > 0  # the paper's model: they cannot know of each other
    for planner in ("utility", "frontier"):
        m = _run_classical(planner, 8, 250)
        assert m["collisions_robot"] == 0, planner
        assert m["distance_px"] > 8 * 50  # they did move


class _OldSensingTeam(EmbeddedTeam):
    """The team's sensing as it was before robots sensed robots: windows only."""

    def begin_tick(self):
        cfg, k = self.preset, self.tick
        pos, vel = self.state.pos.copy(), self.state.vel.copy()
        origin, sensed, obstacles = sensing.sense(self.grid, pos, cfg.world.sensing_radius, cfg.world.line_of_sight)
        inbox = self._inbox(k)
        self.minds.sense(SensorPatches(origin, sensed, obstacles))
        nbrs = self.minds.integrate(k, pos, inbox)
        self._pending = (pos, vel)
        return self.minds.view(k, pos, vel, nbrs)


@pytest.mark.parametrize("planner", ["utility", "frontier"])
def test_no_robot_sensing_is_the_paper_model_exactly(planner):
    preset = get_preset("small").with_overrides(radio={"loss": 0.5}, world={"robot_sensing": False})
    grid = generate_map(256, 0.3, np.random.default_rng(2), clearing_radius=preset.world.clearing_radius)

    def run(cls, p):
        team = cls(grid, p, 5, make_controller(planner, p.world, p.episode), LosslessCodec(), seed=2)
        team.run(max_steps=150)
        return team

    new, old = run(EmbeddedTeam, preset), run(_OldSensingTeam, preset)
    assert np.array_equal(new.state.pos, old.state.pos)
    assert new.summary() == old.summary()
    for k, v in new.minds.state_dict().items():
        assert np.array_equal(v, old.minds.state_dict()[k]), k
    on = run(EmbeddedTeam, replace(preset, world=replace(preset.world, robot_sensing=True)))
    assert not np.array_equal(on.state.pos, new.state.pos)  # robot sensing does steer them


def _noisy_team(fp, fn, seed=3, **world):
    preset = get_preset("small").with_overrides(world={"size": 128, "clearing_radius": 20, "sensor_fp": fp,
                                                       "sensor_fn": fn, **world})
    grid = generate_map(128, 0.3, np.random.default_rng(seed), clearing_radius=20)
    return EmbeddedTeam(grid, preset, 3, make_controller("frontier", preset.world, preset.episode), LosslessCodec(),
                        seed=seed)


def test_imperfect_sensors_same_seed_same_result_and_rate_zero_is_exact():
    a, b = _noisy_team(0.01, 0.1), _noisy_team(0.01, 0.1)
    a.run(max_steps=80)
    b.run(max_steps=80)
    assert np.array_equal(a.state.pos, b.state.pos) and a.summary() == b.summary()
    assert np.array_equal(a.minds.self_obs, b.minds.self_obs)
    exact, zero = _noisy_team(0.0, 0.0), _team_default(3)
    exact.run(max_steps=80)
    zero.run(max_steps=80)
    assert np.array_equal(exact.state.pos, zero.state.pos) and exact.summary() == zero.summary()
    assert np.array_equal(exact.minds.self_obs, zero.minds.self_obs)
    assert not np.array_equal(a.minds.self_obs, exact.minds.self_obs)  # the misreads reach the maps


def _team_default(seed):
    preset = get_preset("small").with_overrides(world={"size": 128, "clearing_radius": 20})
    grid = generate_map(128, 0.3, np.random.default_rng(seed), clearing_radius=20)
    return EmbeddedTeam(grid, preset, 3, make_controller("frontier", preset.world, preset.episode), LosslessCodec(),
                        seed=seed)


def _view(pos, ids, sensed, peers=None, nbrs=None, tick=10, team=4):
    n = len(ids)
    pos = np.asarray(pos, float)
    return MindView(tick=tick, ids=np.asarray(ids), pos=pos, vel=np.zeros_like(pos), shape=(64, 64),
                    fused_obs=np.zeros((n, 64, 1), np.uint64), fused_exp=np.zeros((n, 64, 1), np.uint64),
                    self_obs=np.zeros((n, 64, 1), np.uint64), self_exp=np.zeros((n, 64, 1), np.uint64),
                    neighbours=nbrs if nbrs is not None else virtual_neighbours(pos, 3, (64, 64)),
                    peers=peers if peers is not None else PeerMemory.empty(n, team), sensed=sensed)


def test_avoidance_knows_sensed_robots_and_prefers_them_to_old_radio_reports():
    sensed = SensedRobots(np.array([[1, 3]]), np.array([[[12.0, 10.0], [10.0, 14.0]]]), np.array([[[1.0, 0.0], [0.0, 0.0]]]))
    peers = PeerMemory.empty(1, 4)
    peers.last_tick[0, 1] = 9
    peers.position[0, 1] = [30.0, 30.0]  # an old report of robot 1, elsewhere
    peers.last_tick[0, 2] = 9
    peers.position[0, 2] = [20.0, 20.0]  # robot 2, heard but not seen
    others = known_others(_view([[10.0, 10.0]], [0], sensed, peers), peer_window=10, dt=0.1)
    got = {tuple(p) for p, v in zip(others.pos[0], others.valid[0]) if v}
    assert got == {(12.0, 10.0), (10.0, 14.0), (20.0, 20.0)}
    assert others.gives_way[0][others.valid[0]].sum() == 0  # robot 0 gives way to nobody
    plain = known_others(_view([[10.0, 10.0]], [0], None, peers), peer_window=10, dt=0.1)
    assert {tuple(p) for p, v in zip(plain.pos[0], plain.valid[0]) if v} == {(30.0, 30.0), (20.0, 20.0)}


def test_with_sensed_merges_heard_and_seen_robots_nearest_first():
    own = np.array([[10.0, 10.0]])
    heard = NeighbourSet(ids=np.array([[2, 1, -1]]), position=np.array([[[15.0, 10.0], [30.0, 10.0], [63.0, 63.0]]]),
                         velocity=np.zeros((1, 3, 2)), target=np.array([[[50.0, 50.0], [40.0, 40.0], [63.0, 63.0]]]))
    seen = SensedRobots(np.array([[1, 3]]), np.array([[[11.0, 10.0], [10.0, 22.0]]]), np.array([[[0.5, 0.0], [0.0, 1.0]]]))
    m = with_sensed(heard, seen, own, np.array([0]), (64, 64))
    assert m.ids.tolist() == [[1, 2, 3]]  # robot 1 once, at its sensed position, nearest first
    assert m.position[0].tolist() == [[11.0, 10.0], [15.0, 10.0], [10.0, 22.0]]
    assert m.velocity[0, 0].tolist() == [0.5, 0.0]
    assert m.target[0, 0].tolist() == [40.0, 40.0] and m.target[0, 2].tolist() == [10.0, 22.0]
    assert with_sensed(heard, None, own, np.array([0]), (64, 64)) is heard


def test_with_sensed_can_keep_radio_reports_and_only_add_the_unheard():
    own = np.array([[10.0, 10.0]])
    heard = NeighbourSet(ids=np.array([[2, 1, -1]]), position=np.array([[[15.0, 10.0], [30.0, 10.0], [63.0, 63.0]]]),
                         velocity=np.zeros((1, 3, 2)), target=np.array([[[50.0, 50.0], [40.0, 40.0], [63.0, 63.0]]]))
    seen = SensedRobots(np.array([[1, 3]]), np.array([[[11.0, 10.0], [10.0, 22.0]]]), np.array([[[0.5, 0.0], [0.0, 1.0]]]))
    m = with_sensed(heard, seen, own, np.array([0]), (64, 64), replace_heard=False)
    assert m.ids.tolist() == [[2, 3, 1]]  # robot 3 added (12 px), robot 1 at its radio report (20 px)
    assert m.position[0].tolist() == [[15.0, 10.0], [10.0, 22.0], [30.0, 10.0]]
    # every sensed robot heard too: Algorithm 2's choice as it was
    both = SensedRobots(np.array([[1, 2]]), np.array([[[11.0, 10.0], [16.0, 10.0]]]), np.zeros((1, 2, 2)))
    same = with_sensed(heard, both, own, np.array([0]), (64, 64), replace_heard=False)
    for name in ("ids", "position", "velocity", "target"):
        assert np.array_equal(getattr(same, name), getattr(heard, name)), name
