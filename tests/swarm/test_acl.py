"""What zenoh authentication + access control (swarm.acl) really enforces, with real zenoh
sessions over TCP loopback (scouting and gossip off, explicit endpoints): one hub (a peer, like
the sim node) holding the dictionary and the ACL, robots as peers or as clients of it, each
with its own credential derived from its `swarm keys` signing key.

Enforced: no link without a valid credential; robot 1 cannot put on robot 0's keys (nor on
ctl/faults), cannot fake robot 0's liveliness token, cannot subscribe to robot 0's sensor.
Not enforced (documented, test_peer_listener_bypasses_the_hub): a peer listener without the
ACL is a way around the hub; swarm.acl therefore makes connectors stop listening.
"""

import json
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import zenoh

from swarm import acl, cli  # noqa: E402
from swarm.keys import Keys  # noqa: E402
from swarm.keystore import key_path, load_key  # noqa: E402
from swarm.transport import free_tcp_port  # noqa: E402

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(90)]

RUN = "acl1"
K = Keys(RUN)


@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("acl") / "keys"
    assert cli.main(["keys", "--agents", "3", "--out", str(d)]) == 0
    acl.ensure_service_secret(d)
    return d


def _base(mode, listen=(), connect=()):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}))
    return c


class Log:
    def __init__(self):
        self.items = []
        self.lock = threading.Lock()

    def __call__(self, sample):
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes() if sample.payload is not None else b"",
                               str(sample.kind)))

    def keys(self):
        with self.lock:
            return [k for k, _, _ in self.items]

    def payloads(self):
        with self.lock:
            return [p for _, p, _ in self.items]


