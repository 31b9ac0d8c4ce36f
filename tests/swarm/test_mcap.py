"""``swarm run --mcap FILE``: the MCAP file reads back with the mcap reader, with the expected
channels, schemas and message counts; its messages are deterministic (same scenario, same
bytes) and the same in both runtimes; fault changes land on their tick."""

import base64
import json

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from sim.radio import LinkFaults
from swarm.cli import main
from swarm.episode import run_embedded
from swarm.mcap_record import GLOBAL_TOPICS, EmbeddedRecorder, occupancy, robot_topics
from swarm.mcap_schemas import FREE, OCCUPIED, UNKNOWN
from swarm.scenario import Scenario, build_grid, small_scenario

pytestmark = pytest.mark.timeout(120)

N, STEPS, MAP_EVERY = 3, 100, 10
DT_NS = 100_000_000  # the small preset's dt of 0.1 s


def read_mcap(path):
    """(summary, [(topic, schema name, log_time, decoded JSON)] in file order)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs = [(ch.topic, sc.name, m.log_time, json.loads(m.data)) for sc, ch, m in reader.iter_messages()]
    return summary, msgs


def embedded_mcap(sc, path, map_every=MAP_EVERY, on_tick=None):
    rec = EmbeddedRecorder(path, sc, map_every)

    def hook(team):
        if on_tick is not None:
            on_tick(team)
        rec.on_tick(team)

    team, metrics = run_embedded(sc, progress=False, on_tick=hook)
    return rec.close(), team, metrics


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    path = tmp / "run.mcap"
    rc = main(["run", "--preset", "small", "--agents", str(N), "--max-steps", str(STEPS), "--seed", "4",
               "--frame-every", "0", "--out", str(tmp / "out"), "--mcap", str(path)])
    assert rc == 0
    return path, json.loads((tmp / "out" / "metrics.json").read_text()), Scenario.from_file(tmp / "out" / "scenario.json")


def test_embedded_run_writes_the_channels_with_their_counts(cli_run):
    path, metrics, _ = cli_run
    summary, msgs = read_mcap(path)
    topics = {ch.topic: ch for ch in summary.channels.values()}
    expected = set(GLOBAL_TOPICS) | {t for r in range(N) for t in robot_topics(r)}
    assert set(topics) == expected
    assert all(ch.message_encoding == "json" for ch in topics.values())
    schemas = {s.id: s for s in summary.schemas.values()}
    assert {schemas[ch.schema_id].encoding for ch in topics.values()} == {"jsonschema"}
    assert schemas[topics["/robot/0/pose"].schema_id].name == "foxglove.PoseInFrame"
    assert schemas[topics["/robot/2/fused_map"].schema_id].name == "foxglove.Grid"
    counts = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0) for cid, ch in summary.channels.items()}
    map_ticks = list(range(0, STEPS, MAP_EVERY)) + [STEPS - 1]  # and after the last tick
    for r in range(N):
        for name in ("pose", "velocity", "waypoint"):
            assert counts[f"/robot/{r}/{name}"] == STEPS
        for name in ("fused_map", "self_map"):
            assert counts[f"/robot/{r}/{name}"] == len(map_ticks)
    assert counts["/coverage"] == counts["/radio/stats"] == STEPS
    assert counts["/world/map"] == 1 and counts["/faults"] == 0  # no fault was set
    # simulated time, tick by tick
    cover = [(t, m) for topic, _, t, m in msgs if topic == "/coverage"]
    assert [t for t, _ in cover] == [k * DT_NS for k in range(STEPS)]
    assert [m["tick"] for _, m in cover] == list(range(STEPS))
    assert cover[-1][1]["coverage"] == metrics["coverage"]
    assert [t for topic, _, t, _ in msgs if topic == "/robot/1/self_map"] == [k * DT_NS for k in map_ticks]
    radio = [m for topic, _, _, m in msgs if topic == "/radio/stats"]
    assert sum(m["delivered"] for m in radio) == radio[-1]["total"]["delivered"] == metrics["radio"]["delivered"]
    assert radio[-1]["total"]["sent"] == metrics["radio"]["sent"]


def test_every_message_follows_its_schema(cli_run):
    path, _, _ = cli_run
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        seen = set()
        for schema, channel, message in reader.iter_messages():
            if channel.topic in seen and not channel.topic.endswith("map"):
                continue  # one of each per-tick channel; every grid
            seen.add(channel.topic)
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))


def test_grids_hold_the_maps(cli_run):
    path, _, sc = cli_run
    _, msgs = read_mcap(path)
    ground = build_grid(sc)
    world = next(m for topic, _, _, m in msgs if topic == "/world/map")
    cells = np.frombuffer(base64.b64decode(world["data"]), np.uint8).reshape(-1, world["column_count"])
    assert cells.shape == ground.shape
    assert ((cells == OCCUPIED) == ground).all() and ((cells == FREE) == ~ground).all()
    last = [m for topic, _, _, m in msgs if topic == "/robot/0/self_map"][-1]
    own = np.frombuffer(base64.b64decode(last["data"]), np.uint8).reshape(ground.shape)
    known = own != UNKNOWN
    assert 0 < known.mean() < 1
    assert ((own[known] == OCCUPIED) == ground[known]).all()  # exact sensors: what it knows is true


def test_occupancy_downsamples_blocks():
    obs = np.zeros((5, 5), bool)
    exp = np.zeros((5, 5), bool)
    exp[0, 0] = True          # block (0, 0): free
    exp[2:4, 2:4] = True
    obs[3, 3] = True          # block (1, 1): occupied (an explored obstacle)
    obs[4, 4] = True          # block (2, 2): an obstacle nobody explored stays unknown
    out = occupancy(obs, exp, factor=2)
    assert out.shape == (3, 3)
    assert out[0, 0] == FREE and out[1, 1] == OCCUPIED and out[2, 2] == UNKNOWN and out[0, 2] == UNKNOWN


def test_same_scenario_gives_the_same_file(tmp_path):
    sc = small_scenario(n=N, steps=60, seed=2, loss=0.3)
    embedded_mcap(sc, tmp_path / "a.mcap")
    embedded_mcap(sc, tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    other = small_scenario(n=N, steps=60, seed=3, loss=0.3)
    embedded_mcap(other, tmp_path / "c.mcap")
    assert read_mcap(tmp_path / "a.mcap")[1] != read_mcap(tmp_path / "c.mcap")[1]


def test_a_fault_is_recorded_at_the_tick_it_acts_on(tmp_path):
    sc = small_scenario(n=N, steps=40, seed=1)
    alone = LinkFaults(partition=tuple(frozenset({r}) for r in range(N)))

    def cut(team):  # between ticks 9 and 10: from tick 10 on every link is down
        if team.tick == 10:
            team.radio.set_faults(alone)

    embedded_mcap(sc, tmp_path / "f.mcap", on_tick=cut)
    _, msgs = read_mcap(tmp_path / "f.mcap")
    faults = [(t, m) for topic, _, t, m in msgs if topic == "/faults"]
    assert [t for t, _ in faults] == [10 * DT_NS]
    assert json.loads(faults[0][1]["message"])["faults"]["partition"] == [[0], [1], [2]]
    radio = {m["tick"]: m for topic, _, _, m in msgs if topic == "/radio/stats"}
    assert sum(radio[k]["delivered"] for k in range(10)) > 0
    assert all(radio[k]["dropped_fault"] == 0 for k in range(10))
    assert all(radio[k]["dropped_fault"] == radio[k]["sent"] > 0 for k in range(10, 40))


def test_bad_mcap_path_is_one_line(tmp_path, capsys):
    rc = main(["run", "--preset", "small", "--agents", "2", "--max-steps", "5", "--out", str(tmp_path / "o"),
               "--mcap", str(tmp_path / "missing" / "x.mcap")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "does not exist" in err
    assert not (tmp_path / "o").exists()  # refused before the run


@pytest.mark.distributed
def test_distributed_run_writes_the_embedded_runs_messages(tmp_path, capsys):
    from swarm.launcher import distributed_options, run_distributed
    from tests.swarm.helpers import pids_alive

    sc = small_scenario(n=N, steps=STEPS, seed=4)
    out = tmp_path / "run"
    run_distributed(sc, out, distributed_options(record=True, run_timeout=100, mcap=str(tmp_path / "d.mcap"),
                                                 mcap_map_every=MAP_EVERY))
    assert not pids_alive(out), "processes left behind"
    embedded_mcap(sc, tmp_path / "e.mcap")
    summary, dist = read_mcap(tmp_path / "d.mcap")
    _, emb = read_mcap(tmp_path / "e.mcap")
    assert sum(summary.statistics.channel_message_counts.values()) == len(emb)
    for topic in ("/robot/0/pose", "/coverage"):
        assert [m for m in dist if m[0] == topic] == [m for m in emb if m[0] == topic], topic
    assert dist == emb  # every channel: waypoints, maps, radio counters too
    # the run's recordings replay
    assert main(["replay", str(out), "--robot", "2", "--no-progress"]) == 0
    assert "replay matches (100 ticks" in capsys.readouterr().out
