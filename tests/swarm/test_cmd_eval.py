"""Evaluation worker pool: safe after the parent process has run torch."""

import pytest
import torch

from swarm.cmd_eval import _run_all
from swarm.scenario import Scenario
from sim.config import get_preset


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
    results = _run_all(scs, 2, tmp_path, "check", episode=torch_episode)
    assert [r["seed"] for r in results] == [0, 1, 2]
    assert (tmp_path / "episodes.jsonl").read_text().count("\n") == 3
