"""The nodes' pure cores against the embedded runtime, recording/replay, fault semantics, the
node messages on the wire, and the nodes' input handling of malformed frames (no processes)."""

import types

import numpy as np
import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from agents.team import EmbeddedTeam  # noqa: E402
from sim.radio import LinkFaults, LinkParams  # noqa: E402
from swarm.keys import Keys  # noqa: E402
from swarm.nodes.agent_core import AgentCore  # noqa: E402
from swarm.nodes.agent_node import _Agent  # noqa: E402
from swarm.nodes.agent_replay import Recorder, replay, verify_recording  # noqa: E402
from swarm.nodes.common import NodeOptions  # noqa: E402
from swarm.nodes.radio_core import RadioCore, faults_after, faults_state  # noqa: E402
from swarm.nodes.radio_node import _Radio  # noqa: E402
from swarm.nodes.sim_world import SimWorld  # noqa: E402
from swarm.scenario import (  # noqa: E402
    build_grid,
    make_codec,
    make_controller,
    small_scenario,  # noqa: E402
)
from swarm.transport import AliveEvent, Received, TransportSettings  # noqa: E402
from swarm.wire.control import FaultCommand, RunCommand, encode_control  # noqa: E402
from swarm.wire.rejects import WireError  # noqa: E402
from swarm.wire.runtime import (  # noqa: E402
    Progress,
    decode_progress,
    decode_ready,
    decode_world,
    encode_progress,
    encode_ready,
    encode_world,
)
from swarm.wire.sensor import encode_sensor  # noqa: E402
from swarm.wire.share import decode_share, encode_bundle, encode_share  # noqa: E402

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(60)]


def _embedded(sc, ticks):
    """Embedded run with every tick's inputs and each tick's raw accelerations."""
    inputs, accels = [], []
    ctl = make_controller(sc)
    act = ctl.act

    def spy(view):
        a, t = act(view)
        accels.append(np.array(a, dtype=np.float64))
        return a, t

    ctl.act = spy
    team = EmbeddedTeam(build_grid(sc), sc.preset, sc.n_agents, ctl, make_codec(sc), seed=sc.seed, on_inputs=inputs.append)
    pos = [team.state.pos.copy()]
    for _ in range(ticks):
        team.step()
        pos.append(team.state.pos.copy())
    return team, inputs, accels, np.asarray(pos)


@pytest.fixture(scope="module")
def embedded():
    sc = small_scenario(n=3, steps=1000, planner="utility")
    return (sc, *_embedded(sc, 120))


def test_sim_world_is_the_embedded_world(embedded):
    sc, team, inputs, accels, pos = embedded
    world = SimWorld(sc)
    for k, a in enumerate(accels):
        origin, sensed, obst = world.sense()
        assert np.array_equal(origin, inputs[k].patches.origin) and np.array_equal(sensed, inputs[k].patches.sensed)
        seen = inputs[k].patches.robots
        assert all(np.array_equal(a, b) for a, b in zip(world.robots, (seen.ids, seen.position, seen.velocity)))
        world.step(a, np.ones(3, bool))
        assert world.coverage == team.recorder.curve[k]
    assert np.array_equal(world.arrays()["pos"], pos)
    assert np.array_equal(world.self_exp, team.minds.self_exp)
    assert world.done() is None


def test_sim_world_stops_a_lost_robot():
    sc = small_scenario(n=2, steps=50, planner="random")
    world = SimWorld(sc)
    world.sense()
    world.step(np.full((2, 2), 5.0), np.ones(2, bool))
    world.sense()
    world.step(np.full((2, 2), 5.0), np.array([True, False]))
    assert (world.state.vel[1] == 0).all() and (world.state.pos[1] == world.arrays()["pos"][1][1]).all()


def _frame_and_bundle(ti, r):
    seen = ti.patches.robots
    sensor = encode_sensor(ti.tick, r, ti.pos[r], ti.vel[r], ti.patches.origin[r], ti.patches.sensed[r],
                           ti.patches.obstacles[r], (seen.ids[r], seen.position[r], seen.velocity[r]))
    return sensor, encode_bundle(r, ti.tick, ti.deliveries[r])


