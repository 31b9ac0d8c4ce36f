import os
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from swarm import mavlink as M
from swarm.mavlink import (
    ACCEL_TYPE_MASK,
    COMP_AGENT,
    COMP_SIM,
    Heartbeat,
    MavlinkEncoder,
    MavlinkParser,
    PositionReport,
    Setpoint,
    quantize_accel,
    sysid_of,
)
from swarm.wire.rejects import RejectCounter

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def _pymavlink_decode(buf, key=None):
    mav = mavlink2.MAVLink(None)
    if key is not None:
        mav.signing.secret_key = key
    return mav.parse_buffer(buf) or []


def _refresh_crc(frame: bytes) -> bytes:
    """Recompute a frame's CRC after editing its header or payload (signature left as is)."""
    b = bytearray(frame)
    mlen = b[1]
    cls = mavlink2.mavlink_map[b[7] | b[8] << 8 | b[9] << 16]
    crc = x25crc(bytes(b[1:10 + mlen]) + bytes([cls.crc_extra])).crc
    b[10 + mlen:12 + mlen] = struct.pack("<H", crc)
    return bytes(b)


def test_crc_matches_pymavlink():
    rng = np.random.default_rng(0)
    for n in [0, 1, 2, 7, 50, 255, 300]:
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert M._x25(data) == x25crc(data).crc


def test_sysid_is_robot_id_plus_one():
    assert sysid_of(0) == 1 and sysid_of(254) == 255
    with pytest.raises(ValueError):
        sysid_of(255)
    enc = MavlinkEncoder(6, "robot")
    (hb,) = _pymavlink_decode(enc.heartbeat(1))
    assert hb.get_srcSystem() == 7 and hb.get_srcComponent() == COMP_AGENT


def test_robot_side_round_trip_and_type_mask():
    enc = MavlinkEncoder(4, "robot")
    payload = enc.heartbeat(12) + enc.setpoint(12, [1.5, -2.25])
    pm = _pymavlink_decode(payload)
    assert [m.get_type() for m in pm] == ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"]
    sp = pm[1]
    assert sp.type_mask == ACCEL_TYPE_MASK == 3135
    assert (sp.afx, sp.afy, sp.afz) == (1.5, -2.25, 0.0)
    assert sp.time_boot_ms == 1200 and sp.target_system == 5 and sp.target_component == COMP_SIM
    assert sp.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED
    assert pm[0].custom_mode == 0 and pm[0].type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER

    parser = MavlinkParser(4, "robot")
    hb, got = parser.parse(payload)
    assert isinstance(hb, Heartbeat) and hb.robot == 4 and hb.component == COMP_AGENT and not hb.signed
    assert hb.custom_mode == 0 and hb.mav_type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert isinstance(got, Setpoint) and got.tick == 12 and got.accel.tolist() == [1.5, -2.25]
    assert parser.rejects.total == 0 and parser.accepted == 2


def test_setpoint_precision_is_float32():
    a = np.array([0.1, -1 / 3])
    parser = MavlinkParser(0, "robot")
    (sp,) = parser.parse(MavlinkEncoder(0, "robot").setpoint(1, a))
    assert sp.accel.tobytes() == quantize_accel(a).tobytes()


def test_sim_side_round_trip():
    enc = MavlinkEncoder(2, "sim")
    payload = enc.heartbeat(9) + enc.position(9, [100.5, 20.25], [-1.0, 0.5])
    pm = _pymavlink_decode(payload)
    assert pm[0].get_srcSystem() == 3 and pm[0].get_srcComponent() == COMP_SIM
    assert pm[0].type == mavlink2.MAV_TYPE_GROUND_ROVER
    assert (pm[1].x, pm[1].y, pm[1].vx, pm[1].vy, pm[1].time_boot_ms) == (100.5, 20.25, -1.0, 0.5, 900)
    hb, pos = MavlinkParser(2, "sim").parse(payload)
    assert hb.component == COMP_SIM and hb.custom_mode == M.SIM_CUSTOM_MODE
    assert isinstance(pos, PositionReport) and pos.pos.tolist() == [100.5, 20.25] and pos.vel.tolist() == [-1.0, 0.5]
    with pytest.raises(ValueError):
        enc.setpoint(1, [0, 0])
    with pytest.raises(ValueError):
        MavlinkEncoder(2, "robot").position(1, [0, 0], [0, 0])


