"""``swarm run --no-robot-sensing / --sensor-fp / --sensor-fn``: bad values end in one line; the
settings reach the scenario and survive ``scenario.json``."""

import json

import pytest

from swarm.cli import main
from swarm.scenario import Scenario, small_scenario


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--sensor-fp", "1", "--out", "x"],
        ["run", "--sensor-fp", "1.5", "--out", "x"],
        ["run", "--sensor-fn", "-0.1", "--out", "x"],
        ["run", "--sensor-fn", "often", "--out", "x"],
        ["run", "--sensor-fp", "nan", "--out", "x"],
        ["eval", "noise", "--sensor-fn", "1", "--out", "x"],
    ],
)
def test_bad_sensor_rates_end_in_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2
    assert len(err) == 1 and "expected a rate in [0, 1)" in err[0], err


def test_sensor_flags_reach_the_run(tmp_path):
    out = tmp_path / "run"
    code = main(["run", "--agents", "2", "--max-steps", "5", "--no-robot-sensing", "--sensor-fp", "0.01",
                 "--sensor-fn", "0.2", "--frame-every", "0", "--out", str(out)])
    assert code == 0
    sc = Scenario.from_file(out / "scenario.json")
    w = sc.preset.world
    assert (w.robot_sensing, w.sensor_fp, w.sensor_fn) == (False, 0.01, 0.2)
    assert small_scenario().preset.world.robot_sensing  # on by default


def test_scenario_files_keep_the_sensor_model_and_old_files_are_the_paper_model(tmp_path):
    sc = small_scenario()
    noisy = Scenario.from_dict({**sc.to_dict(), "sensor_fp": 0.125, "sensor_fn": 0.5})
    assert (noisy.preset.world.sensor_fp, noisy.preset.world.sensor_fn) == (0.125, 0.5)
    assert Scenario.from_dict(sc.to_dict()) == sc
    old = {k: v for k, v in sc.to_dict().items() if k not in ("robot_sensing", "sensor_fp", "sensor_fn")}
    assert Scenario.from_dict(old).preset.world.robot_sensing is False  # what such a run did
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps({**sc.to_dict(), "sensor_fn": 1.0}))
    with pytest.raises(ValueError, match="sensor_fn must be a rate in"):
        Scenario.from_file(path)
