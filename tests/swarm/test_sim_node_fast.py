"""The sim's fast paths against their references, byte for byte and reject for reject.

- :class:`swarm.mavlink.MavlinkEncoder` packs its frames itself: they must be pymavlink's
  (``_PymavlinkEncoder`` below is how the encoder used to build them through pymavlink).
- :class:`swarm.mavlink.MavlinkParser` takes a shortcut for a one-frame payload and verifies
  signatures from a copied key hash: ``_ReferenceParser`` is the plain walk it must agree with,
  message for message and reject (kind and detail) for reject.
- :func:`swarm.wire.sensor.encode_sensors` must give :func:`encode_sensor`'s bytes.
- the sim puts a robot's MAVLink downlink only while someone subscribes to it
  (:class:`swarm.nodes.downlink.DownlinkWatch`), and a ground station that subscribes mid-run
  gets signed frames its parser accepts from then on.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import logging
import math
import random
import struct
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from sim import sensing
from swarm import mavlink as M
from swarm.keys import Keys
from swarm.keystore import KeyStore, write_keys
from swarm.mavframe import HDR_V2, IFLAG_SIGNED, SIG_LEN, cut_frames, payload_bytes, signing_timestamp_now, x25, x25_hqx
from swarm.mavlink import COMP_AGENT, COMP_SIM, Heartbeat, MavlinkEncoder, MavlinkParser, PositionReport, Setpoint
from swarm.wire.rejects import RejectCounter
from swarm.wire.sensor import decode_sensor, encode_sensor, encode_sensors

KEY = bytes(range(32))


@pytest.fixture(autouse=True)
def _quiet():
    logging.disable(logging.WARNING)  # every counter logs its first reject of each kind
    yield
    logging.disable(logging.NOTSET)


# ---- the encoder against pymavlink -------------------------------------------------------------


class _Sink:
    def write(self, _buf: bytes) -> None:  # pragma: no cover - never called
        pass


class _PymavlinkEncoder:
    """The frames through pymavlink's message objects (what MavlinkEncoder must reproduce)."""

    def __init__(self, robot, side, key=None, clock=time.time):
        self.side, self.sysid, self.clock = side, robot + 1, clock
        self.mav = mavlink2.MAVLink(_Sink(), srcSystem=robot + 1, srcComponent=COMP_AGENT if side == "robot" else COMP_SIM)
        self.signed = key is not None
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing = key, True
            s.link_id = M.LINK_UP if side == "robot" else M.LINK_DOWN
            s.timestamp = signing_timestamp_now(clock)

    def _pack(self, msg):
        mav = self.mav
        if self.signed:
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp_now(self.clock))
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return bytes(buf)

    def heartbeat(self, status=mavlink2.MAV_STATE_ACTIVE):
        if self.side == "robot":
            args = (mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0)
        else:
            args = (mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_GENERIC, M.SIM_BASE_MODE, M.SIM_CUSTOM_MODE)
        return self._pack(self.mav.heartbeat_encode(*args, status))

    def setpoint(self, tick, ax, ay):
        return self._pack(self.mav.set_position_target_local_ned_encode(
            tick * 100, self.sysid, COMP_SIM, mavlink2.MAV_FRAME_LOCAL_NED, M.ACCEL_TYPE_MASK,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ax, ay, 0.0, 0.0, 0.0))

    def position(self, tick, x, y, vx, vy):
        return self._pack(self.mav.local_position_ned_encode(tick * 100, x, y, 0.0, vx, vy, 0.0))


def _value(rng: random.Random) -> float:
    """A float32-representable-or-not value, often one that packs to trailing zero bytes."""
    kind = rng.random()
    if kind < 0.25:
        return 0.0
    if kind < 0.35:
        return rng.choice([-0.0, 1.0, -1.0, 0.5, 2.0**-149, 3.4e38, -3.4e38, float("inf"), float("-inf"), float("nan")])
    if kind < 0.5:
        return float(rng.randint(-300, 300))
    return rng.uniform(-1e4, 1e4) * 10.0 ** rng.randint(-30, 3)


