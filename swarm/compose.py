"""``compose.yaml`` for the distributed runtime in containers: one service per process.

Services (``swarm compose --agents N`` writes them for any N):

=============  ====================  =========================================================
service        image                 what it runs
=============  ====================  =========================================================
``router``     ``eclipse/zenoh``     ``zenohd`` on ``tcp/0.0.0.0:7447``, multicast scouting off,
                                     its REST API on the container's own loopback (the
                                     healthcheck asks it for the router's admin state); every
                                     other zenoh process is a client of it.  Not there with
                                     ``--secure`` (below)
``setup``      project image, built  the run files (:mod:`swarm.compose_setup`): scenario,
                                     endpoints, keys, broker credentials; once per ``up``
``mosquitto``  ``eclipse-mosquitto`` the MQTT broker: no anonymous clients, the password file,
                                     ACL and config ``setup`` wrote (:mod:`swarm.broker`)
``sim``        project image         ``swarm sim`` (the launcher's command); healthy once it
                                     wrote ``nodes/sim.ready``, the file the launcher waits for
``radio``      project image         ``swarm radio`` (idem, ``nodes/radio.ready``)
``agent-K``    project image         ``swarm agent --id K`` for K = 0..N-1, started once the
                                     sim and the radio are healthy, as the launcher does
``telemetry``  project image         ``swarm telemetry --mqtt mosquitto:1883 --mqtt-auth ...``
``collector``  project image         ``swarm collect`` once the sim has exited 0: the run's
                                     ``metrics.json``, ``coverage.png``, ``animation.gif``
=============  ====================  =========================================================

Commands.  A project service's ``command`` is the argument list after ``swarm`` (the image's
entrypoint) and comes from the launcher's own :func:`swarm.launcher.node_commands` and
:func:`swarm.telemetry.launch.telemetry_command` (:func:`service_commands`), less ``--supervised``
(the container runtime supervises) and with the transport of the container network: every
process a client of ``tcp/router:7447``.

``--secure``: zenoh usrpwd + ACL (:mod:`swarm.acl`) is enforced by the processes that others
dial, and a stock router would be an unauthenticated way around them, so a secure compose run
has no router and uses the launcher's peer topology instead: the sim listens on
``tcp/0.0.0.0:7447`` and the radio on ``:7448`` of their containers, the radio dials
``tcp/sim:7447``, the agents and the telemetry dial both, every node gets ``--secure``.

Restarts (``--restart-agents N``, default 3; 0: none): an agent container that exits non-zero
is restarted by the container runtime (``restart: on-failure:N``) and, like the launcher's
:class:`swarm.launcher.AgentRestarter`, runs its command plus ``--resume`` the second time: a
one-line ``sh`` entrypoint adds it when the run's ``nodes/agent-K.started`` marker (made at the
first start, cleared by ``setup`` for a new run) is there.  The ``command`` stays the launcher's.

Host side.  Ports are published on 127.0.0.1 only, unless ``--public``.  ``--mavlink-udp`` to a
loopback address means the user's machine, not the container: it is sent to
``host.docker.internal`` (``extra_hosts: host-gateway``).  ``--map FILE`` is mounted read-only
at ``/maps/NAME`` into the services that read it (setup, sim, agents).  ``--spawn FILE`` is
mounted read-only at ``/spawn/NAME`` into ``setup`` only: setup writes the positions into
``scenario.json``, which is all the sim reads.

One image: only ``setup`` has a ``build`` section (with the ``TORCH_INDEX_URL`` build argument,
default PyTorch's CPU wheels); every other project service names the image it builds.  The
committed ``compose.yaml`` is ``swarm compose --agents 3`` (a test keeps them equal); the YAML
comes from :mod:`swarm.compose_yaml` (no PyYAML needed).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .args import add_scenario_args, argv_word
from .compose_setup import write_run_dir
from .compose_yaml import render_yaml
from .nodes.timing import DEFAULT_DEADLINE_S

__all__ = [
    "ZENOH_IMAGE", "MOSQUITTO_IMAGE", "PROJECT_IMAGE", "ROUTER_ENDPOINT", "CLIENT_TRANSPORT", "RUNS_DIR",
    "BROKER_DIR", "MAPS_DIR", "SPAWN_DIR", "DEFAULT_RUN_ID", "HOST_GATEWAY", "TORCH_CPU_INDEX",
    "ComposeOptions", "service_commands", "scenario_argv", "map_target", "spawn_target", "mavlink_target", "compose_spec",
    "compose_text", "render_yaml", "write_run_dir",
]

ZENOH_IMAGE = "eclipse/zenoh:1.10.2"      # the zenoh release of the python package we test with
MOSQUITTO_IMAGE = "eclipse-mosquitto:2"
PROJECT_IMAGE = "swarm-explore:local"
IMAGE_USER = "1000:1000"                  # the project image's user (Dockerfile), the broker runs as it too
ROUTER_PORT = 7447
REST_PORT = 8000
ROUTER_ENDPOINT = f"tcp/router:{ROUTER_PORT}"
CLIENT_TRANSPORT = ("--zenoh-mode", "client", "--connect", ROUTER_ENDPOINT)
SIM_PORT, RADIO_PORT = 7447, 7448          # the listeners of a --secure (peer) run
MQTT_PORT = 1883
RUNS_DIR = "/runs"
BROKER_DIR = "/broker"
MOSQUITTO_CONFIG = "/mosquitto/config"
MAPS_DIR = "/maps"
SPAWN_DIR = "/spawn"
DEFAULT_RUN_ID = "compose"
DEFAULT_COLLECT_WAIT_S = 30.0
HOST_GATEWAY = "host.docker.internal"
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"
_LOOPBACK = ("localhost", "::1", "ip6-localhost")


def _default_restarts() -> int:
    from .launcher import DEFAULT_AGENT_RESTARTS

    return DEFAULT_AGENT_RESTARTS


@dataclass(frozen=True)
class ComposeOptions:
    """What one compose file runs.  ``scenario``: the scenario flags as the ``setup`` service
    passes them (a map or a start-position file as its path in the containers); ``map_source``,
    ``spawn_source``: the host files mounted there (as the compose file names them: relative
    to the file's folder, or absolute)."""

    n_agents: int
    scenario: tuple[str, ...] = ()
    run_id: str = DEFAULT_RUN_ID
    clock: str = "lockstep"
    deadline: float | None = DEFAULT_DEADLINE_S
    startup_timeout: float | None = 120.0
    mavlink_udp: str | None = None
    secure: bool = False
    restart_agents: int = field(default_factory=_default_restarts)
    public: bool = False
    frame_every: int = 0
    watch: int = 0
    map_source: str | None = None
    spawn_source: str | None = None
    collect_wait: float = DEFAULT_COLLECT_WAIT_S

    def __post_init__(self) -> None:
        from .keys import MAX_ROBOT_ID, check_run_id

        check_run_id(self.run_id)
        if not 1 <= int(self.n_agents) <= MAX_ROBOT_ID + 1:
            raise ValueError(f"--agents must be in 1..{MAX_ROBOT_ID + 1}, got {self.n_agents}")
        if not 0 <= int(self.watch) < int(self.n_agents):
            raise ValueError(f"--watch {self.watch} names no robot (robots are 0..{int(self.n_agents) - 1})")
        if int(self.restart_agents) < 0 or int(self.frame_every) < 0:
            raise ValueError("--restart-agents and --frame-every must be >= 0")

    @property
    def run_dir(self) -> str:
        return f"{RUNS_DIR}/{self.run_id}"

    @property
    def hubs(self) -> tuple[str | None, str | None]:
        """(sim, radio) endpoints the others dial: the peer topology of ``--secure``, else none."""
        return (f"tcp/sim:{SIM_PORT}", f"tcp/radio:{RADIO_PORT}") if self.secure else (None, None)

    @property
    def telemetry_auth(self) -> str:
        from .broker import TELEMETRY_AUTH_FILE

        return f"{self.run_dir}/keys/{TELEMETRY_AUTH_FILE}"


# --------------------------------------------------------------------------------------------
# command lines: the launcher's


_PY = "python"  # stands for the launcher's interpreter; stripped with "-m swarm.cli"


def _strip(cmd: list[str]) -> list[str]:
    if cmd[:3] != [_PY, "-m", "swarm.cli"]:
        raise RuntimeError(f"unexpected launcher command {cmd[:3]}")
    return cmd[3:]


def _listen_anywhere(cmd: list[str]) -> list[str]:
    """``--listen tcp/NAME:PORT`` -> ``tcp/0.0.0.0:PORT``: a container listens on its own
    interfaces; the others dial it by its service name."""
    out = list(cmd)
    for i, a in enumerate(out[:-1]):
        if a == "--listen":
            out[i + 1] = "tcp/0.0.0.0:" + out[i + 1].rsplit(":", 1)[1]
    return out


def service_commands(opts: ComposeOptions) -> dict[str, list[str]]:
    """The ``swarm`` argument lists of the run's processes, built by the launcher's own
    :func:`swarm.launcher.node_commands` and :func:`swarm.telemetry.launch.telemetry_command`, not
    supervised, as zenoh clients of the router (or, with ``secure``, as the launcher's peers
    around the sim's and the radio's listeners, see the module docstring)."""
    from .launcher import node_commands
    from .telemetry.launch import telemetry_command

    hub, radio_hub = opts.hubs
    transport: dict[str, Any] = ({"hub": hub, "connect": [], "mode": None, "radio_hub": radio_hub} if opts.secure
                                 else {"hub": None, "connect": [ROUTER_ENDPOINT], "mode": "client", "radio_hub": None})
    cmds = node_commands(Path(opts.run_dir), opts.run_id, int(opts.n_agents), transport["hub"], transport["connect"],
                         mode=transport["mode"], radio_hub=transport["radio_hub"], clock=opts.clock,
                         deadline=opts.deadline, startup_timeout=opts.startup_timeout, frame_every=opts.frame_every,
                         watch=opts.watch, supervised=False, python=_PY, secure=opts.secure)
    out = {name: _listen_anywhere(_strip(cmd)) for name, cmd in cmds.items()}
    tel_connect = ([radio_hub] if radio_hub else []) + transport["connect"]
    tel = telemetry_command(opts.run_id, mqtt=f"mosquitto:{MQTT_PORT}", mavlink_udp=mavlink_target(opts.mavlink_udp)[0],
                            hub=hub, connect=tel_connect, mode=transport["mode"], supervised=False,
                            exit_on_stop=False, python=_PY, mqtt_auth=opts.telemetry_auth)
    assert tel is not None
    out["telemetry"] = _strip(tel) + (["--secure", "--keys", f"{opts.run_dir}/keys"] if opts.secure else [])
    return out


def mavlink_target(text: str | None) -> tuple[str | None, bool]:
    """(the ground-station address the telemetry container sends to, whether that is the
    host): a loopback address is the user's machine, so it becomes ``host.docker.internal``."""
    if not text:
        return None, False
    from .gcs import parse_host_port

    host, port = parse_host_port(text)
    if host.lower() in _LOOPBACK or host.startswith("127."):
        return f"{HOST_GATEWAY}:{port}", True
    return text, host == HOST_GATEWAY


def map_target(source: str) -> str:
    """Where the map file ``source`` is mounted in the containers."""
    return f"{MAPS_DIR}/{Path(source).name}"


def spawn_target(source: str) -> str:
    """Where the start-position file ``source`` is mounted in the ``setup`` container."""
    return f"{SPAWN_DIR}/{Path(source).name}"


_SCENARIO_FLAGS = ("planner", "codec", "max_steps", "preset", "difficulty", "seed", "map", "unfamiliar", "spawn",
                   "loss", "latency", "noise", "trust")
"""The valued scenario options in the order :func:`scenario_argv` writes them."""


def _scenario_defaults() -> dict[str, Any]:
    """The defaults of the scenario options, read from the parser that defines them
    (:func:`swarm.args.add_scenario_args`, and :class:`swarm.scenario.Scenario` for the run
    flags), so the options a compose file leaves out are the ones the nodes assume."""
    from .scenario import Scenario

    p = argparse.ArgumentParser(add_help=False)
    add_scenario_args(p)
    return {"planner": Scenario.planner, "codec": Scenario.codec, "max_steps": None,
            **{d: p.get_default(d) for d in _SCENARIO_FLAGS[3:] + ("line_of_sight",)}}


def scenario_argv(args: argparse.Namespace) -> list[str]:
    """The scenario flags of ``args`` (from :func:`swarm.args.add_scenario_args` plus the run
    flags) written back out, canonically: defaults omitted, so the same scenario gives the
    same text."""
    defaults = _scenario_defaults()
    out: list[str] = []
    for dest in _SCENARIO_FLAGS:
        value = getattr(args, dest, None)
        if dest == "noise" and value is not None:
            value = float(value)
        if value is not None and value != defaults[dest]:
            out.extend(["--" + dest.replace("_", "-"), argv_word(value)])
    if getattr(args, "line_of_sight", False) != defaults["line_of_sight"]:
        out.append("--line-of-sight")
    return out


# --------------------------------------------------------------------------------------------
# the compose file


def _dollars(script: str) -> str:
    """A shell script as a compose value: ``$`` is compose's interpolation, ``$$`` a dollar."""
    return script.replace("$", "$$")


def _port(port: int, public: bool) -> str:
    return f"{port}:{port}" if public else f"127.0.0.1:{port}:{port}"


def _health(test: list[str], interval: str = "2s", retries: int = 30, start: str = "60s") -> dict:
    return {"test": test, "interval": interval, "timeout": "5s", "retries": retries, "start_period": start}


def _ready(path: str) -> dict:
    return _health(["CMD", "test", "-f", path])


def _after(**conditions: str) -> dict:
    names = {"completed": "service_completed_successfully", "healthy": "service_healthy", "started": "service_started"}
    return {name.replace("_", "-"): {"condition": names[c]} for name, c in conditions.items()}


def _node_env() -> dict[str, str]:
    """The environment the launcher gives a node process (:class:`swarm.launcher.ProcessGroup`)."""
    from .launcher import NODE_ZENOH_RUNTIME

    return {"PYTHONUNBUFFERED": "1", "ZENOH_RUNTIME": NODE_ZENOH_RUNTIME, "OMP_NUM_THREADS": "1",
            "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _project(command: list[str], depends: dict, volumes: list, restart: str = "no", env: dict | None = None) -> dict:
    return {"image": PROJECT_IMAGE, "pull_policy": "never", "command": command,
            "environment": env if env is not None else {"PYTHONUNBUFFERED": "1"}, "volumes": volumes,
            "depends_on": depends, "restart": restart}


def _resume_entrypoint(marker: str) -> list[str]:
    """``sh -c`` that runs ``swarm`` with the service's command, plus ``--resume`` when the
    run's ``marker`` says this agent has started before (a restart by the container runtime)."""
    script = f'm={marker}; if [ -e "$m" ]; then set -- "$@" --resume; fi; : > "$m" && exec swarm "$@"'
    return ["sh", "-c", _dollars(script), "swarm"]


def _broker(opts: ComposeOptions) -> dict:
    from .broker import VIEWER_AUTH_FILE, VIEWER_USER

    check = (f'mosquitto_sub -h 127.0.0.1 -p {MQTT_PORT} -u {VIEWER_USER} '
             f'-P "$(cut -d: -f2- {MOSQUITTO_CONFIG}/{VIEWER_AUTH_FILE})" -t \'$SYS/broker/version\' -C 1 -W 5 >/dev/null')
    return {
        "image": MOSQUITTO_IMAGE,
        "user": IMAGE_USER,
        "command": ["mosquitto", "-c", f"{MOSQUITTO_CONFIG}/mosquitto.conf"],
        "volumes": [{"type": "volume", "source": "broker", "target": MOSQUITTO_CONFIG, "read_only": True,
                     "volume": {"nocopy": True}}],
        "ports": [_port(MQTT_PORT, opts.public)],
        "depends_on": _after(setup="completed"),
        "healthcheck": _health(["CMD-SHELL", _dollars(check)], retries=15, start="10s"),
        "restart": "unless-stopped",
    }


def compose_spec(opts: ComposeOptions) -> dict:
    """The compose document (a dict in the order it is written)."""
    cmds = service_commands(opts)
    runs = f"runs:{RUNS_DIR}"
    maps: list[Any] = ([{"type": "bind", "source": opts.map_source, "target": map_target(opts.map_source),
                         "read_only": True}] if opts.map_source else [])
    spawn: list[Any] = ([{"type": "bind", "source": opts.spawn_source, "target": spawn_target(opts.spawn_source),
                          "read_only": True}] if opts.spawn_source else [])
    nodes = f"{opts.run_dir}/nodes"
    setup_cmd = ["compose", "--agents", str(int(opts.n_agents)), *opts.scenario, "--run-id", opts.run_id,
                 *(["--secure"] if opts.secure else []), "--init-run-dir", opts.run_dir, "--init-broker-dir", BROKER_DIR]
    services: dict[str, Any] = {}
    if not opts.secure:
        services["router"] = {
            "image": ZENOH_IMAGE,
            "command": ["--listen", f"tcp/0.0.0.0:{ROUTER_PORT}", "--no-multicast-scouting",
                        "--rest-http-port", f"127.0.0.1:{REST_PORT}"],
            "ports": [_port(ROUTER_PORT, opts.public)],
            "healthcheck": _health(["CMD", "wget", "-q", "-O", "/dev/null", f"http://127.0.0.1:{REST_PORT}/@/local/router"],
                                   retries=15, start="10s"),
            "restart": "unless-stopped",
        }
    services["setup"] = {
        "image": PROJECT_IMAGE,
        "build": {"context": ".", "dockerfile": "Dockerfile",
                  "args": {"TORCH_INDEX_URL": f"${{TORCH_INDEX_URL:-{TORCH_CPU_INDEX}}}"}},
        "command": setup_cmd,
        "volumes": [runs, f"broker:{BROKER_DIR}", *maps, *spawn],
        "restart": "no",
    }
    services["mosquitto"] = _broker(opts)
    env = _node_env()
    ready = _after(setup="completed") if opts.secure else _after(setup="completed", router="healthy")
    sim = _project(cmds["sim"], ready, [runs, *maps], env=env)
    sim["healthcheck"] = _ready(f"{nodes}/sim.ready")
    radio = _project(cmds["radio"], {**ready, **(_after(sim="healthy") if opts.secure else {})}, [runs], env=env)
    radio["healthcheck"] = _ready(f"{nodes}/radio.ready")
    if opts.secure:
        sim["ports"] = [_port(SIM_PORT, opts.public)]
        radio["ports"] = [_port(RADIO_PORT, opts.public)]
    services["sim"], services["radio"] = sim, radio
    hubs_up = {**ready, **_after(sim="healthy", radio="healthy")}
    for k in range(int(opts.n_agents)):
        agent = _project(cmds[f"agent-{k}"], hubs_up, [runs, *maps], env=env)
        if opts.restart_agents:
            agent["entrypoint"] = _resume_entrypoint(f"{nodes}/agent-{k}.started")
            agent["restart"] = f"on-failure:{int(opts.restart_agents)}"
        services[f"agent-{k}"] = agent
    tel = _project(cmds["telemetry"], {**hubs_up, **_after(mosquitto="healthy")}, [f"{runs}:ro"],
                   restart="unless-stopped")
    if mavlink_target(opts.mavlink_udp)[1]:
        tel["extra_hosts"] = [f"{HOST_GATEWAY}:host-gateway"]
    services["telemetry"] = tel
    collect = ["collect", "--run-dir", opts.run_dir, "--wait", argv_word(opts.collect_wait)]
    services["collector"] = _project(collect, _after(sim="completed"), [runs])
    return {"services": services, "volumes": {"runs": {}, "broker": {}}}


def _header(opts: ComposeOptions, argv: list[str]) -> list[str]:
    from .broker import VIEWER_AUTH_FILE

    run = opts.run_dir
    join = (f"--connect tcp/127.0.0.1:{SIM_PORT} --connect tcp/127.0.0.1:{RADIO_PORT} --secure --keys ./keys"
            if opts.secure else f"--zenoh-mode client --connect tcp/127.0.0.1:{ROUTER_PORT}")
    return [
        f"Generated by `swarm compose {' '.join(argv)}`: edit the generator (swarm/compose.py), not this file.",
        "",
        "docker compose up --build         # the run; TORCH_INDEX_URL=... picks another torch build (README)",
        "docker compose logs -f sim        # progress",
        f"docker compose cp collector:{run} ./{opts.run_id}   # metrics.json, coverage.png, animation.gif",
        f"docker compose exec mosquitto cat {MOSQUITTO_CONFIG}/{VIEWER_AUTH_FILE}   # viewer:PASSWORD, then:",
        "mosquitto_sub -h 127.0.0.1 -u viewer -P PASSWORD -t 'swarm/#' -v   # telemetry on the host's MQTT port",
        *([f"docker compose cp setup:{run}/keys ./keys   # the run's credentials, for host tools"] if opts.secure else []),
        f"swarm telemetry --mavlink-udp 127.0.0.1:14550 --run-id {opts.run_id} {join}   # a ground station on the host",
    ]


def compose_text(opts: ComposeOptions, argv: list[str] | None = None) -> str:
    """What ``swarm compose`` writes (``argv``: its flags, for the header)."""
    if argv is None:
        argv = ["--agents", str(int(opts.n_agents)), *opts.scenario]
    return render_yaml(compose_spec(opts), _header(opts, list(argv)))
