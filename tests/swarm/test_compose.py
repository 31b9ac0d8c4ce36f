"""compose.yaml: generated for any N, committed for N = 3, valid, running the launcher's commands,
with healthchecks, local-only ports, an authenticated broker, restarts, --secure and the map."""

import asyncio
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from swarm.cli import build_parser, main
from swarm.compose import (
    CLIENT_TRANSPORT,
    MOSQUITTO_IMAGE,
    PROJECT_IMAGE,
    ZENOH_IMAGE,
    ComposeOptions,
    compose_text,
    render_yaml,
    service_commands,
)
from swarm.nodes.timing import DEFAULT_DEADLINE_S

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(60)
PROJECT = ("setup", "sim", "radio", "telemetry", "collector")


def _load(text):
    import yaml
    return yaml.safe_load(text)


def _generate(tmp_path, *argv, name="compose.yaml"):
    out = tmp_path / name
    assert main(["compose", *argv, "--out", str(out)]) == 0
    return out.read_text()


def _unescape(value):
    """A compose value as the container sees it (``$$`` is a literal ``$``)."""
    return value.replace("$$", "$")


def test_committed_compose_yaml_is_the_generator_output(tmp_path):
    committed = (ROOT / "compose.yaml").read_text()
    assert committed == _generate(tmp_path, "--agents", "3"), \
        "compose.yaml is stale: regenerate it with `swarm compose --agents 3 --out compose.yaml`"


@pytest.mark.parametrize("n", [1, 3, 12])
def test_structure_for_any_n(tmp_path, n):
    doc = _load(_generate(tmp_path, "--agents", str(n), "--preset", "small", "--seed", "7", "--difficulty", "0.2"))
    services = doc["services"]
    agents = [f"agent-{k}" for k in range(n)]
    assert list(services) == ["router", "setup", "mosquitto", "sim", "radio", *agents, "telemetry", "collector"]
    assert services["router"]["image"] == ZENOH_IMAGE and ZENOH_IMAGE.startswith("eclipse/zenoh:")
    assert services["mosquitto"]["image"] == MOSQUITTO_IMAGE and MOSQUITTO_IMAGE.startswith("eclipse-mosquitto:")
    assert "--no-multicast-scouting" in services["router"]["command"]
    for name in [*PROJECT, *agents]:
        s = services[name]
        assert s["image"] == PROJECT_IMAGE and all(isinstance(a, str) for a in s["command"])
        assert ("build" in s) == (name == "setup"), "one image, built once (by setup)"
        assert name == "setup" or s["pull_policy"] == "never"
    assert services["setup"]["build"]["args"]["TORCH_INDEX_URL"] == "${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}"
    for name in ["sim", "radio", *agents, "telemetry"]:
        cmd = services[name]["command"]
        assert any(cmd[i:i + 4] == list(CLIENT_TRANSPORT) for i in range(len(cmd))), name
        assert services[name]["depends_on"]["router"] == {"condition": "service_healthy"}
        assert services[name]["depends_on"]["setup"] == {"condition": "service_completed_successfully"}
    for name in ["sim", "radio", *agents]:
        assert "runs:/runs" in services[name]["volumes"]
    for k in range(n):
        agent = services[f"agent-{k}"]
        assert agent["command"][:3] == ["agent", "--id", str(k)]
        assert agent["depends_on"]["sim"] == agent["depends_on"]["radio"] == {"condition": "service_healthy"}
    tel = services["telemetry"]
    assert tel["command"][:7] == ["telemetry", "--run-id", "compose", "--mqtt", "mosquitto:1883", "--mqtt-auth",
                                  "/runs/compose/keys/mqtt-telemetry.auth"]
    assert tel["depends_on"]["mosquitto"] == {"condition": "service_healthy"} and tel["volumes"] == ["runs:/runs:ro"]
    assert services["collector"]["command"] == ["collect", "--run-dir", "/runs/compose", "--wait", "30"]
    assert services["collector"]["depends_on"] == {"sim": {"condition": "service_completed_successfully"}}
    setup = services["setup"]["command"]
    assert setup[:3] == ["compose", "--agents", str(n)] and "--seed" in setup and "--init-run-dir" in setup
    assert doc["volumes"] == {"runs": {}, "broker": {}}


