"""SIGKILL of an agent with restart: the robot's periodic checkpoint, its restore, and
the supervisor's ``--restart-agents`` policy.

Unit: a checkpoint round trip gives identical maps; one of another robot or run, or a truncated
file, is refused in one line and nothing is lost (the file and the mind stay as they were).
Integration: a lockstep run of 3 robots; agent 1 is SIGKILLed after tick ~100; the supervisor
restarts it with ``--resume``; it restores the maps of its last checkpoint (at most 10 ticks =
1 s before it died; self maps checked bit for bit against the ones sensed along the sim's
trajectory, fused maps against the embedded reference) and rejoins; every other process stays
alive; the run ends with a status per robot and its accuracy recorded."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from agents import bitmaps
from swarm.launcher import AgentRestarter
from swarm.nodes.agent_checkpoint import (
    CHECKPOINT_FORMAT,
    Checkpoint,
    CheckpointError,
    checkpoint_path,
    decode_checkpoint,
    read_checkpoint,
    restart_seed,
    write_checkpoint,
)
from swarm.nodes.agent_core import AgentCore
from swarm.nodes.agent_node import resume_core, run_agent
from swarm.nodes.agent_replay import verify_recording
from swarm.scenario import small_scenario
from tests.swarm.helpers import MAP_FIELDS, stop_run

pytestmark = [pytest.mark.faults, pytest.mark.distributed, pytest.mark.timeout(300)]

RUN_ID = "run-ckpt"


def _team(sc, ticks: int):
    from agents.team import EmbeddedTeam
    from swarm.scenario import build_grid, make_codec, make_controller

    team = EmbeddedTeam(build_grid(sc), sc.preset, sc.n_agents, make_controller(sc), make_codec(sc), seed=sc.seed)
    for _ in range(ticks):
        team.step()
    return team


def _row(state: dict, r: int) -> dict:
    return {k: v[r: r + 1].copy() for k, v in state.items()}


@pytest.fixture(scope="module")
def explored():
    """(scenario, robot 1's mind state after 30 embedded ticks): real maps, real radio memory."""
    sc = small_scenario(n=3, steps=100, planner="random")
    team = _team(sc, 30)
    st = _row(team.minds.state_dict(), 1)
    assert st["self_exp"].any() and (st["peer_last_tick"] >= 0).any()
    return sc, st


def _ckpt(st: dict, robot: int = 1, run_id: str = RUN_ID, tick: int = 29) -> Checkpoint:
    return Checkpoint(run_id=run_id, robot=robot, tick=tick, state=st,
                      counters={"counts": {"ticks": 30}, "nonfinite_setpoints": 0, "mind_rejected": {"own_message": 2}},
                      history={"ticks": np.arange(30, dtype=np.int64), "targets": np.ones((30, 2)),
                               "sent": np.zeros((30, 2))})


def test_checkpoint_round_trip_gives_identical_maps(explored, tmp_path):
    sc, st = explored
    path = tmp_path / "agent-1.ckpt"
    size = write_checkpoint(path, _ckpt(st))
    assert path.stat().st_size == size and not list(tmp_path.glob("*.tmp"))  # atomic: no temporary left
    back = read_checkpoint(path, RUN_ID, 1)
    assert (back.run_id, back.robot, back.tick, back.restarts) == (RUN_ID, 1, 29, 0)
    assert back.counters["mind_rejected"] == {"own_message": 2}
    assert np.array_equal(back.history["ticks"], np.arange(30))
    core = AgentCore(sc, 1)
    core.restore(back)
    got = core.state_dict()
    for name in MAP_FIELDS + ("ids",):
        assert got[name].dtype == st[name].dtype and np.array_equal(got[name], st[name]), name
    assert core.minds.rejected["own_message"] == 2


def test_checkpoint_cost_is_small(explored, tmp_path):
    """What one checkpoint of the small preset costs (bytes, ms with fsync); reported."""
    _, st = explored
    path = tmp_path / "agent-1.ckpt"
    long = _ckpt(st)
    long.history = {"ticks": np.arange(9000, dtype=np.int64), "targets": np.ones((9000, 2)), "sent": np.ones((9000, 2))}
    sizes, ms = {}, {}
    for name, ck in (("tick30", _ckpt(st)), ("tick9000", long)):
        times = []
        for _ in range(10):
            t0 = time.perf_counter()
            sizes[name] = write_checkpoint(path, ck)
            times.append(1000 * (time.perf_counter() - t0))
        ms[name] = float(np.median(times))
    print(f"checkpoint cost: {sizes} bytes, {ms} ms (median of 10, fsync included)")
    maps = sum(st[k].nbytes for k in ("self_obs", "self_exp", "fused_obs", "fused_exp"))
    assert sizes["tick30"] < maps + 8192  # the packed maps plus a few KiB
    assert ms["tick30"] < 250


@pytest.mark.parametrize("case", ["robot", "run", "truncated", "garbage", "format"])
def test_a_bad_checkpoint_is_refused_and_nothing_is_lost(explored, tmp_path, case):
    sc, st = explored
    path = tmp_path / "agent-1.ckpt"
    write_checkpoint(path, _ckpt(st, robot=2 if case == "robot" else 1, run_id="other-run" if case == "run" else RUN_ID))
    data = path.read_bytes()
    if case == "truncated":
        data = data[: len(data) // 2]
    elif case == "garbage":
        data = b"\x00" * 100
    elif case == "format":
        ck = decode_checkpoint(data)
        import swarm.nodes.agent_checkpoint as an

        old, an.CHECKPOINT_FORMAT = an.CHECKPOINT_FORMAT, "swarm-agent-checkpoint/0"
        try:
            data = an.encode_checkpoint(ck)
        finally:
            an.CHECKPOINT_FORMAT = old
    path.write_bytes(data)
    match = {"robot": "robot 2's, not robot 1's", "run": "of run 'other-run', not of this run",
             "truncated": "unreadable", "garbage": "unreadable", "format": CHECKPOINT_FORMAT}[case]
    with pytest.raises(CheckpointError, match=match) as info:
        read_checkpoint(path, RUN_ID, 1)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    # through the node's resume path: refused, the file and the (fresh) mind untouched
    (tmp_path / "nodes").mkdir(exist_ok=True)
    node_path = checkpoint_path(tmp_path, 1)
    node_path.write_bytes(data)
    core = AgentCore(sc, 1)
    before = core.state_dict()
    with pytest.raises(CheckpointError, match=match):
        resume_core(core, tmp_path, RUN_ID, logging.getLogger("test"))
    assert node_path.read_bytes() == data
    assert all(np.array_equal(before[k], v) for k, v in core.state_dict().items())


def test_a_checkpoint_of_another_team_does_not_fit(explored, tmp_path):
    sc, st = explored
    (tmp_path / "nodes").mkdir()
    write_checkpoint(checkpoint_path(tmp_path, 1), _ckpt(st))
    core = AgentCore(small_scenario(n=4, steps=100, planner="random"), 1)
    with pytest.raises(CheckpointError, match="does not fit robot 1's mind: checkpoint peer_last_tick has shape"):
        resume_core(core, tmp_path, RUN_ID, logging.getLogger("test"))
    assert not core.minds.self_exp.any()


def test_resume_without_a_checkpoint_starts_fresh(explored, tmp_path):
    sc, _ = explored
    core = AgentCore(sc, 1)
    ckpt, data, restarts = resume_core(core, tmp_path, RUN_ID, logging.getLogger("test"))
    assert ckpt is None and data is None and restarts == 1 and not core.minds.self_exp.any()


def test_restart_seed_is_deterministic_and_its_own_stream():
    assert restart_seed(1, 1, 100) == restart_seed(1, 1, 100)
    seeds = {restart_seed(1, 1, 100), restart_seed(1, 2, 100), restart_seed(1, 1, 110), restart_seed(2, 1, 100),
             restart_seed(1, 1, -1)}
    assert len(seeds) == 5 and 1 not in seeds


def test_agent_process_refuses_a_bad_checkpoint_with_exit_code_2(explored, tmp_path, caplog):
    """``swarm agent --resume`` with another run's checkpoint: one line on the log, exit 2, no
    session opened, the checkpoint file kept."""
    from swarm.keystore import write_keys
    from swarm.nodes.common import NodeOptions
    from swarm.transport import TransportSettings

    sc, st = explored
    (tmp_path / "scenario.json").write_text(json.dumps(sc.to_dict()))
    write_keys(tmp_path / "keys", sc.n_agents, overwrite=True)
    (tmp_path / "nodes").mkdir()
    write_checkpoint(checkpoint_path(tmp_path, 1), _ckpt(st, run_id="other-run"))
    data = checkpoint_path(tmp_path, 1).read_bytes()
    opts = NodeOptions(run_dir=tmp_path, run_id=RUN_ID, clock="lockstep", deadline=None, supervised=False,
                       transport=TransportSettings(), startup_timeout=1.0)
    with caplog.at_level(logging.ERROR):
        code = asyncio.run(run_agent(opts, 1, resume=True, log=logging.getLogger("test.agent1")))
    assert code == 2
    assert any("not of this run" in r.getMessage() for r in caplog.records)
    assert checkpoint_path(tmp_path, 1).read_bytes() == data


class _FakeGroup:
    def __init__(self):
        self.procs = {"agent-1": type("P", (), {"pid": 11})(), "radio": type("P", (), {"pid": 12})()}
        self.cmds = {"agent-1": ["swarm", "agent", "--id", "1"], "radio": ["swarm", "radio"]}
        self.started: list = []

    def start(self, name, cmd, append_log=False):
        self.started.append((name, cmd, append_log))
        self.procs[name] = type("P", (), {"pid": 20 + len(self.started)})()
        self.cmds[name] = cmd
        return self.procs[name]


def test_restart_policy(tmp_path):
    group = _FakeGroup()
    off = AgentRestarter(group, tmp_path, 0)
    assert not off.maybe_restart("agent-1", -9, 100)  # without --restart-agents: lost, as before
    pol = AgentRestarter(group, tmp_path, 2)
    assert not pol.maybe_restart("radio", -9, 100)    # agents only
    assert not pol.maybe_restart("agent-1", 0, 100)   # a clean exit is no crash
    assert not pol.maybe_restart("agent-1", 1, 0)     # before tick 0: the run fails as before
    assert pol.maybe_restart("agent-1", -9, 100)
    assert pol.maybe_restart("agent-1", 1, 150)
    assert not pol.maybe_restart("agent-1", -9, 200)  # at most N per robot
    assert [s[1].count("--resume") for s in group.started] == [1, 1] and all(s[2] for s in group.started)
    events = json.loads((tmp_path / "restarts.json").read_text())["events"]
    assert [(e["robot"], e["attempt"], e["exit_code"], e["signal"], e["tick"]) for e in events] == [
        (1, 1, -9, "SIGKILL", 100), (1, 2, 1, None, 150)]


# ----------------------------------------------------------------------------------------------
# integration


def _wait_log(path: Path, text: str, timeout: float, alive) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.is_file() and text in path.read_text(errors="replace"):
            return
        if not alive():
            raise RuntimeError(f"the run ended before {path.name} said {text!r}")
        time.sleep(0.1)
    raise TimeoutError(f"{path} did not say {text!r} within {timeout:g} s")


def _self_maps(sc, grid: np.ndarray, pos: np.ndarray, robot: int, upto: int) -> dict[int, dict]:
    """Robot ``robot``'s self maps after each tick k in ``upto - 20 .. upto``, sensed along the
    trajectory the sim recorded (``pos[k]``: where it sensed at tick k): what its mind must hold
    whatever the radio did."""
    from agents.codec import LosslessCodec
    from agents.mind import Minds
    from agents.types import SensorPatches
    from sim.sensing import sense

    w = sc.preset.world
    mind = Minds([robot], sc.n_agents, grid.shape, sc.preset.mind, LosslessCodec())
    maps = {}
    for k in range(upto + 1):
        mind.sense(SensorPatches(*sense(grid, pos[k, robot: robot + 1], w.sensing_radius, w.line_of_sight)))
        if k >= upto - 20:
            maps[k] = {"self_obs": mind.self_obs[0].copy(), "self_exp": mind.self_exp[0].copy()}
    return maps


def _embedded_maps(sc, robot: int, upto: int) -> tuple[np.ndarray, dict[int, dict]]:
    """The embedded run's trajectory up to ``upto`` and robot ``robot``'s fused maps after each
    tick from ``upto - 20`` (the distributed lockstep run is this run bit for bit until the kill,
    unless a deadline failsafe made it differ)."""
    from agents.team import EmbeddedTeam
    from swarm.scenario import build_grid, make_codec, make_controller

    team = EmbeddedTeam(build_grid(sc), sc.preset, sc.n_agents, make_controller(sc), make_codec(sc), seed=sc.seed)
    pos, maps = [team.state.pos.copy()], {}
    for k in range(upto + 1):
        team.step()
        pos.append(team.state.pos.copy())
        if k >= upto - 20:
            maps[k] = {name: team.minds.state_dict()[name][robot].copy() for name in ("fused_obs", "fused_exp")}
    return np.asarray(pos), maps


def test_sigkill_agent_is_restarted_and_restores_its_maps(fault_run):
    run = fault_run(n=3, steps=100000, restart_agents=2, record=True, run_timeout=150).start()  # ends when told
    run.wait_tick(105)  # between two checkpoints (ticks 100 and 110)
    before = run.processes()
    os.killpg(before["agent-1"]["pid"], signal.SIGKILL)
    log1 = run.out / "logs" / "agent-1.log"
    _wait_log(log1, "rejoined at tick", 60, run.alive)
    tick = run.wait_tick(0)
    run.wait_tick(tick + 50)
    stop_run(run.out)
    rep = run.finish()  # every robot "stopped", every process exited 0, accuracy recorded
    after = run.processes()
    for name in ("sim", "radio", "agent-0", "agent-2"):  # the others stayed up all along
        assert after[name]["pid"] == before[name]["pid"], name
    assert after["agent-1"]["pid"] != before["agent-1"]["pid"]

    restarts = json.loads((run.out / "restarts.json").read_text())["events"]
    assert [(e["robot"], e["signal"], e["attempt"]) for e in restarts] == [(1, "SIGKILL", 1)]
    metrics = run.result[1]
    assert metrics["distributed"]["restarts"] == restarts and metrics["distributed"]["agent_restarts"][1] == 1

    sim = json.loads((run.out / "nodes" / "sim.json").read_text())
    events = [(e["event"], e["tick"]) for e in sim["events"] if e.get("robot") == 1]
    assert [e for e, _ in events] == ["lost", "rejoined"], events
    lost_tick, rejoin_tick = events[0][1], events[1][1]
    # no failsafe in any integrated tick, the rejoin included (the tick cut short by the test's
    # ctl/run stop counts one in sim.json's totals but is never integrated)
    simz = np.load(run.out / "nodes" / "sim.npz")
    assert not simz["failsafe"][lost_tick:].any()  # the rejoin did not stall the world
    assert not simz["live"][lost_tick + 1: rejoin_tick, 1].any() and simz["live"][rejoin_tick + 2:, 1].all()

    a1 = json.loads((run.out / "nodes" / "agent-1.json").read_text())
    assert a1["status"] == "stopped" and a1["restarts"] == 1
    c = a1["restored_tick"]
    assert c % 10 == 0 and lost_tick - 10 <= c <= lost_tick, (c, lost_tick)  # at most 1 s of map data lost
    first = a1["restores"][-1]["first_tick"]
    assert rejoin_tick <= first <= rejoin_tick + 2 and a1["last_tick"] >= first + 40
    assert a1["checkpoint"]["written"] >= 1 and a1["checkpoint"]["bytes"] > 0

    # the restored maps are the maps of tick c, bit for bit, and hold >= what it had 1 s before it died
    npz = dict(np.load(run.out / "nodes" / "agent-1.npz"))
    ref = _self_maps(run.sc, simz["grid"], simz["pos"], 1, lost_tick)
    for name in ("self_obs", "self_exp"):
        assert np.array_equal(npz[f"restored_{name}"][0], ref[c][name]), name
    emb_pos, emb = _embedded_maps(run.sc, 1, c)
    if np.array_equal(emb_pos, simz["pos"][: c + 2]):  # no startup deadline failsafe: the embedded run
        for name in ("fused_obs", "fused_exp"):
            assert np.array_equal(npz[f"restored_{name}"][0], emb[c][name]), name
    else:
        assert (npz["restored_fused_exp"][0] & ref[c]["self_exp"] == ref[c]["self_exp"]).all()
    restored_cells = int(bitmaps.popcount(npz["restored_self_exp"][0]))
    assert restored_cells >= int(bitmaps.popcount(ref[lost_tick - 10]["self_exp"]))
    assert ((npz["self_exp"][0] & npz["restored_self_exp"][0]) == npz["restored_self_exp"][0]).all()  # kept
    assert int(bitmaps.popcount(npz["self_exp"][0])) > restored_cells  # and it explored on after the restart
    ticks = npz["ticks"].tolist()  # the per-tick history survived the restart too
    assert ticks[: c + 1] == list(range(c + 1)) and ticks[c + 1] == first
    # the restarted process's recording starts from its checkpoint and replays to the same outputs
    replayed = verify_recording(run.out / "nodes" / "agent-1.restart-1.rec")
    assert replayed.ticks[0] == first and replayed.ticks[-1] == a1["last_tick"]
    assert np.array_equal(replayed.core.state_dict()["self_exp"], npz["self_exp"])
    lost_ticks = lost_tick - c
    run.request.node.user_properties.append(("map_ticks_lost_max", lost_ticks))
    run.request.node.user_properties.append(("checkpoint", json.dumps(a1["checkpoint"])))
    print(f"killed at tick ~{lost_tick}, restored tick {c} (<= {lost_ticks} ticks of map data lost), rejoined at "
          f"{first}; checkpoint {a1['checkpoint']}; accuracy {rep['accuracy']:.4f}")
