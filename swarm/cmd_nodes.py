"""``swarm sim``, ``swarm radio``, ``swarm agent --id K``: the processes of the distributed runtime;
``swarm router``: a zenoh router for client-mode runs across hosts, for machines without ``zenohd``.

Each reads ``RUN_DIR/scenario.json`` (every process builds the same scenario), the run id
(``--run-id``, default from ``RUN_DIR/endpoints.json``) and the zenoh flags.  ``swarm run
--runtime distributed`` starts them for you; start one by hand to debug it (``--hold K``
prints the exact command).  See ``docs/distributed.md``.
"""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

from .args import nonneg_int
from .nodes.timing import DEFAULT_SIM_GRACE_S

__all__ = ["register"]


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: need a finite number of seconds >= 0")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    from .nodes.common import add_node_args

    p = sub.add_parser("sim", help="distributed runtime: the world and the clock (zenoh hub)",
                       description="The world and the clock: senses, waits for setpoints, integrates.")
    add_node_args(p)
    p.add_argument("--keys", default=None, metavar="DIR", help="signing keys of every robot (default RUN_DIR/keys)")
    p.add_argument("--frame-every", type=nonneg_int, default=0, help="ticks between animation snapshots (0: none)")
    p.add_argument("--checkpoint-every", type=nonneg_int, default=10, metavar="T", dest="sim_checkpoint_every",
                   help="ticks between sim checkpoints RUN_DIR/nodes/sim.ckpt (default 10 = 1 s at dt 0.1 s; 0: none)")
    p.add_argument("--resume", action="store_true", dest="sim_resume",
                   help="restart: continue this run from RUN_DIR/nodes/sim.ckpt (one of another run is refused)")
    p.set_defaults(func=_main_sim)

    p = sub.add_parser("radio", help="distributed runtime: the radio medium",
                       description="The radio medium: range, loss, latency, noise, partitions per link.")
    add_node_args(p)
    p.add_argument("--keys", default=None, metavar="DIR",
                   help="the run's key directory, for --secure credentials (default RUN_DIR/keys)")
    _add_sim_grace(p)
    p.set_defaults(func=_main_radio)

    p = sub.add_parser("agent", help="distributed runtime: one robot (mind + controller)",
                       description="One robot: its mind and controller, talking MAVLink to the sim.")
    p.add_argument("--id", type=nonneg_int, required=True, dest="robot", help="robot id K (0..N-1)")
    add_node_args(p)
    p.add_argument("--keys", default=None, metavar="DIR", help="directory of robot-K.key (default RUN_DIR/keys)")
    p.add_argument("--record", action="store_true",
                   help="record this robot's inputs per tick to RUN_DIR/nodes/agent-K.rec (replay offline)")
    p.add_argument("--snapshot-every", type=nonneg_int, default=0, help="ticks between map snapshots (animation)")
    p.add_argument("--checkpoint-every", type=nonneg_int, default=10, metavar="T",
                   help="ticks between checkpoints RUN_DIR/nodes/agent-K.ckpt (default 10 = 1 s at dt 0.1 s; 0: none)")
    p.add_argument("--resume", action="store_true",
                   help="restart: continue from this robot's checkpoint of this run (a fresh mind if it has none "
                        "yet; one of another run or robot is refused) and rejoin at the current tick")
    p.add_argument("--watch-downlink", action="store_true",
                   help="also subscribe to this robot's MAVLink downlink and count what it validates (the robot's "
                        "state comes in its sensor frame; the downlink is for ground stations)")
    _add_sim_grace(p)
    p.set_defaults(func=_main_agent)

    p = sub.add_parser("router", help="a zenoh router for --zenoh-mode client runs (no zenohd needed)",
                       description="A zenoh router: every process of a client-mode run (--zenoh-mode client "
                                   "--connect ENDPOINT) meets the others through it.  Runs until SIGINT/SIGTERM.")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default tcp/0.0.0.0:7447)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="a zenoh JSON5 config file to start from")
    p.add_argument("--ready-file", default=None, metavar="PATH",
                   help="write this file once the router listens (for scripts that must wait for it)")
    p.set_defaults(func=_main_router)


def _add_sim_grace(p: argparse.ArgumentParser) -> None:
    """``--sim-grace S`` of the radio and the agents (what they do when the sim vanishes)."""
    p.add_argument("--sim-grace", type=_seconds, default=DEFAULT_SIM_GRACE_S, metavar="S",
                   help=f"seconds to wait for a vanished sim to come back (swarm sim --resume) before stopping with "
                        f"status sim_lost (default {DEFAULT_SIM_GRACE_S:g}; 0: stop at once)")


def _run(coro, name: str = "node") -> int:
    """Run a node; with ``SWARM_PROFILE=DIR`` in the environment, under cProfile (DIR/<name>.prof).

    The profile counts the main thread's CPU time, not wall time: two dozen nodes share a few
    cores, so wall time would charge each function for the time other processes ran."""
    import os

    prof_dir = os.environ.get("SWARM_PROFILE", "")
    profiler = None
    if prof_dir:
        import cProfile
        import time

        profiler = cProfile.Profile(time.thread_time)
        profiler.enable()
    try:
        return int(asyncio.run(coro) or 0)
    except KeyboardInterrupt:  # pragma: no cover - the node handles SIGINT itself
        return 130
    finally:
        if profiler is not None:
            profiler.disable()
            Path(prof_dir).mkdir(parents=True, exist_ok=True)
            profiler.dump_stats(str(Path(prof_dir) / f"{name}.prof"))


def _main_sim(args: argparse.Namespace) -> int:
    from .nodes.common import options_from, setup_logging
    from .nodes.sim_node import run_sim

    opts = options_from(args, role="sim")
    log = setup_logging("sim", args.verbose)
    return _run(run_sim(opts, Path(args.keys) if args.keys else None, frame_every=args.frame_every, log=log,
                        checkpoint_every=args.sim_checkpoint_every, resume=args.sim_resume), "sim")


def _main_radio(args: argparse.Namespace) -> int:
    from .nodes.common import options_from, setup_logging
    from .nodes.radio_node import run_radio

    opts = options_from(args, role="radio")
    log = setup_logging("radio", args.verbose)
    return _run(run_radio(opts, log=log, sim_grace=args.sim_grace), "radio")


def _main_agent(args: argparse.Namespace) -> int:
    from .nodes.agent_node import run_agent
    from .nodes.common import options_from, setup_logging

    opts = options_from(args, dial_only=True, role="agent", robot=args.robot)
    log = setup_logging(f"agent{args.robot}", args.verbose)
    return _run(run_agent(opts, args.robot, Path(args.keys) if args.keys else None, record=args.record,
                          snapshot_every=args.snapshot_every, log=log, checkpoint_every=args.checkpoint_every,
                          resume=args.resume, sim_grace=args.sim_grace, watch_downlink=args.watch_downlink),
                f"agent-{args.robot}")


ROUTER_DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def _main_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .errors import UsageError
    from .transport import TransportError, TransportSettings, open_session

    try:
        settings = TransportSettings(mode="router", listen=tuple(args.listen or (ROUTER_DEFAULT_LISTEN,)),
                                     config_file=args.zenoh_config, multicast_scouting=False)
    except TransportError as exc:
        raise UsageError(str(exc)) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with open_session(settings):
            print(f"swarm router: listening on {', '.join(settings.listen or ())} (Ctrl-C to stop)", flush=True)
            if args.ready_file:
                Path(args.ready_file).write_text("ready\n")
            stop.wait()
    except TransportError as exc:
        raise UsageError(str(exc)) from None
    print("swarm router: stopped", flush=True)
    return 0
