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


@pytest.mark.parametrize("name, damage", [
    ("sim.npz", "truncate"), ("agent-0.npz", "truncate"), ("radio.npz", "garbage"), ("sim.npz", "no grid")])
def test_corrupt_node_files_are_one_line_errors_naming_the_file(finished_run, tmp_path, capsys, name, damage):
    import numpy as np

    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    path = run / "nodes" / name
    if damage == "truncate":  # a node killed while writing
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(b"not an npz at all")
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != "grid"}
        np.savez(path, **arrays)
    assert main(["collect", "--run-dir", str(run), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert name in err and len(err.strip().splitlines()) == 1, err
    if damage == "no grid":
        assert "lacks the array(s) grid" in err


def _local(cmd, root, router):
    """A compose command on this machine: the volumes under ``root``, the router on loopback."""
    swap = lambda a: a.replace("tcp/router:7447", router).replace("/runs/", f"{root}/runs/").replace(  # noqa: E731
        "/broker", f"{root}/broker")
    return [swap(a) for a in cmd]


def test_a_compose_run_gives_the_launchers_results(finished_run, tmp_path):
    """The compose file's services, run as local processes in their order (setup; sim, radio;
    agents through their restart entrypoint; then the collector) against a zenoh router, give
    the metrics the launcher gave for the same scenario (lockstep: the same run)."""
    import os

    import yaml
    import zenoh

    from swarm.transport import free_tcp_port, tcp_endpoint

    text = (tmp_path / "c.yaml")
    assert main(["compose", "--agents", "2", "--planner", "random", "--max-steps", "40", "--frame-every", "20",
                 "--watch", "1", "--seed", "3", "--out", str(text)]) == 0
    services = yaml.safe_load(text.read_text())["services"]
    router = tcp_endpoint(free_tcp_port())
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps([router]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    bin_dir = os.path.dirname(sys.executable)
    procs = {}
    with zenoh.open(cfg):
        assert main(_local(services["setup"]["command"], tmp_path, router)) == 0
        try:
            for name in ("sim", "radio", "agent-0", "agent-1"):
                s = services[name]
                env = dict(os.environ, **s["environment"], PATH=f"{bin_dir}:{os.environ['PATH']}")
                entry = [a.replace("$$", "$") for a in s.get("entrypoint", [])]
                argv = (_local(entry, tmp_path, router) if entry else [sys.executable, "-m", "swarm.cli"])
                procs[name] = subprocess.Popen(argv + _local(s["command"], tmp_path, router), env=env,
                                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            assert procs["sim"].wait(timeout=120) == 0
            assert main(_local(services["collector"]["command"], tmp_path, router)) == 0
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                p.wait(10)
    run = tmp_path / "runs" / "compose"
    assert (run / "nodes" / "agent-1.started").is_file()  # the entrypoint marked the first start
    for name in OUTPUTS:
        assert (run / name).is_file(), name
    got, ran = _metrics(run), _metrics(finished_run)
    assert got["distributed"]["missing_maps"] == [] and got["distributed"]["agent_status"] == \
        ran["distributed"]["agent_status"]
    core = lambda m: {k: v for k, v in m.items() if k not in ("wall_s", "distributed")}  # noqa: E731
    assert core(got) == core(ran)
