import argparse
import asyncio
import json

import pytest

from swarm.keys import Keys  # noqa: E402
from swarm.transport import (  # noqa: E402
    AliveEvent,
    Bridge,
    Received,
    TransportError,
    TransportSettings,
    add_transport_args,
    build_config,
    free_tcp_port,
    open_session,
    settings_from,
    tcp_endpoint,
)

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(60)]


def _get(cfg, key):
    return json.loads(cfg.get_json(key))


# ---- configuration ---------------------------------------------------------------------------------


def test_defaults_peer_loopback_scouting_off():
    cfg = build_config(TransportSettings())
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(cfg, "connect/endpoints") == []


def test_explicit_endpoints_and_remote_default_listen():
    cfg = build_config(TransportSettings(connect=("tcp/127.0.0.1:7001",), listen=("tcp/127.0.0.1:7002",)))
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7001"]
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7002"]
    cfg = build_config(TransportSettings(connect=("tcp/10.0.0.5:7447",)))
    assert _get(cfg, "listen/endpoints") == ["tcp/0.0.0.0:0"]  # reachable from the other host


def test_client_and_router_modes():
    cfg = build_config(TransportSettings(mode="client", connect=("tcp/127.0.0.1:7447",)))
    assert _get(cfg, "mode") == "client" and _get(cfg, "listen/endpoints") == []
    with pytest.raises(TransportError, match="router"):
        build_config(TransportSettings(mode="client"))
    cfg = build_config(TransportSettings(mode="router"))
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    with pytest.raises(TransportError):
        TransportSettings(mode="broker")
    with pytest.raises(TransportError, match="endpoint"):
        TransportSettings(connect=("127.0.0.1:7447",))


def test_env_flags_and_explicit_precedence():
    env = {"SWARM_ZENOH_MODE": "client", "SWARM_ZENOH_CONNECT": "tcp/127.0.0.1:1, tcp/127.0.0.1:2",
           "SWARM_ZENOH_LISTEN": ""}
    s = settings_from(env=env)
    assert s.mode == "client" and s.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2") and s.listen is None
    parser = argparse.ArgumentParser()
    add_transport_args(parser)
    args = parser.parse_args(["--connect", "tcp/127.0.0.1:3", "--connect", "tcp/127.0.0.1:4", "--zenoh-mode", "peer"])
    s = settings_from(args, env=env)
    assert s.mode == "peer" and s.connect == ("tcp/127.0.0.1:3", "tcp/127.0.0.1:4")
    s = settings_from(args, env=env, connect=("tcp/127.0.0.1:5",))
    assert s.connect == ("tcp/127.0.0.1:5",)
    assert settings_from(parser.parse_args([]), env={}) == TransportSettings()
    with pytest.raises(TransportError):
        settings_from(env={"SWARM_ZENOH_MODE": "nonsense"})


