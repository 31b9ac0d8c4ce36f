"""The ground station's side of the GCS link: its requests answered (version, an empty parameter
list, no mission, acks), a signed link, and malformed or forged input counted, never fatal."""

import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from swarm.gcs import GcsForwarder
from swarm.gcs_config import GcsLinkConfig
from swarm.gcs_requests import GCS_REJECT_KINDS, GcsReader
from swarm.keystore import passphrase_key
from swarm.mavlink import MavlinkEncoder
from tests.swarm.test_gcs import ORIGIN, _collect, _free_udp_port, _Sim

pytestmark = pytest.mark.timeout(60)


def test_ground_station_requests_are_answered():
    port = _free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    fwd = GcsForwarder("127.0.0.1", port, config=GcsLinkConfig(origin=ORIGIN))
    m = mavutil.mavlink
    try:
        sim = _Sim(fwd)
        _collect(conn, sim, [(1, "HEARTBEAT"), (2, "HEARTBEAT")])  # mavutil now knows where we are
        conn.mav.command_long_send(1, 1, m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0)
        conn.mav.command_long_send(2, 0, m.MAV_CMD_REQUEST_MESSAGE, 0, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                   0, 0, 0, 0, 0, 0)
        conn.mav.param_request_list_send(0, 0)  # system 0: every vehicle
        conn.mav.mission_request_list_send(1, 1, m.MAV_MISSION_TYPE_FENCE)
        conn.mav.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        conn.mav.command_long_send(1, 1, m.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0)
        conn.mav.param_request_list_send(9, 0)  # no such vehicle: not ours

        def acks(got):
            return {(a.get_srcSystem(), a.command): a for s in (1, 2) for a in got.get((s, "COMMAND_ACK"), [])}

        got = _collect(conn, lambda: fwd.udp.drain_incoming(),
                       [(1, "AUTOPILOT_VERSION"), (2, "AUTOPILOT_VERSION"), (1, "PARAM_VALUE"), (2, "PARAM_VALUE"),
                        (1, "MISSION_COUNT"), (1, "HOME_POSITION")], done=lambda got: len(acks(got)) == 4)
        for s in (1, 2):
            (pv,) = got[(s, "PARAM_VALUE")]
            assert pv.param_count == 0 and pv.param_id == "NO_PARAMS"
            v = got[(s, "AUTOPILOT_VERSION")][0]
            assert v.capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and v.uid == s
        a = acks(got)
        assert a[(1, m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)].result == m.MAV_RESULT_ACCEPTED
        assert a[(2, m.MAV_CMD_REQUEST_MESSAGE)].result == m.MAV_RESULT_ACCEPTED
        assert a[(1, m.MAV_CMD_GET_HOME_POSITION)].result == m.MAV_RESULT_ACCEPTED
        assert a[(1, m.MAV_CMD_COMPONENT_ARM_DISARM)].result == m.MAV_RESULT_UNSUPPORTED  # a read-only view
        assert all(x.target_system == 255 and x.target_component == 190 for x in a.values())
        (mc,) = got[(1, "MISSION_COUNT")]
        assert mc.count == 0 and mc.mission_type == m.MAV_MISSION_TYPE_FENCE
        assert fwd.responder.not_ours == 1
        assert fwd.stats()["requests"]["param_lists"] == 2 and fwd.stats()["gcs_rejects"] == {}
    finally:
        fwd.close()
        conn.close()


def _datagram_to(fwd, data):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, ("127.0.0.1", fwd.udp.sock.getsockname()[1]))


def _drain_until(fwd, n, timeout=5.0):
    deadline = time.monotonic() + timeout
    while fwd.udp.received < n and time.monotonic() < deadline:
        fwd.udp.drain_incoming()
        time.sleep(0.005)
    assert fwd.udp.received >= n