def test_healthchecks_and_local_ports(tmp_path):
    services = _load(_generate(tmp_path, "--agents", "2"))["services"]
    for name in ("router", "mosquitto", "sim", "radio"):
        check = services[name]["healthcheck"]
        assert check["test"][0] in ("CMD", "CMD-SHELL") and check["retries"] > 0, name
    assert services["sim"]["healthcheck"]["test"] == ["CMD", "test", "-f", "/runs/compose/nodes/sim.ready"]
    assert services["radio"]["healthcheck"]["test"] == ["CMD", "test", "-f", "/runs/compose/nodes/radio.ready"]
    router = services["router"]
    assert "http://127.0.0.1:8000/@/local/router" in router["healthcheck"]["test"]
    assert router["command"][router["command"].index("--rest-http-port") + 1] == "127.0.0.1:8000"  # not on the network
    assert "viewer" in services["mosquitto"]["healthcheck"]["test"][1]
    published = [(name, p) for name, s in services.items() for p in s.get("ports", [])]
    assert sorted(published) == [("mosquitto", "127.0.0.1:1883:1883"), ("router", "127.0.0.1:7447:7447")]
    public = _load(_generate(tmp_path, "--agents", "2", "--public", name="public.yaml"))["services"]
    assert public["router"]["ports"] == ["7447:7447"] and public["mosquitto"]["ports"] == ["1883:1883"]


def test_every_command_is_a_valid_swarm_command_line(tmp_path):
    """The real CLI parser accepts each project service's command (flags exist, values valid)."""
    doc = _load(_generate(tmp_path, "--agents", "2", "--mavlink-udp", "10.0.0.5:14550"))
    parser = build_parser()
    seen = set()
    for name, s in doc["services"].items():
        if s.get("image") != PROJECT_IMAGE:
            continue
        args = parser.parse_args(s["command"])
        seen.add(args.command)
        if args.command in ("sim", "radio", "agent"):
            assert args.run_dir == "/runs/compose" and args.run_id == "compose"
            assert args.zenoh_mode == "client" and args.connect == ["tcp/router:7447"]
        if args.command == "agent":
            assert args.robot == int(name.split("-")[1]) and not args.resume
        if args.command == "telemetry":
            assert args.mavlink_udp == "10.0.0.5:14550" and args.mqtt == "mosquitto:1883"
            assert args.mqtt_auth == "/runs/compose/keys/mqtt-telemetry.auth"
    assert seen == {"compose", "sim", "radio", "agent", "telemetry", "collect"}
    assert "extra_hosts" not in doc["services"]["telemetry"]  # an address on the network: as given


def _local(cmd):
    assert cmd[1:3] == ["-m", "swarm.cli"]
    return [a for a in cmd[3:] if a not in ("--supervised", "--exit-on-stop")]


def test_commands_are_the_launchers():
    """Compose runs exactly what the local launcher runs as clients of a router (its own
    node_commands and telemetry_command), less --supervised / --exit-on-stop."""
    from swarm.launcher import node_commands
    from swarm.telemetry.launch import telemetry_command

    auth = "/runs/compose/keys/mqtt-telemetry.auth"
    local = node_commands(Path("/runs/compose"), "compose", 3, None, ["tcp/router:7447"], mode="client",
                          deadline=DEFAULT_DEADLINE_S, startup_timeout=120.0, frame_every=30, watch=1)
    local["telemetry"] = telemetry_command("compose", mqtt="mosquitto:1883", connect=["tcp/router:7447"], mode="client",
                                           mqtt_auth=auth)
    compose = service_commands(ComposeOptions(3, frame_every=30, watch=1))
    assert set(local) == set(compose) == {"sim", "radio", "agent-0", "agent-1", "agent-2", "telemetry"}
    for name, cmd in local.items():
        assert "--supervised" in cmd and "--supervised" not in compose[name]
        assert _local(cmd) == compose[name], name
    assert "--snapshot-every" in compose["agent-1"] and "--frame-every" in compose["sim"]