def test_heartbeat_mode_is_constant_and_named_auto_by_mavutil():
    from pymavlink import mavutil

    for side, mode in (("sim", M.SIM_CUSTOM_MODE), ("robot", 0)):
        enc = MavlinkEncoder(2, side)
        beats = [m for t in (0, 1, 10, 12345) for m in _pymavlink_decode(enc.heartbeat(t))]
        assert {(m.custom_mode, m.base_mode) for m in beats} == {(mode, beats[0].base_mode)}
    sim_beat = _pymavlink_decode(MavlinkEncoder(2, "sim").heartbeat(7))[0]
    assert mavutil.mode_string_v10(sim_beat) == "AUTO"
    assert sim_beat.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert MavlinkEncoder(2, "sim").heartbeat() == MavlinkEncoder(2, "sim").heartbeat(99)  # the tick is not sent


def test_encoder_rejects_bad_input():
    enc = MavlinkEncoder(0, "robot")
    with pytest.raises(ValueError):
        enc.setpoint(1, [np.nan, 0])
    with pytest.raises(ValueError):
        enc.setpoint(-1, [0, 0])
    with pytest.raises(ValueError):
        enc.heartbeat(M.MAX_TICK + 1)
    with pytest.raises(ValueError):
        MavlinkEncoder(0, "robot", key=b"short")


def _counts(parser, payload):
    out = parser.parse(payload)
    return out, parser.rejects.snapshot()


def test_bad_crc_truncated_garbage_dropped_and_counted():
    enc = MavlinkEncoder(1, "robot")
    good = enc.setpoint(3, [1, 2])
    bad = bytearray(good)
    bad[12] ^= 0xFF  # a payload byte
    p = MavlinkParser(1, "robot")
    out, counts = _counts(p, bytes(bad) + good)
    assert counts == {"bad_crc": 1} and len(out) == 1  # the good frame after it still comes through

    p = MavlinkParser(1, "robot")
    out, counts = _counts(p, good + good[:-5])
    assert len(out) == 1 and counts == {"truncated": 1}
    out, counts = _counts(p, good[:4])
    assert out == [] and counts == {"truncated": 2}

    p = MavlinkParser(1, "robot")
    out, counts = _counts(p, b"hello world" + good + b"\x00\x01")
    assert len(out) == 1 and counts == {"garbage": 2}
    assert p.parse(b"") == [] and p.parse(os.urandom(0)) == []


def test_wrong_sysid_compid_target_and_kinds_counted():
    p = MavlinkParser(1, "robot")
    out, counts = _counts(p, MavlinkEncoder(2, "robot").setpoint(3, [1, 2]))  # robot 2 on robot 1's key
    assert out == [] and counts == {"wrong_sysid": 1}
    out, counts = _counts(p, MavlinkEncoder(1, "sim").heartbeat(3))  # right system, sim component
    assert counts["wrong_compid"] == 1

    # a setpoint from system 2 for system 3: target mismatch
    frame = bytearray(MavlinkEncoder(1, "robot").setpoint(3, [1, 2]))
    wire_index = mavlink2.MAVLink_set_position_target_local_ned_message.orders[1]  # target_system
    offset = 10 + struct.calcsize("<I" + "f" * 11 + "H")  # time_boot_ms, 11 floats, type_mask
    assert wire_index == 13
    frame[offset] = 3
    out, counts = _counts(p, _refresh_crc(bytes(frame)))
    assert out == [] and counts["wrong_target"] == 1


