"""``swarm run --runtime distributed --secure``: zenoh usrpwd + ACL (swarm.acl) wired into every
process of a run, attacked from a rogue OS process that holds robot 1's key only.

- the secure run gives the same metrics as the insecure run of the same scenario, and the same
  trajectories and maps as the embedded reference, while the rogue is at work;
- the rogue, authenticated as robot 1, puts on robot 2's keys (``robot/2/mavlink/up``,
  ``radio/tx/2``), on the operator's ``ctl/faults`` and ``ctl/run``, on the services'
  ``ctl/world`` and ``ctl/ready``, and fakes robot 0's liveliness token: the sim and the radio
  never see any of it (their reject counters hold exactly the rogue's puts on robot 1's own
  keys, no fault is applied, the run is not stopped, no robot is lost);
- robot 1's own keys do work for it (its garbage is counted: it arrived);
- a session with a wrong password gets no link (client mode: ``zenoh.open`` fails; peer mode:
  no peer, and what it puts is counted nowhere);
- ``swarm faults show`` joins the secure run with the launcher credential.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh

from swarm import acl, cli  # noqa: E402
from swarm.launcher import node_commands  # noqa: E402
from swarm.scenario import small_scenario
from tests.swarm.helpers import (
    BackgroundRun,
    compare_with_reference,
    embedded_reference,
    happens_within,
    load_run,
    wait_for_file,
)

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[2]
ROUNDS = 12  # rogue rounds: one put per key each

ROGUE = textwrap.dedent("""
    import json, sys, time, zenoh
    sys.path.insert(0, {root!r})
    from swarm import acl
    from swarm.keys import Keys
    from swarm.wire.control import FaultCommand, RunCommand, encode_control
    spec = json.loads(sys.argv[1])
    k = Keys(spec["run_id"])
    cfg = zenoh.Config()
    for name, v in {{"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                    "listen/endpoints": [], "connect/endpoints": spec["connect"],
                    "connect/retry": {{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}}}}.items():
        cfg.insert_json5(name, json.dumps(v))
    acl.apply_connector(cfg, spec["keys"], "agent", 1)   # robot 1's credential, from robot-1.key alone
    with zenoh.open(cfg) as s:
        t0 = time.monotonic()
        while len(list(s.info.peers_zid())) < 2 and time.monotonic() - t0 < 20:
            time.sleep(0.05)
        print("linked", len(list(s.info.peers_zid())), flush=True)
        frames = []
        sub = s.declare_subscriber(k.sensor(1), lambda sample: frames.append(1))  # allowed: its own input
        while not frames and time.monotonic() - t0 < 60:
            time.sleep(0.02)
        print("ticking", bool(frames), flush=True)
        token = s.liveliness().declare_token(k.alive(0))                     # denied: robot 0's token
        forged = {{
            k.mavlink_up(2): b"forged-up-2", k.radio_tx(2): b"forged-tx-2", k.world: b"forged-world",
            k.ready: b"forged-ready",
            k.faults: encode_control(FaultCommand(op="set", down=True, seq=1)),
            k.run: encode_control(RunCommand(op="stop", reason="rogue")),
        }}
        for i in range({rounds}):
            for key, payload in forged.items():
                s.put(key, payload)
            s.put(k.mavlink_up(1), b"own-garbage")   # allowed: counted as garbage by the sim
            s.put(k.radio_tx(1), b"own-garbage")     # allowed: rejected by the radio's decoder
            time.sleep(0.03)
        time.sleep(0.3)
        token.undeclare()                            # robot 0 must not be 'lost' by this
        sub.undeclare()
        print("done", len(frames) > 0, flush=True)
