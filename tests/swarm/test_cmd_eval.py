"""Evaluation worker pool: safe after the parent process has run torch."""

import pytest
import torch

from sim.config import get_preset
from swarm.evaluation import run_all
from swarm.scenario import Scenario


def torch_episode(sc: dict) -> dict:
    """A stand-in episode that, like the learned planner's, runs torch in the worker."""
    x = torch.randn(2, 8, 64, 64)
    torch.nn.functional.conv2d(x, torch.randn(8, 8, 3, 3)).sum()
    return dict(sc)


@pytest.mark.timeout(120)
def test_workers_do_not_hang_after_torch_ran_in_the_parent(tmp_path):
    """``swarm eval results`` runs the navigation check (torch, OpenMP threads) before the
    episode pool; forked workers of such a parent can deadlock, spawned ones do not."""
    torch.set_num_threads(2)
    x = torch.randn(4, 8, 128, 128)
    w = torch.randn(16, 8, 4, 4)
    for _ in range(3):  # start torch's OpenMP thread pool in this process (what the encoder does)
        torch.nn.functional.conv2d(x, w, stride=2).sum()
        (x.reshape(4, -1)[:, :2048] @ torch.randn(2048, 512)).sum()
    scs = [Scenario(preset=get_preset("small"), difficulty=0.2, seed=s, n_agents=1, planner="random") for s in range(3)]
    results = run_all(scs, 2, tmp_path, "check", episode=torch_episode)
    assert [r["seed"] for r in results] == [0, 1, 2]
    assert (tmp_path / "episodes.jsonl").read_text().count("\n") == 3


def slow_episode(sc: dict) -> dict:
    """Writes the worker's pid, then takes far longer than the test waits."""
    import os
    import time
    from pathlib import Path

    (Path(sc["tag"]) / f"{os.getpid()}.pid").write_text("")
    time.sleep(300)
    return dict(sc)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.timeout(120)
@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux")
def test_workers_die_with_a_killed_parent(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    code = "\n".join([
        "import sys",
        "from pathlib import Path",
        "from swarm.evaluation import run_all",
        "from tests.swarm.test_cmd_eval import slow_episode",
        "class S:",
        "    def __init__(self, i): self.i = i",
        "    def to_dict(self): return {'tag': sys.argv[1], 'seed': self.i}",
        "run_all([S(0), S(1)], 2, Path(sys.argv[1]), 'x', episode=slow_episode)",
    ])
    parent = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], cwd=os.getcwd())
    deadline = time.time() + 60
    while len(list(tmp_path.glob("*.pid"))) < 2 and time.time() < deadline:
        time.sleep(0.2)
    pids = [int(p.stem) for p in tmp_path.glob("*.pid")]
    assert len(pids) == 2, "workers did not start"
    parent.send_signal(signal.SIGTERM)
    parent.wait(timeout=30)
    deadline = time.time() + 20
    while any(_alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(_alive(p) for p in pids), "workers outlived their parent"


def test_no_robot_sensing_reaches_every_episode_of_a_sweep():
    import argparse

    from swarm.evaluation import seeded_scenarios

    base = dict(preset="small", max_steps=50, codec="lossless", spawn="centre", episodes=2, seed=3)
    on = seeded_scenarios(argparse.Namespace(**base), "utility", [lambda s: s])
    off = seeded_scenarios(argparse.Namespace(**base, robot_sensing=False), "utility", [lambda s: s])
    assert [s.preset.world.robot_sensing for s in on] == [True, True]
    assert [s.preset.world.robot_sensing for s in off] == [False, False]
    assert [s.seed for s in off] == [3, 4]
