"""Restarts of the services: SIGKILL and restart of the radio, SIGKILL of the sim with a
restart from its checkpoint (``swarm sim --resume``) and without one (the agents stop with
``sim_lost`` after their grace).  Every run ends with every surviving process exited cleanly, a
status per robot and the final map accuracy recorded (``runs/faults-report.jsonl``).

Unit tests first: the sim checkpoint round trip (a restored world given the same setpoints
continues bit for bit), refusal of a damaged or foreign checkpoint in one line, the radio's
persisted fault state."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim.radio import LinkFaults, LinkParams
from swarm.nodes.radio_core import faults_from_state, faults_state, load_radio_state
from swarm.nodes.sim_world import CHECKPOINT_FILE, JOURNAL_FILE, Checkpointer, CheckpointError, SimWorld, load_checkpoint
from swarm.scenario import small_scenario
from tests.swarm.helpers import ManualRun, load_run, maps_accuracy, restart_command, wait_until

from .conftest import REPORT

pytestmark = [pytest.mark.faults, pytest.mark.distributed, pytest.mark.timeout(300)]


# ----------------------------------------------------------------------------------------------
# unit: the sim checkpoint


def _drive(world: SimWorld, accels: np.ndarray, until: int, ckpt: Checkpointer | None = None, every: int = 10) -> None:
    live = np.ones(world.n, bool)
    while world.tick < until:
        world.sense()
        world.step(accels[world.tick], live)
        if ckpt is not None and world.tick % every == 0:
            ckpt.write({"note": "unit"}, [0.001] * world.tick)


def test_checkpoint_round_trip(tmp_path):
    sc = small_scenario(n=3, steps=100)
    accels = np.random.default_rng(7).uniform(-5, 5, size=(60, 3, 2))
    a = SimWorld(sc, frame_every=5)
    ckpt = Checkpointer(tmp_path, "run-a", a)
    ckpt.start()
    _drive(a, accels, 20, ckpt)                       # checkpoints at ticks 10 and 20
    assert ckpt.count == 2
    assert a.rec_from == 20 and len(a.rec["accel"]) == 0 and len(a.rec["pos"]) == 1  # journalled ticks left memory
    size = (tmp_path / "nodes" / CHECKPOINT_FILE).stat().st_size
    _drive(a, accels, 25)
    with open(tmp_path / "nodes" / JOURNAL_FILE, "ab") as fh:  # a chunk written by a sim killed before its checkpoint
        fh.write(b"\x85partial")
    _drive(a, accels, 45)

    b = SimWorld(sc, frame_every=5)
    meta = load_checkpoint(tmp_path, "run-a", b)
    assert meta["tick"] == b.tick == 20 and meta["counters"] == {"note": "unit", "tick_wall": [0.001] * 20}
    _drive(b, accels, 45)
    want, got = a.arrays(ckpt.chunks()), b.arrays()  # a spilled its journalled ticks from memory
    assert sorted(want) == sorted(got)
    for name in want:
        assert np.array_equal(want[name], got[name]), name
    assert b.coverage == a.coverage and np.array_equal(b.state.distance, a.state.distance)
    print(f"checkpoint: {ckpt.summary()} (file {size} B)")


def _garbage(path: Path) -> None:
    path.write_bytes(b"not a checkpoint at all")


@pytest.mark.parametrize("case,message", [
    ("missing", "no sim checkpoint"),
    ("garbage", "is not a sim checkpoint"),
    ("foreign_run", "is from run 'run-a', not 'run-b'"),
    ("other_world", "is of another world"),
    ("short_journal", "journal"),
])
def test_checkpoint_refused(tmp_path, case, message):
    sc = small_scenario(n=3, steps=100)
    world = SimWorld(sc)
    if case != "missing":
        ckpt = Checkpointer(tmp_path, "run-a", world)
        ckpt.start()
        _drive(world, np.zeros((20, 3, 2)), 10, ckpt)
    path = tmp_path / "nodes" / CHECKPOINT_FILE
    run_id, other = "run-a", SimWorld(sc)
    if case == "garbage":
        _garbage(path)
    elif case == "foreign_run":
        run_id = "run-b"
    elif case == "other_world":
        other = SimWorld(small_scenario(n=3, steps=100, seed=2))
    elif case == "short_journal":
        (tmp_path / "nodes" / JOURNAL_FILE).write_bytes(b"")
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path, run_id, other)
    text = str(err.value)
    assert message in text and "\n" not in text


def test_sim_resume_cli_refuses_bad_checkpoint(tmp_path):
    """``swarm sim --resume`` with a damaged checkpoint: exit code 2 and the reason in one line."""
    from swarm.keystore import write_keys

    sc = small_scenario(n=2, steps=50)
    (tmp_path / "scenario.json").write_text(json.dumps(sc.to_dict()))
    write_keys(tmp_path / "keys", 2)
    (tmp_path / "nodes").mkdir()
    _garbage(tmp_path / "nodes" / CHECKPOINT_FILE)
    p = subprocess.run([sys.executable, "-m", "swarm.cli", "sim", "--run-dir", str(tmp_path), "--run-id", "run-x",
                        "--resume"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    errors = [line for line in p.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "is not a sim checkpoint" in errors[0], p.stderr


def test_radio_fault_state_round_trip(tmp_path):
    f = LinkFaults(loss=0.25, latency_ticks=None, noise_sigma=0.01, down=frozenset({(0, 1), (2, 0)}),
                   partition=(frozenset({0}), frozenset({1, 2})),
                   per_link={(1, 2): LinkParams(loss=0.5, latency_ticks=3, noise_sigma=None)})
    assert faults_from_state(json.loads(json.dumps(faults_state(f)))) == f
    assert load_radio_state(tmp_path, "run-a") is None  # a fresh run: no state
    (tmp_path / "nodes").mkdir()
    (tmp_path / "nodes" / "radio-faults.json").write_text(json.dumps(
        {"v": 1, "t": "radio_state", "run_id": "run-a", "incarnation": 0, "faults": faults_state(f), "pending": []}))
    assert faults_from_state(load_radio_state(tmp_path, "run-a")["faults"]) == f
    with pytest.raises(ValueError, match="is from run 'run-a', not 'run-b'"):
        load_radio_state(tmp_path, "run-b")


# ----------------------------------------------------------------------------------------------
# integration


def _record(request, report: dict) -> dict:
    report = {"test": request.node.nodeid, "time": time.time(), **report}
    REPORT.parent.mkdir(parents=True, exist_ok=True)
    with REPORT.open("a") as fh:
        fh.write(json.dumps(report, default=str) + "\n")
    for k in ("status", "accuracy", "coverage"):
        request.node.user_properties.append((k, json.dumps(report.get(k), default=str)))
    return report


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_radio_sigkill_and_restart(fault_run, request):
    """Radio SIGKILLed at tick ~80 of a lockstep run with a partition in force, restarted from its
    processes.json command: the run finishes, the restarted radio rejoins with the partition
    still applied (no message crosses the groups after it was set), every robot stops cleanly."""
    run = fault_run(n=3, steps=900).start()
    run.wait_tick(10)
    run.faults("set", "--partition", "0:1,2")
    run.wait_tick(80)
    procs = run.processes()
    os.killpg(procs["radio"]["pid"], signal.SIGKILL)
    wait_until(lambda: _gone(procs["radio"]["pid"]), 10, "the radio did not die")
    killed_wall = time.time()
    log = open(run.out / "logs" / "radio-restart.log", "wb")
    radio = subprocess.Popen(restart_command(procs["radio"]["cmd"]), stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True)
    log.close()
    run.extra.append(radio)  # the fixture kills it whatever happens

    _, metrics, _, _ = run.bg.join(240)
    assert radio.wait(timeout=60) == 0
    res = load_run(run.out, run.n)
    status = {r: res["agents_json"].get(r, {}).get("status", "missing") for r in range(run.n)}
    codes = metrics["distributed"]["processes"]
    rj, sj = res["radio_json"], res["sim_json"]
    report = _record(request, {
        "status": status, "accuracy": metrics.get("accuracy"), "coverage": metrics.get("coverage"),
        "ticks": metrics.get("steps"), "radio": {k: rj.get(k) for k in ("status", "restarts", "resumed_at_tick",
                                                                        "previous_last_tick", "lost_in_flight")},
        "ticks_without_radio": sj["ticks_without_radio"], "exit_codes": codes, "restart_wait_s": time.time() - killed_wall})
    assert status == {r: "stopped" for r in range(run.n)}, status
    assert all(codes[f"agent-{r}"] == 0 for r in range(run.n)) and codes["sim"] == 0, codes
    assert codes["radio"] == -signal.SIGKILL
    assert rj["status"] == "ok" and rj["restarts"] == 1
    assert rj["resumed_at_tick"] is not None and 80 <= rj["resumed_at_tick"] < metrics["steps"]
    assert rj["previous_last_tick"] is not None and rj["previous_last_tick"] >= 79
    assert not {"stale_world", "future_tick"} & set(rj["rejects"]), rj["rejects"]
    assert sum(rj["missing_shares_per_robot"]) == 0 and sum(rj["stale_shares_per_robot"]) == 0
    # the sim went on without the radio and counted it
    events = [(e.get("role"), e["event"]) for e in sj["events"]]
    assert ("radio", "lost") in events and ("radio", "rejoined") in events, events
    assert sj["ticks_without_radio"] > 0 and sj["failsafe"] == 0
    # the partition set before the kill is in force after the restart: restored, not re-applied
    assert rj["faults"]["partition"] == [[0], [1, 2]]
    applied = [json.loads(line) for line in (run.out / "faults.jsonl").read_text().splitlines()]
    assert len(applied) == 1
    since = applied[0]["applied_from_tick"]
    counts = res["radio_npz"] if "radio_npz" in res else dict(np.load(run.out / "nodes" / "radio.npz"))
    cross = [(0, 1), (0, 2), (1, 0), (2, 0)]
    assert all(counts["count_delivered"][a, b] == 0 for a, b in cross)
    assert all(counts["count_dropped_fault"][a, b] > 0 for a, b in cross)  # the restarted radio cut them
    peers = {r: res["agents"][r]["peer_last_tick"][0] for r in range(run.n)}
    assert peers[0][1] < since and peers[0][2] < since and peers[1][0] < since and peers[2][0] < since, peers
    assert report["accuracy"] is not None and 0.0 <= report["accuracy"] <= 1.0


def _manual(tmp_path, request, grace: float, steps: int) -> ManualRun:
    sc = small_scenario(n=3, steps=steps, planner="random")
    args = ["--sim-grace", f"{grace:g}"]
    return ManualRun(sc, tmp_path / "run", node_args={"agent": args, "radio": args})


@pytest.fixture
def manual_runs(request):
    runs: list[ManualRun] = []
    yield runs
    left = [name for r in runs for name in r.cleanup()]
    assert not left, f"processes still running after the test: {left}"


def test_sim_sigkill_and_resume(tmp_path, request, manual_runs):
    """Sim SIGKILLed at tick ~80, restarted with --resume within the grace: the agents and the
    radio follow the rewound ticks and the run finishes with a status per robot."""
    run = _manual(tmp_path, request, grace=30, steps=250)
    manual_runs.append(run)
    run.start()
    run.wait_tick(85)  # between two checkpoints (every 10 ticks): the resumed sim rewinds
    assert run.kill("sim") == -signal.SIGKILL
    t_kill = time.monotonic()
    run.restart("sim", "--resume")
    codes = run.wait(120)
    _, metrics, _, _ = run.results()
    res = load_run(run.out, 3)
    status = {r: res["agents_json"].get(r, {}).get("status", "missing") for r in range(3)}
    sj, rj = res["sim_json"], res["radio_json"]
    rewound = {r: res["agents_json"][r].get("rewound_ticks", 0) for r in range(3)}
    report = _record(request, {
        "status": status, "accuracy": metrics.get("accuracy"), "coverage": metrics.get("coverage"),
        "ticks": metrics.get("steps"), "resumed_from_tick": sj["resumed_from_tick"], "rewound_ticks": rewound,
        "radio_rewinds": rj["rewinds"], "checkpoints": sj["checkpoints"], "exit_codes": codes,
        "wall_after_kill_s": time.monotonic() - t_kill})
    assert codes == {name: 0 for name in codes}, codes
    assert status == {r: "stopped" for r in range(3)}, status
    assert sj["status"] == "ok" and sj["restarts"] == 1
    resumed = sj["resumed_from_tick"]
    assert resumed % 10 == 0 and 80 <= resumed
    assert metrics["steps"] == 250 and len(res["sim"]["pos"]) == 251  # the whole trajectory, rewound part replaced
    assert all(res["agents_json"][r].get("sim_restarts") == 1 for r in range(3))
    # at most a checkpoint period (+ the tick in flight); a kill right after a checkpoint can
    # leave a robot with nothing to rewind (seen under heavy load), so 0 is allowed
    assert all(0 <= rewound[r] <= 10 + 1 for r in range(3)), rewound
    assert rj["status"] == "ok" and rj["sim_restarts"] == 1 and len(rj["rewinds"]) == 1
    assert rj["rewinds"][0]["to_tick"] == resumed
    assert sj["failsafe"] == 0 and sum(rj["missing_shares_per_robot"]) == 0
    assert not {"stale_world", "future_tick"} & set(rj["rejects"]), rj["rejects"]
    assert report["accuracy"] is not None and 0.0 <= report["accuracy"] <= 1.0


def test_sim_sigkill_without_restart(tmp_path, request, manual_runs):
    """Sim SIGKILLed and never restarted: every agent and the radio stop with ``sim_lost`` once
    their grace is over, and exit cleanly; nothing hangs."""
    grace = 3.0
    run = _manual(tmp_path, request, grace=grace, steps=2000)
    manual_runs.append(run)
    run.start()
    run.wait_tick(30)
    run.kill("sim")
    t_kill = time.monotonic()
    codes = run.wait(grace + 30)
    took = time.monotonic() - t_kill
    res_agents = {r: json.loads((run.out / "nodes" / f"agent-{r}.json").read_text()) for r in range(3)}
    status = {r: j["status"] for r, j in res_agents.items()}
    radio = json.loads((run.out / "nodes" / "radio.json").read_text())
    report = _record(request, {"status": status, "accuracy": maps_accuracy(run.out, run.sc),
                               "radio": radio["status"], "exit_codes": codes, "stopped_after_s": took,
                               "last_ticks": {r: j["last_tick"] for r, j in res_agents.items()}})
    assert status == {r: "sim_lost" for r in range(3)}, status
    assert radio["status"] == "sim_lost"
    assert {n: c for n, c in codes.items() if n != "sim"} == {n: 0 for n in codes if n != "sim"}, codes
    assert grace <= took < grace + 20, took
    assert all(j["last_tick"] >= 29 for j in res_agents.values())
    assert report["accuracy"] is not None and 0.0 <= report["accuracy"] <= 1.0