""")

VOLATILE = {"distributed", "wall_s", "wall", "runtime_s"}


def _metrics(result) -> dict:
    return {k: v for k, v in result[1].items() if k not in VOLATILE}


def _wrong_password_sessions(endpoints: list[str], run_id: str) -> dict:
    """A client with robot 1's user name and a wrong password cannot open a session; a peer
    with it opens one but gets no link, so its put arrives nowhere."""
    from swarm.keys import Keys

    out = {}
    bad = zenoh.Config()
    for name, v in {"mode": "client", "scouting/multicast/enabled": False, "connect/endpoints": endpoints[:1],
                    "transport/auth/usrpwd/user": "robot-1", "transport/auth/usrpwd/password": "guess"}.items():
        bad.insert_json5(name, json.dumps(v))
    try:
        zenoh.open(bad).close()
        out["client_opened"] = True
    except Exception:
        out["client_opened"] = False
    peer = zenoh.Config()
    for name, v in {"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                    "listen/endpoints": [], "connect/endpoints": endpoints,
                    "transport/auth/usrpwd/user": "robot-1", "transport/auth/usrpwd/password": "guess"}.items():
        peer.insert_json5(name, json.dumps(v))
    with zenoh.open(peer) as s:
        # No ordering can show that a link never forms (there is no link for a later marker to
        # follow): a bound is the only way.  Poll for a link for 1 s (a few connect retries).
        happens_within(lambda: list(s.info.peers_zid()) != [], 1.0)
        out["peer_links"] = len(list(s.info.peers_zid()))
        for _ in range(3):
            s.put(Keys(run_id).mavlink_up(1), b"wrong-password-garbage")
    return out


def test_node_commands_carry_secure():
    cmds = node_commands(Path("/r"), "r1", 2, "tcp/127.0.0.1:7000", [], radio_hub="tcp/127.0.0.1:7001", secure=True)
    assert all("--secure" in c for c in cmds.values())
    assert not any("--secure" in c for c in node_commands(Path("/r"), "r1", 2, "tcp/127.0.0.1:7000").values())
    parser = cli.build_parser()
    for name, cmd in cmds.items():
        assert parser.parse_args(cmd[3:]).secure is True, name


def test_secure_needs_peer_mode_and_keys(tmp_path, capsys):
    sc_args = ["run", "--runtime", "distributed", "--secure", "--agents", "2", "--max-steps", "5", "--zenoh-mode",
               "client", "--connect", "tcp/127.0.0.1:9", "--out", str(tmp_path / "c")]
    assert cli.main(sc_args) == 2
    assert "peer mode" in capsys.readouterr().err
    # an agent of a secure run without its key: one line, exit 2
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    (run_dir / "scenario.json").write_text(json.dumps(small_scenario(n=2, steps=5).to_dict()))
    assert cli.main(["agent", "--id", "1", "--run-dir", str(run_dir), "--run-id", "r1", "--secure"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--secure" in err and "robot 1" in err and len(err.splitlines()) == 1


def test_secure_run_matches_insecure_and_resists_a_rogue_robot(tmp_path):
    sc = small_scenario(n=3, steps=400, planner="random")
    insecure = BackgroundRun(sc, tmp_path / "plain", run_timeout=150).start().join(160)

    out = tmp_path / "secure"
    bg = BackgroundRun(sc, out, secure=True, run_timeout=150).start()
    ep = json.loads(wait_for_file(out / "endpoints.json", 60).read_text())
    assert ep["secure"] is True
    rogue_keys = tmp_path / "rogue-keys"  # the rogue holds robot 1's key and nothing else
    rogue_keys.mkdir(mode=0o700)
    shutil.copy2(out / "keys" / "robot-1.key", rogue_keys / "robot-1.key")
    spec = {"run_id": ep["run_id"], "connect": [ep["hub"], ep["radio"]], "keys": str(rogue_keys)}
    shown: dict = {}
    wrong: dict = {}

    def show() -> None:  # the operator, while the run goes on (the radio's queryable is up from the start)
        shown["rc"] = cli.main(["faults", "show", "--run-dir", str(out), "--timeout", "10"])

    def try_wrong_password() -> None:
        wrong.update(_wrong_password_sessions([ep["hub"], ep["radio"]], ep["run_id"]))

    threads = [threading.Thread(target=show), threading.Thread(target=try_wrong_password)]
    for t in threads:
        t.start()
    rogue = subprocess.run([sys.executable, "-c", ROGUE.format(root=str(ROOT), rounds=ROUNDS), json.dumps(spec)],
                           capture_output=True, text=True, timeout=120)
    for t in threads:
        t.join(60)
    result = bg.join(160)

    assert rogue.returncode == 0, rogue.stderr[-3000:]
    assert "linked 2" in rogue.stdout and "ticking True" in rogue.stdout, rogue.stdout
    assert wrong == {"client_opened": False, "peer_links": 0}
    assert shown.get("rc") == 0, "swarm faults show could not join the secure run with the launcher credential"

    # the run: as if nobody had attacked it
    assert _metrics(result) == _metrics(insecure)
    assert compare_with_reference(embedded_reference(sc), load_run(out, 3)) == []
    dist = result[1]["distributed"]
    assert dist["failsafe"] == 0 and dist["lost_robots"] == [] and dist["faults_applied"] == 0
    assert dist["stop_reason"] == insecure[1]["distributed"]["stop_reason"]
    assert not (out / "faults.jsonl").exists() or (out / "faults.jsonl").read_text().strip() == ""
    # robot 1's own keys reached the services (exactly the rogue's puts on them); nothing else did
    assert dist["rejects"]["sim"] == {"garbage": ROUNDS}, dist["rejects"]["sim"]
    assert sum(dist["rejects"]["radio"].values()) == ROUNDS, dist["rejects"]["radio"]
    assert all(not v for name, v in dist["rejects"].items() if name.startswith("agent-"))
    assert insecure[1]["distributed"]["rejects"]["sim"] == {}


def test_listener_zids_are_fixed_and_trusted_by_the_other_listener(tmp_path):
    keys = tmp_path / "keys"
    assert cli.main(["keys", "--agents", "2", "--out", str(keys)]) == 0
    sim = acl.secure_config(zenoh.Config(), keys, "z1", 2, "sim")
    radio = acl.secure_config(zenoh.Config(), keys, "z1", 2, "radio")
    assert json.loads(sim.get_json("id")) == acl.service_zid("z1", "sim")
    sec = json.loads(radio.get_json("access_control"))
    links = [s for s in sec["subjects"] if s["id"] == "service-links"]
    assert [s["zids"] for s in links] == [[acl.service_zid("z1", "sim")]]
    services = [p for p in sec["policies"] if p["id"] == "services"][0]
    assert "service-links" in services["subjects"]
    assert acl.service_zid("z1", "sim") != acl.service_zid("z2", "sim") != acl.service_zid("z1", "radio")
    with pytest.raises(ValueError):
        acl.service_zid("z1", "agent")


def _peer(listen, connect, zid=None):
    c = zenoh.Config()
    for name, v in {"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                    "listen/endpoints": listen, "connect/endpoints": connect,
                    "connect/retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}}.items():
        c.insert_json5(name, json.dumps(v))
    if zid:
        c.insert_json5("id", json.dumps(zid))
    return c


@pytest.mark.parametrize("sim_linked", [True, False], ids=["sim-linked", "before-the-sim"])
def test_a_robot_claiming_the_sims_zid(tmp_path, sim_linked):
    """The radio trusts the sim by zid (documented limit): refused while the real sim is linked,
    a service to the radio before that (the start-up window the docs describe)."""
    from swarm.keys import Keys
    from swarm.transport import free_tcp_port

    keys, run = tmp_path / "keys", "zspoof"
    assert cli.main(["keys", "--agents", "3", "--out", str(keys)]) == 0
    k = Keys(run)
    sim_ep, radio_ep = (f"tcp/127.0.0.1:{free_tcp_port()}" for _ in range(2))
    sessions = []
    try:
        if sim_linked:
            sessions.append(zenoh.open(acl.secure_config(_peer([sim_ep], []), keys, run, 3, "sim")))
        radio = zenoh.open(acl.secure_config(_peer([radio_ep], [sim_ep]), keys, run, 3, "radio"))
        sessions.append(radio)
        seen: list[bytes] = []
        sessions.append(radio.declare_subscriber(k.everything, lambda s: seen.append(s.payload.to_bytes())))
        if sim_linked:
            end = time.monotonic() + 10
            while not list(radio.info.peers_zid()) and time.monotonic() < end:
                time.sleep(0.05)
            assert [str(z) for z in radio.info.peers_zid()] == [acl.service_zid(run, "sim")]
        rogue = zenoh.open(acl.apply_connector(_peer([], [radio_ep], acl.service_zid(run, "sim")), keys, "agent", 1))
        sessions.insert(0, rogue)
        if sim_linked:
            def leaked() -> bool:  # put again on every poll: a link made late would carry it
                rogue.put(k.radio_tx(0), b"spoof-tx0")
                rogue.put(k.faults, b"spoof-faults")
                return list(rogue.info.peers_zid()) != [] or seen != []

            # No ordering can show that a link never forms (there is no link for a later marker
            # to follow): a bound is the only way.  Poll for a link, or a put over one, for 1.5 s.
            assert not happens_within(leaked, 1.5)
        else:
            probe = rogue.declare_publisher(k.radio_tx(0))
            sessions.insert(0, probe)
            assert happens_within(lambda: probe.matching_status.matching, 10), "the window closed? update the docs"
            rogue.put(k.radio_tx(0), b"spoof-tx0")
            rogue.put(k.faults, b"spoof-faults")
            assert happens_within(lambda: b"spoof-tx0" in seen and b"spoof-faults" in seen, 10), \
                "the window closed? update the docs"
    finally:
        for s in sessions:
            try:
                s.undeclare() if hasattr(s, "undeclare") else s.close()
            except Exception:
                pass