def test_agent_core_over_the_wire_is_the_embedded_row_and_replays(embedded, tmp_path):
    sc, team, inputs, accels, _ = embedded
    for r in range(3):
        core = AgentCore(sc, r)
        rec = Recorder(tmp_path / f"a{r}.rec", core)
        for ti, a in zip(inputs, accels):
            sensor, bundle = _frame_and_bundle(ti, r)
            frame, msgs = core.decode_inputs(sensor, [bundle])
            out = core.step(frame, msgs)
            assert np.array_equal(out.accel, a[r]) and not out.nonfinite
            assert np.array_equal(out.sent, a[r].astype(np.float32).astype(np.float64))
            rec.tick(sensor, [bundle], out, encode_share(out.share))
        rec.close()
        for name, value in core.state_dict().items():
            if name != "ids":
                assert np.array_equal(value[0], team.minds.state_dict()[name][r]), (r, name)
        result = verify_recording(tmp_path / f"a{r}.rec")
        assert result.ticks == list(range(len(inputs)))
    # a changed mind is caught by the replay
    class Lazy:
        def reset(self, ids, seed):
            pass

        def act(self, view):
            return np.zeros((1, 2)), view.pos.copy()

    assert replay(tmp_path / "a0.rec", controller=Lazy()).mismatches


def test_radio_core_delivers_what_the_embedded_radio_delivers(embedded):
    sc, team, inputs, _, _ = embedded
    core = RadioCore(sc)
    for k in range(len(inputs) - 1):
        nxt = inputs[k + 1]
        # what each robot sent at k is what the others got at k + 1 (lossless, latency 0): rebuild it
        sent = {}
        for r in range(3):
            for m in nxt.deliveries[(r + 1) % 3] + nxt.deliveries[(r + 2) % 3]:
                if m.sender == r:
                    sent[r] = m
        shares = {r: (encode_share(m), m) for r, m in sent.items()}
        core.schedule(k, inputs[k].pos, shares)
        got = core.deliveries(k + 1)
        for r in range(3):
            assert [decode_share(b).sender for b in got.get(r, [])] == [m.sender for m in nxt.deliveries[r]]
            for b, m in zip(got.get(r, []), nxt.deliveries[r]):
                assert b == encode_share(m)  # forwarded untouched
    assert core.model.pending() == 0


def test_noise_reaches_only_latent_payloads():
    sc = small_scenario(n=2, steps=10, planner="random")
    core = RadioCore(sc)
    core.apply(FaultCommand(op="set", noise=0.5))
    pos = np.array([[10.0, 10.0], [12.0, 10.0]])
    from agents.types import ShareMessage

    vec = np.linspace(-1, 1, 2048, dtype=np.float32)
    lat = ShareMessage(0, 0, pos[0], np.zeros(2), pos[0], vec, vec * 2, "latent")
    lossless = ShareMessage(1, 0, pos[1], np.zeros(2), pos[1], b"\x01\x02", b"\x03", "lossless")
    shares = {0: (encode_share(lat), lat), 1: (encode_share(lossless), lossless)}
    core.schedule(0, pos, shares)
    got = core.deliveries(1)
    to1 = decode_share(got[1][0])
    assert not np.array_equal(to1.obstacles, vec) and to1.obstacles.dtype == np.float32
    assert np.array_equal(to1.position, lat.position) and to1.tick == 0  # the header is not noised
    assert got[0][0] == shares[1][0]  # lossless bytes: untouched, the very bytes sent


