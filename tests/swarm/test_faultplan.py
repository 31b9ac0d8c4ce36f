"""Fault scenario files: parsing and one-line refusals, the timeline landing on its ticks in the
embedded runtime, airtime budgets against the codecs, and the shipped example files."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from agents.team import EmbeddedTeam
from sim.radio import LinkFaults
from swarm import cli
from swarm.faultplan import FaultPlan, FaultPlanError, apply_events, load_fault_plan, parse_fault_plan
from swarm.scenario import Scenario, build_grid, make_codec, make_controller, small_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _write(tmp_path, text, name="f.toml"):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


# -- parsing ------------------------------------------------------------------------------------

def test_every_event_key_parses_and_composes():
    plan = parse_fault_plan({"event": [
        {"tick": 10, "loss": 0.5, "noise": 0.01, "latency": 3, "bandwidth": 20000, "channel": 40000.5},
        {"tick": 5, "partition": [[0, 1], [2]], "down": ["2:0", "0:2"]},
        {"tick": 10, "bandwidth": "off", "partition": []},
        {"tick": 20, "clear": True, "loss": 0.1},
        {"tick": 30, "kill": "agent:2", "restart_after": 4},
        {"tick": 31, "pause": "agent:1", "resume_after": 2},
    ]})
    assert [e.tick for e in plan.events] == [5, 10, 10, 20, 30, 31]  # by tick, file order within one
    sched = plan.radio_schedule()
    assert sorted(sched) == [5, 10, 20]
    assert sched[5] == LinkFaults(partition=(frozenset({0, 1}), frozenset({2})), down=frozenset({(0, 2), (2, 0)}))
    f10 = sched[10]
    assert (f10.loss, f10.noise_sigma, f10.latency_ticks, f10.channel) == (0.5, 0.01, 3, 40000.5)
    assert math.isinf(f10.bandwidth) and f10.partition == () and f10.down == frozenset({(0, 2), (2, 0)})
    assert sched[20] == LinkFaults(loss=0.1)  # clear first, then the event's own keys
    assert [(e.kill, e.restart_after) for e in plan.process_events if e.kill] == [("agent-2", 4)]
    assert [(e.pause, e.resume_after) for e in plan.process_events if e.pause] == [("agent-1", 2)]
    # the JSON form (scenario.json) round-trips
    again = FaultPlan.from_json(json.loads(json.dumps(plan.to_json())))
    assert again.events == plan.events and again.radio_schedule() == sched
    assert apply_events(LinkFaults(latency_ticks=7), plan.by_tick[5]).latency_ticks == 7  # untouched keys stay


def test_shipped_scenario_files_are_valid():
    files = sorted(SCENARIOS.glob("*.toml"))
    assert {f.name for f in files} >= {"blackout.toml", "partition.toml", "lossy_latent.toml", "airtime.toml",
                                       "kill_agent.toml"}
    for f in files:
        plan = load_fault_plan(f, 10, 9000, "distributed")
        assert plan.events
    assert load_fault_plan(SCENARIOS / "kill_agent.toml").process_events
    with pytest.raises(FaultPlanError, match="embedded runtime has no processes"):
        load_fault_plan(SCENARIOS / "kill_agent.toml", 10, 9000, "embedded")


@pytest.mark.parametrize("text,needle", [
    (b"\x89PNG\r\n\x1a\n\x00\x00", "not a TOML fault file"),
    ("[[event]\ntick = 3", "not a TOML fault file"),
    ("[[event]]\ntick = 3\nlos = 0.5\n", "unknown key 'los'"),
    ("speed = 3\n[[event]]\ntick = 1\nloss = 0.1\n", "unknown top-level key 'speed'"),
    ("[[event]]\nloss = 0.5\n", "no tick"),
    ("[[event]]\ntick = -1\nloss = 0.5\n", "tick must be >= 0"),
    ("[[event]]\ntick = 1.5\nloss = 0.5\n", "tick must be an integer"),
    ("[[event]]\ntick = 100\nloss = 0.5\n", "tick 100 is past the run's last tick 99"),
    ("[[event]]\ntick = 3\nloss = 1.5\n", "loss must be finite and in [0, 1]"),
    ("[[event]]\ntick = 3\nbandwidth = 0\n", "bandwidth"),
    ("[[event]]\ntick = 3\nchannel = \"fast\"\n", "channel"),
    ("[[event]]\ntick = 3\npartition = [[0, 1], [3]]\n", "robot 3 is not in a team of 3"),
    ("[[event]]\ntick = 3\npartition = [[0, 1], [1, 2]]\n", "a robot is in two groups"),
    ("[[event]]\ntick = 3\ndown = [\"0-1\"]\n", "'0-1' is not a directed link A:B"),
    ("[[event]]\ntick = 3\ndown = [\"1:1\"]\n", "joins a robot to itself"),
    ("[[event]]\ntick = 3\ndown = [\"0:7\"]\n", "robot 7 is not in a team of 3"),
    ("[[event]]\ntick = 3\nkill = \"agent:5\"\n", "robot 5 is not in a team of 3"),
    ("[[event]]\ntick = 3\nkill = \"robot\"\n", "kill must be one of"),
    ("[[event]]\ntick = 3\npause = \"radio\"\n", "pause takes \"agent:K\""),
    ("[[event]]\ntick = 3\nkill = \"sim\"\nrestart_after = 4\n", "restart_after for the sim must be 0"),
    ("[[event]]\ntick = 3\nresume_after = 4\n", "resume_after belongs to a pause event"),
    ("[[event]]\ntick = 3\nkill = \"agent:1\"\n", "embedded runtime has no processes"),
    ("[[event]]\ntick = 3\nloss = 0.2\nkill = \"agent:1\"\n", "radio and process faults in one event"),
    ("[[event]]\ntick = 3\n", "the event changes nothing"),
    ("[[event]]\ntick = 3\nclear = false\n", "clear must be true"),
    ("description = \"nothing\"\n", "no [[event]] tables"),
])
def test_bad_fault_files_fail_in_one_line_before_anything_runs(tmp_path, capsys, text, needle):
    path = _write(tmp_path, text)
    out = tmp_path / "run"
    code = cli.main(["run", "--agents", "3", "--max-steps", "100", "--faults", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and needle in err, err
    assert str(path) in err
    assert not out.exists()  # refused before anything started


def test_missing_fault_file_and_bad_airtime_flags_are_one_line(tmp_path, capsys):
    assert cli.main(["run", "--agents", "3", "--faults", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot read the fault file" in err
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--agents", "3", "--bandwidth", "-3", "--out", str(tmp_path / "r")])
    assert exc.value.code == 2
    assert "bytes/s > 0" in capsys.readouterr().err


def test_scenario_carries_the_plan_and_checks_it():
    plan = parse_fault_plan({"event": [{"tick": 5, "loss": 1.0}, {"tick": 7, "kill": "agent:1"}]}, "x.toml")
    sc = Scenario(small_scenario(n=3, steps=50).preset, 0.3, 1, 3, faults=plan)
    back = Scenario.from_dict(json.loads(json.dumps(sc.to_dict())))
    assert back.faults is not None and back.faults.events == plan.events and back == sc
    with pytest.raises(ValueError, match="robot 1 is not in a team of 1"):
        Scenario(sc.preset, 0.3, 1, 1, faults=plan)
    with pytest.raises(ValueError, match="past the run's last tick 4"):
        Scenario(small_scenario(n=3, steps=5).preset, 0.3, 1, 3, faults=plan)


# -- the timeline lands on its ticks (embedded) ----------------------------------------------------

def _team(sc, plan=None):
    return EmbeddedTeam(build_grid(sc), sc.preset, sc.n_agents, make_controller(sc), make_codec(sc), seed=sc.seed,
                        fault_schedule=None if plan is None else plan.radio_schedule())


def _per_tick(team, ticks):
    """Radio totals after each tick's schedule (index k: the messages sent at tick k included)."""
    out = []
    for _ in range(ticks):
        team.step()
        out.append(team.radio.totals())
    return out


