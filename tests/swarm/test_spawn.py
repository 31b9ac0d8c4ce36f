"""``--spawn`` below the command line: start-position files, the scenario that carries the
choice, both runtimes' worlds starting from the same positions, and the evaluations' check."""

import argparse
import json
from dataclasses import replace

import numpy as np
import pytest

from agents.codec import LosslessCodec
from agents.simple import RandomWaypointController
from agents.team import EmbeddedTeam
from sim.spawn import SpawnConfig
from swarm.errors import UsageError
from swarm.evaluation import check_spawns, seeded_scenarios
from swarm.nodes.sim_world import SimWorld
from swarm.scenario import Scenario, build_grid, check_spawn, small_scenario
from swarm.spawnfile import SpawnFileError, load_spawn_file, parse_spawn

POS = [(20.5, 30.25), (40.0, 50.0), (60.0, 70.0)]
CLEAR = [(120.5, 128.25), (128.0, 128.0), (136.0, 128.0)]
"""Three positions in the centre clearing of the small preset's maps (free on every map)."""


def test_text_json_and_npy_files_give_the_same_positions(tmp_path):
    (tmp_path / "p.csv").write_text("x,y\n# robot 0 first\n20.5,30.25\n\n40, 50\n60 70\n")
    (tmp_path / "p.txt").write_text("20.5 30.25\n40\t50\n60,70\n")
    (tmp_path / "p.json").write_text(json.dumps([list(p) for p in POS]))
    np.save(tmp_path / "p.npy", np.array(POS))
    np.save(tmp_path / "i.npy", np.array([[20, 30], [40, 50]], dtype=np.int32))
    for name in ("p.csv", "p.txt", "p.json", "p.npy"):
        spec = load_spawn_file(tmp_path / name)
        assert spec == SpawnConfig("given", tuple(POS)), name
    assert load_spawn_file(tmp_path / "p.csv").labels == ("p.csv line 3", "p.csv line 5", "p.csv line 6")
    assert load_spawn_file(tmp_path / "p.json").labels[2] == "p.json entry 2"
    assert load_spawn_file(tmp_path / "i.npy").positions == ((20.0, 30.0), (40.0, 50.0))
    assert parse_spawn("centre") == SpawnConfig() and parse_spawn("anywhere") == SpawnConfig("anywhere")


@pytest.mark.parametrize("name, content, needle", [
    ("p.csv", "1,2\n3,four\n", "p.csv line 2: expected 'x,y'"),
    ("p.csv", "1,2\n3,4,5\n", "line 2: expected 'x,y'"),
    ("p.txt", "1 2\n\n3 inf\n", "line 3: coordinates must be finite"),
    ("p.csv", "# nothing\n", "holds no start position"),
    ("p.json", '[[1, 2], [3, "a"]]', "p.json entry 1: expected [x, y]"),
    ("p.json", '{"x": 1}', "expected a JSON list"),
    ("p.json", "[[1, 2]", "not a JSON file"),
    ("p.npy", b"not numpy", "not a readable .npy file"),
    ("p.json", "[[1, 2], [3, 1" + "0" * 400 + "]]", "p.json entry 1: expected [x, y]"),
])
def test_unusable_files_are_one_line_errors(tmp_path, name, content, needle):
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(SpawnFileError) as exc:
        load_spawn_file(path)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_npy_shape_and_missing_file(tmp_path):
    np.save(tmp_path / "bad.npy", np.zeros((3, 3)))
    with pytest.raises(SpawnFileError, match=r"expected an \(N, 2\) array"):
        load_spawn_file(tmp_path / "bad.npy")
    with pytest.raises(SpawnFileError, match="no such start-position file"):
        parse_spawn(str(tmp_path / "none.csv"))
    np.savez(tmp_path / "archive.npz", np.zeros((3, 2)))
    (tmp_path / "archive.npz").rename(tmp_path / "archive.npy")
    with pytest.raises(SpawnFileError, match=r"archive.npy: an .npz archive, not an .npy array") as exc:
        load_spawn_file(tmp_path / "archive.npy")
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("spawn", [SpawnConfig(), SpawnConfig("anywhere"), SpawnConfig("given", tuple(POS))])
def test_scenario_json_round_trip_keeps_the_spawn(tmp_path, spawn):
    sc = replace(small_scenario(n=3), spawn=spawn)
    d = json.loads(json.dumps(sc.to_dict()))
    assert Scenario.from_dict(d) == sc
    (tmp_path / "scenario.json").write_text(json.dumps(d))
    assert Scenario.from_file(tmp_path / "scenario.json").spawn == spawn


