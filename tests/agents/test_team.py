"""The embedded runtime: same seed same episode, the clock's order, the radio's effect."""

import numpy as np
import pytest

from agents import bitmaps
from agents.codec import LosslessCodec
from agents.simple import RandomWaypointController
from agents.team import EmbeddedTeam
from sim.config import get_preset
from sim.mapgen import generate_map


def _team(n=4, seed=3, **radio):
    preset = get_preset("small").with_overrides(world={"size": 128, "clearing_radius": 20}, radio=radio)
    grid = generate_map(128, 0.3, np.random.default_rng(seed), clearing_radius=20)
    return EmbeddedTeam(grid, preset, n, RandomWaypointController(grid.shape), LosslessCodec(), seed=seed)


def _trace(team, ticks):
    out = []
    for _ in range(ticks):
        team.step()
        out.append(team.state.pos.copy())
    return np.array(out)


def test_same_seed_same_episode_bit_for_bit():
    a, b = _team(), _team()
    ta, tb = _trace(a, 120), _trace(b, 120)
    assert np.array_equal(ta, tb)
    for k, v in a.minds.state_dict().items():
        assert np.array_equal(v, b.minds.state_dict()[k]), k
    assert a.summary() == b.summary()


def test_different_seed_differs():
    assert not np.array_equal(_trace(_team(seed=3), 60), _trace(_team(seed=4), 60))


def test_coverage_never_decreases_and_metrics_have_the_keys():
    team = _team()
    cov = []
    for _ in range(150):
        cov.append(team.step()["coverage"])
    assert np.all(np.diff(cov) >= 0)
    m = team.summary()
    for key in ("t80_s", "coverage", "distance_px", "steps", "collisions", "accuracy", "bytes_sent_per_robot_s"):
        assert key in m
    assert m["steps"] == 150
    assert m["accuracy"] == 1.0  # lossless, noiseless: every fused obstacle is true
    assert m["bytes_sent_per_robot_s"] > 0


def _others_cells(team):
    """Cells in each robot's fused map that its own sensing never covered."""
    w = team.grid.shape[1]
    fused = bitmaps.unpack(team.minds.fused_exp, w)
    own = bitmaps.unpack(team.minds.self_exp, w)
    return (fused & ~own).sum(axis=(1, 2))


def test_total_loss_keeps_every_robot_alone():
    team = _team(loss=1.0)
    _trace(team, 100)
    assert team.radio.totals()["delivered"] == 0
    assert np.all(_others_cells(team) == 0)


def test_lossless_radio_shares_maps():
    team = _team(loss=0.0)
    _trace(team, 100)
    assert team.radio.totals()["delivered"] > 0
    assert _others_cells(team).sum() > 0


def test_latency_delays_first_delivery():

    team = _team(latency_ticks=5)
    got = []
    orig = team.minds.integrate

    def spy(tick, pos, deliveries):
        got.append((tick, sum(len(d) for d in deliveries)))
        return orig(tick, pos, deliveries)

    team.minds.integrate = spy
    _trace(team, 10)
    assert [t for t, c in got if c] and min(t for t, c in got if c) == 6
    assert all(c == 0 for t, c in got if t < 6)


def test_partition_keeps_groups_apart():
    from sim.radio import LinkFaults

    team = _team(n=4)
    team.radio.set_faults(LinkFaults(partition=(frozenset({0, 1}), frozenset({2, 3}))))
    _trace(team, 100)
    c = team.radio.counts["delivered"]
    assert c[0, 2] == c[0, 3] == c[1, 2] == c[1, 3] == 0
    assert c[2, 0] == c[3, 0] == c[2, 1] == c[3, 1] == 0
    heard = team.minds.peers.last_tick
    assert np.all(heard[0, 2:] == -1) and np.all(heard[2, :2] == -1)


def test_bad_team_size():
    with pytest.raises(ValueError, match="at least one robot"):
        _team(n=0)


class _RawCodec:
    """Fixed-size payloads (the packed words themselves), counting encoded maps."""

    name = "raw"

    def __init__(self):
        self.encoded = 0

    def encode(self, packed, shape):
        self.encoded += packed.shape[0]
        return [packed[i].tobytes() for i in range(packed.shape[0])]

    def decode(self, payloads, shape):
        from agents import bitmaps as bm

        wq = bm.words_per_row(shape[1])
        return np.stack([np.frombuffer(p, dtype=np.uint64).reshape(shape[0], wq) for p in payloads])


class _SizedRawCodec(_RawCodec):
    def payload_nbytes(self):
        return 128 * 2 * 8  # 128 rows x 2 words x 8 bytes


def test_unheard_robots_are_not_encoded_and_nothing_else_changes():
    preset = get_preset("small").with_overrides(world={"size": 128, "clearing_radius": 20})
    grid = generate_map(128, 0.3, np.random.default_rng(3), clearing_radius=20)
    teams = [EmbeddedTeam(grid, preset, 4, RandomWaypointController(grid.shape), c(), seed=3) for c in (_RawCodec, _SizedRawCodec)]
    traces = [_trace(t, 150) for t in teams]
    assert np.array_equal(traces[0], traces[1])
    assert teams[0].summary() == teams[1].summary()
    for k, v in teams[0].minds.state_dict().items():
        assert np.array_equal(v, teams[1].minds.state_dict()[k]), k
    assert teams[0].codec.encoded == 2 * 4 * 150
    assert teams[1].codec.encoded < teams[0].codec.encoded


def test_200_robots_start_anywhere_and_run():
    """The centre clearing holds about 50 robots; ``anywhere`` starts 200 across the map."""
    from sim.spawn import SpawnConfig, SpawnError

    preset = get_preset("small")
    grid = generate_map(256, 0.3, np.random.default_rng(1))
    with pytest.raises(SpawnError, match="cannot spawn 200 robots"):
        EmbeddedTeam(grid, preset, 200, RandomWaypointController(grid.shape), LosslessCodec(), seed=1)
    team = EmbeddedTeam(grid, preset, 200, RandomWaypointController(grid.shape), LosslessCodec(), seed=1,
                        spawn=SpawnConfig("anywhere"))
    start = team.state.pos.copy()
    centre = preset.world.size / 2
    assert (np.hypot(*(start - centre).T) > preset.world.clearing_radius).mean() > 0.8
    trace = _trace(team, 5)
    assert trace.shape == (5, 200, 2) and team.tick == 5
    assert team.state.distance.sum() > 0