def test_json5_config_file(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text("""{
      // a comment: this is json5
      mode: "client",
      connect: { endpoints: ["tcp/127.0.0.1:9999"] },
      scouting: { multicast: { enabled: false } },
    }""")
    cfg = build_config(settings_from(env={"SWARM_ZENOH_CONFIG": str(path)}))
    assert _get(cfg, "mode") == "client" and _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:9999"]
    # flags override what the file says
    cfg = build_config(TransportSettings(config_file=str(path), mode="peer", connect=("tcp/127.0.0.1:1",)))
    assert _get(cfg, "mode") == "peer" and _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:1"]
    with pytest.raises(TransportError, match="does not exist"):
        build_config(TransportSettings(config_file=str(tmp_path / "missing.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(TransportError, match="not valid"):
        build_config(TransportSettings(config_file=str(bad)))


# ---- sessions over loopback -------------------------------------------------------------------------


def _pair():
    ep = tcp_endpoint(free_tcp_port())
    return TransportSettings(listen=(ep,)), TransportSettings(connect=(ep,))


async def _eventually(predicate, timeout=5.0):
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not predicate():
        if loop.time() > deadline:
            return False
        await asyncio.sleep(0.01)
    return True


def test_pubsub_through_the_asyncio_bridge():
    keys = Keys("t1")
    hub, spoke = _pair()

    async def main():
        with open_session(hub) as a, open_session(spoke) as b, Bridge(a) as ba, Bridge(b) as bb:
            inbox = ba.subscribe(keys.all_radio_tx)
            assert await bb.wait_subscribers([keys.radio_tx(2)], timeout=5)
            payloads = [bytes([i]) * (1 + 100 * i) for i in range(20)]
            for p in payloads:
                bb.put(keys.radio_tx(2), p)
            bb.put(keys.radio_tx(7), b"last")
            got = [await asyncio.wait_for(inbox.get(), 5) for _ in range(21)]
            assert all(isinstance(r, Received) for r in got)
            assert [r.payload for r in got[:20]] == payloads  # in order, intact
            assert {r.key for r in got[:20]} == {keys.radio_tx(2)} and got[20].key == keys.radio_tx(7)
            assert keys.robot_of(got[20].key, "radio_tx") == 7
            assert ba.publisher(keys.ctl("run")) is ba.publisher(keys.ctl("run"))  # declared once
            # the reverse direction
            back = bb.subscribe(keys.sensor(2))
            assert await ba.wait_subscribers([keys.sensor(2)], timeout=5)
            ba.put(keys.sensor(2), b"s")
            assert (await asyncio.wait_for(back.get(), 5)).payload == b"s"

    asyncio.run(main())


def test_bounded_inbox_keeps_the_latest():
    hub, spoke = _pair()

    async def main():
        with open_session(hub) as a, open_session(spoke) as b, Bridge(a) as ba, Bridge(b) as bb:
            inbox = ba.subscribe("swarm/t2/x", maxsize=1)
            assert await bb.wait_subscribers(["swarm/t2/x"])
            # publish from a worker thread while the loop sleeps, so samples pile up
            await asyncio.to_thread(lambda: [bb.put("swarm/t2/x", str(i).encode()) for i in range(50)])
            assert await _eventually(lambda: inbox.received == 50)
            assert inbox.qsize() == 1 and inbox.dropped == 49
            assert inbox.get_nowait().payload == b"49"

    asyncio.run(main())


def test_liveliness_join_and_leave():
    keys = Keys("t3")
    hub, spoke = _pair()

    async def main():
        with open_session(hub) as a, Bridge(a) as ba:
            ba.declare_alive(keys.alive_service("sim"))
            with open_session(spoke) as b:
                bb = Bridge(b)
                bb.declare_alive(keys.alive(1))
                # history: a watcher that comes later still sees who is alive right now
                watch = ba.watch_alive(keys.all_alive)
                seen = {}
                while len(seen) < 2:
                    ev = await asyncio.wait_for(watch.get(), 5)
                    assert isinstance(ev, AliveEvent)
                    seen[ev.key] = ev.alive
                assert seen == {keys.alive(1): True, keys.alive_service("sim"): True}
                token = bb.declare_alive(keys.alive(2))
                assert await asyncio.wait_for(watch.get(), 5) == AliveEvent(keys.alive(2), True)
                token.undeclare()  # a clean leave
                assert await asyncio.wait_for(watch.get(), 5) == AliveEvent(keys.alive(2), False)
            # the whole process's session goes away (as on a crash): its token vanishes
            assert await asyncio.wait_for(watch.get(), 5) == AliveEvent(keys.alive(1), False)

    asyncio.run(main())


def test_no_discovery_without_endpoints():
    """Scouting is off: two sessions that were told of no endpoint never meet."""

    async def main():
        with open_session(TransportSettings()) as a, open_session(TransportSettings()) as b:
            ba, bb = Bridge(a), Bridge(b)
            inbox = ba.subscribe("swarm/t4/**")

            def met() -> bool:
                return inbox.qsize() > 0 or bb.has_subscribers("swarm/t4/x") or list(b.info.peers_zid()) != []

            # No ordering can show that two sessions never meet (there is no link for a marker to
            # follow): a bound is the only way.  Put for 0.4 s, failing at the first sign of a link.
            for _ in range(20):
                bb.put("swarm/t4/x", b"hello?")
                await asyncio.sleep(0.02)
                assert not met()

    asyncio.run(main())


def test_three_peers_mesh_through_one_hub():
    """Peers that only connect to a hub still reach each other (each listens on loopback:0, gossip)."""
    hub, spoke = _pair()

    async def main():
        with open_session(hub) as _h, open_session(spoke) as b, open_session(spoke) as c:
            bb, bc = Bridge(b), Bridge(c)
            inbox = bc.subscribe("swarm/t5/x")
            assert await bb.wait_subscribers(["swarm/t5/x"], timeout=5)
            bb.put("swarm/t5/x", b"direct")
            assert (await asyncio.wait_for(inbox.get(), 5)).payload == b"direct"

    asyncio.run(main())


def test_client_mode_through_a_router():
    ep = tcp_endpoint(free_tcp_port())

    async def main():
        with open_session(TransportSettings(mode="router", listen=(ep,))) as _r, \
                open_session(TransportSettings(mode="client", connect=(ep,))) as b, \
                open_session(TransportSettings(mode="client", connect=(ep,))) as c:
            bb, bc = Bridge(b), Bridge(c)
            inbox = bc.subscribe("swarm/t6/**")
            assert await bb.wait_subscribers(["swarm/t6/a"], timeout=5)
            bb.put("swarm/t6/a", b"via router")
            assert (await asyncio.wait_for(inbox.get(), 5)).payload == b"via router"

    asyncio.run(main())


def test_client_without_router_fails_clearly():
    with pytest.raises(TransportError, match="cannot open"):
        with open_session(TransportSettings(mode="client", connect=(tcp_endpoint(free_tcp_port()),))):
            pass


def test_bridge_refuses_another_process(monkeypatch):
    import os

    async def main():
        with open_session(TransportSettings()) as a:
            bridge = Bridge(a)
            real = os.getpid()
            monkeypatch.setattr(os, "getpid", lambda: real + 1)
            with pytest.raises(RuntimeError, match="fork"):
                bridge.subscribe("swarm/t7/x")
            with pytest.raises(RuntimeError, match="after fork"):
                Bridge(a)
            monkeypatch.undo()

    asyncio.run(main())
