"""``swarm eval results``: refuses to run without loadable learned weights, before any episode."""

import policies.controllers as controllers
from swarm.cli import main


def test_results_page_needs_the_learned_weights(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(controllers, "WEIGHTS_DIR", tmp_path)
    page = tmp_path / "results.md"
    rc = main(["eval", "results", "--preset", "small", "--episodes", "1", "--out", str(page)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "learned planner cannot be loaded" in err and "swarm train navigation --preset small" in err
    assert len(err.strip().splitlines()) == 1
    assert not page.exists() and not (tmp_path / "results").exists()