def test_secure_is_the_launchers_peer_topology(tmp_path):
    from swarm.launcher import node_commands
    from swarm.telemetry.launch import telemetry_command

    hub, radio = "tcp/sim:7447", "tcp/radio:7448"
    local = node_commands(Path("/runs/compose"), "compose", 2, hub, [], radio_hub=radio, deadline=DEFAULT_DEADLINE_S,
                          startup_timeout=120.0, secure=True)
    compose = service_commands(ComposeOptions(2, secure=True))
    for name, cmd in local.items():
        mine = _local(cmd)
        if name in ("sim", "radio"):  # a container listens on its interfaces, the others dial its name
            i = mine.index("--listen")
            mine[i + 1] = "tcp/0.0.0.0:" + mine[i + 1].rsplit(":", 1)[1]
        assert mine == compose[name] and "--secure" in mine, name
    tel = telemetry_command("compose", mqtt="mosquitto:1883", hub=hub, connect=[radio],
                            mqtt_auth="/runs/compose/keys/mqtt-telemetry.auth")
    assert _local(tel) + ["--secure", "--keys", "/runs/compose/keys"] == compose["telemetry"]
    services = _load(_generate(tmp_path, "--agents", "2", "--secure"))["services"]
    assert "router" not in services  # an unauthenticated router would be a way around the ACL
    assert services["sim"]["ports"] == ["127.0.0.1:7447:7447"] and services["radio"]["ports"] == ["127.0.0.1:7448:7448"]
    assert services["radio"]["depends_on"]["sim"] == {"condition": "service_healthy"}
    assert "--secure" in services["setup"]["command"]


def test_agents_restart_with_resume(tmp_path):
    services = _load(_generate(tmp_path, "--agents", "2", "--restart-agents", "5"))["services"]
    agent = services["agent-1"]
    assert agent["restart"] == "on-failure:5" and agent["entrypoint"][:2] == ["sh", "-c"]
    # run the entrypoint twice with a stand-in `swarm` that prints its arguments
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "swarm").write_text('#!/bin/sh\necho "$@"\n')
    (bin_dir / "swarm").chmod(0o755)
    marker = tmp_path / "agent-1.started"
    script = _unescape(agent["entrypoint"][2]).replace("/runs/compose/nodes/agent-1.started", str(marker))
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}")
    runs = [subprocess.run(["sh", "-c", script, *agent["entrypoint"][3:], *agent["command"]], env=env,
                           capture_output=True, text=True, timeout=10) for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0]
    assert runs[0].stdout.split() == agent["command"]                 # the launcher's command
    assert runs[1].stdout.split() == agent["command"] + ["--resume"]  # = AgentRestarter's restart command
    none = _load(_generate(tmp_path, "--agents", "2", "--restart-agents", "0", name="c0.yaml"))["services"]["agent-0"]
    assert none["restart"] == "no" and "entrypoint" not in none


def test_mavlink_to_the_host_goes_through_the_host_gateway(tmp_path, capsys):
    tel = _load(_generate(tmp_path, "--agents", "1", "--mavlink-udp", "127.0.0.1:14550"))["services"]["telemetry"]
    args = build_parser().parse_args(tel["command"])
    assert args.mavlink_udp == "host.docker.internal:14550"
    assert tel["extra_hosts"] == ["host.docker.internal:host-gateway"]
    assert "host.docker.internal:14550" in capsys.readouterr().err


def test_map_is_checked_and_mounted_read_only(tmp_path, capsys):
    assert main(["compose", "--agents", "2", "--map", str(tmp_path / "missing.png"), "--out", str(tmp_path / "c.yaml")]) == 2
    err = capsys.readouterr().err
    assert "missing.png" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "c.yaml").exists()
    import numpy as np

    grid = np.zeros((64, 64), bool)
    grid[20:30, 20:30] = True
    (tmp_path / "maps").mkdir()
    np.save(tmp_path / "maps" / "room.npy", grid)
    doc = _load(_generate(tmp_path, "--agents", "2", "--map", str(tmp_path / "maps" / "room.npy")))
    mount = {"type": "bind", "source": "./maps/room.npy", "target": "/maps/room.npy", "read_only": True}  # relative:
    # to the compose file's folder, which moves with it
    readers = {name for name, s in doc["services"].items() if mount in s.get("volumes", [])}
    assert readers == {"setup", "sim", "agent-0", "agent-1"}
    setup = doc["services"]["setup"]["command"]
    assert setup[setup.index("--map") + 1] == "/maps/room.npy"


