"""Telemetry bridge: zenoh (fake sim downlink) -> MQTT, against a real mosquitto broker."""

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import aiomqtt
import msgpack
import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from swarm.keys import Keys  # noqa: E402
from swarm.mavlink import MavlinkEncoder  # noqa: E402
from swarm.telemetry.bridge import TelemetryConfig, run_telemetry  # noqa: E402
from swarm.telemetry.launch import telemetry_argv  # noqa: E402
from swarm.telemetry.state import TelemetryState  # noqa: E402
from swarm.telemetry.topics import Topics  # noqa: E402
from swarm.transport import Bridge, TransportSettings, free_tcp_port, open_session, tcp_endpoint  # noqa: E402
from swarm.wire.control import FaultCommand, encode_control  # noqa: E402
from swarm.wire.runtime import Progress, encode_progress  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(60)
needs_broker = [pytest.mark.mqtt, pytest.mark.distributed]


# ---- the broker ------------------------------------------------------------------------------------


def _wait_port(port: int, proc: subprocess.Popen, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"mosquitto exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"mosquitto did not listen on {port} within {timeout} s")


def _mosquitto_exe():
    exe = shutil.which("mosquitto") or next((p for p in ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto")
                                             if os.access(p, os.X_OK)), None)
    if exe is None:
        pytest.skip("the mosquitto binary is not installed (Debian: apt-get install mosquitto; .ci/run installs it)")
    return exe


def _start_mosquitto(d: Path, port: int) -> subprocess.Popen:
    conf = d / f"mosquitto-{port}.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
                    f"log_dest file {d / f'mosquitto-{port}.log'}\n")
    proc = subprocess.Popen([_mosquitto_exe(), "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_port(port, proc)
    except BaseException:
        _stop(proc)
        raise
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    """A real mosquitto on a free loopback port (anonymous, no persistence)."""
    _mosquitto_exe()
    port = free_tcp_port()
    proc = _start_mosquitto(tmp_path_factory.mktemp("mosquitto"), port)
    try:
        yield "127.0.0.1", port
    finally:
        _stop(proc)


async def _collect(client, until, timeout=15.0):
    """MQTT messages as {topic: [decoded json, ...]} until ``until(got)`` holds."""
    got: dict[str, list] = {}

    async def loop():
        async for msg in client.messages:
            got.setdefault(msg.topic.value, []).append(json.loads(msg.payload))
            if until(got):
                return

    await asyncio.wait_for(loop(), timeout)
    return got


def _downlink(enc: MavlinkEncoder, tick: int) -> bytes:
    return enc.heartbeat(tick) + enc.position(tick, (10.0 + tick, 20.5 - tick), (1.0, -1.0))


# ---- the state machine alone (no broker) -----------------------------------------------------------


def test_state_poses_links_summary_and_rejects():
    keys = Keys("tel0")
    st = TelemetryState("tel0", clock=lambda: 100.0)
    enc0, enc1 = MavlinkEncoder(0, side="sim"), MavlinkEncoder(1, side="sim")
    frames = st.ingest(keys.mavlink_down(0), _downlink(enc0, 3))
    assert len(frames) == 2  # both good frames come back untouched, for a ground station
    st.ingest(keys.mavlink_down(1), _downlink(enc1, 3))
    st.ingest(keys.mavlink_down(1), _downlink(enc1, 6))  # ticks 4, 5 missed
    # malformed input: garbage, a frame of robot 0 on robot 1's key, a corrupted CRC, a bad key
    bad_crc = bytearray(enc1.position(7, (1, 2), (0, 0)))
    bad_crc[-1] ^= 0xFF
    assert st.ingest(keys.mavlink_down(1), b"\x00garbage" + enc0.heartbeat(7) + bytes(bad_crc)) == []
    st.ingest("swarm/tel0/robot/01/mavlink/down", enc1.heartbeat(8))
    st.on_alive(keys.alive(0), True)
    st.on_alive(keys.alive_service("sim"), True)
    st.ingest(keys.ctl("status"), msgpack.packb({"v": 1, "t": "status", "tick": 6, "coverage": 0.25}))
    st.ingest(keys.ctl("faults"), encode_control(FaultCommand("set", loss=0.5)))
    st.ingest(keys.ctl("faults"), b"\xc1 not msgpack")
    st.ingest(keys.ctl("progress"), b"\x93 bad progress")
    st.ingest(keys.ctl("world"), b"skipped")
    out = {m.topic: (json.loads(m.payload), m.retain) for m in st.outgoing()}
    t = Topics("tel0")
    assert out[t.pose(0)] == ({"tick": 3, "x": 13.0, "y": 17.5, "vx": 1.0, "vy": -1.0}, False)
    assert out[t.pose(1)][0]["tick"] == 6
    link1, retained = out[t.link(1)]
    assert retained and link1["missed_ticks"] == 2 and link1["rejects"] == 3 and link1["frames"] == 4
    assert link1["sysid"] == 2 and link1["alive"] is None
    summary = out[t.summary][0]
    assert summary["live_robots"] == [0] and summary["tick"] == 6 and summary["coverage"] == 0.25
    assert summary["services"] == {"sim": True}
    assert summary["rejects"]["garbage"] == 1 and summary["rejects"]["wrong_sysid"] == 1
    assert summary["rejects"]["bad_crc"] == 1 and summary["rejects"]["bad_key"] == 1
    assert summary["rejects_total"] == 6  # + the bad fault command and the bad progress
    assert "world" not in summary and summary["sim_live"] is None
    assert out[t.coverage][0] == {"tick": 6, "coverage": 0.25}
    assert out[t.faults][0]["loss"] == 0.5 and out[t.status("status")][0]["coverage"] == 0.25
    # nothing changed: nothing more to say
    assert st.outgoing() == []
    # an older report never moves the robot back
    st.ingest(keys.mavlink_down(0), enc0.position(1, (0, 0), (0, 0)))
    assert [m.topic for m in st.outgoing(stats=False)] == []


def test_state_counts_radio_traffic():
    keys = Keys("tel1")
    st = TelemetryState("tel1")
    st.ingest(keys.radio_tx(2), b"x" * 100)
    st.ingest(keys.radio_rx(2), msgpack.packb({"v": 1, "t": "rx", "to": 2, "tick": 4, "msgs": [b"a", b"b"]}))
    st.ingest(keys.radio_rx(2), msgpack.packb({"v": 1, "t": "rx", "to": 3, "tick": 4, "msgs": []}))
    st.ingest(keys.radio_rx(2), b"\xff\xff")
    r = st.robots[2]
    assert (r.share_sent, r.share_sent_bytes, r.bundles, r.delivered, r.delivered_tick) == (1, 100, 1, 2, 4)
    assert st.rejects["id_mismatch"] == 1 and st.rejects.total == 2


def test_argv_and_config_checks():
    assert telemetry_argv("r1", mqtt="mosquitto:1883", transport_args=["--zenoh-mode", "client"]) == [
        "telemetry", "--run-id", "r1", "--mqtt", "mosquitto:1883", "--zenoh-mode", "client"]
    with pytest.raises(ValueError, match="nothing to do"):
        TelemetryConfig(run_id="r1")
    with pytest.raises(ValueError):
        TelemetryConfig(run_id="r1", mqtt="localhost:99999")


# ---- zenoh -> telemetry -> mosquitto ----------------------------------------------------------------


@pytest.mark.mqtt
@pytest.mark.distributed
def test_zenoh_to_mqtt_end_to_end(broker):
    host, port = broker
    run = "telE2E"
    keys, topics = Keys(run), Topics(run)
    ep = tcp_endpoint(free_tcp_port())
    cfg = TelemetryConfig(run_id=run, mqtt=f"{host}:{port}", period=0.05, stats_period=0.2,
                          transport=TransportSettings(connect=(ep,)))

    async def main():
        stop = asyncio.Event()
        with open_session(TransportSettings(listen=(ep,))) as session, Bridge(session) as sim:
            sim.declare_alive(keys.alive(0))
            sim.declare_alive(keys.alive(1))
            sim.declare_alive(keys.alive_service("sim"))
            async with aiomqtt.Client(host, port, identifier="test-watch") as watch:
                await watch.subscribe(topics.everything, qos=1)
                tel = asyncio.create_task(run_telemetry(cfg, stop))
                assert await sim.wait_subscribers([keys.mavlink_down(0), keys.mavlink_down(1)], timeout=10)
                enc = [MavlinkEncoder(0, side="sim"), MavlinkEncoder(1, side="sim")]
                sim.put(keys.mavlink_down(1), b"\xfd\x09\x00garbage!")  # truncated / garbage: counted
                sim.put(keys.mavlink_down(0), enc[1].heartbeat(0))      # robot 1's frame on robot 0's key
                for tick in range(1, 11):
                    for k in (0, 1):
                        sim.put(keys.mavlink_down(k), _downlink(enc[k], tick))
                    await asyncio.sleep(0.01)
                sim.put(keys.ctl("progress"), encode_progress(Progress(10, 0.42, (0, 1), (), 0, False)))
                sim.put(keys.ctl("world"), b"ignored: the sim's truth for the radio")

                def done(got):
                    poses = [got.get(topics.pose(k), [{}])[-1].get("tick") for k in (0, 1)]
                    s = got.get(topics.summary, [{}])[-1]
                    return poses == [10, 10] and s.get("coverage") == 0.42 and s.get("rejects_total", 0) >= 2 \
                        and s.get("live_robots") == [0, 1]

                got = await _collect(watch, done)
                assert got[topics.pose(1)][-1] == {"tick": 10, "x": 20.0, "y": 10.5, "vx": 1.0, "vy": -1.0}
                s = got[topics.summary][-1]
                assert s["tick"] == 10 and s["services"]["sim"] is True and s["telemetry"] == "online"
                assert s["rejects"].get("wrong_sysid") == 1 and s["sim_live"] == [0, 1] and s["done"] is False
                assert got[topics.coverage][-1] == {"tick": 10, "coverage": 0.42}
                assert got[topics.status("progress")][-1]["failsafe"] == 0
                assert got[topics.telemetry][0]["state"] == "online"
                stop.set()
                stats = await asyncio.wait_for(tel, 10)
            assert stats["frames"] == 40 and stats["mqtt_errors"] == 0
        # a late subscriber still reads the retained summary and link statistics
        async with aiomqtt.Client(host, port, identifier="test-late") as late:
            await late.subscribe(topics.summary, qos=1)
            await late.subscribe(topics.link(0), qos=1)
            await late.subscribe(topics.telemetry, qos=1)
            got = await _collect(late, lambda g: len(g) == 3, timeout=5)
        s = got[topics.summary][-1]
        assert s["telemetry"] == "stopped" and s["coverage"] == 0.42 and s["frames"] == 40
        assert got[topics.link(0)][-1]["frames"] == 20 and got[topics.link(0)][-1]["alive"] is True
        assert got[topics.telemetry][-1] == {"state": "stopped"}

    asyncio.run(main())


@pytest.mark.mqtt
@pytest.mark.distributed
def test_cli_process_and_sigterm(broker, tmp_path):
    """``swarm telemetry`` as its own process, told the run by the launcher's endpoints.json:
    publishes, and SIGTERM ends it cleanly."""
    host, port = broker
    run = "telCLI"
    keys, topics = Keys(run), Topics(run)
    ep = tcp_endpoint(free_tcp_port())
    (tmp_path / "endpoints.json").write_text(json.dumps({"run_id": run, "hub": ep, "connect": [ep], "mode": "peer"}))
    cmd = [sys.executable, "-m", "swarm.cli", "telemetry", "--mqtt", f"{host}:{port}", "--endpoints", str(tmp_path),
           "--period", "0.05", "--stats-period", "0.2"]

    async def main():
        with open_session(TransportSettings(listen=(ep,))) as session, Bridge(session) as sim:
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                async with aiomqtt.Client(host, port, identifier="test-cli") as watch:
                    await watch.subscribe(topics.everything, qos=1)
                    assert await sim.wait_subscribers([keys.mavlink_down(0)], timeout=20), "telemetry never subscribed"
                    enc = MavlinkEncoder(0, side="sim")
                    for tick in range(5):
                        sim.put(keys.mavlink_down(0), _downlink(enc, tick))
                    sim.put(keys.mavlink_down(0), b"\x01\x02\x03")
                    got = await _collect(watch, lambda g: g.get(topics.pose(0), [{}])[-1].get("tick") == 4
                                         and g.get(topics.summary, [{}])[-1].get("rejects_total") == 1)
                    assert got[topics.pose(0)][-1]["x"] == 14.0
                    proc.send_signal(signal.SIGTERM)
                    got = await _collect(watch, lambda g: {"state": "stopped"} in g.get(topics.telemetry, []), timeout=10)
                    assert got[topics.summary][-1]["telemetry"] == "stopped"
                out, err = await asyncio.to_thread(proc.communicate, timeout=10)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(5)
            assert proc.returncode == 0, err
            assert "10 frames from 1 robots" in err, err
            assert "rejected: garbage 1" in err, err

    asyncio.run(main())


def test_telemetry_command_like_the_launchers_nodes():
    from swarm.telemetry.launch import telemetry_command

    assert telemetry_command("r1") is None  # neither --mqtt nor --mavlink-udp: no process
    cmd = telemetry_command("r1", mqtt="127.0.0.1:1883", hub="tcp/127.0.0.1:7000", connect=["tcp/127.0.0.1:7447"],
                            python="py")
    assert cmd == ["py", "-m", "swarm.cli", "telemetry", "--run-id", "r1", "--mqtt", "127.0.0.1:1883", "--supervised",
                   "--exit-on-stop", "--connect", "tcp/127.0.0.1:7000", "--connect", "tcp/127.0.0.1:7447"]
    from swarm.cli import build_parser

    args = build_parser().parse_args(cmd[3:])
    assert args.exit_on_stop and args.supervised and args.connect == ["tcp/127.0.0.1:7000", "tcp/127.0.0.1:7447"]


@pytest.mark.mqtt
@pytest.mark.distributed
def test_exit_on_run_stop(broker):
    """With exit_on_stop (what the launcher asks for) the bridge ends by itself when the sim
    announces the end of the run, after a final summary."""
    from swarm.wire.control import RunCommand

    host, port = broker
    run = "telStop"
    keys, topics = Keys(run), Topics(run)
    ep = tcp_endpoint(free_tcp_port())
    cfg = TelemetryConfig(run_id=run, mqtt=f"{host}:{port}", period=0.05, stats_period=0.2, exit_on_stop=True,
                          stop_linger=0.1, transport=TransportSettings(connect=(ep,)))

    async def main():
        with open_session(TransportSettings(listen=(ep,))) as session, Bridge(session) as sim:
            tel = asyncio.create_task(run_telemetry(cfg))
            assert await sim.wait_subscribers([keys.mavlink_down(0), keys.run], timeout=10)
            sim.put(keys.mavlink_down(0), _downlink(MavlinkEncoder(0, side="sim"), 7))
            sim.put(keys.progress, encode_progress(Progress(8, 0.81, (0,), (), 0, True)))
            sim.put(keys.run, encode_control(RunCommand(op="stop", reason="done", tick=8)))
            return await asyncio.wait_for(tel, 10)

    stats = asyncio.run(main())
    assert stats["frames"] == 2

    async def late():
        async with aiomqtt.Client(host, port, identifier="test-stop") as c:
            await c.subscribe(topics.summary, qos=1)
            return await _collect(c, lambda g: topics.summary in g, timeout=5)

    s = asyncio.run(late())[topics.summary][-1]
    assert s["telemetry"] == "stopped" and s["done"] is True and s["coverage"] == 0.81
    assert s["run_state"]["op"] == "stop" and s["tick"] == 8


@pytest.mark.mqtt
@pytest.mark.distributed
def test_broker_late_and_restarted(tmp_path):
    """No broker yet: the bridge keeps the latest state, connects when one appears, and
    republishes everything current after the broker restarts."""
    _mosquitto_exe()
    run = "telRe"
    keys, topics = Keys(run), Topics(run)
    port = free_tcp_port()
    ep = tcp_endpoint(free_tcp_port())
    cfg = TelemetryConfig(run_id=run, mqtt=f"127.0.0.1:{port}", period=0.05, stats_period=0.2,
                          transport=TransportSettings(connect=(ep,)))

    async def read_summary(tick):
        async with aiomqtt.Client("127.0.0.1", port, identifier=f"test-re-{tick}") as c:
            await c.subscribe(topics.everything, qos=1)
            got = await _collect(c, lambda g: g.get(topics.summary, [{}])[-1].get("tick") == tick, timeout=15)
        return got

    async def main():
        stop = asyncio.Event()
        procs = []
        try:
            with open_session(TransportSettings(listen=(ep,))) as session, Bridge(session) as sim:
                tel = asyncio.create_task(run_telemetry(cfg, stop))
                assert await sim.wait_subscribers([keys.mavlink_down(0)], timeout=10)
                enc = MavlinkEncoder(0, side="sim")
                sim.put(keys.mavlink_down(0), _downlink(enc, 1))
                await asyncio.sleep(0.5)  # the bridge retries against nothing meanwhile
                procs.append(await asyncio.to_thread(_start_mosquitto, tmp_path, port))
                await read_summary(1)
                _stop(procs.pop())       # the broker goes away (and forgets what was retained)
                sim.put(keys.mavlink_down(0), _downlink(enc, 2))
                procs.append(await asyncio.to_thread(_start_mosquitto, tmp_path, port))
                got = await read_summary(2)
                assert got[topics.summary][-1]["frames"] == 4
                stop.set()
                stats = await asyncio.wait_for(tel, 10)
                assert stats["mqtt_connects"] >= 2 and stats["mqtt_errors"] >= 1
        finally:
            for p in procs:
                _stop(p)

    asyncio.run(main())