def _wait(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


class Hub:
    """A protected listener (the sim's role) with a subscriber on everything of the run."""

    def __init__(self, keys_dir, n=3):
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.session = zenoh.open(acl.secure_config(_base("peer", [self.ep]), keys_dir, RUN, n, "sim"))
        self.data = Log()
        self.alive = Log()
        self.subs = [self.session.declare_subscriber(K.everything, self.data),
                     self.session.liveliness().declare_subscriber(K.all_alive, self.alive, history=True)]

    def close(self):
        self.session.close()


@pytest.fixture
def hub(keys_dir):
    h = Hub(keys_dir)
    yield h
    h.close()


def _robot(keys_dir, hub, r, mode):
    return zenoh.open(acl.secure_config(_base(mode, ["tcp/127.0.0.1:0"], [hub.ep]), keys_dir, RUN, 3, "agent", robot=r))


# ---- configuration ----------------------------------------------------------------------------


def test_credentials_derive_from_the_signing_keys(keys_dir):
    c0 = acl.load_credential(keys_dir, "agent", 0)
    assert c0.user == "robot-0" and len(c0.password) == 64
    assert c0 == acl.robot_credential(0, load_key(key_path(keys_dir, 0)))
    assert c0.password != acl.load_credential(keys_dir, "agent", 1).password
    assert load_key(key_path(keys_dir, 0)).hex() not in c0.password and "***" in repr(c0)
    sim = acl.load_credential(keys_dir, "sim")
    assert sim.user == "sim" and sim.password not in (c0.password,)
    path = acl.write_dictionary(keys_dir, 3)
    lines = path.read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["robot-0", "robot-1", "robot-2", "sim", "radio", "telemetry",
                                                    "launcher"]
    assert (path.stat().st_mode & 0o777) == 0o600
    with pytest.raises(ValueError):
        acl.load_credential(keys_dir, "agent")


def test_acl_section_is_accepted_by_zenoh_and_scoped_per_robot():
    sec = acl.acl_section(RUN, 3)
    cfg = zenoh.Config()
    cfg.insert_json5("access_control", json.dumps(sec))  # zenoh validates the schema here
    assert json.loads(cfg.get_json("access_control/enabled")) is True
    rules = {r["id"]: r for r in sec["rules"]}
    assert rules["robot1-put"]["key_exprs"] == [K.mavlink_up(1), K.radio_tx(1)]
    assert rules["robot1-put"]["flows"] == ["ingress"]
    assert rules["robot1-token"]["key_exprs"] == [K.alive(1)]
    assert set(rules["robot1-sub"]["key_exprs"]) == {K.sensor(1), K.mavlink_down(1), K.radio_rx(1), K.run}
    assert sec["default_permission"] == "deny"
    for pol in sec["policies"]:
        if pol["id"].startswith("robot"):
            assert all(rules[x]["id"].startswith(pol["id"] + "-") for x in pol["rules"])
    # every key any rule names is inside the run
    assert all(ke.startswith(K.prefix) for r in sec["rules"] for ke in r["key_exprs"])


def test_connector_stops_listening_in_peer_mode(keys_dir):
    cfg = acl.secure_config(_base("peer", ["tcp/127.0.0.1:0"]), keys_dir, RUN, 3, "agent", robot=2)
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "robot-2"
    lst = acl.secure_config(_base("peer", ["tcp/127.0.0.1:0"]), keys_dir, RUN, 3, "radio")
    assert json.loads(cfg.get_json("access_control/enabled")) is False
    assert json.loads(lst.get_json("access_control/enabled")) is True
    assert json.loads(lst.get_json("transport/auth/usrpwd/user")) == "radio"


# ---- enforcement ------------------------------------------------------------------------------


def test_no_link_without_a_valid_credential(keys_dir, hub):
    # client mode: open fails outright
    bad = _base("client", connect=[hub.ep])
    bad.insert_json5("transport/auth/usrpwd/user", '"robot-1"')
    bad.insert_json5("transport/auth/usrpwd/password", '"guess"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(bad).close()
    # peer mode: the session opens but no link is made, so nothing it puts arrives
    anon = zenoh.open(_base("peer", connect=[hub.ep]))
    good = _robot(keys_dir, hub, 2, "peer")  # dials the hub at the same time, with its credential
    try:
        assert _wait(lambda: list(good.info.peers_zid()) != []), "the hub accepts no link at all?"

        def leaked():  # put again on every poll: a link made late would carry it
            anon.put(K.mavlink_up(0), b"anonymous")
            return list(anon.info.peers_zid()) != [] or b"anonymous" in hub.data.payloads()

        # No ordering can show that a link never forms (there is no link for a later marker to
        # follow), so a bound is the only way: poll for the link, or a put of it, for 1 s (a few
        # connect retries of 100-500 ms) after a credentialed session dialling alongside linked.
        assert not _wait(leaked, 1.0)
    finally:
        good.close()
        anon.close()


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_robot_cannot_publish_on_another_robots_keys(keys_dir, hub, mode):
    r0, r1 = _robot(keys_dir, hub, 0, mode), _robot(keys_dir, hub, 1, mode)
    try:
        pub0 = r0.declare_publisher(K.mavlink_up(0))
        assert _wait(lambda: pub0.matching_status.matching), "robot 0 does not see the hub's subscriber"
        forged = {K.mavlink_up(0): b"forged-up", K.radio_tx(0): b"forged-tx", K.sensor(0): b"forged-sensor",
                  K.faults: b"forged-faults", K.run: b"forged-stop", K.mavlink_up(2): b"forged-up2"}
        for key, payload in forged.items():
            r1.put(key, payload)
        # markers on robot 1's own keys, after the forged puts: zenoh delivers one session's
        # puts on its one link (to the hub) in order, so a forged put let through would have
        # reached the hub's subscriber before them
        r1.put(K.mavlink_up(1), b"own-up")
        r1.put(K.radio_tx(1), b"own-tx")
        pub0.put(b"genuine")
        assert _wait(lambda: {b"genuine", b"own-up", b"own-tx"} <= set(hub.data.payloads()))
        got = hub.data.payloads()
        assert not set(forged.values()) & set(got), got
        assert hub.data.keys().count(K.mavlink_up(0)) == 1
    finally:
        r0.close()
        r1.close()


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_robot_cannot_fake_liveliness_or_eavesdrop(keys_dir, hub, mode):
    r1 = _robot(keys_dir, hub, 1, mode)
    try:
        stolen = Log()
        sub = r1.declare_subscriber(K.sensor(0), stolen)
        own = Log()
        sub_own = r1.declare_subscriber(K.sensor(1), own)
        # the real token is the marker: declared after the fake one, on the same link, it
        # reaches the hub after the fake one would have
        fake = r1.liveliness().declare_token(K.alive(0))
        real = r1.liveliness().declare_token(K.alive(1))
        assert _wait(lambda: K.alive(1) in hub.alive.keys())
        assert K.alive(0) not in hub.alive.keys()
        pub1 = hub.session.declare_publisher(K.sensor(1))
        assert _wait(lambda: pub1.matching_status.matching)
        # and robot 1's own sensor message, put after robot 0's on the hub's one link to robot
        # 1: robot 0's, if it were routed there, would be delivered first
        hub.session.put(K.sensor(0), b"robot0-sensor")
        pub1.put(b"robot1-sensor")
        assert _wait(lambda: own.payloads() == [b"robot1-sensor"])
        assert stolen.payloads() == []
        for x in (sub, sub_own, fake, real, pub1):
            x.undeclare()
    finally:
        r1.close()


ATTACKER = textwrap.dedent("""
    import json, sys, time, zenoh
    sys.path.insert(0, {root!r})
    from swarm import acl
    cfg = zenoh.Config()
    for k, v in {{"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                 "listen/endpoints": [], "connect/endpoints": [{ep!r}]}}.items():
        cfg.insert_json5(k, json.dumps(v))
    acl.apply_connector(cfg, {keys!r}, "agent", 1)
    with zenoh.open(cfg) as s:
        t0 = time.monotonic()
        while not list(s.info.peers_zid()) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        print("linked", len(list(s.info.peers_zid())), flush=True)
        for i in range(5):
            s.put({key!r}, b"forged-from-another-process")
            s.put({own!r}, b"own-from-another-process")
            time.sleep(0.05)
        time.sleep(0.3)
""")


def test_another_process_cannot_publish_on_robot0s_setpoint_key(keys_dir, hub):
    """The process boundary: robot 1 is its own OS process, holding only its own key."""
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[2])
    code = ATTACKER.format(root=root, ep=hub.ep, keys=str(keys_dir), key=K.mavlink_up(0), own=K.mavlink_up(1))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "linked 1" in out.stdout
    assert _wait(lambda: b"own-from-another-process" in hub.data.payloads())
    assert b"forged-from-another-process" not in hub.data.payloads()


@pytest.mark.parametrize("robot0", ["open_listener", "credential_listener", "acl_connector"])
def test_peer_listener_bypasses_the_hub(keys_dir, hub, robot0):
    """The limit of ACL in peer mode: zenoh applies it on the faces of the process holding it.

    ``open_listener``: a peer listening without usrpwd (a process started without swarm.acl,
    or an outside ``--connect`` extra) accepts any *anonymous* session: robot 1's process opens
    one to it directly and is heard on robot 0's keys, which the hub would deny.
    ``credential_listener``: robot 0 has its credential but still listens: with usrpwd enabled
    and no dictionary (no user to accept) zenoh 1.10 refuses every incoming session, anonymous
    or not (found here).  ``acl_connector``: swarm.acl's agent config does not listen at all."""
    port = free_tcp_port()
    cfg0 = _base("peer", [f"tcp/127.0.0.1:{port}"])
    if robot0 == "acl_connector":
        acl.apply_connector(cfg0, keys_dir, "agent", 0)  # drops the listener
        assert json.loads(cfg0.get_json("listen/endpoints")) == []
    elif robot0 == "credential_listener":
        cfg0.insert_json5("transport/auth/usrpwd/user", '"robot-0"')
        cfg0.insert_json5("transport/auth/usrpwd/password",
                          json.dumps(acl.load_credential(keys_dir, "agent", 0).password))
    r0 = zenoh.open(cfg0)
    anon = zenoh.open(_base("peer", connect=[f"tcp/127.0.0.1:{port}"]))  # robot 1's anonymous session
    authed = zenoh.open(acl.apply_connector(_base("peer", connect=[f"tcp/127.0.0.1:{port}"]), keys_dir, "agent", 1))
    try:
        seen = Log()
        sub = r0.declare_subscriber(K.sensor(0), seen)
        refused = [(authed, b"forged-authed")]  # a credentialed session needs a listener with usrpwd and a dictionary
        if robot0 == "open_listener":
            assert _wait(lambda: len(list(anon.info.peers_zid())) == 1), "the bypass no longer works?"
            probe = anon.declare_publisher(K.sensor(0))
            assert _wait(lambda: probe.matching_status.matching)  # robot 0's subscriber is known over the link
            anon.put(K.sensor(0), b"forged-anon")
            assert _wait(lambda: b"forged-anon" in seen.payloads()), "the bypass no longer works?"
            probe.undeclare()
        else:
            refused.append((anon, b"forged-anon"))

        def leaked():  # put again on every poll: a link made late would carry it
            for session, payload in refused:
                session.put(K.sensor(0), payload)
            return any(list(session.info.peers_zid()) != [] or payload in seen.payloads() for session, payload in refused)

        # No ordering can show that a link never forms (there is no link for a later marker to
        # follow), so a bound is the only way: poll for a link, or a put over one, for 1 s (a
        # few connect retries of 100-500 ms).
        assert not _wait(leaked, 1.0)
        sub.undeclare()
    finally:
        authed.close()
        anon.close()
        r0.close()