def test_bad_setpoint_fields_counted():
    mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=COMP_AGENT)

    def sp(**kw):
        args = dict(time_boot_ms=500, target_system=2, target_component=COMP_SIM,
                    coordinate_frame=mavlink2.MAV_FRAME_LOCAL_NED, type_mask=ACCEL_TYPE_MASK,
                    x=0, y=0, z=0, vx=0, vy=0, vz=0, afx=1, afy=2, afz=0, yaw=0, yaw_rate=0)
        args.update(kw)
        return bytes(mav.set_position_target_local_ned_encode(**args).pack(mav))

    p = MavlinkParser(1, "robot")
    assert len(p.parse(sp())) == 1
    for kw, kind in [({"type_mask": 0}, "bad_type_mask"), ({"type_mask": 3576}, "bad_type_mask"),
                     ({"coordinate_frame": mavlink2.MAV_FRAME_BODY_NED}, "bad_frame"),
                     ({"time_boot_ms": 550}, "bad_tick"), ({"afx": float("nan")}, "not_finite"),
                     ({"afy": float("inf")}, "not_finite"), ({"target_component": 0}, "wrong_target")]:
        assert p.parse(sp(**kw)) == [], kind
        assert p.rejects[kind] >= 1, kind


def test_unknown_unexpected_and_mavlink1():
    p = MavlinkParser(0, "robot")
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=COMP_AGENT)
    other = bytes(mav.sys_status_encode(*([0] * 13)).pack(mav))
    assert p.parse(other) == [] and p.rejects["unexpected_msg"] == 1
    pos = MavlinkEncoder(0, "sim").position(1, [0, 0], [0, 0])  # a downlink message on the uplink
    assert p.parse(pos) == []
    unknown = bytearray(MavlinkEncoder(0, "robot").heartbeat(1))
    unknown[7:10] = (60000).to_bytes(3, "little")
    assert p.parse(bytes(unknown)) == [] and p.rejects["unknown_msg"] == 1
    v1 = bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav, force_mavlink1=True))
    assert v1[0] == 0xFE and p.parse(v1) == [] and p.rejects["mavlink1"] == 1
    flags = bytearray(MavlinkEncoder(0, "robot").heartbeat(1))
    flags[2] = 0x02
    assert p.parse(bytes(flags)) == [] and p.rejects["bad_flags"] == 1


# ---- signing -------------------------------------------------------------------------------------


def test_signed_accepted_and_verified_by_pymavlink():
    enc = MavlinkEncoder(3, "robot", key=KEY)
    payload = enc.heartbeat(1) + enc.setpoint(1, [0.5, 0.25])
    assert all(m._signed for m in _pymavlink_decode(payload, key=KEY))
    p = MavlinkParser(3, "robot", key=KEY)
    hb, sp = p.parse(payload)
    assert hb.signed and sp.signed and sp.accel.tolist() == [0.5, 0.25]
    assert p.rejects.total == 0


def test_unsigned_rejected_when_signing_required():
    p = MavlinkParser(3, "robot", key=KEY)
    assert p.parse(MavlinkEncoder(3, "robot").setpoint(1, [1, 1])) == []
    assert p.rejects.snapshot() == {"unsigned": 1}
    lax = MavlinkParser(3, "robot", key=KEY, require_signed=False)
    assert len(lax.parse(MavlinkEncoder(3, "robot").setpoint(1, [1, 1]))) == 1


def test_wrong_key_rejected():
    p = MavlinkParser(3, "robot", key=KEY)
    assert p.parse(MavlinkEncoder(3, "robot", key=OTHER_KEY).setpoint(1, [1, 1])) == []
    assert p.rejects.snapshot() == {"bad_signature": 1}
    # a forged frame must not advance the stream: the genuine robot still gets through afterwards
    forged = bytearray(MavlinkEncoder(3, "robot", key=KEY).setpoint(1, [9, 9]))
    forged[-12:-6] = (2**47).to_bytes(6, "little")  # a far-future timestamp, signature now wrong
    assert p.parse(bytes(forged)) == [] and p.rejects["bad_signature"] == 2
    assert len(p.parse(MavlinkEncoder(3, "robot", key=KEY).setpoint(2, [1, 1]))) == 1


