"""Faults while the distributed runtime runs: total loss, a partition (with noise on the
lossless codec), SIGKILL of one agent, and malformed frames on every key.

Faults that must hold from tick 0 are set while the world waits for a held robot (``--hold``):
the test sets them with ``swarm faults set``, then starts the held robot with the printed
command, so the run is deterministic and is compared with the embedded run under the same
faults."""

import asyncio
import json
import os
import signal
import subprocess

import numpy as np
import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from sim.radio import LinkFaults  # noqa: E402
from swarm import cli  # noqa: E402
from swarm.keys import Keys  # noqa: E402
from swarm.mavlink import MavlinkEncoder  # noqa: E402
from swarm.scenario import small_scenario
from swarm.transport import Bridge, TransportSettings, free_tcp_port, open_session, tcp_endpoint  # noqa: E402
from tests.swarm.helpers import (
    BackgroundRun,
    compare_with_reference,
    embedded_reference,
    load_run,
    pids_alive,
    stop_run,
    wait_for_file,
    wait_for_progress,
)

pytestmark = [pytest.mark.distributed, pytest.mark.faults, pytest.mark.timeout(150)]


def _faults(*argv):
    assert cli.main(["faults", *argv]) == 0


def _held_run(tmp_path, sc, fault_argv, hold=2):
    """Start with robot ``hold`` held, inject the faults, start the held robot, finish."""
    out = tmp_path / "run"
    bg = BackgroundRun(sc, out, hold=hold, run_timeout=120).start()
    held = json.loads(wait_for_file(out / "hold.json", 60).read_text())
    assert "--supervised" not in held["command"] and f"--id {hold}" in held["shell"]
    _faults("set", *fault_argv, "--run-dir", str(out))
    log = open(tmp_path / "held.log", "wb")
    proc = subprocess.Popen(held["command"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        result = bg.join(120)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    assert proc.returncode == 0
    assert not pids_alive(out)
    records = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert len(records) == 1 and records[0]["applied_from_tick"] == 0 and records[0]["received_at_tick"] == -1
    return out, result


def test_total_loss_no_share_arrives_robots_explore_alone(tmp_path):
    sc = small_scenario(n=3, steps=150, planner="random")
    out, (_, metrics, curve, _) = _held_run(tmp_path, sc, ["--loss", "1.0"])
    run = load_run(out, 3)
    assert metrics["radio"]["delivered"] == 0 and metrics["radio"]["dropped_loss"] > 0
    for r in range(3):
        a = run["agents"][r]
        assert (a["peer_last_tick"] == -1).all(), f"robot {r} heard someone"
        assert a["self_exp"].any()
        assert run["agents_json"][r]["status"] == "stopped"
    assert curve[-1] > curve[0]  # they still explore
    assert compare_with_reference(embedded_reference(sc, LinkFaults(loss=1.0)), run) == []


def test_partition_keeps_maps_apart_and_noise_changes_nothing_lossless(tmp_path):
    # seed 1: robots 1 and 2 start 10 px apart, robot 0 ~40 px away (it meets 2 later when free)
    sc = small_scenario(n=3, steps=150, planner="random")
    out, (_, metrics, _, _) = _held_run(tmp_path, sc, ["--partition", "1,2:0", "--noise", "0.5"])
    run = load_run(out, 3)
    a = run["agents"]
    for r in (1, 2):
        assert (a[r]["peer_last_tick"][0, 0] == -1).all()
        assert (a[0]["peer_last_tick"][0, r] == -1).all()
    assert a[1]["peer_last_tick"][0, 2] >= 0 and a[2]["peer_last_tick"][0, 1] >= 0  # within a group they talk
    # robot 0's fused map holds only what robot 0 sensed; the group's only what the group sensed
    assert not (a[0]["fused_exp"][0] & ~a[0]["self_exp"][0]).any()
    group = a[1]["self_exp"][0] | a[2]["self_exp"][0]
    for r in (1, 2):
        assert not (a[r]["fused_exp"][0] & ~group).any()
    assert (a[1]["fused_exp"][0] & ~a[1]["self_exp"][0]).any()  # ... and they did share
    radio = np.load(out / "nodes" / "radio.npz")
    assert radio["count_delivered"][[1, 2], 0].sum() == 0 and radio["count_delivered"][0, [1, 2]].sum() == 0
    assert metrics["radio"]["dropped_fault"] > 0
    # noise reaches only latents: with the lossless codec the run is the noiseless one, bit for bit
    ref = embedded_reference(sc, LinkFaults(partition=(frozenset({1, 2}), frozenset({0}))))
    assert compare_with_reference(ref, run) == []


def test_sigkill_of_one_agent_leaves_the_others_running(tmp_path):
    sc = small_scenario(n=3, steps=100000, planner="random")  # ends when the test says so
    out = tmp_path / "run"
    bg = BackgroundRun(sc, out, run_timeout=120).start()
    try:
        wait_for_progress(out, 40, timeout=60, alive=bg.thread.is_alive)
        victim = json.loads((out / "processes.json").read_text())["agent-1"]["pid"]
        os.kill(victim, signal.SIGKILL)
        _faults("set", "--latency", "2", "--link", "0:2", "--run-dir", str(out))  # faults mid-run, too
        _faults("show", "--run-dir", str(out))
        _faults("clear", "--link", "0:2", "--run-dir", str(out))
        tick = wait_for_progress(out, 0, timeout=10, alive=bg.thread.is_alive)
        wait_for_progress(out, tick + 30, timeout=60, alive=bg.thread.is_alive)
        stop_run(out)
        _, metrics, _, _ = bg.join(120)
    finally:
        if bg.thread.is_alive():
            bg.join(60)
    assert not pids_alive(out)
    run = load_run(out, 3)
    sim = run["sim_json"]
    assert sim["lost_robots"] == [1] and sim["stop_reason"] == "stopped: test over"
    steps = sim["steps"]
    lost_at = next(e["tick"] for e in sim["events"] if e["event"] == "lost")
    assert 40 <= lost_at < steps
    pos = run["sim"]["pos"][lost_at + 1:, 1]
    assert (pos == pos[0]).all(), "a lost robot is stopped"
    assert metrics["distributed"]["lost_robots"] == [1] and metrics["distributed"]["missing_maps"] == [1]
    assert metrics["distributed"]["processes"]["agent-1"] == -signal.SIGKILL
    for r in (0, 2):
        assert run["agents_json"][r]["status"] == "stopped" and run["agents_json"][r]["last_tick"] >= steps - 1
    rec = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert len(rec) == 2 and all(r["applied_from_tick"] == r["received_at_tick"] + 1 for r in rec)
    assert rec[0]["faults"]["per_link"]["0:2"]["latency"] == 2 and rec[1]["faults"]["per_link"] == {}
    assert rec[0]["applied_from_tick"] <= rec[1]["applied_from_tick"] < steps


def _garbage_for(keys: Keys, n: int) -> list[tuple[str, bytes]]:
    unsigned = MavlinkEncoder(0, "robot").setpoint(3, (1.0, 2.0))  # valid frame, but not signed
    bad_crc = bytearray(unsigned)
    bad_crc[-3] ^= 0xFF
    frames = [b"\x00garbage", unsigned[:7], bytes(bad_crc), b"\xfe\x05" + bytes(10)]
    packs = [b"\xc1", b"\x81\xa1v\x01", b"\x85\xa1v\x02\xa1t\xa6sensor", b"\x92\x01\x02", bytes(range(40))]
    out = []
    for r in range(n):
        out += [(keys.mavlink_up(r), f) for f in frames] + [(keys.mavlink_down(r), f) for f in frames]
        out += [(key, p) for key in (keys.sensor(r), keys.radio_tx(r), keys.radio_rx(r)) for p in packs]
    out += [(keys.mavlink_up(n + 7), frames[0])]  # a robot that is not in the run
    out += [(key, p) for key in (keys.faults, keys.run, keys.world, keys.ready) for p in packs]
    return out


def test_malformed_frames_on_every_key_are_dropped_and_counted(tmp_path):
    sc = small_scenario(n=3, steps=500, planner="random")
    out = tmp_path / "run"
    port = free_tcp_port()
    # the outside session listens and every process of the run connects to it (swarm run --connect)
    with open_session(TransportSettings(listen=(tcp_endpoint(port),))) as session:
        bg = BackgroundRun(sc, out, connect=[tcp_endpoint(port)], run_timeout=120).start()
        try:
            ep = json.loads(wait_for_file(out / "endpoints.json", 30).read_text())
            keys = Keys(ep["run_id"])
            wait_for_progress(out, 5, timeout=60, session=session, alive=bg.thread.is_alive)

            async def inject():
                with Bridge(session) as bridge:
                    garbage = _garbage_for(keys, 3)
                    # nobody in the run listens to a robot's MAVLink downlink (ground stations do; an
                    # agent only with --watch-downlink): the network drops what is put there
                    listened = {k for k, _ in garbage if "/robot/10/" not in k and "/mavlink/down" not in k}
                    assert await bridge.wait_subscribers(sorted(listened), timeout=20)
                    for key, payload in garbage:
                        bridge.put(key, payload)
                    await asyncio.sleep(0.5)

            asyncio.run(inject())
            _, metrics, _, _ = bg.join(120)
        finally:
            if bg.thread.is_alive():
                bg.join(60)
    run = load_run(out, 3)
    rejects = metrics["distributed"]["rejects"]
    for kind in ("garbage", "truncated", "bad_crc", "mavlink1", "unknown_robot"):
        assert rejects["sim"].get(kind, 0) > 0, (kind, rejects["sim"])
    assert sum(rejects["radio"].values()) >= 15, rejects["radio"]  # 3 tx + faults + world keys, 5 each
    for r in range(3):
        got = rejects[f"agent-{r}"]
        assert sum(got.values()) >= 5 + 5 + 5, got  # sensor, rx, ctl/run
        assert run["agents_json"][r]["status"] == "stopped"
    assert run["sim_json"]["status"] == "ok" and run["radio_json"]["status"] == "ok"
    # dropped means dropped: nothing reached a map or a robot
    assert compare_with_reference(embedded_reference(sc), run) == []
