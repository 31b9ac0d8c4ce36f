"""``swarm faults set|clear|show``: inject radio faults into a running distributed run.

    swarm faults set --loss 0.3 --run-dir runs/demo            # every link
    swarm faults set --latency 5 --link 0:1 --run-dir runs/demo # the directed link 0 -> 1
    swarm faults set --partition 0,1,2:3,4 --run-dir runs/demo  # two groups that cannot talk
    swarm faults set --down --link 2:3 --run-dir runs/demo      # link 2 -> 3 carries nothing
    swarm faults set --bandwidth 20000 --run-dir runs/demo      # airtime: bytes/s per transmitter
    swarm faults set --channel off --run-dir runs/demo          # bytes/s per receiver ('off': unlimited)
    swarm faults clear [--link A:B] --run-dir runs/demo
    swarm faults show --run-dir runs/demo

For a fault timeline that replays exactly (both runtimes, same tick every time), write a fault
file and pass ``swarm run --faults FILE.toml`` (:mod:`swarm.faultplan`).

Commands go to ``ctl/faults``; the radio applies them from the next tick and appends each
application to ``RUN_DIR/faults.jsonl``; ``show`` asks the radio's ``ctl/faults/state``.
The run is found through ``--run-dir`` (its ``endpoints.json``) or ``--run-id`` plus
``--connect ENDPOINT``.  A ``--secure`` run (``endpoints.json`` says so, or ``--secure``) is
joined with the ``launcher`` credential from ``--keys DIR`` (default ``RUN_DIR/keys``): the
only identity besides the services that may put on ``ctl/faults``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from pathlib import Path

from .args import bytes_rate_or_off, nonneg_int, probability
from .errors import UsageError

__all__ = ["register", "parse_link", "parse_partition", "send_fault", "query_faults"]


def parse_link(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a directed link A:B (robot ids), got {text!r}") from None
    if a < 0 or b < 0 or a == b:
        raise argparse.ArgumentTypeError(f"a link joins two different robots, got {text!r}")
    return a, b


def parse_partition(text: str) -> tuple[tuple[int, ...], ...]:
    """``"0,1,2:3,4"`` -> ((0, 1, 2), (3, 4)); ``""`` or ``"none"`` -> () (no partition)."""
    if text.strip() in ("", "none"):
        return ()
    groups = []
    seen: set[int] = set()
    for part in text.split(":"):
        try:
            g = tuple(int(x) for x in part.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected groups like 0,1,2:3,4, got {text!r}") from None
        if not g or min(g) < 0:
            raise argparse.ArgumentTypeError(f"empty group or negative id in {text!r}")
        if seen.intersection(g) or len(set(g)) != len(g):
            raise argparse.ArgumentTypeError(f"a robot is in two groups in {text!r}")
        seen.update(g)
        groups.append(g)
    return tuple(groups)


def _sigma(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a noise sigma >= 0, got {text!r}") from None
    if not (v >= 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite noise sigma >= 0, got {text!r}")
    return v


def _where_args(p: argparse.ArgumentParser) -> None:
    from .transport import add_transport_args

    p.add_argument("--run-dir", default=None, metavar="DIR", help="the run's directory (reads DIR/endpoints.json)")
    p.add_argument("--run-id", default=None, help="the run id (with --connect, instead of --run-dir)")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S", help="how long to look for the radio")
    p.add_argument("--secure", action="store_true",
                   help="the run uses zenoh authentication (implied when DIR/endpoints.json says secure)")
    p.add_argument("--keys", default=None, metavar="DIR",
                   help="the run's key directory for --secure (default RUN_DIR/keys)")
    add_transport_args(p)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("faults", help="inject radio faults into a running distributed run", description=__doc__)
    fs = p.add_subparsers(dest="faults_command", required=True, metavar="{set,clear,show}")
    s = fs.add_parser("set", help="change loss / noise / latency / link state / partition")
    s.add_argument("--loss", type=probability, default=None, help="loss probability per message and link")
    s.add_argument("--noise", type=_sigma, default=None, help="Gaussian sigma on latent payloads")
    s.add_argument("--latency", type=nonneg_int, default=None, help="extra latency (ticks)")
    s.add_argument("--bandwidth", type=bytes_rate_or_off, default=None, metavar="B|off",
                   help="airtime budget of every transmitter (bytes/s; 'off': unlimited)")
    s.add_argument("--channel", type=bytes_rate_or_off, default=None, metavar="C|off",
                   help="capacity around every receiver, shared by its range (bytes/s; 'off': unlimited)")
    s.add_argument("--link", type=parse_link, default=None, metavar="A:B", help="only the directed link A -> B")
    s.add_argument("--partition", type=parse_partition, default=None, metavar="G1:G2",
                   help="groups of robot ids, e.g. 0,1,2:3,4 ('none' removes the partition)")
    updown = s.add_mutually_exclusive_group()
    updown.add_argument("--down", dest="down", action="store_const", const=True, default=None,
                        help="the link (or every link) carries nothing")
    updown.add_argument("--up", dest="down", action="store_const", const=False, help="undo --down")
    _where_args(s)
    s.set_defaults(func=main)
    c = fs.add_parser("clear", help="back to the configured radio (or clear one link's overrides)")
    c.add_argument("--link", type=parse_link, default=None, metavar="A:B")
    _where_args(c)
    c.set_defaults(func=main)
    w = fs.add_parser("show", help="print the faults the radio applies now")
    _where_args(w)
    w.set_defaults(func=main)


def _locate(args: argparse.Namespace):
    from .keys import Keys
    from .transport import settings_from

    connect = list(args.connect or [])
    run_id = args.run_id
    run_mode = None
    if args.run_dir:
        path = Path(args.run_dir) / "endpoints.json"
        try:
            ep = json.loads(path.read_text())
        except (OSError, ValueError):
            raise UsageError(f"{path} is missing or unreadable: is a distributed run going on in {args.run_dir}?") from None
        run_id = run_id or ep.get("run_id")
        connect = connect or list(ep.get("connect") or [])
        run_mode = ep.get("mode")
    if not run_id or not connect:
        raise UsageError("say which run: --run-dir DIR, or --run-id ID with --connect ENDPOINT")
    try:
        keys = Keys(run_id)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    mode = args.zenoh_mode or ("client" if run_mode == "client" else "peer")  # a routed run: join as a client
    return keys, settings_from(args, connect=tuple(connect), mode=mode,
                               listen=() if mode == "client" else (args.listen or None))


def query_faults(session, keys, timeout: float = 2.0) -> dict | None:
    """The radio's current faults (``ctl/faults/state``), or None when no radio answers."""
    for reply in session.get(keys.faults_state, timeout=timeout):
        try:
            return json.loads(reply.ok.payload.to_bytes())
        except Exception:  # an error reply or not JSON
            continue
    return None