def test_spawn_file_is_checked_and_reaches_the_scenario_through_setup(tmp_path, capsys):
    from swarm.nodes.common import load_scenario

    (tmp_path / "spawn").mkdir()
    pos = tmp_path / "spawn" / "start.csv"
    pos.write_text("120.5,128\n128,128\n")
    for argv, needle in ((["--agents", "3", "--spawn", str(pos)], "2 start positions given for 3 robots"),
                         (["--agents", "200"], "--spawn anywhere starts the robots across the map"),
                         (["--agents", "2", "--spawn", str(tmp_path / "none.csv")], "no such start-position file")):
        assert main(["compose", *argv, "--out", str(tmp_path / "c.yaml")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "c.yaml").exists()
    doc = _load(_generate(tmp_path, "--agents", "2", "--spawn", str(pos)))
    mount = {"type": "bind", "source": "./spawn/start.csv", "target": "/spawn/start.csv", "read_only": True}
    assert {name for name, s in doc["services"].items() if mount in s.get("volumes", [])} == {"setup"}
    setup = doc["services"]["setup"]["command"]
    assert setup[setup.index("--spawn") + 1] == "/spawn/start.csv"
    run_dir = tmp_path / "run"
    setup = [str(pos) if a == "/spawn/start.csv" else a for a in setup]
    assert main([*setup[:setup.index("--init-run-dir")], "--init-run-dir", str(run_dir)]) == 0
    assert load_scenario(run_dir).spawn.positions == ((120.5, 128.0), (128.0, 128.0))  # what the sim reads
    anywhere = _load(_generate(tmp_path, "--agents", "2", "--spawn", "anywhere"))["services"]["setup"]
    assert anywhere["command"][anywhere["command"].index("--spawn") + 1] == "anywhere"
    assert not any("/spawn" in str(v) for v in anywhere["volumes"])


def test_setup_writes_what_the_nodes_read(tmp_path):
    from swarm.broker import read_auth_file
    from swarm.keystore import KeyStore
    from swarm.nodes.common import load_scenario

    run_dir, broker = tmp_path / "runs" / "c9", tmp_path / "broker"
    doc = _load(_generate(tmp_path, "--agents", "2", "--seed", "5", "--planner", "frontier", "--run-id", "c9"))
    setup = [str(run_dir) if a == "/runs/c9" else str(broker) if a == "/broker" else a
             for a in doc["services"]["setup"]["command"]]
    assert main(setup) == 0
    sc = load_scenario(run_dir)
    assert (sc.n_agents, sc.seed, sc.planner) == (2, 5, "frontier")
    ep = json.loads((run_dir / "endpoints.json").read_text())
    assert ep["run_id"] == "c9" and ep["connect"] == ["tcp/router:7447"] and ep["secure"] is False
    keys = KeyStore(run_dir / "keys").keys(range(2))
    login = read_auth_file(run_dir / "keys" / "mqtt-telemetry.auth")
    for name in ("mosquitto.conf", "passwd", "acl", "viewer.auth"):
        assert (broker / name).stat().st_mode & 0o077 == 0, name
    assert "allow_anonymous false" in (broker / "mosquitto.conf").read_text()
    # a finished run's outputs go, a second setup keeps the keys and logins the services hold
    nodes = run_dir / "nodes"
    for name in ("sim.ready", "sim.json", "agent-0.ckpt", "agent-0.started"):
        (nodes / name).write_text("{}")
    (run_dir / "metrics.json").write_text("{}")
    assert main(setup) == 0
    assert list(nodes.iterdir()) == [] and not (run_dir / "metrics.json").exists()
    assert KeyStore(run_dir / "keys").keys(range(2)) == keys
    assert read_auth_file(run_dir / "keys" / "mqtt-telemetry.auth") == login
    # ...but the files of a run still going stay
    (nodes / "sim.ready").write_text("{}")
    (nodes / "agent-1.ckpt").write_text("x")
    assert main(setup) == 0
    assert sorted(p.name for p in nodes.iterdir()) == ["agent-1.ckpt", "sim.ready"]


def test_secure_setup_writes_the_credentials(tmp_path):
    from swarm.acl import DICTIONARY_FILE, SERVICE_SECRET_FILE, load_credential

    run_dir = tmp_path / "run"
    assert main(["compose", "--agents", "2", "--secure", "--init-run-dir", str(run_dir)]) == 0
    keys = run_dir / "keys"
    assert (keys / SERVICE_SECRET_FILE).is_file()
    users = (keys / DICTIONARY_FILE).read_text()
    assert load_credential(keys, "agent", 1).user in users and load_credential(keys, "telemetry").user in users
    ep = json.loads((run_dir / "endpoints.json").read_text())
    assert ep["secure"] is True and ep["connect"] == ["tcp/sim:7447", "tcp/radio:7448"] and ep["mode"] == "peer"


def test_float_flags_reach_the_containers_exactly(tmp_path):
    """Scenario and timing floats are written so they parse back to the same number: a
    rounded difficulty would be another map."""
    doc = _load(_generate(tmp_path, "--agents", "2", "--difficulty", "0.123456789", "--noise", "0.0123456789",
                          "--deadline", "1.23456789"))
    setup = doc["services"]["setup"]["command"]
    assert setup[setup.index("--difficulty") + 1] == "0.123456789"
    assert setup[setup.index("--noise") + 1] == "0.0123456789"
    sim = doc["services"]["sim"]["command"]
    assert sim[sim.index("--deadline") + 1] == "1.23456789"


def test_scenario_argv_omits_the_parsers_defaults():
    from swarm.compose import scenario_argv

    args = build_parser().parse_args(["compose", "--agents", "2"])
    assert scenario_argv(args) == []
    args = build_parser().parse_args(["compose", "--agents", "2", "--seed", "3", "--line-of-sight", "--trust", "0.5"])
    assert scenario_argv(args) == ["--seed", "3", "--trust", "0.5", "--line-of-sight"]


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert main(["compose", "--agents", "3", "--run-id", "bad/id", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "run id" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["compose", "--agents", "0"])
    assert main(["compose", "--agents", "300", "--out", str(tmp_path / "c.yaml")]) == 2
    assert main(["compose", "--agents", "2", "--watch", "2", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "--watch 2 names no robot" in capsys.readouterr().err
    assert main(["telemetry", "--run-id", "r", "--mqtt", "127.0.0.1:1", "--mqtt-auth", str(tmp_path / "no")]) == 2
    assert "cannot read MQTT credentials" in capsys.readouterr().err


def test_yaml_emitter_round_trips():
    doc = {"a": {"b": ["x", "y: z", "'q'", "\"dq\"", "yes", "#hash", "", "null", "ünï", "$${X}"], "n": 3, "t": True,
                 "none": None, "empty": {}, "k y": "v", "On": 1},
           "list": [{"m": 1, "n": ["p"], "o": {"q": True}}, "s"], "yes": "no"}
    assert _load(render_yaml(doc, ["header"])) == doc


def test_dockerfile_installs_cpu_torch_before_the_project():
    text = (ROOT / "Dockerfile").read_text()
    assert "ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu" in text
    lines = text.splitlines()
    torch_line = next(i for i, line in enumerate(lines) if line.startswith("RUN pip install --index-url"))
    project_line = next(i for i, line in enumerate(lines) if line.startswith("RUN pip install ."))
    assert torch_line < project_line and "torch==" in lines[torch_line]


def _variants():
    return {"committed": None,
            "paper": compose_text(ComposeOptions(6, ("--preset", "paper", "--seed", "2"), mavlink_udp="127.0.0.1:14550")),
            "secure": compose_text(ComposeOptions(3, secure=True, public=True, restart_agents=0)),
            "map": compose_text(ComposeOptions(2, ("--map", "/maps/m.png"), map_source="./m.png"))}


def test_docker_compose_config_accepts_it(tmp_path):
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("the docker-compose binary is not installed (Debian: apt-get install docker-compose; .ci/run installs it)")
    (tmp_path / "m.png").write_bytes(b"")
    for name, text in _variants().items():
        path = ROOT / "compose.yaml" if text is None else tmp_path / f"{name}.yaml"
        if text is not None:
            path.write_text(text)
        res = subprocess.run([exe, "-f", str(path), "config", "-q"], cwd=path.parent, capture_output=True, text=True,
                             timeout=50)
        assert res.returncode == 0, f"{name}: {res.stderr}"


def test_compose_rules_without_docker():
    """What `docker compose config` checks that matters here, and what it does not: every
    dependency exists, a service_healthy one has a healthcheck, a completed one exits."""
    for name, text in _variants().items():
        doc = _load((ROOT / "compose.yaml").read_text() if text is None else text)
        services = doc["services"]
        for svc, s in services.items():
            for dep, cond in s.get("depends_on", {}).items():
                assert dep in services, (name, svc, dep)
                if cond["condition"] == "service_healthy":
                    assert "healthcheck" in services[dep], (name, svc, dep)
                if cond["condition"] == "service_completed_successfully":
                    assert services[dep]["restart"] == "no", (name, svc, dep)
            for vol in s.get("volumes", []):
                source = vol["source"] if isinstance(vol, dict) else vol.split(":")[0]
                assert source.startswith((".", "/")) or source in doc["volumes"], (name, svc, vol)
            assert all(p.startswith("127.0.0.1:") for p in s.get("ports", [])) or name == "secure"


@pytest.mark.mqtt
@pytest.mark.distributed
def test_the_broker_files_work_with_mosquitto(tmp_path):
    """The generated login, password file, ACL and config in a real mosquitto: the telemetry's
    login publishes through the bridge's own client, the viewer reads, nobody else gets in."""
    import aiomqtt

    from swarm.broker import read_auth_file, write_broker_files
    from swarm.telemetry.bridge import TelemetryConfig, run_telemetry
    from swarm.transport import TransportSettings, free_tcp_port

    exe = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else None)
    if exe is None:
        pytest.skip("the mosquitto binary is not installed (Debian: apt-get install mosquitto)")
    port = free_tcp_port()
    files = write_broker_files(tmp_path / "broker", tmp_path / "keys", config_dir=str(tmp_path / "broker"), port=port)
    if os.geteuid() == 0:  # as root mosquitto would drop to its own user, which cannot read 0600 files
        files.conf.write_text(files.conf.read_text() + "user root\n")
    proc = subprocess.Popen([exe, "-c", str(files.conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    viewer = read_auth_file(files.viewer_auth)
    cfg = TelemetryConfig(run_id="brk", mqtt=f"127.0.0.1:{port}", mqtt_auth=read_auth_file(files.telemetry_auth),
                          duration=1.0, transport=TransportSettings(listen=()))

    async def go():
        for _ in range(100):
            try:
                async with aiomqtt.Client("127.0.0.1", port, username=viewer[0], password=viewer[1]) as watch:
                    break
            except aiomqtt.MqttError:
                await asyncio.sleep(0.05)
        async with aiomqtt.Client("127.0.0.1", port, username=viewer[0], password=viewer[1]) as watch:
            await watch.subscribe("swarm/brk/telemetry", qos=1)
            await watch.subscribe("$SYS/broker/version")  # what the healthcheck reads
            stats = await run_telemetry(cfg)
            got: dict[str, list] = {}
            async with asyncio.timeout(5):
                async for msg in watch.messages:
                    got.setdefault(msg.topic.value, []).append(msg.payload)
                    if len(got) == 2 and b"stopped" in got["swarm/brk/telemetry"][-1]:
                        break
        assert stats["mqtt_connects"] >= 1 and stats["mqtt_errors"] == 0
        states = [json.loads(p)["state"] for p in got["swarm/brk/telemetry"]]
        assert states[0] == "online" and states[-1] == "stopped" and b"mosquitto" in got["$SYS/broker/version"][0]
        for user, password in ((None, None), ("telemetry", "wrong")):
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", port, username=user, password=password, timeout=3):
                    pass

    try:
        asyncio.run(go())
    finally:
        proc.terminate()
        proc.wait(10)
