"""``swarm compose``: write a compose file that runs the distributed swarm in containers.

    swarm compose --agents 5 --preset small --difficulty 0.3 --seed 1 --out compose.yaml
    docker compose up --build
    docker compose cp collector:/runs/compose ./compose     # metrics.json, coverage.png, animation.gif

Services: a zenoh router (``eclipse/zenoh``), a setup step, the sim, the radio, N agents,
telemetry, mosquitto (``eclipse-mosquitto``, with a generated login) and a collector that
writes what ``swarm run`` writes once the sim has finished.  The project's services run the
image built from the repository's ``Dockerfile`` with the same commands as
``swarm run --runtime distributed``.  Ports are published on 127.0.0.1 unless ``--public``.
``--map FILE`` must exist here; it is mounted read-only into the containers that read it.
``--spawn FILE`` is read and checked against the map here (one line, exit 2, when the robots
cannot start there) and mounted read-only into ``setup``, which writes the positions into the
run's ``scenario.json``.
``--secure`` is the launcher's ``--secure`` (peer topology, no router: see swarm/compose.py).
``--init-run-dir DIR`` is what the compose ``setup`` service runs: it writes the run's files
into DIR instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .args import add_scenario_args, argv_word, nonneg_int, positive_int

__all__ = ["register", "main"]


def register(sub: argparse._SubParsersAction) -> None:
    from .compose import DEFAULT_RUN_ID
    from .gcs import host_port_arg
    from .launcher import DEFAULT_AGENT_RESTARTS
    from .scenario import CODECS, PLANNERS

    p = sub.add_parser("compose", help="write a compose.yaml for the distributed swarm", description=__doc__)
    p.add_argument("--agents", type=positive_int, required=True, help="number of robots N (one agent service each)")
    p.add_argument("--out", default=None, metavar="FILE", help="where to write it (default: stdout)")
    p.add_argument("--run-id", default=DEFAULT_RUN_ID, help="zenoh run id of the compose run")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--deadline", type=float, default=None, metavar="S",
                   help="lockstep per-tick deadline for setpoints, 0 = none (default: the launcher's 10)")
    p.add_argument("--startup-timeout", type=float, default=120.0, metavar="S",
                   help="how long the nodes wait for each other before tick 0, 0 = forever")
    p.add_argument("--mavlink-udp", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="also forward the robots' MAVLink to a ground station from the telemetry service "
                        "(a loopback address is this machine: sent to host.docker.internal)")
    p.add_argument("--secure", action="store_true",
                   help="zenoh user/password + ACL as swarm run --secure (the sim and the radio listen, no router)")
    p.add_argument("--restart-agents", type=nonneg_int, default=DEFAULT_AGENT_RESTARTS, metavar="N",
                   help="restart a failed agent container with --resume, at most N times (0: never)")
    p.add_argument("--public", action="store_true",
                   help="publish the zenoh and MQTT ports on every interface (default: 127.0.0.1 only)")
    p.add_argument("--frame-every", type=nonneg_int, default=None,
                   help="ticks between animation frames (0: no animation; default as swarm run)")
    p.add_argument("--watch", type=nonneg_int, default=0, help="robot whose four maps the animation shows")
    p.add_argument("--init-run-dir", default=None, metavar="DIR", help=argparse.SUPPRESS)
    p.add_argument("--init-broker-dir", default=None, metavar="DIR", help=argparse.SUPPRESS)
    p.add_argument("--planner", choices=PLANNERS, default="utility")
    p.add_argument("--codec", choices=CODECS, default="lossless")
    p.add_argument("--max-steps", type=positive_int, default=None, help="tick limit (default: the preset's)")
    add_scenario_args(p)
    p.set_defaults(func=main)


def _check_map(path: str) -> None:
    """A missing or unreadable ``--map`` is one line here, not a traceback in a container."""
    from .errors import UsageError
    from .mapio import MapFileError, load_grid

    try:
        load_grid(path)
    except MapFileError as exc:
        raise UsageError(f"--map: {exc}") from None


def _map_source(path: str, out: Path | None) -> str:
    """A host file (map, start positions) as the compose file names it: relative to the file's
    folder when it lies below it (the checkout moves with it), else absolute."""
    src = Path(path).resolve()
    base = (out.resolve().parent if out is not None else Path.cwd().resolve())
    try:
        return "./" + src.relative_to(base).as_posix()
    except ValueError:
        return src.as_posix()


def _init(args: argparse.Namespace, sc) -> int:
    """The ``setup`` service: the run's files into ``--init-run-dir``, the broker's into
    ``--init-broker-dir`` (:func:`swarm.compose_setup.write_run_dir`)."""
    from .compose import ROUTER_ENDPOINT, ComposeOptions
    from .compose_setup import write_run_dir
    from .errors import UsageError
    from .keystore import KeyStoreError

    hub, radio_hub = ComposeOptions(sc.n_agents, run_id=args.run_id, secure=args.secure).hubs
    broker = Path(args.init_broker_dir) if args.init_broker_dir else None
    try:
        fresh = write_run_dir(Path(args.init_run_dir), sc, args.run_id, connect=[ROUTER_ENDPOINT], hub=hub,
                              radio_hub=radio_hub, secure=args.secure, broker_dir=broker)
    except (OSError, KeyStoreError) as exc:
        raise UsageError(f"cannot write the run files into {args.init_run_dir}: {exc}") from None
    note = "" if fresh else " (a run is in progress there: its node files were kept)"
    print(f"swarm compose: wrote the run files of {args.run_id} into {args.init_run_dir}{note}", file=sys.stderr)
    return 0


def main(args: argparse.Namespace) -> int:
    from .compose import (
        DEFAULT_RUN_ID,
        ComposeOptions,
        compose_text,
        map_target,
        mavlink_target,
        scenario_argv,
        spawn_target,
    )
    from .episode import frame_every_for
    from .errors import UsageError
    from .keys import KeyExprError, check_run_id
    from .launcher import DEFAULT_AGENT_RESTARTS
    from .nodes.timing import DEFAULT_DEADLINE_S
    from .scenario import check_spawn, scenario_from_args

    try:
        check_run_id(args.run_id)
    except KeyExprError as exc:
        raise UsageError(str(exc)) from None
    for name in ("deadline", "startup_timeout"):
        v = getattr(args, name)
        if v is not None and not (v >= 0 and v != float("inf")):
            raise UsageError(f"--{name.replace('_', '-')} must be a number of seconds >= 0")
    if args.map:
        _check_map(args.map)
    sc = scenario_from_args(args)  # validates the scenario flags (one-line errors)
    check_spawn(sc)
    if args.init_run_dir:
        return _init(args, sc)
    out = None if args.out in (None, "-") else Path(args.out)
    if out is not None and out.is_dir():
        raise UsageError(f"--out {out} is a directory")
    scenario = scenario_argv(args)
    argv = ["--agents", str(args.agents), *scenario]
    map_source = None
    if args.map:
        map_source = _map_source(args.map, out)
        i = scenario.index("--map")
        scenario[i + 1] = map_target(args.map)
    spawn_source = None
    if sc.spawn.mode == "given":
        spawn_source = _map_source(args.spawn, out)
        i = scenario.index("--spawn")
        scenario[i + 1] = spawn_target(args.spawn)
    flags: list[tuple[str, object, object]] = [
        ("--run-id", args.run_id, DEFAULT_RUN_ID), ("--clock", args.clock, "lockstep"),
        ("--deadline", args.deadline, None), ("--startup-timeout", args.startup_timeout, 120.0),
        ("--mavlink-udp", args.mavlink_udp, None), ("--restart-agents", args.restart_agents, DEFAULT_AGENT_RESTARTS),
        ("--frame-every", args.frame_every, None), ("--watch", args.watch, 0)]
    for name, value, default in flags:
        if value != default:
            argv += [name, argv_word(value)]
    argv += [f for f, on in (("--secure", args.secure), ("--public", args.public)) if on]
    deadline = DEFAULT_DEADLINE_S if args.deadline is None else (None if args.deadline == 0 else args.deadline)
    target, to_host = mavlink_target(args.mavlink_udp)
    if to_host and target != args.mavlink_udp:
        print(f"swarm compose: --mavlink-udp {args.mavlink_udp} is this machine: the telemetry container sends to "
              f"{target}", file=sys.stderr)
    try:
        opts = ComposeOptions(args.agents, tuple(scenario), args.run_id, args.clock, deadline,
                              None if args.startup_timeout == 0 else args.startup_timeout, args.mavlink_udp,
                              secure=args.secure, restart_agents=args.restart_agents, public=args.public,
                              frame_every=frame_every_for(args.frame_every, sc), watch=args.watch, map_source=map_source,
                              spawn_source=spawn_source)
        text = compose_text(opts, argv)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if out is None:
        sys.stdout.write(text)
        return 0
    out.write_text(text)
    print(f"swarm compose: {args.agents} agents -> {out}", file=sys.stderr)
    return 0

