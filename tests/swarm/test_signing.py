"""MAVLink 2 signing at the process boundary.

Keys come from ``swarm keys``.  Robot processes (each its own OS process, holding only its own
key file) publish setpoints over zenoh on ``robot/0/mavlink/up``; the test plays the sim: one
session listening on loopback, the sim-side :class:`~swarm.mavlink.MavlinkParser` of robot 0
with robot 0's key and the sim's counter.  It must accept the genuine stream, reject and count
unsigned frames, frames signed with another robot's key, another robot's genuine frames on this
key, and replayed frames, and accept a restarted robot (new process, new encoder, same key)
going forward.
"""

import hashlib
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from swarm import cli  # noqa: E402
from swarm.keys import Keys  # noqa: E402
from swarm.keystore import KeyStore  # noqa: E402
from swarm.mavlink import Heartbeat, MavlinkEncoder, MavlinkParser, Setpoint  # noqa: E402
from swarm.transport import free_tcp_port, tcp_endpoint  # noqa: E402
from swarm.wire.rejects import RejectCounter  # noqa: E402

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(120)]

ROOT = Path(__file__).resolve().parents[2]
RUN = "sign1"
K = Keys(RUN)

ROBOT = textwrap.dedent("""
    # one robot-side process: python -c ROBOT '<json args>'
    import json, sys, time
    sys.path.insert(0, {root!r})
    import zenoh
    from swarm.keystore import KeyStore
    from swarm.mavlink import MavlinkEncoder
    a = json.loads(sys.argv[1])
    cfg = zenoh.Config()
    for k, v in {{"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                 "listen/endpoints": [], "connect/endpoints": [a["connect"]]}}.items():
        cfg.insert_json5(k, json.dumps(v))
    with zenoh.open(cfg) as s:
        pub = s.declare_publisher(a["key"])
        t0 = time.monotonic()
        while not pub.matching_status.matching:
            if time.monotonic() - t0 > 20:
                sys.exit("no subscriber")
            time.sleep(0.01)
        frames = []
        if a["mode"] == "replay":
            frames = [bytes.fromhex(h) for h in a["frames"]]
        else:
            key = None if a["mode"] == "unsigned" else KeyStore(a["keys"]).key(a["key_of"])
            enc = MavlinkEncoder(a["as_robot"], "robot", key=key)
            for t in range(a["first"], a["first"] + a["n"]):
                frames.append((enc.heartbeat(t) if t % 10 == 0 else b"") + enc.setpoint(t, (0.25 * t, -1.0)))
        for f in frames:
            pub.put(f)
            time.sleep(0.002)
        time.sleep(0.3)
    print("sent", len(frames), flush=True)
""").format(root=str(ROOT))


@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("signing") / "keys"
    assert cli.main(["keys", "--agents", "2", "--out", str(d)]) == 0
    return d