async def send_fault(session, keys, cmd, timeout: float = 10.0) -> dict | None:
    """Publish ``cmd`` once the radio subscribes; returns the radio's state once it holds it."""
    from .transport import Bridge
    from .wire.control import encode_control

    with Bridge(session) as bridge:
        if not await bridge.wait_subscribers([keys.faults], timeout=timeout):
            return None
        bridge.put(keys.faults, encode_control(cmd))
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            state = await asyncio.get_running_loop().run_in_executor(None, query_faults, session, keys, 1.0)
            if state is not None:
                seqs = {p.get("seq") for p in state.get("pending", [])}
                if cmd.seq in seqs or (state.get("last_seq") is not None and state["last_seq"] >= cmd.seq):
                    return state
            await asyncio.sleep(0.05)
    return None


def _secured(args: argparse.Namespace, settings):
    """``settings``, or for a secure run a zenoh config with the ``launcher`` credential."""
    ep = {}
    if args.run_dir:
        try:
            ep = json.loads((Path(args.run_dir) / "endpoints.json").read_text())
        except (OSError, ValueError):
            ep = {}
    if not (args.secure or ep.get("secure")):
        return settings
    keys_dir = args.keys or (Path(args.run_dir) / "keys" if args.run_dir else None)
    from .acl import outside_connector

    return outside_connector(settings, keys_dir, "launcher",
                             "--secure with --run-id needs --keys DIR (the run's key directory)")


def main(args: argparse.Namespace) -> int:
    from .transport import TransportError, open_session
    from .wire.control import FaultCommand
    from .wire.rejects import WireError

    keys, settings = _locate(args)
    settings = _secured(args, settings)
    op = args.faults_command
    cmd = None
    if op == "set":
        if all(getattr(args, a) is None for a in ("loss", "noise", "latency", "partition", "down", "bandwidth", "channel")):
            raise UsageError("faults set changes nothing: give --loss, --noise, --latency, --partition, --down/--up, "
                             "--bandwidth or --channel")
        if args.partition is not None and args.link is not None:
            raise UsageError("--partition is for the whole team, not one --link")
        if (args.bandwidth is not None or args.channel is not None) and args.link is not None:
            raise UsageError("--bandwidth and --channel are limits per robot, not per --link")
        cmd = FaultCommand(op="set", loss=args.loss, noise=args.noise, latency=args.latency, down=args.down,
                           link=args.link, partition=args.partition, seq=time.time_ns() // 1000,
                           bandwidth=args.bandwidth, channel=args.channel)
    elif op == "clear":
        cmd = FaultCommand(op="clear", link=args.link, seq=time.time_ns() // 1000)
    try:
        with open_session(settings) as session:
            if cmd is None:
                state = query_faults(session, keys, timeout=args.timeout)
                if state is None:
                    raise UsageError(f"no radio answered on {keys.faults_state} within {args.timeout:g} s")
                print(json.dumps(state, indent=2))
                return 0
            try:
                state = asyncio.run(send_fault(session, keys, cmd, timeout=args.timeout))
            except WireError as exc:
                raise UsageError(f"bad fault command: {exc}") from None
    except TransportError as exc:
        raise UsageError(str(exc)) from None
    if state is None:
        raise UsageError(f"no radio took the command on {keys.faults} within {args.timeout:g} s")
    print(f"faults {op} (seq {cmd.seq}) taken by the radio at tick {state.get('tick')}; applied from the next tick")
    print(json.dumps({k: v for k, v in state.items() if k not in ("pending",)}, indent=2))
    return 0
