"""THE central integration test: same seed and config, lossless radio, lockstep -> the embedded
and the distributed runtimes give bit-for-bit the same trajectories and the same final maps of
every robot (3 robots, small preset, 300 ticks), for the classical utility planner, for the learned
hierarchical policy behind its safety shield (shipped small-preset weights), for the learned
candidate choice and for the cheapest controller; and a robot's recording replays offline to the same outputs."""

import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from swarm.launcher import distributed_options, run_distributed  # noqa: E402
from swarm.nodes.agent_replay import verify_recording  # noqa: E402
from swarm.scenario import small_scenario
from tests.swarm.helpers import compare_with_reference, embedded_reference, load_run, pids_alive

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(150)]

SAME_METRICS = ("t80_s", "t90_s", "coverage", "distance_px", "distance_px_per_robot", "steps", "duration_s",
                "collisions", "collisions_obstacle", "collisions_robot", "accuracy", "bytes_sent",
                "bytes_sent_per_robot_s", "curve_area", "overlap_ratio", "rejected_messages", "radio",
                "rejected_commands")


@pytest.mark.parametrize("planner,record", [("utility", False), ("random", True), ("learned-shield", False),
                                            ("frontier-learned-nav", False), ("learned-choice", False)])
def test_distributed_lockstep_equals_embedded_bit_for_bit(tmp_path, planner, record):
    sc = small_scenario(n=3, steps=300, planner=planner)
    out = tmp_path / "run"
    grid, metrics, curve, frames = run_distributed(sc, out, distributed_options(record=record, run_timeout=120))
    assert not pids_alive(out), "processes left behind"
    ref = embedded_reference(sc)
    run = load_run(out, 3)
    assert compare_with_reference(ref, run) == []
    assert run["sim_json"]["failsafe"] == 0 and run["sim_json"]["lost_robots"] == []
    assert curve == ref["curve"]
    assert set(ref["metrics"]) <= set(metrics)
    for key in SAME_METRICS:
        assert metrics[key] == ref["metrics"][key], key
    assert metrics["radio"]["delivered"] > 0  # they did talk
    if planner in ("learned-shield", "frontier-learned-nav"):
        assert metrics["collisions"] == 0  # the shipped policy alone collides here (104 robot-ticks)
    assert metrics["distributed"]["missing_maps"] == []
    if record:
        replayed = verify_recording(out / "nodes" / "agent-1.rec")
        assert replayed.ticks == list(range(300))
        final = replayed.core.state_dict()
        for name in ("self_obs", "fused_obs", "fused_exp", "peer_last_tick"):
            assert (final[name] == run["agents"][1][name]).all(), name


def test_distributed_equals_embedded_with_spawn_anywhere(tmp_path):
    """Robots started across the map (``--spawn anywhere``): the sim node draws the embedded
    team's start positions from scenario.json, and the runs stay equal bit for bit."""
    from dataclasses import replace

    from sim.spawn import SpawnConfig

    sc = replace(small_scenario(n=3, steps=150, planner="random"), spawn=SpawnConfig("anywhere"))
    out = tmp_path / "run"
    grid, metrics, curve, frames = run_distributed(sc, out, distributed_options(run_timeout=120))
    assert not pids_alive(out), "processes left behind"
    ref = embedded_reference(sc)
    centre = sc.preset.world.size / 2
    assert (abs(ref["pos"][0] - centre) > sc.preset.world.clearing_radius).any()  # not the clearing's draw
    run = load_run(out, 3)
    assert compare_with_reference(ref, run) == []
    assert curve == ref["curve"]
    for key in SAME_METRICS:
        assert metrics[key] == ref["metrics"][key], key


def test_distributed_equals_embedded_with_robot_sensing_and_imperfect_sensors(tmp_path):
    """The sim node's sensor frames carry the sensed robots and the misread windows: with the
    radio silent (loss 1.0, robots know each other only by sight) and the sensors imperfect,
    the runs stay equal bit for bit."""
    from dataclasses import replace

    base = small_scenario(n=3, steps=200, planner="utility", loss=1.0)
    sc = replace(base, preset=base.preset.with_overrides(world={"sensor_fp": 0.002, "sensor_fn": 0.05}))
    assert sc.preset.world.robot_sensing
    out = tmp_path / "run"
    grid, metrics, curve, frames = run_distributed(sc, out, distributed_options(run_timeout=120))
    assert not pids_alive(out), "processes left behind"
    ref = embedded_reference(sc)
    run = load_run(out, 3)
    assert compare_with_reference(ref, run) == []
    assert curve == ref["curve"]
    for key in SAME_METRICS:
        assert metrics[key] == ref["metrics"][key], key
    assert metrics["radio"]["delivered"] == 0 and metrics["collisions_robot"] == 0
    assert metrics["accuracy"] < 1.0  # the misreads did reach the maps