@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("clock_kind", ["wall", "frozen", "jumpy"])
def test_encoder_bytes_equal_pymavlink(signed, clock_kind):
    rng = random.Random(f"{signed}{clock_kind}")
    now = [time.time() if clock_kind == "wall" else 1_700_000_000.0]

    def tick_clock():
        """Both encoders read the same clock for the same frame; it moves between frames."""
        if clock_kind == "wall":
            now[0] = time.time()
        elif clock_kind == "jumpy":  # steps forward and back: the timestamp must still only go up
            now[0] += rng.choice([-5.0, -1e-5, 0.0, 1e-5, 3e-5, 2.0])

    key = KEY if signed else None
    for side in ("robot", "sim"):
        for robot in (0, 7, 254):
            ours = MavlinkEncoder(robot, side, key=key, clock=lambda: now[0])
            ref = _PymavlinkEncoder(robot, side, key=key, clock=lambda: now[0])
            for i in range(700):  # past 256 frames: the sequence number wraps
                tick_clock()
                if rng.random() < 0.05:  # a message the encoder has no method for, through pymavlink
                    args = [rng.randint(0, 2**32 - 1)] + [rng.uniform(-3, 3) for _ in range(6)]
                    a, b = ours._pack(ours._mav.attitude_encode(*args)), ref._pack(ref.mav.attitude_encode(*args))
                elif rng.random() < 0.2:
                    status = rng.choice([mavlink2.MAV_STATE_ACTIVE, mavlink2.MAV_STATE_STANDBY, 0, 255])
                    a, b = ours.heartbeat(rng.randint(0, 10**6), system_status=status), ref.heartbeat(status)
                elif side == "robot":
                    tick = rng.choice([0, 1, i, M.MAX_TICK, rng.randint(0, M.MAX_TICK)])
                    ax, ay = _value(rng), _value(rng)
                    if not (math.isfinite(ax) and math.isfinite(ay)):
                        with pytest.raises(ValueError):
                            ours.setpoint(tick, [ax, ay])
                        continue
                    try:
                        b = ref.setpoint(tick, ax, ay)
                    except (OverflowError, struct.error):
                        with pytest.raises((OverflowError, struct.error)):
                            ours.setpoint(tick, [ax, ay])
                        continue
                    a = ours.setpoint(tick, np.array([ax, ay]))
                else:
                    tick = rng.choice([0, i, M.MAX_TICK, rng.randint(0, M.MAX_TICK)])
                    x, y, vx, vy = (_value(rng) for _ in range(4))
                    try:
                        b = ref.position(tick, x, y, vx, vy)
                    except (OverflowError, struct.error):
                        with pytest.raises((OverflowError, struct.error)):
                            ours.position(tick, [x, y], [vx, vy])
                        continue
                    a = ours.position(tick, [x, y], np.array([vx, vy]))
                assert a == b, (side, robot, i)


def test_crc_implementations_agree():
    rng = np.random.default_rng(3)
    for n in [0, 1, 2, 9, 50, 255, 300, 1000]:
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert x25(data) == x25_hqx(data)


def test_skipped_frames_keep_the_signed_stream_valid():
    """Frames built and dropped (or never built) leave the next ones acceptable to a parser
    that saw earlier ones: timestamps only go up, and the sequence number may jump."""
    now = [1_700_000_000.0]
    enc = MavlinkEncoder(2, "sim", key=KEY, clock=lambda: now[0])
    p = MavlinkParser(2, "sim", key=KEY, clock=lambda: now[0])
    assert len(p.parse(enc.heartbeat(0) + enc.position(0, [1.0, 2.0], [0.0, 0.0]))) == 2
    for tick in range(1, 40):
        frame = enc.position(tick, [1.0, 2.0], [0.0, 0.0])
        if tick % 3 == 0:
            assert len(p.parse(frame)) == 1
    now[0] -= 10.0  # a clock stepping back: still strictly increasing
    assert len(p.parse(enc.position(40, [0.0, 0.0], [0.0, 0.0]))) == 1
    assert p.rejects.total == 0


# ---- the parser against the plain walk ---------------------------------------------------------


class _Recorder(RejectCounter):
    def __init__(self):
        super().__init__("test")
        self.calls = []

    def count(self, kind, detail="", n=1):
        self.calls.append((kind, detail))
        super().count(kind, detail, n)


