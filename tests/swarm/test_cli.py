"""The command line: bad input ends in one line and exit code 2; good input writes its files."""

import subprocess
import sys

import numpy as np
import pytest

from swarm.cli import main


def _run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code, capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", "--preset", "huge", "--out", "x"], "unknown preset 'huge'"),
        (["run", "--difficulty", "1.5", "--out", "x"], "difficulty must be in [0, 1]"),
        (["run", "--difficulty", "-0.1", "--out", "x"], "difficulty must be in [0, 1]"),
        (["run", "--agents", "0", "--out", "x"], "positive integer"),
        (["run", "--agents", "three", "--out", "x"], "positive integer"),
        (["mapgen", "--difficulty", "abc", "--out", "m.png"], "difficulty must be a number"),
        (["eval", "grid", "--agents", "1,0", "--out", "x"], "positive integer"),
        (["eval", "grid", "--planner", "magic", "--out", "x"], "unknown planner"),
    ],
)
def test_bad_arguments_end_in_one_line(argv, needle, capsys):
    code, err = _run(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert needle in lines[0]


def test_bad_map_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "map.png"
    bad.write_bytes(b"this is not a png")
    code = main(["run", "--map", str(bad), "--agents", "1", "--max-steps", "2", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "not a readable image" in err[0]
    assert not (tmp_path / "r" / "metrics.json").exists()


def test_mapgen_one_and_many(tmp_path):
    assert main(["mapgen", "--preset", "small", "--seed", "2", "--out", str(tmp_path / "m.npy")]) == 0
    m = np.load(tmp_path / "m.npy")
    assert m.shape == (256, 256) and m.dtype == bool and m[0].all()
    assert main(["mapgen", "--count", "3", "--size", "64", "--out", str(tmp_path / "maps.npz")]) == 0
    z = np.load(tmp_path / "maps.npz")
    assert z["maps"].shape == (3, 64, 64) and z["difficulties"].shape == (3,)
    assert (tmp_path / "maps.png").exists()


def test_mapgen_png_round_trips_through_map_loader(tmp_path):
    from swarm.mapio import load_grid

    assert main(["mapgen", "--seed", "5", "--out", str(tmp_path / "m.png")]) == 0
    grid = load_grid(tmp_path / "m.png")
    from sim.mapgen import generate_map

    assert np.array_equal(grid, generate_map(256, 0.3, np.random.default_rng(5)))


def test_console_script_is_installed():
    out = subprocess.run([sys.executable, "-m", "swarm", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "mapgen" in out.stdout and "run" in out.stdout


def test_reconstruction_figure_with_shipped_weights(tmp_path, capsys):
    out = tmp_path / "fig5.png"
    assert main(["figure", "reconstruction", "--preset", "small", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.stat().st_size > 10_000
    assert "spiral" in text and "pixel accuracy" in text


def test_reconstruction_figure_without_weights_is_one_line(tmp_path, capsys):
    code = main(["figure", "reconstruction", "--weights", str(tmp_path / "none.pt"), "--out", str(tmp_path / "f.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1


def test_run_rereads_its_scenario_file(tmp_path, capsys):
    import json

    first = tmp_path / "a"
    assert main(["run", "--agents", "2", "--max-steps", "60", "--seed", "4", "--difficulty", "0.2", "--loss", "0.1",
                 "--frame-every", "0", "--out", str(first)]) == 0
    again = tmp_path / "b"
    assert main(["run", "--scenario", str(first / "scenario.json"), "--frame-every", "0", "--out", str(again)]) == 0
    assert json.loads((again / "scenario.json").read_text()) == json.loads((first / "scenario.json").read_text())
    m1, m2 = (json.loads((d / "metrics.json").read_text()) for d in (first, again))
    m1.pop("wall_s"), m2.pop("wall_s")
    assert m1 == m2 and m1["steps"] == 60


def test_scenario_file_refuses_contradicting_options_and_bad_files(tmp_path, capsys):
    sc = tmp_path / "scenario.json"
    sc.write_text('{"preset": "small"}')
    cases = [
        (["--scenario", str(sc), "--seed", "3", "--agents", "4"], "drop --seed, --agents"),
        (["--scenario", str(sc)], "lacks the key 'radio'"),
        (["--scenario", str(tmp_path / "none.json")], "no such scenario file"),
    ]
    for extra, needle in cases:
        assert main(["run", *extra, "--out", str(tmp_path / "r")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    sc.write_text("[1, 2]")
    assert main(["run", "--scenario", str(sc), "--out", str(tmp_path / "r")]) == 2
    assert "JSON object" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_version_is_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and out.count("\n") == 1 and out.startswith("swarm-explore ")


def test_help_is_plain_text_with_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert "(default: embedded)" in out and "(default: utility)" in out and "(default: small)" in out
    assert "``" not in out and ":class:" not in out
    assert "(default: None)" not in out and "(default: False)" not in out


def test_plain_text_strips_inline_markup():
    from swarm.helpfmt import plain_text

    assert plain_text("see :class:`~agents.team.EmbeddedTeam` and ``--out DIR``") == "see EmbeddedTeam and --out DIR"
    assert plain_text(":func:`swarm.scenario.build_grid` / :ref:`the clock <clock>`") == "swarm.scenario.build_grid / the clock"


def _one_line_error(code, capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    return err[0]


def test_too_many_robots_for_the_centre_clearing_is_one_line_suggesting_anywhere(tmp_path, capsys):
    for runtime in ("embedded", "distributed"):
        out = tmp_path / runtime
        line = _one_line_error(main(["run", "--runtime", runtime, "--agents", "200", "--preset", "small", "--out", str(out)]),
                               capsys)
        assert "cannot spawn 200 robots" in line and "--spawn anywhere" in line
        assert not out.exists()


def test_spawn_anywhere_starts_200_robots(tmp_path):
    import json

    out = tmp_path / "r"
    assert main(["run", "--agents", "200", "--preset", "small", "--spawn", "anywhere", "--max-steps", "5",
                 "--frame-every", "0", "--out", str(out)]) == 0
    assert json.loads((out / "scenario.json").read_text())["spawn"] == "anywhere"
    metrics = json.loads((out / "metrics.json").read_text())
    assert 1 <= metrics["steps"] <= 5 and metrics["collisions_robot"] == 0  # 200 sensor disks cover 80 % at once


def _room(tmp_path):
    """A 64 x 64 map file with an obstacle block at rows 20..29, columns 30..39."""
    grid = np.zeros((64, 64), dtype=bool)
    grid[20:30, 30:40] = True
    np.save(tmp_path / "room.npy", grid)
    return str(tmp_path / "room.npy")


@pytest.mark.parametrize("lines, agents, needle", [
    ("10.5,10.5\n35,25\n", 2, "start position 1 (p.csv line 2) (35, 25) px lies in an obstacle"),
    ("10.5,10.5\n70,10\n", 2, "start position 1 (p.csv line 2) (70, 10) px is outside the 64 x 64 px map"),
    ("x,y\n10.5,10.5\n50,50\n10.5,10.5\n", 3, "(p.csv line 2) and start position 2 (p.csv line 4) are the same position"),
    ("10.5,10.5\n12,10.5\n", 2, "are 1.5 px apart; robots start at least 7.0 px apart"),
    ("10.5,10.5\n1.5,30\n", 2, "(p.csv line 2) (1.5, 30) px is within the collision radius"),
    ("10.5,10.5\n50,50\n", 3, "--spawn: 2 start positions given for 3 robots (--agents 3)"),
    ("10.5,10.5\n50,fifty\n", 2, "--spawn: "),
])
def test_bad_start_position_files_are_one_line_naming_the_line(tmp_path, capsys, lines, agents, needle):
    room = _room(tmp_path)
    (tmp_path / "p.csv").write_text(lines)
    for runtime in ("embedded", "distributed"):
        out = tmp_path / runtime
        line = _one_line_error(main(["run", "--runtime", runtime, "--map", room, "--agents", str(agents), "--spawn",
                                     str(tmp_path / "p.csv"), "--max-steps", "2", "--out", str(out)]), capsys)
        assert needle in line, line
        assert not out.exists()


def test_unreadable_spawn_file_is_one_line(tmp_path, capsys):
    for name, content, needle in (("none.csv", None, "no such start-position file"), ("p.json", "[[1, 2]", "not a JSON file"),
                                  ("p.csv", "1,2\n3,x\n", "p.csv line 2: expected 'x,y'")):
        if content is not None:
            (tmp_path / name).write_text(content)
        line = _one_line_error(main(["run", "--agents", "2", "--spawn", str(tmp_path / name), "--out", str(tmp_path / "r")]),
                               capsys)
        assert line.startswith("swarm run: error: --spawn: ") and needle in line, line
    assert not (tmp_path / "r").exists()


def test_spawn_file_run_keeps_its_positions_in_the_scenario(tmp_path, capsys):
    import json

    room = _room(tmp_path)
    (tmp_path / "p.json").write_text("[[10.5, 10.5], [50.25, 50.0]]")
    first = tmp_path / "a"
    assert main(["run", "--map", room, "--agents", "2", "--spawn", str(tmp_path / "p.json"), "--max-steps", "3",
                 "--frame-every", "0", "--out", str(first)]) == 0
    assert json.loads((first / "scenario.json").read_text())["spawn"] == [[10.5, 10.5], [50.25, 50.0]]
    (tmp_path / "p.json").unlink()  # the scenario carries the positions, not the file's name
    again = tmp_path / "b"
    assert main(["run", "--scenario", str(first / "scenario.json"), "--frame-every", "0", "--out", str(again)]) == 0
    m1, m2 = (json.loads((d / "metrics.json").read_text()) for d in (first, again))
    m1.pop("wall_s"), m2.pop("wall_s")
    assert m1 == m2
    capsys.readouterr()
    line = _one_line_error(main(["run", "--scenario", str(first / "scenario.json"), "--spawn", "anywhere",
                                 "--out", str(tmp_path / "c")]), capsys)
    assert "drop --spawn" in line


def test_evaluations_refuse_impossible_spawns_before_any_episode(tmp_path, capsys):
    (tmp_path / "p.csv").write_text("120.5,128\n128,128\n")
    cases = [(["grid", "--agents", "2,3", "--spawn", str(tmp_path / "p.csv")], "N=3, d=0.1: --spawn: 2 start positions given for 3"),
             (["unfamiliar", "--agents", "100"], "N=100, unfamiliar map"),
             (["noise", "--agents", "100", "--beta", "0.5", "--sigma", "0"], "cannot spawn 100 robots"),
             (["grid", "--agents", "3", "--spawn", str(tmp_path / "none.csv")], "--spawn: ")]
    for extra, needle in cases:
        out = tmp_path / "e"
        line = _one_line_error(main(["eval", *extra, "--episodes", "1", "--difficulty", "0.1", "--max-steps", "2",
                                     "--workers", "1", "--out", str(out)] if extra[0] == "grid" else
                                    ["eval", *extra, "--episodes", "1", "--max-steps", "2", "--workers", "1", "--out", str(out)]),
                               capsys)
        assert needle in line, line
        assert not out.exists()


def test_trainers_refuse_a_team_too_large_for_the_clearing(tmp_path, capsys):
    for task in ("navigation", "exploration"):
        line = _one_line_error(main(["train", task, "--n-agents", "200", "--steps", "0", "--out", str(tmp_path / f"{task}.zip")]),
                               capsys)
        assert "--n-agents 200: cannot spawn 200 robots" in line and "centre clearing" in line
    assert not list(tmp_path.iterdir())


def _all_parsers(parser, name="swarm"):
    import argparse

    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _all_parsers(sub, f"{name} {sub_name}")


def test_every_command_states_each_default_once():
    import re

    from swarm.cli import build_parser

    seen = 0
    for name, parser in _all_parsers(build_parser()):
        fmt = parser._get_formatter()
        for action in parser._actions:
            if not action.option_strings or not action.help:
                continue
            text = fmt._get_help_string(action) % {**vars(action), "prog": name}
            seen += "(default: " in text
            assert len(re.findall(r"\bdefault\b", text, re.IGNORECASE)) <= 1, (name, action.option_strings, text)
            assert "(default: )" not in text and "``" not in text, (name, action.option_strings, text)
    assert seen > 50  # the defaults are there, once
