"""``swarm eval results``: refuses to run without loadable learned weights, before any episode."""

import pytest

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


def test_training_section_describes_each_policy_from_its_metadata(tmp_path, monkeypatch):
    import json

    from swarm.cmd_results import _training_section

    monkeypatch.setattr(controllers, "WEIGHTS_DIR", tmp_path)
    bc = {"teacher": "agents.planning.utility.UtilityPlanner", "rounds": 10, "labelled_states": 123, "kept": "round 7"}
    for task, args in (("navigation", {"probe_side": 19}),
                       ("exploration", {"map_decoder": True, "map_grid": 32, "neighbour_knots": 8})):
        meta = {"timesteps": 0, "net_arch": [256, 256], "wall_s": 600.0, "best": {"timesteps": 0},
                "tricks": {"behaviour_cloning": bc}, "args": {"learning_rate": 1e-4, **args}}
        controllers.policy_paths("small", task)[1].write_text(json.dumps(meta))
    rows = [r for r in _training_section("small") if r.startswith("| navigation") or r.startswith("| exploration")]
    assert len(rows) == 2
    nav, expl = rows
    assert "19x19 crop probe" in nav and "neighbour" not in nav
    assert "behaviour cloning of UtilityPlanner, 10 DAgger rounds, 123 labelled states, kept round 7" in expl
    assert "32x32 exploration map" in expl and "learned neighbour-distance score over 8 cells" in expl
    assert "| 10 min |" in expl


def test_by_n_section_averages_each_measure_over_difficulties():
    from swarm.cmd_results import DEFAULT_COLUMNS, _by_n_section

    def cell(t, area, overlap, rate, coll):
        return {"time_mean": t, "curve_area_mean": area, "overlap_mean": overlap,
                "bytes_per_robot_s_mean": rate, "collisions_mean": coll}

    tables = {p: {(5, 0.1): cell(10.0 + i, 0.5, 1.5, 100.0, 0.0), (5, 0.4): cell(30.0 + i, 0.7, 2.5, 300.0, 2.0),
                  (10, 0.1): cell(5.0, 0.9, 3.0, 50.0, 1.0)} for i, p in enumerate(DEFAULT_COLUMNS)}
    md, summary = _by_n_section(tables, [5, 10])
    assert summary[5]["t80"] == {p: 20.0 + i for i, p in enumerate(DEFAULT_COLUMNS)}
    assert summary[5]["curve_area"]["utility"] == 0.6 and summary[5]["overlap"]["frontier"] == 2.0
    assert summary[5]["bytes_per_robot_s"]["learned"] == 200.0 and summary[5]["collisions"]["learned"] == 1.0
    assert summary[10]["overlap"]["learned-shield"] == 3.0
    assert "| 5 | 20.0 | 21.0 | 22.0 | 23.0 | 1.0 / 1.0 / 1.0 / 1.0 |" in md
    assert "| 5 | overlap | 2.00 | 2.00 | 2.00 | 2.00 |" in md
    assert "| 10 | bytes per robot s | 50 | 50 | 50 | 50 |" in md


def test_planners_flag_picks_the_columns_and_rejects_unknown_names(tmp_path, capsys):
    from swarm.cmd_results import _by_n_section, _side_by_side
    from swarm.scenario import planner_list

    assert planner_list("utility, learned-shield") == ["utility", "learned-shield"]
    page = tmp_path / "results.md"
    for bad in ("learned,greedy", "utility,utility", ","):
        with pytest.raises(SystemExit) as exc:
            main(["eval", "results", "--planners", bad, "--out", str(page)])
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and "--planners" in err and "expected distinct planners" in err, bad
        assert len(err.splitlines()) == 1
    assert not page.exists()
    cell = {"time_mean": 1.0, "time_std": 0.0, "distance_mean": 2.0, "distance_std": 0.0, "reached": 1, "episodes": 1,
            "curve_area_mean": 0.5, "overlap_mean": 1.0, "bytes_per_robot_s_mean": 9.0, "collisions_mean": 0.0}
    tables = {"utility": {(5, 0.1): cell}, "learned-shield": {(5, 0.1): {**cell, "time_mean": 3.0}}}
    md = _side_by_side("T", ("N", "d"), [(5, 0.1)], tables, "time", ".1f")
    assert md[1] == "| N | d | utility | learned-shield |"
    assert md[3] == "| 5 | 0.10 | 1.0 ± 0.0 (1/1) | 3.0 ± 0.0 (1/1) |"
    by_n, _ = _by_n_section(tables, [5])
    assert "| 5 | 1.0 | 3.0 | 0.0 / 0.0 |" in by_n


def test_verdict_counts_cells_no_worse_than_cost_utility():
    from swarm.cmd_results import _verdict_section

    def cell(t, reached=2):
        return {"time_mean": t, "reached": reached, "episodes": 2}

    cells = [(5, 0.1), (5, 0.2), (10, 0.1)]
    tables = {"utility": {c: cell(10.0) for c in cells},
              "learned-choice": {(5, 0.1): cell(9.0), (5, 0.2): cell(10.0), (10, 0.1): cell(14.0, reached=1)},
              "frontier": {c: cell(1.0) for c in cells}}
    ucells = [(10, "circles"), (10, "corners")]
    utables = {"utility": {c: cell(20.0) for c in ucells}, "learned-choice": {(10, "circles"): cell(25.0), (10, "corners"): cell(15.0)}}
    md = _verdict_section(tables, utables, cells, ucells)
    rows = [r for r in md if r.startswith("| learned-choice")]
    assert rows == ["| learned-choice | 2 of 3 | 11.0 / 10.0 s | 1 of 2 | 20.0 / 20.0 s | 9 of 10 |"]
    assert not any(r.startswith("| frontier") for r in md)  # classical columns are not judged
    assert _verdict_section({"learned": tables["learned-choice"]}, {}, cells, ucells) == []  # nothing to compare with
