"""Ground-control view: robots' MAVLink downlink as vehicles over UDP, read by pymavlink's mavutil
acting as the ground station (what MAVProxy does with ``--master=udpin:...``)."""

import asyncio
import math
import socket
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from swarm.cli import main as cli_main
from swarm.gcs import GcsForwarder, parse_host_port, validated_frames
from swarm.gcs_config import EARTH_RADIUS_M, GcsLinkConfig, GeoOrigin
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
        assert fwd.udp.sent + fwd.udp.send_errors == 20  # one datagram per payload, never an exception
    finally:
        fwd.close()


def _haversine_m(lat1, lon1, lat2, lon2):
    p1, p2 = math.radians(lat1), math.radians(lat2)
    a = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(math.sqrt(a))


def test_geo_origin_transform():
    o = GeoOrigin(47.397742, 8.545594, 488.0, m_per_px=0.25)
    assert o.to_geo(0, 0) == (47.397742, 8.545594)
    lat, lon = o.to_geo(400, 0)  # 100 m north
    assert lon == 8.545594 and _haversine_m(o.lat_deg, o.lon_deg, lat, lon) == pytest.approx(100, abs=1e-3)
    lat, lon = o.to_geo(0, -400)  # 100 m west
    assert lat == 47.397742 and lon < o.lon_deg
    assert _haversine_m(o.lat_deg, o.lon_deg, lat, lon) == pytest.approx(100, abs=1e-3)
    assert GeoOrigin(0.0, 179.9999, m_per_px=10).to_geo(0, 100)[1] < -179  # wraps at the antimeridian
    for bad in ({"lat_deg": 90.0}, {"lon_deg": 181.0}, {"m_per_px": 0.0}, {"m_per_px": float("nan")},
                {"alt_m": float("inf")}):
        with pytest.raises(ValueError):
            GeoOrigin(**bad)


ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0, m_per_px=0.25)
START = {0: (100.0, 40.0), 1: (-20.0, 300.0)}  # px
VEL = {0: (0.0, 2.0), 1: (-1.0, -1.0)}          # px/s
STREAM = ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
          "GPS_GLOBAL_ORIGIN", "HOME_POSITION")


def _collect(conn, pump, want, timeout=10.0, done=lambda got: True):
    """{(sysid, type): [msg, ...]} until every (sysid, type) in ``want`` was seen and ``done(got)``;
    ``pump()`` runs between reads (it feeds the forwarder)."""
    got: dict = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pump()
        while (msg := conn.recv_match(blocking=True, timeout=0.05)) is not None:
            if msg.get_type() != "BAD_DATA":
                got.setdefault((msg.get_srcSystem(), msg.get_type()), []).append(msg)
        if all(w in got for w in want) and done(got):
            return got
    raise AssertionError(f"missing {sorted(set(want) - set(got))} (or not done) within {timeout} s")


class _Sim:
    """Two robots' downlink, one tick per call, into a forwarder."""

    def __init__(self, fwd, key=None):
        self.fwd, self.tick = fwd, 0
        self.encs = {k: MavlinkEncoder(k, side="sim", key=key) for k in (0, 1)}

    def __call__(self):
        t = self.tick
        for k, enc in self.encs.items():
            pos = (START[k][0] + VEL[k][0] * t / 10, START[k][1] + VEL[k][1] * t / 10)
            self.fwd.forward(k, enc.heartbeat(t) + enc.position(t, pos, VEL[k]))
        self.tick += 1
        self.fwd.udp.drain_incoming()