def test_old_scenario_files_start_in_the_centre_and_bad_spawns_name_the_file(tmp_path):
    d = small_scenario(n=3).to_dict()
    del d["spawn"]
    assert Scenario.from_dict(d).spawn == SpawnConfig()
    d["spawn"] = [[1.0, 2.0], [3.0]]
    (tmp_path / "scenario.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"scenario.json: spawn position 1 must be \[x, y\]"):
        Scenario.from_file(tmp_path / "scenario.json")
    d["spawn"] = [[1.0, 2.0], [3.0, 10 ** 400]]  # an integer no float holds
    (tmp_path / "scenario.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"scenario.json: spawn position 1 must be \[x, y\]"):
        Scenario.from_file(tmp_path / "scenario.json")
    d["spawn"], d["difficulty"] = "centre", 10 ** 400
    (tmp_path / "scenario.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="scenario.json: ") as exc:
        Scenario.from_file(tmp_path / "scenario.json")
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("spawn", [SpawnConfig(), SpawnConfig("anywhere"), SpawnConfig("given", tuple(CLEAR))])
def test_both_runtimes_worlds_start_from_the_same_positions(spawn):
    """The distributed sim (SimWorld) and the embedded team draw the same start positions."""
    sc = replace(small_scenario(n=3, seed=5, difficulty=0.1), spawn=spawn)
    grid = build_grid(sc)
    team = EmbeddedTeam(grid, sc.preset, 3, RandomWaypointController(grid.shape), LosslessCodec(), seed=sc.seed, spawn=sc.spawn)
    world = SimWorld(Scenario.from_dict(json.loads(json.dumps(sc.to_dict()))))
    np.testing.assert_array_equal(world.state.pos, team.state.pos)
    np.testing.assert_array_equal(world.state.pos, check_spawn(sc, grid))
    if spawn.mode == "given":
        np.testing.assert_array_equal(world.state.pos, np.array(CLEAR))
    other = SimWorld(replace(sc, seed=6))
    assert np.array_equal(other.state.pos, world.state.pos) == (spawn.mode == "given")


def test_anywhere_spreads_the_team_beyond_the_clearing():
    sc = replace(small_scenario(n=40, seed=2), spawn=SpawnConfig("anywhere"))
    pos = check_spawn(sc)
    centre = sc.preset.world.size / 2
    assert (np.hypot(pos[:, 0] - centre, pos[:, 1] - centre) > sc.preset.world.clearing_radius).mean() > 0.8


def test_check_spawn_messages_say_what_to_change():
    sc = small_scenario(n=200)
    with pytest.raises(UsageError, match="--spawn anywhere starts the robots across the map"):
        check_spawn(sc)
    with pytest.raises(UsageError, match=r"--spawn anywhere: cannot spawn 5000 robots .* \(try fewer --agents\)"):
        check_spawn(replace(sc, n_agents=5000, spawn=SpawnConfig("anywhere")))
    with pytest.raises(UsageError, match=r"--spawn: 3 start positions given for 200 robots \(--agents 200\)"):
        check_spawn(replace(sc, spawn=SpawnConfig("given", tuple(CLEAR))))


def _eval_args(**kw):
    base = dict(preset="small", max_steps=5, episodes=2, seed=0, codec="lossless", spawn="centre")
    return argparse.Namespace(**{**base, **kw})


def test_evaluations_check_every_episode_before_the_first(tmp_path):
    cells = [lambda s, n=n: replace(s, n_agents=n) for n in (3, 60)]
    with pytest.raises(UsageError, match=r"episode seed 0, N=60, d=0.3: cannot spawn 60 robots"):
        check_spawns(seeded_scenarios(_eval_args(), "utility", cells))
    check_spawns(seeded_scenarios(_eval_args(spawn="anywhere"), "utility", cells))
    (tmp_path / "p.csv").write_text("\n".join(f"{x},{y}" for x, y in CLEAR))
    scs = seeded_scenarios(_eval_args(spawn=str(tmp_path / "p.csv")), "utility", cells)
    assert scs[0].spawn.positions == tuple(CLEAR)
    with pytest.raises(UsageError, match="N=60, d=0.3: --spawn: 3 start positions given for 60 robots"):
        check_spawns(scs)
