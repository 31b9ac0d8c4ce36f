"""compose.yaml: generated for any N, committed for N = 3, valid, and running the launcher's commands."""

import json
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
    compose_text,
    render_yaml,
    service_commands,
)
from swarm.nodes.timing import DEFAULT_DEADLINE_S

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(60)


def _load(text):
    import yaml
    return yaml.safe_load(text)


def _generate(tmp_path, *argv):
    out = tmp_path / "compose.yaml"
    assert main(["compose", *argv, "--out", str(out)]) == 0
    return out.read_text()


def test_committed_compose_yaml_is_the_generator_output(tmp_path):
    committed = (ROOT / "compose.yaml").read_text()
    assert committed == _generate(tmp_path, "--agents", "3"), \
        "compose.yaml is stale: regenerate it with `swarm compose --agents 3 --out compose.yaml`"


@pytest.mark.parametrize("n", [1, 3, 12])
def test_structure_for_any_n(tmp_path, n):
    doc = _load(_generate(tmp_path, "--agents", str(n), "--preset", "small", "--seed", "7", "--difficulty", "0.2"))
    services = doc["services"]
    agents = [f"agent-{k}" for k in range(n)]
    assert list(services) == ["router", "setup", "sim", "radio", *agents, "telemetry", "mosquitto"]
    assert services["router"]["image"] == ZENOH_IMAGE and ZENOH_IMAGE.startswith("eclipse/zenoh:")
    assert services["mosquitto"]["image"] == MOSQUITTO_IMAGE and MOSQUITTO_IMAGE.startswith("eclipse-mosquitto:")
    assert "--no-multicast-scouting" in services["router"]["command"]
    project = ["setup", "sim", "radio", *agents, "telemetry"]
    for name in project:
        s = services[name]
        assert s["image"] == PROJECT_IMAGE and s["build"] == {"context": ".", "dockerfile": "Dockerfile"}
        assert all(isinstance(a, str) for a in s["command"])
    for name in ["sim", "radio", *agents, "telemetry"]:
        cmd = services[name]["command"]
        assert cmd[-4:] == list(CLIENT_TRANSPORT), name
        assert "router" in services[name]["depends_on"]
    for name in ["sim", "radio", *agents]:
        assert services[name]["depends_on"]["setup"] == {"condition": "service_completed_successfully"}
        assert "runs:/runs" in services[name]["volumes"]
    for k in range(n):
        assert services[f"agent-{k}"]["command"][:3] == ["agent", "--id", str(k)]
    assert services["telemetry"]["command"][:5] == ["telemetry", "--run-id", "compose", "--mqtt", "mosquitto:1883"]
    setup = services["setup"]["command"]
    assert setup[:3] == ["compose", "--agents", str(n)] and "--seed" in setup and "--init-run-dir" in setup
    assert doc["volumes"] == {"runs": {}}


def test_every_command_is_a_valid_swarm_command_line(tmp_path):
    """The real CLI parser accepts each project service's command (flags exist, values valid)."""
    doc = _load(_generate(tmp_path, "--agents", "2", "--mavlink-udp", "host.docker.internal:14550"))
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
            assert args.robot == int(name.split("-")[1])
        if args.command == "telemetry":
            assert args.mavlink_udp == "host.docker.internal:14550" and args.mqtt == "mosquitto:1883"
    assert seen == {"compose", "sim", "radio", "agent", "telemetry"}


def _without_transport(argv):
    """``argv`` less the zenoh flags (and their values) and ``--supervised`` / ``--exit-on-stop``."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in ("--zenoh-mode", "--connect", "--listen", "--zenoh-config"):
            skip = True
        elif a not in ("--supervised", "--exit-on-stop"):
            out.append(a)
    return out


def test_commands_are_the_launchers():
    """Compose runs what the local launcher runs (its own node_commands), with the router's
    client flags in place of the launcher's loopback hub and without --supervised."""
    from swarm.launcher import node_commands
    from swarm.telemetry.launch import telemetry_command

    local = node_commands(Path("/runs/compose"), "compose", 3, "tcp/127.0.0.1:7000", [], deadline=DEFAULT_DEADLINE_S,
                          startup_timeout=120.0)
    local["telemetry"] = telemetry_command("compose", mqtt="mosquitto:1883", hub="tcp/127.0.0.1:7000")
    compose = service_commands(3)
    assert set(local) == set(compose) == {"sim", "radio", "agent-0", "agent-1", "agent-2", "telemetry"}
    for name, cmd in local.items():
        assert cmd[1:3] == ["-m", "swarm.cli"]
        assert "--supervised" in cmd and "--supervised" not in compose[name]
        assert _without_transport(cmd[3:]) == _without_transport(compose[name]), name
        assert compose[name][-4:] == list(CLIENT_TRANSPORT)
    assert "--listen" in local["sim"] and "--exit-on-stop" in local["telemetry"]


def test_setup_writes_what_the_nodes_read(tmp_path):
    from swarm.keystore import KeyStore
    from swarm.nodes.common import load_scenario

    run_dir = tmp_path / "runs" / "c9"
    doc = _load(_generate(tmp_path, "--agents", "2", "--seed", "5", "--planner", "frontier", "--run-id", "c9"))
    setup = doc["services"]["setup"]["command"]
    setup = [str(run_dir) if a == "/runs/c9" else a for a in setup]
    assert main(setup) == 0
    sc = load_scenario(run_dir)
    assert (sc.n_agents, sc.seed, sc.planner) == (2, 5, "frontier")
    assert json.loads((run_dir / "endpoints.json").read_text())["run_id"] == "c9"
    keys = KeyStore(run_dir / "keys").keys(range(2))
    assert main(setup) == 0  # a second run of setup keeps the keys the nodes hold
    assert KeyStore(run_dir / "keys").keys(range(2)) == keys


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert main(["compose", "--agents", "3", "--run-id", "bad/id", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "run id" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["compose", "--agents", "0"])
    assert main(["compose", "--agents", "300", "--out", str(tmp_path / "c.yaml")]) == 2


def test_yaml_emitter_round_trips():
    doc = {"a": {"b": ["x", "y: z", "'q'", "\"dq\"", "yes", "#hash", "", "null", "ünï"], "n": 3, "t": True,
                 "none": None, "empty": {}, "k y": "v"},
           "list": [{"m": 1, "n": ["p"]}, "s"], "yes": "no"}
    assert _load(render_yaml(doc, ["header"])) == doc


def test_docker_compose_config_accepts_it(tmp_path):
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("the docker-compose binary is not installed (Debian: apt-get install docker-compose; .ci/run installs it)")
    for path in (ROOT / "compose.yaml", tmp_path / "c.yaml"):
        if path.parent == tmp_path:
            path.write_text(compose_text(6, ["--preset", "paper", "--seed", "2"], mavlink_udp="127.0.0.1:14550"))
        res = subprocess.run([exe, "-f", str(path), "config", "-q"], cwd=path.parent, capture_output=True, text=True,
                             timeout=50)
        assert res.returncode == 0, f"{path}: {res.stderr}"
