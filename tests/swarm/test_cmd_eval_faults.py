"""``swarm eval faults``: levels from files and sweeps, fault windows, and a small report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarm.cli import main
from swarm.cmd_eval_faults import fault_windows, sweep_levels
from swarm.errors import UsageError
from swarm.faultplan import parse_fault_plan

ROOT = Path(__file__).resolve().parents[2]


def test_sweep_levels_one_plan_per_value_set_at_the_start_tick():
    levels = sweep_levels("loss=0.2, 0.8", 10, None)
    assert [lv.name for lv in levels] == ["loss=0.2", "loss=0.8"]
    assert [lv.value for lv in levels] == [0.2, 0.8]
    sched = levels[1].plan.radio_schedule()
    assert list(sched) == [10] and sched[10].loss == 0.8


def test_sweep_until_clears_the_radio_again():
    (lv,) = sweep_levels("latency=4", 5, 20)
    sched = lv.plan.radio_schedule()
    assert sched[5].latency_ticks == 4 and sched[20].latency_ticks is None
    assert fault_windows(lv.plan, 100) == [(5, 20)]


@pytest.mark.parametrize("spec, until, msg", [
    ("speed=1", None, "KEY one of"),
    ("loss", None, "KEY one of"),
    ("loss=", None, "no values"),
    ("loss=abc", None, "not a number"),
    ("loss=1.5", None, "loss"),
    ("latency=3", 0, "--sweep-until"),
])
def test_bad_sweeps_are_one_line(spec, until, msg):
    with pytest.raises(UsageError) as exc:
        sweep_levels(spec, 0, until)
    assert msg in str(exc.value) and "\n" not in str(exc.value)


def test_fault_windows_follow_the_radio_schedule():
    plan = parse_fault_plan({"event": [{"tick": 10, "loss": 1.0}, {"tick": 30, "clear": True},
                                       {"tick": 50, "partition": [[0], [1]]}]})
    assert fault_windows(plan, 80) == [(10, 30), (50, 80)]
    assert fault_windows(plan, 40) == [(10, 30)]
    assert fault_windows(None, 80) == []


def test_a_process_event_file_is_refused_in_one_line(tmp_path, capsys):
    rc = main(["eval", "faults", "--faults", str(ROOT / "scenarios" / "kill_agent.toml"), "--agents", "3",
               "--episodes", "1", "--max-steps", "200", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "process event" in err[0]


def test_no_levels_is_one_line(tmp_path, capsys):
    rc = main(["eval", "faults", "--episodes", "1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--sweep" in err[0]


def test_a_small_report_shows_the_loss_it_injected(tmp_path):
    out = tmp_path / "report"
    rc = main(["eval", "faults", "--planner", "random", "--sweep", "loss=1.0", "--sweep-from", "20", "--agents", "3",
               "--episodes", "2", "--max-steps", "80", "--workers", "1", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    cells = {(c["faults"], c["planner"]): c for c in summary["cells"]}
    assert set(cells) == {("none", "random"), ("loss=1.0", "random")}
    none, lossy = cells[("none", "random")], cells[("loss=1.0", "random")]
    assert none["episodes"] == lossy["episodes"] == 2
    assert none["radio_mean"]["dropped_loss"] == 0 and none["radio_mean"]["delivered"] > 0
    assert lossy["radio_mean"]["dropped_loss"] > 0
    assert lossy["radio_mean"]["delivered"] < none["radio_mean"]["delivered"]  # only ticks 0-19 deliver
    assert summary["levels"][1]["windows"] == [[20, 80]]
    report = (out / "report.md").read_text()
    assert "--sweep loss=1.0 --sweep-from 20" in report
    assert sum(1 for line in report.splitlines() if line.startswith("| none") or line.startswith("| loss=1.0")) == 2
    assert (out / "coverage.png").stat().st_size > 0 and (out / "sweep.png").stat().st_size > 0
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 4