def test_tampered_signed_payload_rejected():
    frame = bytearray(MavlinkEncoder(3, "robot", key=KEY).setpoint(1, [1, 1]))
    frame[14] ^= 0x01
    p = MavlinkParser(3, "robot", key=KEY)
    assert p.parse(_refresh_crc(bytes(frame))) == [] and p.rejects.snapshot() == {"bad_signature": 1}


def test_replay_rejected():
    enc = MavlinkEncoder(3, "robot", key=KEY)
    first, second = enc.setpoint(1, [1, 1]), enc.setpoint(2, [2, 2])
    p = MavlinkParser(3, "robot", key=KEY)
    assert len(p.parse(first)) == 1 and len(p.parse(second)) == 1
    assert p.parse(second) == [] and p.parse(first) == []  # same and older timestamps
    assert p.rejects.snapshot() == {"replay": 2}
    # a restarted robot (new encoder) keeps going: its wall-clock timestamps are above the old ones
    assert len(p.parse(MavlinkEncoder(3, "robot", key=KEY).setpoint(3, [3, 3]))) == 1


def test_stale_new_stream_rejected_as_replay():
    now = [1_700_000_000.0]
    old = MavlinkEncoder(3, "robot", key=KEY, clock=lambda: now[0]).setpoint(1, [1, 1])
    now[0] += 3600
    p = MavlinkParser(3, "robot", key=KEY, clock=lambda: now[0])
    assert p.parse(old) == [] and p.rejects.snapshot() == {"replay": 1}
    fresh = MavlinkParser(3, "robot", key=KEY, new_stream_window_s=None, clock=lambda: now[0])
    assert len(fresh.parse(old)) == 1


def test_timestamps_strictly_increase_even_with_a_frozen_clock():
    enc = MavlinkEncoder(0, "robot", key=KEY, clock=lambda: 1_700_000_000.0)
    frames = [enc.setpoint(t, [0, 0]) for t in range(5)]
    stamps = [int.from_bytes(f[-12:-6], "little") for f in frames]
    assert stamps == sorted(set(stamps))
    p = MavlinkParser(0, "robot", key=KEY, clock=lambda: 1_700_000_000.0)
    assert len(p.parse(b"".join(frames))) == 5


def test_signed_downlink():
    enc = MavlinkEncoder(5, "sim", key=KEY)
    p = MavlinkParser(5, "sim", key=KEY)
    hb, pos = p.parse(enc.heartbeat(2) + enc.position(2, [1, 2], [3, 4]))
    assert hb.signed and pos.signed and pos.tick == 2


def test_shared_counter():
    rc = RejectCounter("sim")
    a = MavlinkParser(0, "robot", key=KEY, counter=rc)
    b = MavlinkParser(1, "robot", key=KEY, counter=rc)
    a.parse(b"junk")
    b.parse(MavlinkEncoder(1, "robot").heartbeat(0))
    assert rc.snapshot() == {"garbage": 1, "unsigned": 1}


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_random_bytes_never_raise(data):
    p = MavlinkParser(1, "robot", key=KEY)
    out = p.parse(data)
    assert isinstance(out, list)
    assert set(p.rejects.snapshot()) <= set(M.REJECT_KINDS)


_GOOD = MavlinkEncoder(1, "robot", key=KEY).heartbeat(1) + MavlinkEncoder(1, "robot", key=KEY).setpoint(1, [1, 2])


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_frames_never_raise_and_never_pass_unsigned(data):
    buf = bytearray(_GOOD)
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] ^= data.draw(st.integers(1, 255))
    p = MavlinkParser(1, "robot", key=KEY, new_stream_window_s=None)
    for msg in p.parse(bytes(buf)):
        assert msg.signed and msg.robot == 1
        if isinstance(msg, Setpoint):
            assert np.isfinite(msg.accel).all()