def _robot(ep, keys_dir, mode, *, key_of=0, as_robot=0, first=0, n=10, frames=(), key=None):
    args = {"connect": ep, "keys": str(keys_dir), "key": key or K.mavlink_up(0), "mode": mode, "key_of": key_of,
            "as_robot": as_robot, "first": first, "n": n, "frames": [f.hex() for f in frames]}
    out = subprocess.run([sys.executable, "-c", ROBOT, json.dumps(args)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    return int(out.stdout.split()[-1])


class SimSide:
    """The sim's view of robot 0's uplink: a listening session, its parser, what arrived."""

    def __init__(self, keys_dir):
        self.ep = tcp_endpoint(free_tcp_port())
        self.rejects = RejectCounter("sim")
        self.parser = MavlinkParser(0, "robot", key=KeyStore(keys_dir).key(0), counter=self.rejects)
        self.raw: list[bytes] = []
        self.setpoints: list[Setpoint] = []
        self.heartbeats = 0

    def on_sample(self, sample):  # zenoh's thread; the parser is only used here
        data = sample.payload.to_bytes()
        self.raw.append(data)
        for m in self.parser.parse(data):
            if isinstance(m, Setpoint):
                self.setpoints.append(m)
            elif isinstance(m, Heartbeat):
                self.heartbeats += 1

    def wait(self, count, timeout=10.0):
        end = time.monotonic() + timeout
        while len(self.raw) < count and time.monotonic() < end:
            time.sleep(0.01)
        return len(self.raw)


def test_sim_accepts_only_the_genuine_and_the_restarted_robot(keys_dir):
    sim = SimSide(keys_dir)
    cfg = zenoh.Config()
    for k, v in {"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                 "listen/endpoints": [sim.ep]}.items():
        cfg.insert_json5(k, json.dumps(v))
    session = zenoh.open(cfg)
    try:
        sub = session.declare_subscriber(K.mavlink_up(0), sim.on_sample)
        counts = lambda: sim.rejects.snapshot()  # noqa: E731

        # 1. the genuine robot 0: ticks 0..9, all accepted
        assert _robot(sim.ep, keys_dir, "genuine", n=10) == 10
        assert sim.wait(10) == 10
        genuine = list(sim.raw)
        assert [s.tick for s in sim.setpoints] == list(range(10)) and all(s.signed for s in sim.setpoints)
        assert sim.heartbeats == 1 and counts() == {}
        np.testing.assert_array_equal(sim.setpoints[3].accel, [0.75, -1.0])

        # 2. unsigned setpoints claiming robot 0
        assert _robot(sim.ep, keys_dir, "unsigned", first=10, n=5) == 5
        assert sim.wait(15) == 15
        assert counts() == {"unsigned": 5 + 1}  # + the heartbeat of tick 10

        # 3. signed with another robot's key (robot 1's process forging robot 0's system id)
        assert _robot(sim.ep, keys_dir, "other_key", key_of=1, as_robot=0, first=10, n=5) == 5
        assert sim.wait(20) == 20
        assert counts() == {"unsigned": 6, "bad_signature": 6}

        # 4. robot 1's genuine frames published on robot 0's key
        assert _robot(sim.ep, keys_dir, "impostor", key_of=1, as_robot=1, first=10, n=4) == 4
        assert sim.wait(24) == 24
        assert counts() == {"unsigned": 6, "bad_signature": 6, "wrong_sysid": 4 + 1}  # + its tick-10 heartbeat

        # 5. a recorder replaying robot 0's genuine frames (byte for byte) from another process
        assert _robot(sim.ep, keys_dir, "replay", frames=genuine) == 10
        assert sim.wait(34) == 34
        assert counts()["replay"] == 11  # 10 setpoints + the heartbeat
        assert len(sim.setpoints) == 10

        # 6. robot 0 restarted: a new process, a new encoder, the same key: accepted going forward
        assert _robot(sim.ep, keys_dir, "genuine", first=10, n=10) == 10
        assert sim.wait(44) == 44
        assert [s.tick for s in sim.setpoints] == list(range(20))
        assert sim.heartbeats == 2
        # ... and the old stream replayed once more is still refused
        assert _robot(sim.ep, keys_dir, "replay", frames=genuine[:3]) == 3
        assert sim.wait(47) == 47
        final = counts()
        assert final == {"unsigned": 6, "bad_signature": 6, "wrong_sysid": 5, "replay": 11 + 4}, final  # 3 payloads: HB + 3 setpoints
        assert len(sim.setpoints) == 20 and sim.parser.accepted == 22
        sub.undeclare()
    finally:
        session.close()


def test_the_nodes_sim_parser_setup_with_the_keystore(keys_dir):
    """In-process, as sim_node builds it: one parser per robot sharing the sim's counter, each
    with that robot's key; robot 1's genuine frames on robot 0's uplink and vice versa."""
    store = KeyStore(keys_dir)
    rejects = RejectCounter("sim")
    parsers = [MavlinkParser(r, "robot", key=store.key(r), counter=rejects) for r in range(2)]
    enc = [MavlinkEncoder(r, "robot", key=store.key(r)) for r in range(2)]
    assert len(parsers[0].parse(enc[0].setpoint(1, (1, 1)))) == 1
    assert parsers[0].parse(enc[1].setpoint(1, (1, 1))) == []
    assert parsers[1].parse(enc[0].setpoint(2, (1, 1))) == []
    forged = MavlinkEncoder(1, "robot", key=store.key(0))  # robot 0's key, robot 1's id
    assert parsers[1].parse(forged.setpoint(3, (1, 1))) == []
    assert rejects.snapshot() == {"wrong_sysid": 2, "bad_signature": 1}


def test_restart_with_a_clock_behind_the_old_stream_is_refused_until_it_passes():
    """The limit of timestamp-based replay protection: the signing timestamp comes from the wall
    clock, so a robot restarted on a host whose clock is behind its previous run's last frame is
    refused (``replay``) until its clock passes that point; with a correct clock it never is."""
    key = bytes(range(32))
    now = [1_800_000_000.0]
    parser = MavlinkParser(0, "robot", key=key, clock=lambda: now[0])
    old = MavlinkEncoder(0, "robot", key=key, clock=lambda: now[0])
    assert len(parser.parse(old.setpoint(1, (0, 0)))) == 1
    behind = [now[0] - 1.0]
    restarted = MavlinkEncoder(0, "robot", key=key, clock=lambda: behind[0])
    assert parser.parse(restarted.setpoint(2, (0, 0))) == []
    assert parser.rejects["replay"] == 1
    behind[0] = now[0] + 0.01  # its clock has caught up
    assert len(parser.parse(restarted.setpoint(3, (0, 0)))) == 1


def test_a_forged_huge_timestamp_does_not_lock_the_stream_out():
    """A frame with a huge signing timestamp but a bad signature must not advance the stream
    (pymavlink's own check would); the genuine robot keeps being accepted."""
    key = bytes(range(32))
    parser = MavlinkParser(0, "robot", key=key)
    enc = MavlinkEncoder(0, "robot", key=key)
    frame = bytearray(enc.setpoint(1, (0, 0)))
    frame[-12:-6] = (2**48 - 1).to_bytes(6, "little")
    assert parser.parse(bytes(frame)) == [] and parser.rejects["bad_signature"] == 1
    assert len(parser.parse(enc.setpoint(2, (0, 0)))) == 1


def test_a_passphrase_key_signs_frames_a_pymavlink_peer_with_that_key_accepts():
    """``swarm keys --passphrase WORD`` and MAVProxy's ``signing setup WORD`` hold the same key:
    a pymavlink peer set up as MAVProxy does (sha256 of the passphrase) accepts our frames, one
    with another passphrase does not, and frames that peer signs pass our parser."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink2

    from swarm.keystore import passphrase_key

    key = passphrase_key("swarm-demo")
    assert key == hashlib.sha256(b"swarm-demo").digest()
    enc = MavlinkEncoder(3, "sim", key=key)
    payload = enc.heartbeat(1) + enc.position(1, (10.0, 20.0), (1.0, 0.0))

    def peer(secret):
        mav = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
        mav.robust_parsing = True
        mav.signing.secret_key = secret
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 7
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)  # as mavutil.setup_signing
        return mav

    good = peer(hashlib.sha256(b"swarm-demo").digest()).parse_buffer(payload)
    assert [m.get_type() for m in good] == ["HEARTBEAT", "LOCAL_POSITION_NED"] and all(m._signed for m in good)
    assert mavutil.mode_string_v10(good[0]) == "AUTO"
    bad = peer(hashlib.sha256(b"swarm-demo2").digest()).parse_buffer(payload)
    assert [m.get_type() for m in bad] == ["BAD_DATA", "BAD_DATA"]

    theirs = peer(key)
    frame = bytes(theirs.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_GENERIC,
                                          0, 0, 4).pack(theirs))
    parser = MavlinkParser(3, "sim", key=key)
    (hb,) = parser.parse(frame)
    assert isinstance(hb, Heartbeat) and hb.signed
    assert MavlinkParser(3, "sim", key=passphrase_key("other")).parse(frame) == []
