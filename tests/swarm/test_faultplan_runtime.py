"""Fault scenario files in the distributed runtime: the same file and seed give the embedded
run's metrics bit for bit (latent codec, lossy, airtime-limited), the radio events land on the
same ticks with the same counters, message sizes agree tick by tick, and the process events
(kill + restart, pause + resume) happen to the agent processes."""

import json
from dataclasses import replace

import numpy as np
import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from agents.team import EmbeddedTeam
from swarm.faultplan import embedded_timeline, parse_fault_plan
from swarm.launcher import distributed_options, run_distributed
from swarm.scenario import build_grid, make_codec, make_controller, small_scenario
from tests.swarm.helpers import load_run, pids_alive
from tests.swarm.test_equivalence import SAME_METRICS

pytestmark = [pytest.mark.distributed, pytest.mark.faults, pytest.mark.timeout(240)]

PLAN = {"event": [
    {"tick": 0, "loss": 0.2, "noise": 0.02},
    {"tick": 12, "bandwidth": 12000},            # below one float32 latent message (16448 B): all dropped
    {"tick": 25, "bandwidth": 30000, "channel": 40000, "latency": 2},
    {"tick": 40, "partition": [[0], [1, 2]]},
    {"tick": 55, "clear": True, "loss": 0.1},
]}


def test_scenario_file_gives_identical_metrics_in_both_runtimes(tmp_path):
    sc = replace(small_scenario(n=3, steps=100, planner="random", seed=3), codec="latent",
                 faults=parse_fault_plan(PLAN, "plan.toml"))
    # the embedded run, as swarm.episode.run_embedded builds it, with a spy on the sizes its radio gets
    team = EmbeddedTeam(build_grid(sc), sc.preset, 3, make_controller(sc), make_codec(sc), seed=sc.seed,
                        fault_schedule=sc.faults.radio_schedule())
    sizes: list[int] = []
    schedule = team.radio.schedule

    def spy(*a, **kw):
        sizes.append(int(sum(kw["sizes"])))
        return schedule(*a, **kw)

    team.radio.schedule = spy  # type: ignore[method-assign]
    ref = team.run()
    want = embedded_timeline(sc.faults, team)
    out = tmp_path / "run"
    grid, metrics, curve, _ = run_distributed(sc, out, distributed_options(run_timeout=200))
    assert not pids_alive(out), "processes left behind"
    for key in SAME_METRICS:
        assert metrics[key] == ref[key], key
    assert curve == list(team.recorder.curve)
    got = metrics["faults_timeline"]
    assert [r["tick"] for r in got] == [0, 12, 25, 40, 55]
    assert got == want  # same ticks, events, resulting faults and counters just before
    radio = metrics["radio"]
    assert radio["dropped_bandwidth"] > 0 and radio["delivered"] > 0
    assert radio["dropped_loss"] > 0 and radio["dropped_fault"] > 0
    assert [json.loads(x) for x in (out / "faults_timeline.jsonl").read_text().splitlines()] == got
    assert load_run(out, 3)["radio_json"]["plan_applied"] == want
    # message sizes: the radio node's per-tick bytes (decoded wire messages) against the embedded team's
    radz = np.load(out / "nodes" / "radio.npz")
    assert radz["tick"].tolist() == list(range(100))
    assert radz["bytes"].tolist() == sizes


def test_process_events_kill_restart_pause_resume_agents(tmp_path):
    plan = parse_fault_plan({"event": [
        {"tick": 20, "kill": "agent:2", "restart_after": 2},
        # Robot 1 paused over the restart holds the lockstep world (each tick waits the 0.7 s
        # deadline for it) until tick 33, so the restarted robot 2 has several seconds to rejoin
        # however fast the cheap planner would otherwise run the remaining ticks; at most
        # 13 x 0.7 s, inside zenoh's 10 s lease, so the paused robot is not taken for lost.
        {"tick": 20, "pause": "agent:1", "resume_after": 13},
        {"tick": 80, "loss": 0.5},
    ]}, "procs.toml")
    sc = replace(small_scenario(n=3, steps=130, planner="random"), faults=plan)
    out = tmp_path / "run"
    _, metrics, _, _ = run_distributed(sc, out, distributed_options(run_timeout=200, deadline=0.7))
    assert not pids_alive(out), "processes left behind"
    timeline = metrics["faults_timeline"]
    procs = [(r["action"], r["process"], r["tick"]) for r in timeline if r["kind"] == "process"]
    assert procs == [("kill", "agent-2", 20), ("pause", "agent-1", 20), ("restart", "agent-2", 22),
                     ("resume", "agent-1", 33)]
    assert not any("error" in r for r in timeline), timeline
    assert all(r["at_tick"] >= r["tick"] for r in timeline if r["kind"] == "process")
    kill, restart = (r for r in timeline if r.get("process") == "agent-2")
    assert restart["old_pid"] == kill["pid"] and restart["pid"] != kill["pid"]
    assert [r["tick"] for r in timeline if r["kind"] == "radio"] == [80]
    run = load_run(out, 3)
    assert run["agents_json"][2]["restarts"] >= 1  # it came back from its checkpoint
    assert all(run["agents_json"][r]["status"] == "stopped" for r in (0, 1)), run["agents_json"]
    # Whether the restarted robot rejoins before a fast world ends is a race the plan cannot pin.
    assert run["agents_json"][2]["status"] in ("stopped", "terminated"), run["agents_json"][2]
    assert metrics["steps"] == 130
    codes = metrics["distributed"]["processes"]
    assert codes["sim"] == 0 and codes["agent-1"] == 0, codes


def test_process_events_kill_and_restart_the_radio_and_the_sim(tmp_path):
    plan = parse_fault_plan({"event": [
        {"tick": 30, "kill": "radio", "restart_after": 10},
        {"tick": 80, "kill": "sim", "restart_after": 0},
    ]}, "services.toml")
    sc = replace(small_scenario(n=3, steps=150, planner="random"), faults=plan)
    out = tmp_path / "run"
    _, metrics, _, _ = run_distributed(sc, out, distributed_options(run_timeout=200, deadline=5.0))
    assert not pids_alive(out), "processes left behind"
    timeline = [r for r in metrics["faults_timeline"] if r["kind"] == "process"]
    assert [(r["action"], r["process"], r["tick"]) for r in timeline] == [
        ("kill", "radio", 30), ("restart", "radio", 40), ("kill", "sim", 80), ("restart", "sim", 80)]
    assert all(r["at_tick"] >= r["tick"] and "error" not in r for r in timeline), timeline
    for kill, restart in (timeline[:2], timeline[2:]):
        assert restart["old_pid"] == kill["pid"] and restart["pid"] != kill["pid"]
    assert metrics["steps"] == 150  # the restarted sim continued the run to its end
    run = load_run(out, 3)
    assert run["sim_json"]["status"] == "ok"
    assert all(run["agents_json"][r]["status"] == "stopped" for r in (0, 1)), run["agents_json"]
    # Whether the restarted robot rejoins before a fast world ends is a race the plan cannot pin.
    assert run["agents_json"][2]["status"] in ("stopped", "terminated"), run["agents_json"][2]
