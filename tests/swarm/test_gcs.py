"""Ground-control view: robots' MAVLink downlink as vehicles over UDP, read by pymavlink's mavutil
acting as the ground station (what MAVProxy does with ``--master=udpin:...``)."""

import asyncio
import math
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from swarm.cli import main as cli_main
from swarm.gcs import GcsForwarder, parse_host_port, validated_frames
from swarm.gcs_config import EARTH_RADIUS_M, GcsLinkConfig, GeoOrigin
from swarm.gcs_requests import GCS_REJECT_KINDS, GcsReader
from swarm.keys import Keys
from swarm.keystore import passphrase_key
from swarm.mavlink import SIM_CUSTOM_MODE, MavlinkEncoder, MavlinkParser

pytestmark = pytest.mark.timeout(60)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _receive(conn, want_systems, timeout=10.0):
    """{(sysid, type): [msg, ...]} until HEARTBEAT and LOCAL_POSITION_NED came from every system."""
    got: dict = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED"], blocking=True, timeout=0.2)
        if msg is None:
            continue
        got.setdefault((msg.get_srcSystem(), msg.get_type()), []).append(msg)
        if all((s, t) in got for s in want_systems for t in ("HEARTBEAT", "LOCAL_POSITION_NED")):
            return got
    raise AssertionError(f"only got {sorted(got)} within {timeout} s")


def test_parse_host_port():
    assert parse_host_port("127.0.0.1:14550") == ("127.0.0.1", 14550)
    assert parse_host_port("gcs.local:1") == ("gcs.local", 1)
    assert parse_host_port("[::1]:14550") == ("::1", 14550)
    assert parse_host_port("host", default_port=1883) == ("host", 1883)
    for bad in ("", "host", ":14550", "host:0", "host:70000", "host:x", "::1:5"):
        with pytest.raises(ValueError):
            parse_host_port(bad)


def test_validated_frames_keeps_good_frames_and_counts_the_rest():
    enc = MavlinkEncoder(4, side="sim")
    hb, pos = enc.heartbeat(9), enc.position(9, (1.5, 2.5), (0.1, 0.2))
    bad_crc = bytearray(enc.heartbeat(10))
    bad_crc[-2] ^= 0x55
    mav1 = b"\xfe\x02\x00\x05\x01\x00ab\x00\x00"
    parser = MavlinkParser(4, expect_from="sim")
    data = b"junk" + hb + mav1 + bytes(bad_crc) + MavlinkEncoder(5, side="sim").heartbeat(1) + pos + pos[:7]
    good = validated_frames(parser, data)
    assert [f for f, _ in good] == [hb, pos]  # the raw frames, byte for byte
    assert [type(m).__name__ for _, m in good] == ["Heartbeat", "PositionReport"]
    assert parser.rejects.snapshot() == {"garbage": 1, "mavlink1": 1, "bad_crc": 1, "wrong_sysid": 1, "truncated": 1}
    assert validated_frames(parser, b"") == []


def test_two_robots_seen_as_two_vehicles_by_mavutil():
    port = _free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    fwd = GcsForwarder("127.0.0.1", port)
    try:
        encs = {k: MavlinkEncoder(k, side="sim") for k in (0, 1)}
        deadline = time.monotonic() + 10
        got = {}
        tick = 0
        while time.monotonic() < deadline:
            for k, enc in encs.items():
                msgs = fwd.forward(k, enc.heartbeat(tick) + enc.position(tick, (10.0 * k + tick, 5.0), (1.0, 0.0)))
                assert len(msgs) == 2
            fwd.forward(1, b"\x00\x01garbage")  # dropped and counted, never sent
            tick += 1
            try:
                got = _receive(conn, (1, 2), timeout=0.3)
                break
            except AssertionError:
                continue
        assert got, "mavutil saw no heartbeats from both systems"
        hb = got[(1, "HEARTBEAT")][0]
        assert hb.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER and hb.get_srcComponent() == 1
        p = got[(2, "LOCAL_POSITION_NED")][-1]  # in metres on the GCS link (default 0.1 m per pixel)
        assert p.y == pytest.approx(0.5) and p.vx == pytest.approx(0.1)
        assert p.x == pytest.approx(0.1 * (10.0 + p.time_boot_ms / 100), rel=1e-6)
        assert fwd.rejects["garbage"] == tick and fwd.stats()["systems"] == [1, 2]
        assert fwd.stats()["sent"] == 2 * tick and fwd.udp.send_errors == 0  # one datagram per robot and tick
        assert p.time_boot_ms == 100 * tick - 100 or p.time_boot_ms < 100 * tick
        # the ground station's own heartbeat comes back to us: read and counted, never forwarded
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        for _ in range(100):
            if fwd.udp.drain_incoming():
                break
            time.sleep(0.01)
        assert fwd.udp.received >= 1 and fwd.stats()["requests"] == {"heartbeats": 1}
    finally:
        fwd.close()
        conn.close()


def test_unreachable_ground_station_never_raises():
    fwd = GcsForwarder("127.0.0.1", _free_udp_port())  # nobody listens there
    try:
        enc = MavlinkEncoder(0, side="sim")
        for tick in range(20):
            fwd.forward(0, enc.heartbeat(tick))
            fwd.udp.drain_incoming()
        assert fwd.forwarded + fwd.udp.send_errors == 20
    finally:
        fwd.close()


@pytest.mark.distributed
def test_telemetry_process_forwards_the_zenoh_downlink(tmp_path):
    """``swarm telemetry --mavlink-udp``: the sim's zenoh downlink reaches mavutil as two vehicles."""
    import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

    from swarm.telemetry.bridge import TelemetryConfig, run_telemetry
    from swarm.transport import Bridge, TransportSettings, free_tcp_port, open_session, tcp_endpoint

    run = "gcs1"
    keys = Keys(run)
    udp_port = _free_udp_port()
    ep = tcp_endpoint(free_tcp_port())
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}")
    cfg = TelemetryConfig(run_id=run, mavlink_udp=f"127.0.0.1:{udp_port}", period=0.05,
                          transport=TransportSettings(connect=(ep,)))

    async def main():
        stop = asyncio.Event()
        with open_session(TransportSettings(listen=(ep,))) as session, Bridge(session) as sim:
            tel = asyncio.create_task(run_telemetry(cfg, stop))
            assert await sim.wait_subscribers([keys.mavlink_down(0), keys.mavlink_down(1)], timeout=10)
            encs = [MavlinkEncoder(k, side="sim") for k in (0, 1)]
            got = {}
            for tick in range(200):
                for k in (0, 1):
                    sim.put(keys.mavlink_down(k), encs[k].heartbeat(tick) + encs[k].position(tick, (k, tick), (0, 0)))
                sim.put(keys.mavlink_down(0), b"\xfd\x01")  # truncated: dropped and counted
                await asyncio.sleep(0.02)
                try:
                    got = await asyncio.to_thread(_receive, conn, (1, 2), 0.05)
                    break
                except AssertionError:
                    continue
            stop.set()
            stats = await asyncio.wait_for(tel, 10)
            return got, stats

    try:
        got, stats = asyncio.run(main())
    finally:
        conn.close()
    assert {s for s, _ in got} == {1, 2}
    assert stats["gcs"]["systems"] == [1, 2] and stats["gcs"]["sent"] >= 2 and stats["gcs"]["frames"] >= 4
    assert stats["rejects"]["truncated"] >= 1