class _ReferenceParser:
    """How a parser walks a payload with no shortcut: every frame through cut_frames, field
    indices looked up by name, the signature as sha256(key + frame)."""

    def __init__(self, robot, expect_from, key, rejects, window_s, clock):
        self.robot, self.sysid, self.expect_from = robot, robot + 1, expect_from
        self.compid = COMP_AGENT if expect_from == "robot" else COMP_SIM
        self.accepted_ids = {M._HB.id, M._SP.id} if expect_from == "robot" else {M._HB.id, M._LP.id}
        self.key, self.rejects, self.clock = key, rejects, clock
        self.window = None if window_s is None else int(window_s * 100_000)
        self.streams = {}
        self.accepted = 0

    def parse(self, data):
        buf = payload_bytes(data, self.rejects, "garbage", "payload")
        if buf is None:
            return []
        out = []
        for cut in cut_frames(buf):
            if cut.kind is not None:
                self.rejects.count(cut.kind, cut.detail)
                continue
            msg = self._frame(cut.data)
            if msg is not None:
                out.append(msg)
                self.accepted += 1
        return out

    def _check(self, frame):
        sysid, compid = frame[5], frame[6]
        if not hmac.compare_digest(hashlib.sha256(self.key + frame[:-6]).digest()[:6], frame[-6:]):
            return "bad_signature", f"system {sysid} component {compid}"
        link_id, stamp = frame[-SIG_LEN], int.from_bytes(frame[-12:-6], "little")
        last = self.streams.get((link_id, sysid, compid))
        if last is not None:
            if stamp <= last:
                return "replay", f"timestamp {stamp} <= {last} on link {link_id}"
        elif self.window is not None and stamp + self.window < signing_timestamp_now(self.clock):
            return "replay", f"new stream on link {link_id} starts {stamp}, older than the window"
        self.streams[(link_id, sysid, compid)] = stamp
        return None

    def _frame(self, frame):
        rej = self.rejects.count
        mlen, iflags = frame[1], frame[2]
        if iflags & ~IFLAG_SIGNED:
            rej("bad_flags", f"incompat flags 0x{iflags:02x}")
            return None
        sysid, compid = frame[5], frame[6]
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        cls = mavlink2.mavlink_map.get(msgid)
        if cls is None:
            rej("unknown_msg", f"message id {msgid}")
            return None
        body_end = HDR_V2 + mlen
        if x25_hqx(frame[1:body_end] + bytes((cls.crc_extra,))) != frame[body_end] | (frame[body_end + 1] << 8):
            rej("bad_crc", f"message id {msgid}")
            return None
        if sysid != self.sysid:
            rej("wrong_sysid", f"system {sysid} on robot {self.robot}'s link (expects {self.sysid})")
            return None
        if compid != self.compid:
            rej("wrong_compid", f"component {compid}, expected {self.compid}")
            return None
        signed = bool(iflags & IFLAG_SIGNED)
        if signed:
            bad = self._check(frame)
            if bad is not None:
                rej(*bad)
                return None
        else:
            rej("unsigned", f"unsigned {cls.msgname}")
            return None
        if msgid not in self.accepted_ids:
            rej("unexpected_msg", f"{cls.msgname} from the {self.expect_from} side")
            return None
        payload = frame[HDR_V2:body_end]
        size = cls.unpacker.size
        if len(payload) < size:
            payload += bytes(size - len(payload))
        v = dict(zip(cls.ordered_fieldnames, cls.unpacker.unpack(payload[:size])))
        if msgid == M._HB.id:
            return Heartbeat(self.robot, self.compid, v["type"], v["system_status"], v["custom_mode"], signed)
        ms = v["time_boot_ms"]
        if ms % 100:
            rej("bad_tick", f"time_boot_ms {ms} is not a multiple of 100")
            return None
        if msgid == M._SP.id:
            if v["target_system"] != self.sysid or v["target_component"] != COMP_SIM:
                rej("wrong_target", f"setpoint for {v['target_system']}/{v['target_component']}")
                return None
            if v["coordinate_frame"] != mavlink2.MAV_FRAME_LOCAL_NED:
                rej("bad_frame", f"coordinate frame {v['coordinate_frame']}")
                return None
            if v["type_mask"] != M.ACCEL_TYPE_MASK:
                rej("bad_type_mask", f"type_mask {v['type_mask']}, expected {M.ACCEL_TYPE_MASK}")
                return None
            ax, ay, az = v["afx"], v["afy"], v["afz"]
            if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
                rej("not_finite", f"acceleration ({ax}, {ay}, {az})")
                return None
            return Setpoint(self.robot, ms // 100, np.array((ax, ay)), signed)
        x, y, vx, vy = v["x"], v["y"], v["vx"], v["vy"]
        if not all(math.isfinite(f) for f in (x, y, vx, vy)):
            rej("not_finite", f"position ({x}, {y}) velocity ({vx}, {vy})")
            return None
        return PositionReport(self.robot, ms // 100, np.array((x, y)), np.array((vx, vy)), signed)


def _same(a, b):
    assert type(a) is type(b)
    for name in vars(a):
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and va.tobytes() == vb.tobytes()
        else:
            assert va == vb


def _pair(expect_from="robot", robot=1, window_s=60.0):
    clock = lambda: 1_700_000_100.0  # noqa: E731
    ours = MavlinkParser(robot, expect_from, key=KEY, counter=_Recorder(), new_stream_window_s=window_s, clock=clock)
    ref = _ReferenceParser(robot, expect_from, KEY, _Recorder(), window_s, clock)
    return ours, ref


def _feed(ours, ref, payload):
    got, want = ours.parse(payload), ref.parse(payload)
    assert len(got) == len(want)
    for a, b in zip(got, want):
        _same(a, b)
    assert ours.rejects.calls == ref.rejects.calls
    assert ours.accepted == ref.accepted


def _stream(side, robot, n, clock, key=KEY):
    enc = MavlinkEncoder(robot, side, key=key, clock=clock)
    out = []
    for t in range(n):
        out.append(enc.heartbeat(t))
        out.append(enc.setpoint(t, [0.5 * t, -0.25]) if side == "robot" else enc.position(t, [t, 2.0], [0.0, 1.0]))
    return out


def test_parser_rejects_each_kind_as_the_plain_walk_does():
    clock = lambda: 1_700_000_100.0  # noqa: E731
    good = _stream("robot", 1, 4, clock)
    ours, ref = _pair()
    cases = [good[0], good[1]]
    bad_sig = bytearray(good[2])
    bad_sig[-1] ^= 1
    bad_crc = bytearray(good[3])
    bad_crc[12] ^= 0xFF
    cases += [bytes(bad_sig), bytes(bad_crc)]
    cases += _stream("robot", 2, 1, clock)                         # wrong system id
    cases += [good[1]]                                             # replayed timestamp
    cases += _stream("robot", 1, 1, clock, key=bytes(32))          # another key
    cases += _stream("robot", 1, 1, clock, key=None)               # unsigned
    cases += _stream("sim", 1, 1, clock)                           # the other side's component
    cases += [good[4] + good[5], b"junk" + good[6], good[7][:-3], good[7][:5], b"", b"\xfd", bytes(bad_sig) + good[7]]
    old = MavlinkEncoder(1, "robot", key=KEY, clock=lambda: 1_600_000_000.0)
    cases += [old.setpoint(1, [1.0, 1.0])]                         # a new stream from long ago (window)
    for payload in cases:
        _feed(ours, ref, payload)
    kinds = {k for k, _ in ours.rejects.calls}
    assert {"bad_signature", "bad_crc", "wrong_sysid", "replay", "unsigned", "wrong_compid", "garbage",
            "truncated"} <= kinds


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_parser_agrees_with_the_plain_walk_on_mutated_streams(data):
    clock = lambda: 1_700_000_100.0  # noqa: E731
    side = data.draw(st.sampled_from(["robot", "sim"]))
    frames = _stream(side, 1, 3, clock)
    ours, ref = _pair(side, window_s=data.draw(st.sampled_from([None, 60.0])))
    for _ in range(data.draw(st.integers(1, 6))):
        picks = data.draw(st.lists(st.integers(0, len(frames) - 1), min_size=1, max_size=3))
        buf = bytearray(b"".join(frames[i] for i in picks))
        for _ in range(data.draw(st.integers(0, 3))):
            i = data.draw(st.integers(0, len(buf) - 1))
            buf[i] ^= data.draw(st.integers(1, 255))
        cut = data.draw(st.integers(0, len(buf)))
        _feed(ours, ref, bytes(buf[:cut]) if data.draw(st.booleans()) else bytes(buf))


def test_parser_takes_non_bytes_as_before():
    ours, ref = _pair()
    for payload in (None, 12, "text", memoryview(_stream("robot", 1, 1, lambda: 1_700_000_100.0)[1])):
        _feed(ours, ref, payload)


# ---- sensor frames ------------------------------------------------------------------------------


def _frames(rng, n, p):
    pos = rng.uniform(-50, 300, (n, 2))
    vel = rng.normal(size=(n, 2))
    org = rng.integers(-100, 300, (n, 2))
    sensed = rng.random((n, p, p)) < 0.6
    obst = sensed & (rng.random((n, p, p)) < 0.3)
    return pos, vel, org, sensed, obst


def test_encode_sensors_equals_encode_sensor_on_random_frames():
    rng = np.random.default_rng(0)
    for trial in range(250):
        n, p = int(rng.integers(1, 30)), int(rng.choice([1, 2, 3, 7, 8, 9, 31, 61, 63]))
        pos, vel, org, sensed, obst = _frames(rng, n, p)
        seen = None if trial % 4 == 0 else sensing.sense_robots(pos, vel, float(rng.uniform(0.5, 400)))
        robots = sorted(rng.choice(n, int(rng.integers(0, n + 1)), replace=False).tolist())
        tick = int(rng.choice([0, 1, 127, 128, 255, 256, 65535, 65536, 2**32, 2**40, int(rng.integers(0, 2**40))]))
        got = encode_sensors(tick, robots, pos, vel, org, sensed, obst, seen)
        want = [encode_sensor(tick, r, pos[r], vel[r], org[r], sensed[r], obst[r],
                              None if seen is None else (seen[0][r], seen[1][r], seen[2][r])) for r in robots]
        assert got == want, trial
    pos, vel, org, sensed, obst = _frames(rng, 3, 61)
    (frame,) = encode_sensors(9, [2], pos, vel, org, sensed, obst, sensing.sense_robots(pos, vel, 400.0))
    f = decode_sensor(frame, expect_id=2, window=61, expect_robots=True)
    assert f.tick == 9 and f.patch.robots.ids.tolist() == [[0, 1]] and (f.patch.sensed[0] == sensed[2]).all()


def test_encode_sensors_odd_robot_lists_and_errors():
    rng = np.random.default_rng(1)
    pos, vel, org, sensed, obst = _frames(rng, 4, 5)
    ids = np.array([[1, -1, 3], [0, 2, -1], [-1, -1, -1], [0, 1, 2]])  # row 0 has a hole: the per-robot path
    rp, rv = rng.normal(size=(4, 3, 2)), rng.normal(size=(4, 3, 2))
    got = encode_sensors(3, [0, 1, 2, 3], pos, vel, org, sensed, obst, (ids, rp, rv))
    assert got == [encode_sensor(3, r, pos[r], vel[r], org[r], sensed[r], obst[r], (ids[r], rp[r], rv[r])) for r in range(4)]
    for bad in (np.array([[1, 1], [0, -1], [0, -1], [0, -1]]), np.array([[2, 1], [0, -1], [0, -1], [0, -1]]),
                np.array([[300, -1], [0, -1], [0, -1], [0, -1]])):
        with pytest.raises(ValueError):
            encode_sensors(3, [0], pos, vel, org, sensed, obst, (bad, rp[:, :2], rv[:, :2]))
        with pytest.raises(ValueError):
            encode_sensor(3, 0, pos[0], vel[0], org[0], sensed[0], obst[0], (bad[0], rp[0, :2], rv[0, :2]))
    with pytest.raises(ValueError):
        encode_sensors(3, [0], pos, vel, org, sensed[:, :, :4], obst, None)
    with pytest.raises(ValueError):
        encode_sensors(3, [0], pos[:3], vel, org, sensed, obst, None)
    with pytest.raises(ValueError):
        encode_sensors(3, [4], pos, vel, org, sensed, obst, None)
    assert encode_sensors(3, [], pos, vel, org, sensed, obst, None) == []


# ---- the downlink only while someone listens ---------------------------------------------------


def _sim(tmp_path: Path, n: int, put, wanted=None):
    from sim.config import get_preset
    from swarm.nodes import sim_node
    from swarm.nodes.common import NodeOptions
    from swarm.nodes.sim_world import SimWorld
    from swarm.scenario import Scenario
    from swarm.transport import TransportSettings

    write_keys(tmp_path / "keys", n)
    store = KeyStore(tmp_path / "keys")
    sc = Scenario(preset=get_preset("small"), difficulty=0.3, seed=0, n_agents=n, planner="random")
    shell = types.SimpleNamespace(keys=Keys("t"), put=put, bytes_out=0, msgs_out=0)
    opts = NodeOptions(tmp_path, "t", "lockstep", 1.0, False, TransportSettings(), 10.0)
    sim = sim_node._Sim(opts, shell, SimWorld(sc), store, logging.getLogger("t"))
    sim.alive[:] = True
    if wanted is not None:
        sim.down_wanted = wanted
    return sim, store


def _step(sim):
    sim.world.step(np.zeros((sim.n, 2)), np.ones(sim.n, bool))


def test_publish_tick_puts_the_downlink_of_the_watched_robots_only(tmp_path):
    puts = []
    wanted = [False, False, False]
    sim, _ = _sim(tmp_path, 3, lambda key, data: puts.append((key, data)), wanted)
    k = sim.k
    for tick in range(25):
        if tick == 7:
            wanted[1] = True
        if tick == 16:
            wanted[1] = False
            wanted[2] = True
        puts.clear()
        sim.publish_tick()
        keys = [key for key, _ in puts]
        assert keys[:3] == [k.sensor(r) for r in range(3)] and keys[3] == k.world
        assert keys[4:] == [k.mavlink_down(r) for r in range(3) if wanted[r]]
        _step(sim)
    sim2, store2 = _sim(tmp_path / "b", 3, lambda key, data: puts.append((key, data)))
    parser = MavlinkParser(1, "sim", key=store2.key(1))
    puts.clear()
    sim2.publish_tick()  # no watch: every robot's downlink (a heartbeat at tick 0)
    frames = [data for key, data in puts if key == k.mavlink_down(1)]
    assert [type(m) for m in parser.parse(frames[0])] == [Heartbeat, PositionReport]


def test_a_ground_station_subscribing_mid_run_gets_frames_within_a_tick(tmp_path):
    """Real zenoh: the sim's session publishes, a second session subscribes at tick 5 and
    unsubscribes at tick 15; its parser accepts every frame it got, and it got every tick's
    from the first one after its subscription was known."""
    from swarm.nodes.downlink import DownlinkWatch
    from swarm.transport import Bridge, TransportSettings, free_tcp_port, open_session, tcp_endpoint

    ep = tcp_endpoint(free_tcp_port())

    async def main():
        with open_session(TransportSettings(listen=(ep,))) as s_sim, open_session(TransportSettings(connect=(ep,))) as s_gcs:
            bridge = Bridge(s_sim)
            puts = []

            def put(key, data):
                puts.append(key)
                bridge.put(key, data)

            sim, store = _sim(tmp_path, 2, put)
            watch = DownlinkWatch(bridge, sim.down_key)
            sim.down_wanted = watch.wanted
            assert watch.wanted == [False, False]
            got: list[bytes] = []
            lock = threading.Lock()

            def on_sample(sample):
                with lock:
                    got.append(sample.payload.to_bytes())

            sub = None
            ticks_with_frames = []
            for tick in range(30):
                if tick == 5:
                    sub = s_gcs.declare_subscriber(sim.k.mavlink_down(1), on_sample)
                    t0 = time.monotonic()
                    while not watch.wanted[1]:
                        assert time.monotonic() - t0 < 5.0, "the matching listener never fired"
                        await asyncio.sleep(0.001)
                    assert not watch.wanted[0]
                if tick == 15:
                    sub.undeclare()
                    t0 = time.monotonic()
                    while watch.wanted[1]:
                        assert time.monotonic() - t0 < 5.0, "the matching listener never fired"
                        await asyncio.sleep(0.001)
                puts.clear()
                sim.publish_tick()
                if sim.k.mavlink_down(1) in puts:
                    ticks_with_frames.append(tick)
                assert sim.k.mavlink_down(0) not in puts
                _step(sim)
                await asyncio.sleep(0.005)
            t0 = time.monotonic()
            while len(got) < 10 and time.monotonic() - t0 < 5.0:
                await asyncio.sleep(0.01)
            watch.close()
            bridge.close()
            return ticks_with_frames, got, store

    ticks, got, store = asyncio.run(main())
    assert ticks == list(range(5, 15))
    parser = MavlinkParser(1, "sim", key=store.key(1))
    msgs = [m for payload in got for m in parser.parse(payload)]
    assert parser.rejects.total == 0
    assert [m.tick for m in msgs if isinstance(m, PositionReport)] == list(range(5, 15))
    assert sum(isinstance(m, Heartbeat) for m in msgs) == 1  # tick 10


# ---- the self exploration maps -----------------------------------------------------------------


def test_or_windows_sets_the_bits_or_region_sets():
    from agents import bitmaps
    from swarm.nodes.sim_world import or_windows

    rng = np.random.default_rng(5)
    for trial in range(200):
        h, w, n = int(rng.integers(1, 300)), int(rng.integers(1, 300)), int(rng.integers(1, 25))
        p = int(rng.choice([1, 3, 61, 63, 64, 65, 129]))
        origin = np.stack([rng.integers(-p - 5, h + 5, n), rng.integers(-p - 5, w + 5, n)], 1)
        sensed = rng.random((n, p, p)) < 0.5
        wq = bitmaps.words_per_row(w)
        start = bitmaps.pack(rng.random((n, h, w)) < 0.1)
        want, got = start.copy(), start.copy()
        for i in range(n):
            r0, c0 = (int(v) for v in origin[i])
            ra, rb, ca, cb = max(r0, 0), min(r0 + p, h), max(c0, 0), min(c0 + p, w)
            if ra < rb and ca < cb:
                bitmaps.or_region(want[i], ra, ca, sensed[i, ra - r0: rb - r0, ca - c0: cb - c0])
        or_windows(got, w, origin, sensed)
        assert got.shape == (n, h, wq) and (got == want).all(), trial
    with pytest.raises(ValueError):
        or_windows(np.zeros((2, 4, 8), np.uint64)[:, :, ::2], 256, np.zeros((2, 2), int), np.ones((2, 3, 3), bool))


@pytest.mark.distributed
@pytest.mark.timeout(240)
def test_a_distributed_run_serves_the_downlink_to_a_late_ground_station(tmp_path):
    """The sim node itself: nobody watches the downlink at first; a ground station joins at
    tick 20 and its parser (with the robot's key) accepts an unbroken run of signed frames."""
    import json

    from swarm.scenario import small_scenario
    from swarm.transport import TransportSettings, open_session
    from tests.swarm.helpers import BackgroundRun, wait_for_file, wait_for_progress

    sc = small_scenario(n=2, steps=400, planner="random")
    out = tmp_path / "run"
    bg = BackgroundRun(sc, out, run_timeout=200).start()
    ep = json.loads(wait_for_file(out / "endpoints.json", 60).read_text())
    keys = Keys(ep["run_id"])
    got: list[bytes] = []
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.append(sample.payload.to_bytes())

    with open_session(TransportSettings(connect=tuple(ep["connect"]))) as sess:
        start = wait_for_progress(out, 20, timeout=120, session=sess)
        sub = sess.declare_subscriber(keys.mavlink_down(1), on_sample)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            with lock:
                if len(got) >= 40:
                    break
            time.sleep(0.02)
        sub.undeclare()
    bg.join(200)
    parser = MavlinkParser(1, "sim", key=KeyStore(out / "keys").key(1))
    with lock:
        msgs = [m for payload in got for m in parser.parse(payload)]
    assert parser.rejects.total == 0 and len(got) >= 40
    ticks = [m.tick for m in msgs if isinstance(m, PositionReport)]
    assert ticks[0] >= start and ticks == list(range(ticks[0], ticks[0] + len(ticks)))
    beats = [i for i, m in enumerate(msgs) if isinstance(m, Heartbeat)]
    assert beats and all(isinstance(msgs[i + 1], PositionReport) and msgs[i + 1].tick % 10 == 0 for i in beats)
