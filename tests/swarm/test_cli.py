"""The command line: bad input ends in one line and exit code 2; good input writes its files."""

import json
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
