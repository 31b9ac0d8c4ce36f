"""``swarm replay DIR --robot K``: a recording replays to a match (exit 0); a tampered one (an
input or an output changed at some tick, records cut off) is caught, naming the first
mismatching tick (exit 1); a directory that is not a run, a robot outside the team or a file
that is not a recording is a one-line error (exit 2).

The recordings are made here as the agent node makes them (its :class:`AgentCore` fed with
the wire encoding of the embedded team's per-tick inputs), without starting processes; the
distributed run of ``test_mcap.py`` replays a real one."""

import json

import msgpack
import numpy as np
import pytest

from agents.team import EmbeddedTeam
from swarm.cli import main
from swarm.nodes.agent_core import AgentCore
from swarm.nodes.agent_replay import Recorder
from swarm.scenario import build_grid, make_codec, make_controller, small_scenario
from swarm.wire.sensor import decode_sensor, encode_sensor
from swarm.wire.share import encode_bundle, encode_share

pytestmark = pytest.mark.timeout(60)

N, TICKS, ROBOT = 3, 40, 1


def make_run_dir(path):
    """A run directory whose robot ROBOT recorded TICKS ticks (nodes/agent-1.rec, agent-1.json)."""
    sc = small_scenario(n=N, steps=TICKS, seed=5)
    inputs = []
    team = EmbeddedTeam(build_grid(sc), sc.preset, N, make_controller(sc), make_codec(sc), seed=sc.seed,
                        on_inputs=inputs.append)
    for _ in range(TICKS):
        team.step()
    nodes = path / "nodes"
    nodes.mkdir(parents=True)
    (path / "scenario.json").write_text(json.dumps(sc.to_dict()))
    core = AgentCore(sc, ROBOT)
    rec = Recorder(nodes / f"agent-{ROBOT}.rec", core)
    for ti in inputs:
        r = ROBOT
        sensor = encode_sensor(ti.tick, r, ti.pos[r], ti.vel[r], ti.patches.origin[r], ti.patches.sensed[r],
                               ti.patches.obstacles[r], _seen(ti.patches, r))
        bundle = encode_bundle(r, ti.tick, ti.deliveries[r])
        out = core.step(*core.decode_inputs(sensor, [bundle]))
        rec.tick(sensor, [bundle], out, encode_share(out.share))
    rec.close()
    (nodes / f"agent-{ROBOT}.json").write_text(json.dumps({"robot": ROBOT, "ticks": TICKS, "restarts": 0}))
    return path


def _seen(patches, r):
    """Row ``r`` of the robots a sensor window saw, as the sim encodes it (None: robot sensing off)."""
    robots = getattr(patches, "robots", None)
    return None if robots is None else (robots.ids[r], robots.position[r], robots.velocity[r])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return make_run_dir(tmp_path_factory.mktemp("replay") / "run")


def rewrite(src_dir, dst_dir, change):
    """Copy the run directory with ``change(records)`` applied to robot ROBOT's tick records."""
    import shutil

    shutil.copytree(src_dir, dst_dir)
    path = dst_dir / "nodes" / f"agent-{ROBOT}.rec"
    items = list(msgpack.Unpacker(open(path, "rb"), raw=False))
    header, records = items[0], items[1:]
    records = change(records)
    with open(path, "wb") as fh:
        for obj in [header] + records:
            fh.write(msgpack.packb(obj, use_bin_type=True))
    return dst_dir


def replay(run_dir, capsys, robot=ROBOT):
    rc = main(["replay", str(run_dir), "--robot", str(robot), "--no-progress"])
    captured = capsys.readouterr()
    return rc, captured.out.strip().splitlines(), captured.err.strip().splitlines()


def test_a_recording_replays_to_a_match(recorded, capsys):
    rc, out, err = replay(recorded, capsys)
    assert rc == 0, out
    assert out[-1] == f"robot {ROBOT}: replay matches ({TICKS} ticks from 1 recording)"
    assert err == []


def test_a_changed_output_is_caught_at_its_tick(recorded, tmp_path, capsys):
    def move_target(records):
        target = np.frombuffer(records[17]["target"], "<f8") + [3.0, 0.0]
        records[17]["target"] = target.astype("<f8").tobytes()
        return records

    rc, out, _ = replay(rewrite(recorded, tmp_path / "run", move_target), capsys)
    assert rc == 1
    assert len(out) == 1 and out[0].startswith(f"robot {ROBOT}: agent-{ROBOT}.rec: tick 17: target differs")
    assert "first of 1 mismatching" in out[0]


def test_a_changed_input_is_caught_at_its_tick(recorded, tmp_path, capsys):
    def shift_sensor(records):
        f = decode_sensor(records[23]["sensor"])
        records[23]["sensor"] = encode_sensor(f.tick, f.robot, f.pos + [0.5, 0.0], f.vel, f.patch.origin[0],
                                              f.patch.sensed[0], f.patch.obstacles[0], _seen(f.patch, 0))
        return records

    rc, out, _ = replay(rewrite(recorded, tmp_path / "run", shift_sensor), capsys)
    assert rc == 1 and len(out) == 1
    assert ": tick 23: " in out[0]  # the first mismatch is the changed tick (its share says where it was)


def test_an_input_that_does_not_decode_is_caught(recorded, tmp_path, capsys):
    def garble(records):
        records[5]["rx"] = [b"\x00not a bundle"]
        return records

    rc, out, _ = replay(rewrite(recorded, tmp_path / "run", garble), capsys)
    assert rc == 1 and "tick 5: recorded inputs do not decode" in out[0]


def test_a_recording_cut_short_is_caught(recorded, tmp_path, capsys):
    rc, out, _ = replay(rewrite(recorded, tmp_path / "run", lambda records: records[:-3]), capsys)
    assert rc == 1
    assert out[-1] == f"robot {ROBOT}: the recording holds {TICKS - 3} ticks, the robot acted on {TICKS} (a recording cut short)"


def _usage_error(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("swarm replay: error: "), err
    return err[0]


def test_bad_input_is_a_one_line_error(recorded, tmp_path, capsys):
    assert "no such run directory" in _usage_error(capsys, ["replay", str(tmp_path / "nowhere"), "--robot", "0"])
    assert "not a run directory" in _usage_error(capsys, ["replay", str(tmp_path), "--robot", "0"])
    assert "names no robot (robots are 0..2)" in _usage_error(capsys, ["replay", str(recorded), "--robot", "3"])
    assert "no recording of robot 0" in _usage_error(capsys, ["replay", str(recorded), "--robot", "0"])
    bogus = rewrite(recorded, tmp_path / "run", lambda records: records)
    (bogus / "nodes" / "agent-0.rec").write_bytes(b"\xc1 this is no msgpack")
    assert "is not an agent recording" in _usage_error(capsys, ["replay", str(bogus), "--robot", "0"])
    (bogus / "nodes" / "agent-2.rec").write_bytes(msgpack.packb({"t": "something else"}))
    assert "is not an agent recording" in _usage_error(capsys, ["replay", str(bogus), "--robot", "2"])
    (bogus / "nodes" / "agent-0.rec").write_bytes(b"")
    assert "is empty" in _usage_error(capsys, ["replay", str(bogus), "--robot", "0"])
