"""``swarm eval navigation``: seed ranges and bad input (a full comparison runs on the results page)."""

import argparse

import pytest

from swarm.args import seed_range
from swarm.cli import main


def test_seed_ranges():
    assert seed_range("90101-90103") == [90101, 90102, 90103]
    assert seed_range("5,7, 9-10") == [5, 7, 9, 10]
    for bad in ("", "3-1", "a-b", "-4", "1,x"):
        with pytest.raises(argparse.ArgumentTypeError):
            seed_range(bad)


def test_missing_weights_is_one_line(tmp_path, capsys):
    assert main(["eval", "navigation", "--weights", str(tmp_path / "nav.zip"), "--seeds", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "nav.zip" in err and len(err.splitlines()) == 1
