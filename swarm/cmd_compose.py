"""``swarm compose``: write a compose file that runs the distributed swarm in containers.

    swarm compose --agents 5 --preset small --difficulty 0.3 --seed 1 --out compose.yaml
    docker compose up --build

Services: a zenoh router (official ``eclipse/zenoh`` image), the sim, the radio, N agents,
telemetry and mosquitto (``eclipse-mosquitto``); the project's services are built from the
repository's ``Dockerfile`` and run the same commands as ``swarm run --runtime distributed``,
as zenoh clients of the router.  ``--init-run-dir DIR`` is what the compose ``setup`` service
runs: it writes the run's ``scenario.json`` / ``endpoints.json`` into DIR instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .args import add_scenario_args, positive_int

__all__ = ["register", "main"]


def register(sub: argparse._SubParsersAction) -> None:
    from .compose import DEFAULT_RUN_ID
    from .gcs import host_port_arg
    from .scenario import CODECS, PLANNERS

    p = sub.add_parser("compose", help="write a compose.yaml for the distributed swarm", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=positive_int, required=True, help="number of robots N (one agent service each)")
    p.add_argument("--out", default=None, metavar="FILE", help="where to write it (default: stdout)")
    p.add_argument("--run-id", default=DEFAULT_RUN_ID, help=f"zenoh run id of the compose run (default {DEFAULT_RUN_ID})")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--deadline", type=float, default=None, metavar="S",
                   help="lockstep per-tick deadline for setpoints, 0 = none (default: the launcher's 10)")
    p.add_argument("--startup-timeout", type=float, default=120.0, metavar="S",
                   help="how long the nodes wait for each other before tick 0, 0 = forever (default 120)")
    p.add_argument("--mavlink-udp", type=host_port_arg, default=None, metavar="HOST:PORT",
                   help="also forward the robots' MAVLink to a ground station from the telemetry service")
    p.add_argument("--init-run-dir", default=None, metavar="DIR", help=argparse.SUPPRESS)
    p.add_argument("--planner", choices=PLANNERS, default="utility")
    p.add_argument("--codec", choices=CODECS, default="lossless")
    p.add_argument("--max-steps", type=positive_int, default=None, help="tick limit (default: the preset's)")
    add_scenario_args(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from .cli import UsageError
    from .compose import DEFAULT_DEADLINE_S, DEFAULT_RUN_ID, compose_text, scenario_argv, write_run_dir
    from .keys import KeyExprError, check_run_id
    from .scenario import scenario_from_args

    try:
        check_run_id(args.run_id)
    except KeyExprError as exc:
        raise UsageError(str(exc)) from None
    for name in ("deadline", "startup_timeout"):
        v = getattr(args, name)
        if v is not None and not (v >= 0 and v != float("inf")):
            raise UsageError(f"--{name.replace('_', '-')} must be a number of seconds >= 0")
    sc = scenario_from_args(args)  # validates the scenario flags (one-line errors)
    if args.init_run_dir:
        from .keystore import KeyStoreError

        try:
            write_run_dir(Path(args.init_run_dir), sc, args.run_id)
        except (OSError, KeyStoreError) as exc:
            raise UsageError(f"cannot write the run files into {args.init_run_dir}: {exc}") from None
        print(f"swarm compose: wrote the run files of {args.run_id} into {args.init_run_dir}", file=sys.stderr)
        return 0
    scenario = scenario_argv(args)
    argv = ["--agents", str(args.agents), *scenario]
    if args.run_id != DEFAULT_RUN_ID:
        argv += ["--run-id", args.run_id]
    if args.clock != "lockstep":
        argv += ["--clock", args.clock]
    deadline = DEFAULT_DEADLINE_S
    if args.deadline is not None:
        argv += ["--deadline", f"{args.deadline:g}"]
        deadline = None if args.deadline == 0 else args.deadline
    if args.startup_timeout != 120.0:
        argv += ["--startup-timeout", f"{args.startup_timeout:g}"]
    startup = None if args.startup_timeout == 0 else args.startup_timeout
    if args.mavlink_udp:
        argv += ["--mavlink-udp", args.mavlink_udp]
    try:
        text = compose_text(args.agents, scenario, args.run_id, args.clock, deadline, startup, args.mavlink_udp, argv)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.out is None or args.out == "-":
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out} is a directory")
    out.write_text(text)
    print(f"swarm compose: {args.agents} agents -> {out}", file=sys.stderr)
    return 0