def test_malformed_ground_station_input_is_counted_not_fatal():
    fwd = GcsForwarder("127.0.0.1", _free_udp_port())
    try:
        fwd.forward(0, MavlinkEncoder(0, side="sim").heartbeat(0))
        gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        good = bytes(gcs.param_request_list_encode(1, 0).pack(gcs))
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        unknown = bytearray(good)
        unknown[7:10] = (60000).to_bytes(3, "little")
        v1 = bytes(gcs.param_request_list_encode(1, 0).pack(gcs, force_mavlink1=True))
        for d in (b"junk", good[:6], bytes(bad_crc), bytes(unknown), b"\xfd\xff" + bytes(20), v1, good):
            _datagram_to(fwd, d)
        _drain_until(fwd, 7)
        assert fwd.gcs_rejects.snapshot() == {"garbage": 1, "truncated": 2, "bad_crc": 1, "unknown_msg": 1}
        assert fwd.responder.handled == {"param_lists": 2}  # the MAVLink 1 request and the good one
        assert fwd.rejects.total == 0  # the downlink's counter is untouched by GCS input
    finally:
        fwd.close()


def test_signed_ground_station_link():
    """With a link key (``--gcs-passphrase WORD``, MAVProxy's ``signing setup WORD``), a ground
    station holding that key accepts every frame and its signed requests are answered; a request
    signed with another key is counted and not answered."""
    key = passphrase_key("swarm-gcs")
    port = _free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    conn.setup_signing(key, sign_outgoing=True)  # what MAVProxy's `signing key swarm-gcs` does
    fwd = GcsForwarder("127.0.0.1", port, config=GcsLinkConfig(key=key))
    try:
        sim = _Sim(fwd, key=bytes(range(32)))  # the run's own keys differ from the link's
        got = _collect(conn, sim, [(1, "HEARTBEAT"), (2, "GLOBAL_POSITION_INT")])
        assert all(m._signed for ms in got.values() for m in ms)
        forger = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        forger.signing.secret_key, forger.signing.sign_outgoing = passphrase_key("guess"), True
        forger.signing.timestamp = conn.mav.signing.timestamp
        _datagram_to(fwd, bytes(forger.param_request_list_encode(1, 0).pack(forger)))
        _drain_until(fwd, 1)
        assert fwd.gcs_rejects.snapshot() == {"bad_signature": 1} and "param_lists" not in fwd.responder.handled
        conn.mav.param_request_list_send(1, 0)
        got = _collect(conn, lambda: fwd.udp.drain_incoming(), [(1, "PARAM_VALUE")])
        assert got[(1, "PARAM_VALUE")][0]._signed and fwd.responder.handled["param_lists"] == 1
        wrong = mavlink2.MAVLink(None)
        wrong.robust_parsing = True
        wrong.signing.secret_key = passphrase_key("guess")
        frame = fwd.vehicle(0).heartbeat()
        assert [m.get_type() for m in wrong.parse_buffer(frame)] == ["BAD_DATA"]
    finally:
        fwd.close()
        conn.close()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_gcs_reader_never_raises(data):
    r = GcsReader(key=bytes(range(32)))
    assert isinstance(r.read(data), list)
    assert set(r.rejects.snapshot()) <= set(GCS_REJECT_KINDS)


_REQ = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
_GOOD_REQUESTS = b"".join(bytes(m.pack(_REQ)) for m in (
    _REQ.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0), _REQ.param_request_read_encode(1, 1, b"NO_PARAMS", -1)))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_requests_never_raise(data):
    buf = bytearray(_GOOD_REQUESTS)
    for _ in range(data.draw(st.integers(1, 4))):
        buf[data.draw(st.integers(0, len(buf) - 1))] ^= data.draw(st.integers(1, 255))
    fwd = GcsForwarder("127.0.0.1", 9)  # the discard port: replies go nowhere
    try:
        fwd.forward(0, MavlinkEncoder(0, side="sim").heartbeat(0))
        fwd._on_datagram(bytes(buf))
        assert set(fwd.gcs_rejects.snapshot()) <= set(GCS_REJECT_KINDS)
    finally:
        fwd.close()