def test_radio_events_land_exactly_on_their_tick_embedded():
    # robots start together in the clearing: they hear each other during the first ticks
    sc = small_scenario(n=3, steps=40, planner="random")
    plan = parse_fault_plan({"event": [{"tick": 6, "loss": 1.0}, {"tick": 9, "clear": True},
                                       {"tick": 12, "bandwidth": 100}, {"tick": 15, "bandwidth": "off"}]})
    team = _team(sc, plan)
    totals = _per_tick(team, 20)
    delta = {k: {c: totals[k][c] - (totals[k - 1][c] if k else 0) for c in totals[k]} for k in range(20)}
    assert all(delta[k]["delivered"] > 0 for k in (5, 9, 11, 15)), delta
    assert all(delta[k]["delivered"] == 0 and delta[k]["dropped_loss"] > 0 for k in (6, 7, 8))
    assert all(delta[k]["dropped_bandwidth"] == 0 for k in (11, 15, 16))
    assert all(delta[k]["dropped_bandwidth"] > 0 and delta[k]["delivered"] == 0 for k in (12, 13, 14))  # > 100 B: never
    assert team.faults_applied == [(6, totals[5]), (9, totals[8]), (12, totals[11]), (15, totals[14])]
    # the same as a run without a plan until tick 6
    ref = _per_tick(_team(sc), 6)
    assert ref == totals[:6]


