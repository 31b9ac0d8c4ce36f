"""The launcher: ``swarm run --runtime distributed`` end to end, Ctrl-C, ``--hold``, real time,
and an outside zenoh client joining through ``--connect``."""

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from swarm import cli  # noqa: E402
from swarm.keys import Keys  # noqa: E402
from swarm.launcher import node_commands  # noqa: E402
from swarm.scenario import small_scenario
from swarm.transport import Bridge, TransportSettings, free_tcp_port, open_session, tcp_endpoint  # noqa: E402
from swarm.wire.runtime import decode_progress  # noqa: E402
from tests.swarm.helpers import (
    BackgroundRun,
    compare_with_reference,
    embedded_reference,
    happens_within,
    load_run,
    pids_alive,
    wait_for_file,
    wait_for_progress,
)

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(120)]


def _popen(argv, log):
    return subprocess.Popen([sys.executable, "-m", "swarm.cli", *argv], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


def _kill(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)


def test_node_commands_are_the_processes_of_a_run(tmp_path):
    cmds = node_commands(tmp_path, "r1", 2, "tcp/127.0.0.1:7000", ["tcp/10.0.0.1:7447"], radio_hub="tcp/127.0.0.1:7001",
                         record=True, frame_every=10)
    assert set(cmds) == {"sim", "radio", "agent-0", "agent-1"}
    assert cmds["sim"][cmds["sim"].index("--listen") + 1] == "tcp/127.0.0.1:7000"
    assert cmds["radio"][cmds["radio"].index("--listen") + 1] == "tcp/127.0.0.1:7001"
    assert cmds["radio"].count("--connect") == 2 and "tcp/127.0.0.1:7000" in cmds["radio"]
    for name in ("agent-0", "agent-1"):
        assert cmds[name].count("--connect") == 3 and {"tcp/127.0.0.1:7000", "tcp/127.0.0.1:7001"} <= set(cmds[name])
    assert cmds["agent-1"][cmds["agent-1"].index("--id") + 1] == "1" and "--record" in cmds["agent-1"]
    assert "--snapshot-every" in cmds["agent-0"] and "--snapshot-every" not in cmds["agent-1"]


def test_node_without_a_run_dir_is_a_usage_error(tmp_path, capsys):
    assert cli.main(["sim", "--run-dir", str(tmp_path), "--run-id", "x"]) == 2
    assert "scenario.json" in capsys.readouterr().err
    assert cli.main(["faults", "show", "--run-dir", str(tmp_path)]) == 2


def test_mqtt_auth_is_checked_before_any_process_starts(tmp_path, capsys):
    auth = tmp_path / "telemetry.auth"
    auth.write_text("telemetry:secret\n")
    run = ["run", "--runtime", "distributed", "--agents", "1", "--out", str(tmp_path / "out")]
    assert cli.main([*run, "--mqtt-auth", str(auth)]) == 2
    err = capsys.readouterr().err
    assert "--mqtt-auth needs --mqtt" in err and len(err.strip().splitlines()) == 1
    assert cli.main([*run, "--mqtt", "127.0.0.1:1", "--mqtt-auth", str(tmp_path / "none.auth")]) == 2
    err = capsys.readouterr().err
    assert "cannot read MQTT credentials" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "logs").exists(), "no process was started"


