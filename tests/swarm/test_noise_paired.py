"""Paired noise test (swarm/noise_paired.py): shadow minds fuse the driving minds' inputs."""

from __future__ import annotations

import numpy as np
import pytest

from sim.config import get_preset
from swarm import noise_paired
from swarm.scenario import Scenario


def _scenario(codec: str, steps: int, sigma: float = 0.0, trust: float = 0.8) -> Scenario:
    preset = get_preset("small").with_overrides(episode={"max_steps": steps}, radio={"noise_sigma": sigma},
                                                mind={"trust": trust})
    return Scenario(preset=preset, difficulty=0.3, seed=3, n_agents=3, planner="utility", codec=codec)


def _capture(monkeypatch):
    """Keep the shadows and the team of the next paired episode."""
    seen = {}
    real_minds, real_team = noise_paired.Minds, None

    class Spy(real_minds):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            seen.setdefault("shadows", []).append(self)

    monkeypatch.setattr(noise_paired, "Minds", Spy)
    import agents.team as team_mod

    real_team = team_mod.EmbeddedTeam

    class TeamSpy(real_team):
        def __post_init__(self):
            super().__post_init__()
            seen["team"] = self

    monkeypatch.setattr(team_mod, "EmbeddedTeam", TeamSpy)
    return seen


@pytest.mark.parametrize("codec, sigma", [("lossless", 0.0), ("latent", 0.004)])
def test_shadow_with_the_driving_beta_reproduces_the_driving_maps(monkeypatch, codec, sigma):
    import torch  # noqa: F401  (a hard dependency: a broken install fails here)
    if codec == "latent":
        from policies.latent_codec import weights_path

        if not weights_path("small").exists():
            pytest.skip("no shipped small-preset autoencoder")
    seen = _capture(monkeypatch)
    sc = _scenario(codec, steps=40 if codec == "lossless" else 25, sigma=sigma, trust=0.8)
    out = noise_paired.run_paired_episode(sc.to_dict(), betas=[0.1, 0.8, 1.0])
    assert set(out["paired_accuracy"]) == {0.1, 0.8, 1.0}
    assert all(0.0 <= a <= 1.0 for a in out["paired_accuracy"].values())
    team, shadows = seen["team"], {m.cfg.trust: m for m in seen["shadows"]}
    assert team.tick == out["steps"] > 0
    same = shadows[0.8]
    assert np.array_equal(same.fused_obs, team.minds.fused_obs) and np.array_equal(same.fused_exp, team.minds.fused_exp)
    assert np.array_equal(same.self_exp, team.minds.self_exp)  # self maps never depend on fusion
    assert out["paired_accuracy"][0.8] == out["drive_accuracy"]
    # every shadow heard the same deliveries: the explored maps agree whatever beta
    assert all(np.array_equal(m.fused_exp, team.minds.fused_exp) for m in shadows.values())


def test_cli_paired_noise_table(tmp_path, capsys):
    from swarm import cli

    rc = cli.main(["eval", "noise", "--paired", "--codec", "lossless", "--beta", "0.2,0.9", "--sigma", "0", "--agents", "2",
                   "--episodes", "1", "--max-steps", "30", "--workers", "1", "--out", str(tmp_path)])
    assert rc == 0
    text = (tmp_path / "results.md").read_text()
    assert "paired (driven with beta=0.8" in text and "| 0.2 |" in text and "| 0.9 |" in text
    assert (tmp_path / "utility" / "accuracy.csv").read_text().count("\n") == 3


def test_cli_rejects_bad_beta(tmp_path):
    from swarm import cli

    assert cli.main(["eval", "noise", "--paired", "--beta", "0.2,1.5", "--sigma", "0", "--out", str(tmp_path)]) == 2


def test_robot_accuracy_is_the_paper_formula_per_robot():
    from agents import bitmaps
    from sim.metrics import map_accuracy

    rng = np.random.default_rng(0)
    truth = rng.random((20, 70)) < 0.3
    obs, exp = rng.random((3, 20, 70)) < 0.3, rng.random((3, 20, 70)) < 0.5
    exp[2] = False
    got = noise_paired.robot_accuracy(bitmaps.pack(truth), bitmaps.pack(obs), bitmaps.pack(exp))
    want = [map_accuracy(truth, obs[i], exp[i]) for i in range(3)]
    assert got.tolist() == pytest.approx(want, abs=1e-15) and got[2] == 1.0


def test_contact_accuracy_is_reported_per_beta():
    sc = _scenario("lossless", steps=40)
    out = noise_paired.run_paired_episode(sc.to_dict(), betas=[0.1, 0.9])
    assert out["contact_robot_ticks"] > 0  # three robots start side by side and hear each other
    assert set(out["contact_accuracy"]) == {0.1, 0.9}
    assert all(0.9 < a <= 1.0 for a in out["contact_accuracy"].values())