def test_fault_commands_compose():
    f = faults_after(LinkFaults(), FaultCommand(op="set", loss=0.3, latency=2), 4)
    assert (f.loss, f.latency_ticks, f.noise_sigma) == (0.3, 2, None)
    f = faults_after(f, FaultCommand(op="set", noise=0.1, link=(0, 1), down=True), 4)
    assert f.per_link[(0, 1)] == LinkParams(noise_sigma=0.1) and f.down == {(0, 1)}
    f = faults_after(f, FaultCommand(op="set", partition=((0, 1), (2,))), 4)
    assert f.partition == (frozenset({0, 1}), frozenset({2})) and f.loss == 0.3
    state = faults_state(f)
    assert state["per_link"]["0:1"]["noise"] == 0.1 and state["partition"] == [[0, 1], [2]]
    f = faults_after(f, FaultCommand(op="clear", link=(0, 1)), 4)
    assert (0, 1) not in f.per_link and not f.down and f.partition
    assert faults_after(f, FaultCommand(op="set", down=True), 3).down == {(a, b) for a in range(3) for b in range(3) if a != b}
    assert faults_after(f, FaultCommand(op="clear"), 4) == LinkFaults()
    core = RadioCore(small_scenario(n=2))
    with pytest.raises(ValueError):
        core.apply(FaultCommand(op="set", loss=1.0, link=(0, 5)))


def test_node_messages_round_trip_and_reject():
    data = encode_world(4, np.arange(6.0).reshape(3, 2), [True, False, True])
    w = decode_world(data, n=3)
    assert w.tick == 4 and w.live.tolist() == [True, False, True] and w.pos[2, 1] == 5.0
    with pytest.raises(WireError) as e:
        decode_world(data, n=4)
    assert e.value.kind == "bad_shape"
    with pytest.raises(WireError) as e:
        decode_world(encode_world(0, np.array([[np.nan, 0.0]]), [True]))
    assert e.value.kind == "not_finite"
    with pytest.raises(WireError):
        decode_world(data[:-3])
    assert decode_ready(encode_ready("radio", [0, 2])).robots == (0, 2)
    p = Progress(7, 0.25, (0, 1), (2,), 3, True)
    assert decode_progress(encode_progress(p)) == p
    with pytest.raises(WireError):
        decode_progress(encode_world(0, np.zeros((1, 2)), [True]))
    k = Keys("r1")
    assert (k.world, k.faults, k.faults_state, k.progress, k.ready, k.run) == (
        "swarm/r1/ctl/world", "swarm/r1/ctl/faults", "swarm/r1/ctl/faults/state", "swarm/r1/ctl/progress",
        "swarm/r1/ctl/ready", "swarm/r1/ctl/run")


GARBAGE = [b"", b"\xc1", b"\x81\xa1v\x01", b"\x85\xa1v\x02\xa1t\xa6sensor", bytes(range(256)), b"\xfd" + bytes(30)]


def _stub_shell(run_id="t"):
    return types.SimpleNamespace(keys=Keys(run_id), put=lambda key, data: None, bytes_out=0, msgs_out=0,
                                 bridge=types.SimpleNamespace(has_subscribers=lambda key: False))


def _opts(tmp_path):
    return NodeOptions(tmp_path, "t", "lockstep", 1.0, False, TransportSettings(), 10.0)


def test_agent_and_radio_input_handling_drops_and_counts_malformed_frames(tmp_path):
    sc = small_scenario(n=3)
    shell = _stub_shell()
    k = shell.keys
    agent = _Agent(_opts(tmp_path), shell, AgentCore(sc, 1), bytes(32), log=__import__("logging").getLogger("t"))
    for key in (k.sensor(1), k.radio_rx(1), k.mavlink_down(1), k.run):
        for g in GARBAGE:
            agent.handle(Received(key, g))
    agent.handle(Received(k.sensor(1), encode_sensor(0, 2, (1, 1), (0, 0), (0, 0), np.zeros((61, 61), bool),
                                                     np.zeros((61, 61), bool))))  # robot 2's frame on 1's key
    agent.handle(AliveEvent(k.alive_service("radio"), True))
    assert agent.rejects["id_mismatch"] == 1 and agent.rejects.total >= 3 * len(GARBAGE)
    assert not agent.sensors and not agent.bundles and agent.stop is None
    radio = _Radio(_opts(tmp_path), shell, RadioCore(sc), __import__("logging").getLogger("t"))
    for key in (k.radio_tx(0), k.world, k.faults, k.run):
        for g in GARBAGE:
            radio.handle(Received(key, g))
    radio.handle(Received(k.faults, encode_control(RunCommand(op="stop"))))
    assert radio.rejects.total == 4 * len(GARBAGE) + 1 and not radio.shares and not radio.worlds
    assert radio.stop_tick is None and not radio.pending