def test_run_writes_the_applied_timeline(tmp_path):
    f = _write(tmp_path, "[[event]]\ntick = 4\nloss = 1.0\n[[event]]\ntick = 4\nlatency = 2\n"
                         "[[event]]\ntick = 10\nclear = true\n")
    out = tmp_path / "run"
    assert cli.main(["run", "--agents", "3", "--max-steps", "30", "--planner", "random", "--faults", str(f),
                     "--frame-every", "0", "--out", str(out)]) == 0
    lines = [json.loads(x) for x in (out / "faults_timeline.jsonl").read_text().splitlines()]
    assert [(r["tick"], r["events"]) for r in lines] == [(4, [1, 2]), (10, [3])]
    assert lines[0]["faults"]["loss"] == 1.0 and lines[0]["faults"]["latency"] == 2
    assert lines[1]["faults"]["loss"] is None
    assert lines[0]["counts_before"]["sent"] == 4 * 6  # 4 ticks, 3 robots, 2 links each
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["faults_timeline"] == lines
    assert json.loads((out / "scenario.json").read_text())["faults"]["events"][0] == {"tick": 4, "loss": 1.0}


# -- airtime against the codecs -------------------------------------------------------------------

def test_airtime_limited_latent_run_drops_and_lossless_fits():
    """15 kB/s per transmitter: a float32 latent message (64 B + 2 x 8 KiB = 16448 B) is larger
    than the bucket (1 s of budget) and never goes out; the lossless maps of these first ticks fit."""
    from policies.latent_codec import LatentCodec, load_autoencoder

    sc = small_scenario(n=3, steps=60, planner="random", bandwidth=15000.0)
    grid = build_grid(sc)
    runs = {}
    for name, codec in (("lossless", make_codec(sc)), ("latent", LatentCodec(load_autoencoder("small")))):
        team = EmbeddedTeam(grid, sc.preset, 3, make_controller(sc), codec, seed=sc.seed)
        team.run()
        runs[name] = team.summary()
    lat, ll = runs["latent"]["radio"], runs["lossless"]["radio"]
    assert lat["dropped_bandwidth"] > 0 and lat["delivered"] == 0
    assert ll["dropped_bandwidth"] == 0 and ll["delivered"] > 0
    assert runs["latent"]["bytes_sent"] > 10 * runs["lossless"]["bytes_sent"]  # bytes offered, not carried


def test_airtime_off_is_the_paper_radio_exactly():
    """No limit and limits nothing reaches give the same episode, bit for bit."""
    base = small_scenario(n=3, steps=60, planner="random", loss=0.3)
    huge = small_scenario(n=3, steps=60, planner="random", loss=0.3, bandwidth=1e12, channel=1e12)
    a, b = _team(base), _team(huge)
    a.run()
    b.run()
    assert b.radio.airtime_on and not a.radio.airtime_on
    sa, sb = a.summary(), b.summary()
    assert sa == sb
    assert np.array_equal(a.state.pos, b.state.pos)


# -- interactive airtime (swarm faults set --bandwidth/--channel) -----------------------------------

def test_airtime_fault_commands_travel_and_apply():
    from swarm.args import bytes_rate_or_off as parse_rate
    from swarm.nodes.radio_core import faults_after, faults_from_state, faults_state
    from swarm.wire.control import FaultCommand, decode_control, encode_control
    from swarm.wire.rejects import WireError

    cmd = FaultCommand("set", bandwidth=parse_rate("off"), channel=parse_rate("5000"), seq=4)
    assert decode_control(encode_control(cmd)) == cmd
    f = faults_after(LinkFaults(loss=0.2), cmd, 3)
    assert math.isinf(f.bandwidth) and f.channel == 5000.0 and f.loss == 0.2
    state = faults_state(f)
    assert state["bandwidth"] == "off" and faults_from_state(json.loads(json.dumps(state))) == f
    with pytest.raises(ValueError, match="per robot"):
        faults_after(f, FaultCommand("set", bandwidth=10.0, link=(0, 1)), 3)
    with pytest.raises(WireError):
        encode_control(FaultCommand("set", channel=0.0))
    with pytest.raises(WireError):
        encode_control(FaultCommand("set", bandwidth=100.0, link=(0, 1)))
