"""``compose.yaml`` for the distributed runtime in containers: one service per process.

Services (``swarm compose --agents N`` writes them for any N):

=============  ==========================  ===================================================
service        image                       what it runs
=============  ==========================  ===================================================
``router``     ``eclipse/zenoh``           ``zenohd`` on ``tcp/0.0.0.0:7447``, multicast
                                           scouting off; every other zenoh process is a
                                           client of it (published on the host's 7447, so
                                           outside clients can join or watch the run)
``setup``      project image               writes ``scenario.json`` / ``endpoints.json`` of
                                           the run into the shared ``runs`` volume, once
``sim``        project image               ``swarm sim``   (the same command as the launcher's)
``radio``      project image               ``swarm radio`` (idem)
``agent-K``    project image               ``swarm agent --id K`` for K = 0..N-1 (idem)
``telemetry``  project image               ``swarm telemetry --mqtt mosquitto:1883``
``mosquitto``  ``eclipse-mosquitto``       the MQTT broker (published on the host's 1883)
=============  ==========================  ===================================================

Every project service is built from the repository's one ``Dockerfile`` (entrypoint
``swarm``), so a service's ``command`` is the argument list after ``swarm``: exactly what the
local launcher starts, plus ``--zenoh-mode client --connect tcp/router:7447`` in place of the
launcher's loopback peer endpoints: the command lines come from the launcher's own
:func:`swarm.launcher.node_commands` (:func:`service_commands`), minus ``--supervised``.

There is no secure variant: ``swarm run --secure`` (zenoh usrpwd + ACL, :mod:`swarm.acl`) is
peer mode only, and here every process is a client of a stock router, which would have to
hold the ACL itself; :func:`service_commands` therefore asks the launcher for its default,
insecure commands.

The committed ``compose.yaml`` at the repository root is ``swarm compose --agents 3`` (a test
keeps them equal).  The YAML is written by a small deterministic emitter (no PyYAML needed).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any, Optional, Sequence

__all__ = [
    "ZENOH_IMAGE",
    "MOSQUITTO_IMAGE",
    "PROJECT_IMAGE",
    "ROUTER_ENDPOINT",
    "CLIENT_TRANSPORT",
    "RUNS_DIR",
    "DEFAULT_RUN_ID",
    "service_commands",
    "scenario_argv",
    "compose_spec",
    "render_yaml",
    "compose_text",
    "write_run_dir",
]

ZENOH_IMAGE = "eclipse/zenoh:1.10.2"      # the zenoh release of the python package we test with
MOSQUITTO_IMAGE = "eclipse-mosquitto:2"
PROJECT_IMAGE = "swarm-explore:local"
ROUTER_PORT = 7447
ROUTER_ENDPOINT = f"tcp/router:{ROUTER_PORT}"
CLIENT_TRANSPORT = ("--zenoh-mode", "client", "--connect", ROUTER_ENDPOINT)
MQTT_PORT = 1883
RUNS_DIR = "/runs"
DEFAULT_RUN_ID = "compose"
DEFAULT_DEADLINE_S = 10.0  # = swarm.nodes.common.DEFAULT_DEADLINE_S, the launcher's default


# --------------------------------------------------------------------------------------------
# command lines: the launcher's


_PY = "python"  # stands for the launcher's interpreter; stripped with "-m swarm.cli"


def _strip(cmd: list[str]) -> list[str]:
    if cmd[:3] != [_PY, "-m", "swarm.cli"]:
        raise RuntimeError(f"unexpected launcher command {cmd[:3]}")
    return cmd[3:]


def service_commands(n_agents: int, run_id: str = DEFAULT_RUN_ID, clock: str = "lockstep",
                     deadline: Optional[float] = DEFAULT_DEADLINE_S, startup_timeout: Optional[float] = 120.0,
                     mqtt: Optional[str] = f"mosquitto:{MQTT_PORT}",
                     mavlink_udp: Optional[str] = None) -> dict[str, list[str]]:
    """The ``swarm`` argument lists of the run's processes, built by the launcher's own
    :func:`swarm.launcher.node_commands` (and :func:`swarm.telemetry.telemetry_command`) as
    zenoh clients of the router, not supervised (the container runtime supervises).

    ``deadline`` / ``startup_timeout``: seconds, None = wait forever (written ``0``), as the
    launcher writes them."""
    from .launcher import node_commands
    from .telemetry import telemetry_command

    cmds = node_commands(Path(RUNS_DIR) / run_id, run_id, int(n_agents), None, [ROUTER_ENDPOINT], mode="client",
                         clock=clock, deadline=deadline, startup_timeout=startup_timeout, supervised=False, python=_PY)
    out = {name: _strip(cmd) for name, cmd in cmds.items()}
    tel = telemetry_command(run_id, mqtt=mqtt, mavlink_udp=mavlink_udp, connect=[ROUTER_ENDPOINT], mode="client",
                            supervised=False, exit_on_stop=False, python=_PY)
    if tel is not None:
        out["telemetry"] = _strip(tel)
    return out


def scenario_argv(args: argparse.Namespace) -> list[str]:
    """The scenario flags of ``args`` (from :func:`swarm.args.add_scenario_args` plus the run
    flags) written back out, canonically: defaults omitted, so the same scenario gives the
    same text."""
    out: list[str] = []

    def flag(name: str, value: Any, default: Any) -> None:
        if value is None or value == default:
            return
        out.extend([name, f"{value:g}" if isinstance(value, float) else str(value)])

    flag("--planner", getattr(args, "planner", None), "utility")
    flag("--codec", getattr(args, "codec", None), "lossless")
    flag("--max-steps", getattr(args, "max_steps", None), None)
    flag("--preset", args.preset, "small")
    flag("--difficulty", args.difficulty, 0.3)
    flag("--seed", args.seed, 0)
    flag("--map", args.map, None)
    flag("--unfamiliar", args.unfamiliar, None)
    flag("--loss", args.loss, 0.0)
    flag("--latency", args.latency, 0)
    flag("--noise", float(args.noise), 0.0)
    flag("--trust", args.trust, None)
    if args.line_of_sight:
        out.append("--line-of-sight")
    return out


# --------------------------------------------------------------------------------------------
# the compose file


def _project(command: list[str], depends: dict[str, str], restart: str = "no") -> dict:
    return {
        "image": PROJECT_IMAGE,
        "build": {"context": ".", "dockerfile": "Dockerfile"},
        "command": command,
        "environment": {"PYTHONUNBUFFERED": "1"},
        "volumes": [f"runs:{RUNS_DIR}"],
        "depends_on": {name: {"condition": cond} for name, cond in depends.items()},
        "restart": restart,
    }


def compose_spec(n_agents: int, scenario: Sequence[str] = (), run_id: str = DEFAULT_RUN_ID, clock: str = "lockstep",
                 deadline: Optional[float] = DEFAULT_DEADLINE_S, startup_timeout: Optional[float] = 120.0,
                 mavlink_udp: Optional[str] = None) -> dict:
    """The compose document (a dict in the order it is written)."""
    from .keys import MAX_ROBOT_ID, check_run_id

    check_run_id(run_id)
    if not 1 <= int(n_agents) <= MAX_ROBOT_ID + 1:
        raise ValueError(f"--agents must be in 1..{MAX_ROBOT_ID + 1}, got {n_agents}")
    cmds = service_commands(n_agents, run_id, clock, deadline, startup_timeout, mavlink_udp=mavlink_udp)
    run_dir = f"{RUNS_DIR}/{run_id}"
    setup_cmd = ["compose", "--agents", str(int(n_agents)), *scenario, "--run-id", run_id, "--init-run-dir", run_dir]
    ready = {"setup": "service_completed_successfully", "router": "service_started"}
    services: dict[str, Any] = {
        "router": {
            "image": ZENOH_IMAGE,
            "command": ["--listen", f"tcp/0.0.0.0:{ROUTER_PORT}", "--no-multicast-scouting"],
            "ports": [f"{ROUTER_PORT}:{ROUTER_PORT}"],
            "restart": "unless-stopped",
        },
        "setup": {
            "image": PROJECT_IMAGE,
            "build": {"context": ".", "dockerfile": "Dockerfile"},
            "command": setup_cmd,
            "volumes": [f"runs:{RUNS_DIR}"],
            "restart": "no",
        },
        "sim": _project(cmds["sim"], ready),
        "radio": _project(cmds["radio"], ready),
    }
    for k in range(int(n_agents)):
        services[f"agent-{k}"] = _project(cmds[f"agent-{k}"], ready)
    tel = _project(cmds["telemetry"], {"router": "service_started", "mosquitto": "service_started"},
                   restart="unless-stopped")
    del tel["volumes"]
    services["telemetry"] = tel
    services["mosquitto"] = {
        "image": MOSQUITTO_IMAGE,
        "command": ["mosquitto", "-c", "/mosquitto-no-auth.conf"],
        "ports": [f"{MQTT_PORT}:{MQTT_PORT}"],
        "restart": "unless-stopped",
    }
    return {"services": services, "volumes": {"runs": {}}}


# ---- a small YAML emitter (block mappings, flow lists of scalars, JSON-quoted strings) --------

_PLAIN_KEY = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*\Z")


def _scalar(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid YAML double-quoted scalar
    raise TypeError(f"cannot write {type(v).__name__} as YAML")


def _key(k: str) -> str:
    return k if _PLAIN_KEY.match(k) and k not in ("true", "false", "null", "yes", "no", "on", "off") else json.dumps(k)


def _emit(obj: Any, indent: int, lines: list[str]) -> None:
    pad = "  " * indent
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict):
                if v:
                    lines.append(f"{pad}{_key(k)}:")
                    _emit(v, indent + 1, lines)
                else:
                    lines.append(f"{pad}{_key(k)}: {{}}")
            elif isinstance(v, list):
                if all(not isinstance(x, (dict, list)) for x in v):
                    lines.append(f"{pad}{_key(k)}: [{', '.join(_scalar(x) for x in v)}]")
                else:
                    lines.append(f"{pad}{_key(k)}:")
                    _emit(v, indent + 1, lines)
            else:
                lines.append(f"{pad}{_key(k)}: {_scalar(v)}")
    elif isinstance(obj, list):
        for v in obj:
            if isinstance(v, (dict, list)):
                sub: list[str] = []
                _emit(v, indent + 1, sub)
                lines.append(f"{pad}- {sub[0].lstrip()}")
                lines.extend(sub[1:])
            else:
                lines.append(f"{pad}- {_scalar(v)}")
    else:
        lines.append(pad + _scalar(obj))


def render_yaml(doc: dict, header: Sequence[str] = ()) -> str:
    lines = [f"# {h}" if h else "#" for h in header]
    _emit(doc, 0, lines)
    return "\n".join(lines) + "\n"


def compose_text(n_agents: int, scenario: Sequence[str] = (), run_id: str = DEFAULT_RUN_ID, clock: str = "lockstep",
                 deadline: Optional[float] = DEFAULT_DEADLINE_S, startup_timeout: Optional[float] = 120.0,
                 mavlink_udp: Optional[str] = None, argv: Optional[Sequence[str]] = None) -> str:
    """What ``swarm compose --agents N [flags]`` writes (``argv``: the flags, for the header)."""
    if argv is None:
        argv = ["--agents", str(int(n_agents)), *scenario]
    header = [
        f"Generated by `swarm compose {' '.join(argv)}`: edit the generator (swarm/compose.py), not this file.",
        "",
        "docker compose up --build       # router, sim, radio, agents, telemetry, mosquitto",
        "docker compose logs -f sim      # progress; results in the 'runs' volume under " + f"{RUNS_DIR}/{run_id}/nodes/",
        "mosquitto_sub -h 127.0.0.1 -t 'swarm/#' -v   # telemetry on the host's MQTT port",
        "swarm telemetry --mavlink-udp 127.0.0.1:14550 --run-id " + run_id
        + " --zenoh-mode client --connect tcp/127.0.0.1:7447   # a ground station on the host",
    ]
    doc = compose_spec(n_agents, scenario, run_id, clock, deadline, startup_timeout, mavlink_udp)
    return render_yaml(doc, header)


# --------------------------------------------------------------------------------------------
# the setup service


def write_run_dir(run_dir: Path, sc, run_id: str) -> None:
    """Write what the nodes of a compose run read (what the launcher writes before it starts
    them): ``scenario.json``, ``endpoints.json`` (run id, router) and ``keys/robot-K.key``.

    Existing keys are kept when all N are there (a re-run of ``setup`` while nodes hold them
    must not change them); otherwise fresh ones are made for every robot."""
    from .keystore import key_path, write_keys

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2) + "\n")
    endpoints = {"run_id": run_id, "mode": "client", "connect": [ROUTER_ENDPOINT]}
    (run_dir / "endpoints.json").write_text(json.dumps(endpoints, indent=2) + "\n")
    keys = run_dir / "keys"
    if not all(key_path(keys, r).is_file() for r in range(sc.n_agents)):
        write_keys(keys, sc.n_agents, overwrite=True)