def test_ground_station_sees_each_robot_as_a_vehicle_on_the_map():
    port = _free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    fwd = GcsForwarder("127.0.0.1", port, config=GcsLinkConfig(origin=ORIGIN))
    try:
        sim = _Sim(fwd)
        got = _collect(conn, sim, [(s, t) for s in (1, 2) for t in STREAM])
        for s, k in ((1, 0), (2, 1)):
            beats = got[(s, "HEARTBEAT")]
            assert {(b.custom_mode, b.base_mode, b.type) for b in beats} == {
                (SIM_CUSTOM_MODE, beats[0].base_mode, mavlink2.MAV_TYPE_GROUND_ROVER)}
            assert conn.sysid_state[s].flightmode == "AUTO" and conn.sysid_state[s].armed
            assert all(m.get_srcComponent() == 1 for (sysid, _), ms in got.items() if sysid == s for m in ms)
            g = got[(s, "GLOBAL_POSITION_INT")][-1]
            t = g.time_boot_ms // 100
            x, y = START[k][0] + VEL[k][0] * t / 10, START[k][1] + VEL[k][1] * t / 10
            lat = ORIGIN.lat_deg + math.degrees(x * 0.25 / EARTH_RADIUS_M)
            lon = ORIGIN.lon_deg + math.degrees(y * 0.25 / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN.lat_deg))))
            assert abs(g.lat - lat * 1e7) <= 1 and abs(g.lon - lon * 1e7) <= 1
            assert _haversine_m(ORIGIN.lat_deg, ORIGIN.lon_deg, g.lat / 1e7, g.lon / 1e7) == pytest.approx(
                0.25 * math.hypot(x, y), abs=0.03)
            assert g.alt == 488_000 and g.relative_alt == 0
            assert (g.vx, g.vy) == (round(VEL[k][0] * 25), round(VEL[k][1] * 25))  # cm/s
            yaw = math.atan2(VEL[k][1], VEL[k][0])
            assert g.hdg == round(math.degrees(yaw) * 100) % 36000
            att = got[(s, "ATTITUDE")][-1]
            assert att.yaw == pytest.approx(yaw, abs=1e-6) and att.roll == 0 and att.pitch == 0
            o = got[(s, "GPS_GLOBAL_ORIGIN")][-1]
            assert (o.latitude, o.longitude, o.altitude) == (473977420, 85455940, 488_000)
            h = got[(s, "HOME_POSITION")][-1]  # where the robot was first seen
            hlat, hlon = ORIGIN.to_geo(*START[k])
            assert (h.latitude, h.longitude) == (round(hlat * 1e7), round(hlon * 1e7))
            assert (h.x, h.y) == pytest.approx((START[k][0] * 0.25, START[k][1] * 0.25))
            st_ = got[(s, "SYS_STATUS")][-1]
            assert st_.battery_remaining == -1 and st_.drop_rate_comm == 0
        assert conn.mav_loss == 0  # one sequence per vehicle: nothing looks lost
    finally:
        fwd.close()
        conn.close()


def test_cli_ground_station_options():
    from swarm.cli import build_parser
    from swarm.cmd_telemetry import config_from_args

    parser = build_parser()
    args = parser.parse_args(["telemetry", "--mavlink-udp", "127.0.0.1:14550", "--run-id", "r1",
                              "--gcs-origin", "47.5,8.5,400", "--gcs-m-per-px", "0.05", "--gcs-passphrase", "w0rd"])
    cfg = config_from_args(args)
    assert cfg.gcs_link.origin == GeoOrigin(47.5, 8.5, 400.0, 0.05)
    assert cfg.gcs_link.key == passphrase_key("w0rd")
    args = parser.parse_args(["telemetry", "--mavlink-udp", "127.0.0.1:14550", "--run-id", "r1"])
    assert config_from_args(args).gcs_link == GcsLinkConfig()
    for bad in (["--gcs-origin", "95,8"], ["--gcs-origin", "x"], ["--gcs-m-per-px", "-1"],
                ["--gcs-passphrase", "a", "--gcs-key", "f"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["telemetry", "--mavlink-udp", "127.0.0.1:14550", "--run-id", "r1", *bad])
    assert cli_main(["telemetry", "--mavlink-udp", "127.0.0.1:1", "--run-id", "r1", "--gcs-passphrase", "two words",
                     "--duration", "0.01"]) == 2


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