def test_swarm_run_distributed_cli_writes_the_embedded_outputs(tmp_path):
    out = tmp_path / "demo"
    with open(tmp_path / "launcher.log", "wb") as log:
        proc = _popen(["run", "--runtime", "distributed", "--planner", "random", "--agents", "3", "--preset", "small",
                       "--seed", "1", "--max-steps", "80", "--frame-every", "20", "--out", str(out)], log)
        try:
            assert proc.wait(timeout=90) == 0, (tmp_path / "launcher.log").read_text()
        finally:
            _kill(proc)
    assert not pids_alive(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["runtime"] == "distributed" and metrics["steps"] == 80
    assert metrics["distributed"]["failsafe"] == 0 and metrics["distributed"]["missing_maps"] == []
    assert 0.9 < metrics["accuracy"] <= 1.0
    for name in ("coverage.png", "animation.gif", "scenario.json", "endpoints.json", "processes.json"):
        assert (out / name).is_file(), name
    for name in ("sim", "radio", "agent-0", "agent-1", "agent-2"):
        assert (out / "logs" / f"{name}.log").stat().st_size > 0
    ep = json.loads((out / "endpoints.json").read_text())
    assert ep["hub"].startswith("tcp/127.0.0.1:") and ep["connect"] == [ep["hub"], ep["radio"]]
    assert ep["key_prefix"] == f"swarm/{ep['run_id']}/"


def test_ctrl_c_stops_every_process_cleanly(tmp_path):
    out = tmp_path / "long"
    with open(tmp_path / "launcher.log", "wb") as log:
        # a generous SIGTERM -> SIGKILL grace: on a loaded machine a node may wait seconds for a core
        proc = _popen(["run", "--runtime", "distributed", "--planner", "random", "--agents", "3", "--max-steps", "100000",
                       "--frame-every", "0", "--grace", "20", "--out", str(out)], log)
        try:
            wait_for_progress(out, 20, timeout=60, alive=lambda: proc.poll() is None)
            pids = pids_alive(out)
            assert len(pids) == 5
            proc.send_signal(signal.SIGINT)
            try:
                code = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                code = None
            if code != 130:  # say what the launcher and the sim were doing (a rare flake on loaded machines)
                log.flush()
                tail = (tmp_path / "launcher.log").read_bytes()[-400:].decode(errors="replace")
                sim = (out / "logs" / "sim.log").read_text()[-400:] if (out / "logs" / "sim.log").is_file() else ""
                pytest.fail(f"launcher exit code {code} after SIGINT (want 130); launcher log ...{tail!r}; sim log ...{sim!r}")
        finally:
            _kill(proc)
    assert not pids_alive(out), "a node outlived the launcher"
    for name in ("sim", "radio", "agent-0"):
        assert json.loads((out / "nodes" / f"{name}.json").read_text())["status"] == "terminated", name
        assert (out / "logs" / f"{name}.log").is_file()
    assert "interrupted" in (tmp_path / "launcher.log").read_text()


def test_hold_waits_for_the_robot_started_by_hand(tmp_path):
    sc = small_scenario(n=3, steps=60, planner="random")
    out = tmp_path / "run"
    bg = BackgroundRun(sc, out, hold=0, record=True, run_timeout=90).start()
    held = json.loads(wait_for_file(out / "hold.json", 60).read_text())
    assert held["robot"] == 0 and held["command"][1:4] == ["-m", "swarm.cli", "agent"]
    # the other robots are up, waiting for the sim: a world that did not wait would start now
    for r in (1, 2):
        log_r = wait_for_file(out / "logs" / f"agent-{r}.log", 60)
        assert happens_within(lambda r=r, log_r=log_r: f"robot {r} up" in log_r.read_text(), 60), f"robot {r} is not up"
    sim_log = out / "logs" / "sim.log"

    def started() -> bool:  # tick 0 (the sim's line before it), or the run's end
        return (sim_log.is_file() and "everyone is here" in sim_log.read_text()) or (out / "nodes" / "sim.json").exists()

    # Nothing the sim sends says "not yet", so no marker can prove that the world waits: a bound
    # is the only way.  Poll for tick 0 for 1.5 s after the others are up.
    assert not happens_within(started, 1.5), "the world did not wait"
    with open(tmp_path / "held.log", "wb") as log:
        proc = subprocess.Popen(held["command"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            _, metrics, _, _ = bg.join(90)
            assert proc.wait(timeout=30) == 0
        finally:
            _kill(proc)
    assert metrics["steps"] == 60 and metrics["distributed"]["failsafe"] == 0
    assert compare_with_reference(embedded_reference(sc), load_run(out, 3)) == []
    assert (out / "nodes" / "agent-0.rec").is_file()


def test_realtime_clock_and_an_outside_client_joining_through_connect(tmp_path):
    sc = small_scenario(n=2, steps=30, planner="random")
    out = tmp_path / "rt"
    port = free_tcp_port()
    seen = []
    with open_session(TransportSettings(listen=(tcp_endpoint(port),))) as outside:
        bg = BackgroundRun(sc, out, clock="realtime", connect=[tcp_endpoint(port)], run_timeout=90)
        t0 = time.monotonic()
        bg.start()
        ep = json.loads(wait_for_file(out / "endpoints.json", 30).read_text())
        assert tcp_endpoint(port) in ep["connect"]

        async def watch():
            with Bridge(outside) as bridge:
                inbox = bridge.subscribe(Keys(ep["run_id"]).progress)
                while True:
                    async with asyncio.timeout(60):
                        p = decode_progress((await inbox.get()).payload)
                    seen.append(p.tick)
                    if p.done:
                        return

        asyncio.run(watch())
        _, metrics, _, _ = bg.join(60)
        wall = time.monotonic() - t0
    assert seen and seen[-1] == 30  # the outside session only knows the endpoint it listens on
    assert metrics["steps"] == 30 and metrics["distributed"]["clock"] == "realtime"
    assert wall >= 30 * 0.1
    assert metrics["distributed"]["ticks_per_s"] < 12  # about 10 ticks per second of wall time
    assert not pids_alive(out)
