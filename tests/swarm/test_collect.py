"""``swarm collect``: the results of a finished distributed run, rebuilt from its node files,
are the ones ``swarm run --runtime distributed`` wrote."""

import json
import shutil
import subprocess
import sys

import pytest

from swarm.cli import main
from swarm.collect import recorded_view, run_facts, wait_for_results

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(180)]

OUTPUTS = ("metrics.json", "coverage.png", "animation.gif", "scenario.json")


def _metrics(path):
    return json.loads((path / "metrics.json").read_text())


def _without_wall(metrics):
    """``wall_s`` is the wall time of the command that wrote the file (the launcher's whole
    command, the collector's view of the sim): the one field that cannot be the same."""
    return {k: v for k, v in metrics.items() if k != "wall_s"}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A short distributed run by the launcher (2 robots, 40 ticks, animation frames, robot 1 watched)."""
    out = tmp_path_factory.mktemp("run") / "d2"
    argv = [sys.executable, "-m", "swarm.cli", "run", "--runtime", "distributed", "--planner", "random", "--agents", "2",
            "--max-steps", "40", "--frame-every", "20", "--watch", "1", "--seed", "3", "--out", str(out)]
    res = subprocess.run(argv, capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return out


def test_collect_writes_what_swarm_run_wrote(finished_run, tmp_path, capsys):
    out = tmp_path / "collected"
    assert main(["collect", "--run-dir", str(finished_run), "--out", str(out)]) == 0
    assert "collected run: " in capsys.readouterr().out
    ran, got = _metrics(finished_run), _metrics(out)
    assert _without_wall(got) == _without_wall(ran)
    assert list(got) == list(ran)  # same keys in the same order: the same file, but for wall_s
    assert got["distributed"]["processes"] == {"sim": 0, "radio": 0, "agent-0": 0, "agent-1": 0}
    assert got["steps"] == 40 and got["distributed"]["missing_maps"] == []
    for name in ("coverage.png", "animation.gif", "scenario.json"):
        assert (out / name).read_bytes() == (finished_run / name).read_bytes(), name


def test_collect_into_the_run_dir_of_node_files_only(finished_run, tmp_path):
    """What a compose run leaves: scenario, endpoints and nodes/, no launcher files."""
    run = tmp_path / "compose"
    shutil.copytree(finished_run / "nodes", run / "nodes")
    shutil.copy(finished_run / "scenario.json", run / "scenario.json")
    (run / "endpoints.json").write_text(json.dumps({"run_id": "compose", "mode": "client",
                                                    "connect": ["tcp/router:7447"]}))
    assert main(["collect", "--run-dir", str(run), "--wait", "1"]) == 0
    for name in OUTPUTS:
        assert (run / name).is_file(), name
    ran, got = _metrics(finished_run), _metrics(run)
    facts = ("processes", "run_id", "hub", "radio_hub")
    assert got["distributed"]["processes"] == {} and got["distributed"]["run_id"] == "compose"
    assert got["distributed"]["hub"] is None and got["distributed"]["radio_hub"] is None
    strip = lambda m: {**_without_wall(m), "distributed": {k: v for k, v in m["distributed"].items()  # noqa: E731
                                                            if k not in facts}}
    assert strip(got) == strip(ran)
    assert (run / "animation.gif").read_bytes() == (finished_run / "animation.gif").read_bytes()


def test_what_the_nodes_recorded_and_what_the_launcher_knew(finished_run):
    assert recorded_view(finished_run, 2) == (1, 1)  # frames kept, robot 1 took the snapshots
    facts = run_facts(finished_run)
    ep = json.loads((finished_run / "endpoints.json").read_text())
    assert facts["run_id"] == ep["run_id"] and facts["hub"] == ep["hub"] and facts["radio_hub"] == ep["radio"]
    assert wait_for_results(finished_run, 2, 0) == []
    assert wait_for_results(finished_run, 3, 0.3) == ["agent-2.json"]  # waited, then gave up


def test_unusable_run_dirs_are_one_line_errors(finished_run, tmp_path, capsys):
    assert main(["collect", "--run-dir", str(tmp_path / "nope")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main(["collect", "--run-dir", str(tmp_path)]) == 2
    assert "scenario.json" in capsys.readouterr().err
    unfinished = tmp_path / "unfinished"
    (unfinished / "nodes").mkdir(parents=True)
    shutil.copy(finished_run / "scenario.json", unfinished / "scenario.json")
    assert main(["collect", "--run-dir", str(unfinished)]) == 2
    err = capsys.readouterr().err
    assert "has not finished" in err and len(err.strip().splitlines()) == 1
    assert main(["collect", "--run-dir", str(finished_run), "--out", str(tmp_path / "x"), "--watch", "5"]) == 2
    assert "--watch 5 names no robot" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["collect", "--run-dir", str(finished_run), "--wait", "-1"])
