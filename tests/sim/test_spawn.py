"""Start positions: every mode seeded and deterministic, non-overlapping, off forbidden cells;
``anywhere`` in the largest free component; given positions checked one by one; impossible
teams refused at once."""

import numpy as np
import pytest
from scipy import ndimage

import sim.spawn as spawn_module
from sim.config import WorldConfig
from sim.kinematics import forbidden_grid, in_forbidden, spawn
from sim.spawn import SpawnConfig, SpawnError, check_given, packing_bound, spawn_anywhere, start_positions

CFG = WorldConfig(size=128)  # collision radius 3 px -> robots start >= 7 px apart
SEP = 2 * CFG.collision_radius + 1.0


def two_rooms(size=128):
    """A closed map split by a wall at columns 80..83: a large room (x < 80) and a small one."""
    grid = np.zeros((size, size), dtype=bool)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    grid[:, 80:84] = True
    return grid


def pairwise_min(p):
    d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
    d[np.eye(len(p), dtype=bool)] = np.inf
    return d.min()


@pytest.mark.parametrize("mode", ["centre", "anywhere"])
def test_drawn_modes_are_seeded_and_deterministic(mode):
    grid = two_rooms()
    a = start_positions(SpawnConfig(mode), 30, grid, CFG, np.random.default_rng(7))
    b = start_positions(SpawnConfig(mode), 30, grid, CFG, np.random.default_rng(7))
    c = start_positions(SpawnConfig(mode), 30, grid, CFG, np.random.default_rng(8))
    assert a.shape == (30, 2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_given_positions_do_not_depend_on_the_seed():
    pos = ((10.5, 10.5), (30.0, 40.0), (60.25, 100.75))
    spec = SpawnConfig("given", pos)
    a = start_positions(spec, 3, two_rooms(), CFG, np.random.default_rng(1))
    b = start_positions(spec, 3, two_rooms(), CFG, np.random.default_rng(2))
    np.testing.assert_array_equal(a, np.array(pos))
    np.testing.assert_array_equal(a, b)


def test_centre_mode_draws_what_the_kinematics_spawn_draws():
    """The paper's setting keeps its exact start positions (the tables stay comparable)."""
    grid = two_rooms()
    forb = forbidden_grid(grid, CFG.collision_radius)
    for seed in range(5):
        a = start_positions(SpawnConfig(), 20, grid, CFG, np.random.default_rng(seed), forbidden=forb)
        np.testing.assert_array_equal(a, spawn(20, grid, CFG, np.random.default_rng(seed)))


def test_anywhere_lies_in_the_largest_free_component_apart_and_off_forbidden_cells():
    grid = two_rooms()
    forb = forbidden_grid(grid, CFG.collision_radius)
    labels, _ = ndimage.label(~forb)
    largest = np.argmax(np.bincount(labels.ravel())[1:]) + 1
    for seed in range(3):
        p = spawn_anywhere(80, grid, CFG, np.random.default_rng(seed), forbidden=forb)
        assert p.shape == (80, 2)
        assert not in_forbidden(forb, p).any()
        assert (labels[np.floor(p[:, 1]).astype(int), np.floor(p[:, 0]).astype(int)] == largest).all()
        assert pairwise_min(p) >= SEP
        assert p[:, 0].max() < 80  # the small room is another component
        assert np.ptp(p[:, 0]) > 50 and np.ptp(p[:, 1]) > 80  # spread over the room, not a clearing


def test_anywhere_holds_far_more_than_the_centre_clearing():
    grid = two_rooms(256)
    with pytest.raises(SpawnError, match="within 32.0 px of centre"):
        start_positions(SpawnConfig(), 200, grid, CFG, np.random.default_rng(0))
    p = start_positions(SpawnConfig("anywhere"), 200, grid, CFG, np.random.default_rng(0))
    assert p.shape == (200, 2) and pairwise_min(p) >= SEP


def test_impossible_teams_fail_at_once_in_one_line(monkeypatch):
    grid = two_rooms()

    def no_sampling(*args, **kwargs):
        raise AssertionError("the packing bound should refuse before any sampling")

    with monkeypatch.context() as m:  # refused by the bound alone: nothing is drawn
        m.setattr(spawn_module, "_sample", no_sampling)
        m.setattr(spawn_module.kinematics, "spawn", no_sampling)
        for mode, n in (("centre", 3000), ("anywhere", 50_000)):
            with pytest.raises(SpawnError, match="at most [0-9]+ fit there") as exc:
                start_positions(SpawnConfig(mode), n, grid, CFG, np.random.default_rng(0))
            assert "\n" not in str(exc.value) and exc.value.index is None
    with pytest.raises(SpawnError, match="no cell where a robot fits"):
        start_positions(SpawnConfig("anywhere"), 1, np.ones((32, 32), bool), CFG, np.random.default_rng(0))
    with pytest.raises(SpawnError, match="placed"):  # under the bound, beyond what random placement reaches
        spawn_anywhere(30, grid[:40, :40], CFG, np.random.default_rng(0))


def test_packing_bound_is_an_upper_bound():
    region = np.zeros((60, 60), dtype=bool)
    region[10:50, 10:50] = True
    # a hexagonal lattice SEP apart, as dense as points can be
    pts = [(x, y) for j, y in enumerate(np.arange(10.0, 50.0, SEP * np.sqrt(3) / 2))
           for x in np.arange(10.0 + (SEP / 2 if j % 2 else 0.0), 50.0, SEP)]
    assert len(pts) <= packing_bound(region, SEP) < 3 * len(pts)
    assert packing_bound(region[:1, :1] | True, SEP) >= 1


@pytest.mark.parametrize("pos, needle, index", [
    (((10.5, 10.5), (130.0, 20.0)), "start position 1 (130, 20) px is outside the 128 x 128 px map", 1),
    (((10.5, 10.5), (-0.5, 20.0)), "is outside", 1),
    (((81.5, 50.0), (10.5, 10.5)), "start position 0 (81.5, 50) px lies in an obstacle", 0),
    (((10.5, 10.5), (78.5, 50.0)), "within the collision radius (3 px)", 1),
    (((10.5, 10.5), (30.0, 30.0), (10.5, 10.5)), "start position 0 and start position 2 are the same position", 2),
    (((10.5, 10.5), (14.5, 10.5)), "start position 0 and start position 1 are 4 px apart; robots start at least 7.0 px apart", 1),
])
def test_given_positions_are_checked_one_by_one(pos, needle, index):
    with pytest.raises(SpawnError) as exc:
        check_given(SpawnConfig("given", pos), len(pos), two_rooms(), CFG)
    assert needle in str(exc.value)
    assert exc.value.index == index


def test_given_messages_use_the_labels_and_count_must_match():
    spec = SpawnConfig("given", ((10.5, 10.5), (81.5, 50.0)), ("p.csv line 2", "p.csv line 4"))
    with pytest.raises(SpawnError, match=r"start position 1 \(p.csv line 4\) \(81.5, 50\) px lies in an obstacle"):
        check_given(spec, 2, two_rooms(), CFG)
    with pytest.raises(SpawnError, match="2 start positions given for 3 robots"):
        check_given(spec, 3, two_rooms(), CFG)


def test_spawn_config_json_round_trip_and_errors():
    for spec in (SpawnConfig(), SpawnConfig("anywhere"), SpawnConfig("given", ((1.25, 2.0), (3.0, 4.5)), ("a", "b"))):
        assert SpawnConfig.from_json(spec.to_json()) == spec
    assert SpawnConfig().to_json() == "centre"
    assert SpawnConfig("given", ((1, 2),)).to_json() == [[1.0, 2.0]]
    for bad in ("middle", [], [[1, 2, 3]], [["a", 1]], [[1, float("nan")]], {"x": 1}, [[True, 1]],
                [[1, 10 ** 400]]):
        with pytest.raises(ValueError):
            SpawnConfig.from_json(bad)
    with pytest.raises(ValueError, match="unknown spawn mode"):
        SpawnConfig("everywhere")
    with pytest.raises(ValueError, match="exactly when"):
        SpawnConfig("anywhere", ((1.0, 2.0),))
