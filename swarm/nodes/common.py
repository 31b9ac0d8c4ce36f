"""What every node shares: options, the run directory, one merged inbox, stop handling."""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from ..errors import UsageError
from ..keys import Keys
from ..scenario import Scenario
from ..transport import (
    AliveEvent,
    Bridge,
    Inbox,
    Received,
    TransportSettings,
    add_transport_args,
    direct_callback,
    open_session,
    settings_from,
)
from .timing import DEFAULT_DEADLINE_S

__all__ = [
    "CLOCKS", "STOP", "NodeOptions", "add_node_args", "options_from", "load_scenario",
    "results_dir", "write_json", "read_json", "json_default", "thread_cpu", "MergedInbox", "NodeShell", "setup_logging",
        "grid_shape", "node_config",
    "NodeSecurity", "security_from",
]

CLOCKS = ("lockstep", "realtime")


class _Stop:
    def __repr__(self) -> str:
        return "STOP"


STOP = _Stop()
"""Pushed into a node's inbox on SIGTERM / SIGINT or when its supervisor died."""


@dataclass(frozen=True)
class NodeOptions:
    run_dir: Path
    run_id: str
    clock: str
    deadline: float | None  # None: wait forever
    supervised: bool
    transport: TransportSettings
    startup_timeout: float | None
    security: NodeSecurity | None = None  # --secure: zenoh usrpwd + ACL (swarm.acl)


@dataclass(frozen=True)
class NodeSecurity:
    """What ``--secure`` gives one node process (see :mod:`swarm.acl`): its role (``sim`` and
    ``radio`` listen and hold the dictionary and the ACL; ``agent`` only dials, with robot
    ``robot``'s credential), the keys directory the credentials derive from, the run id and
    team size the ACL is built for."""

    role: str
    keys_dir: Path
    run_id: str
    n_robots: int
    robot: int | None = None


def security_from(args: argparse.Namespace, run_dir: Path, run_id: str, role: str | None,
                  robot: int | None = None) -> NodeSecurity | None:
    """The :class:`NodeSecurity` of ``--secure`` (None without it); the credential is loaded
    here once, so a missing key or service secret is one usage error, not a traceback."""
    from ..acl import LISTENER_ROLES, ensure_service_secret, load_credential
    from ..keystore import KeyStoreError

    if not getattr(args, "secure", False):
        return None
    if role is None:
        raise UsageError("--secure: this command does not say which node it is (options_from(..., role=...))")
    from ..transport import settings_from

    if settings_from(args).mode == "client":
        raise UsageError("--secure works in peer mode only (in client mode the router would have to hold the ACL)")
    keys_dir = Path(getattr(args, "keys", None) or Path(run_dir) / "keys")
    try:
        n = load_scenario(run_dir).n_agents
        if role in LISTENER_ROLES:
            ensure_service_secret(keys_dir)  # the launcher made it; by hand the first listener does
        load_credential(keys_dir, role, robot)
    except (KeyStoreError, OSError, ValueError) as exc:
        raise UsageError(f"--secure: no credential for {role if robot is None else f'robot {robot}'}: {exc}") from None
    return NodeSecurity(role=role, keys_dir=keys_dir, run_id=run_id, n_robots=n, robot=robot)


def add_node_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-dir", required=True, metavar="DIR", help="run directory holding scenario.json")
    p.add_argument("--run-id", default=None, help="zenoh run id (default: the one in DIR/endpoints.json)")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep",
                   help="lockstep: wait for every live robot each tick; realtime: dt of wall time per tick")
    p.add_argument("--deadline", type=float, default=DEFAULT_DEADLINE_S, metavar="S",
                   help=f"lockstep per-tick deadline in seconds, 0 = wait forever (default {DEFAULT_DEADLINE_S:g})")
    p.add_argument("--startup-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the other processes before tick 0 (0 = forever)")
    p.add_argument("--supervised", action="store_true", help="exit when the parent process (the launcher) dies")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--secure", action="store_true",
                   help="zenoh user/password authentication and access control (swarm.acl) with the "
                        "credentials derived from the keys in --keys / RUN_DIR/keys")
    add_transport_args(p)


def options_from(args: argparse.Namespace, dial_only: bool = False, role: str | None = None,
                 robot: int | None = None) -> NodeOptions:
    """``dial_only`` (agents): listen on nothing unless ``--listen`` / ``SWARM_ZENOH_LISTEN``
    says otherwise, so nobody can open a link to a robot's process (it dials the sim, the radio
    and any ``--connect`` extra itself).  ``role`` (``sim``, ``radio``, ``agent`` with
    ``robot``): whose credential ``--secure`` uses."""
    run_dir = Path(args.run_dir)
    if not (run_dir / "scenario.json").is_file():
        raise UsageError(f"{run_dir}/scenario.json does not exist (the launcher writes it; see swarm run --help)")
    run_id = args.run_id
    if run_id is None:
        ep = read_json(run_dir / "endpoints.json")
        if not ep or "run_id" not in ep:
            raise UsageError(f"no --run-id given and {run_dir}/endpoints.json names none")
        run_id = ep["run_id"]
    Keys(run_id)  # validates
    if args.deadline < 0 or args.startup_timeout < 0:
        raise UsageError("--deadline and --startup-timeout must be >= 0")
    return NodeOptions(
        run_dir=run_dir, run_id=run_id, clock=args.clock,
        deadline=None if args.deadline == 0 else float(args.deadline),
        supervised=bool(args.supervised),
        transport=_transport(args, dial_only),
        startup_timeout=None if args.startup_timeout == 0 else float(args.startup_timeout),
        security=security_from(args, run_dir, run_id, role, robot),
    )


def _transport(args: argparse.Namespace, dial_only: bool) -> TransportSettings:
    settings = settings_from(args)
    if dial_only and settings.listen is None and settings.mode in (None, "peer") and not settings.config_file:
        settings = settings_from(args, listen=())
    return settings


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")
    return logging.getLogger(f"swarm.{name}")


def load_scenario(run_dir: Path) -> Scenario:
    return Scenario.from_file(Path(run_dir) / "scenario.json")


def grid_shape(sc: Scenario) -> tuple[int, int]:
    """(H, W) of the run's map, without looking at it when it is generated (agents never see
    the ground truth; a user map file is read for its shape only)."""
    if sc.map_path:
        from ..scenario import build_grid

        return tuple(build_grid(sc).shape)
    size = sc.preset.world.size
    return (size, size)


def results_dir(run_dir: Path) -> Path:
    d = Path(run_dir) / "nodes"
    d.mkdir(parents=True, exist_ok=True)
    return d


def write_json(path: Path, obj: Any) -> None:
    """Write atomically (a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=json_default) + "\n")
    os.replace(tmp, path)


def json_default(o: Any) -> Any:
    """``json.dumps`` default for numpy scalars and arrays (anything else: its str)."""
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def thread_cpu() -> dict[str, float]:
    """CPU seconds (user + system) per thread name of this process (Linux; {} elsewhere):
    shows how much of a node's CPU goes to its Python thread and how much to zenoh's."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/stat") as fh:
                text = fh.read()
        except OSError:
            continue
        name = text[text.index("(") + 1: text.rindex(")")]
        fields = text[text.rindex(")") + 2:].split()
        out[name] = round(out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick, 3)
    return out


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def node_config(settings: TransportSettings, security: NodeSecurity | None = None):
    """The zenoh config of a node: the transport settings with gossip off (unless a config file
    is given).  The run's links are explicit (agents connect to the sim and the radio, the radio
    to the sim): gossip would add links on its own, and two peers dialling each other at once
    get one of the two links closed, losing what was in flight on it.

    With ``security`` (``--secure``): :func:`swarm.acl.secure_config` on top (the sim and the
    radio: credential, dictionary, ACL; an agent: its robot's credential and no listener), and
    gossip off even with a config file (gossip would open links the ACL was not planned for)."""
    from ..transport import build_config

    cfg = build_config(settings)
    if not settings.config_file or security is not None:
        cfg.insert_json5("scouting/gossip/enabled", "false")
    if security is not None:
        from ..acl import secure_config

        secure_config(cfg, security.keys_dir, security.run_id, security.n_robots, security.role, security.robot)
    return cfg


class MergedInbox(Inbox):
    """One :class:`~swarm.transport.Inbox` fed by several subscriptions (data and liveliness),
    so a node's loop awaits one queue and handles everything in arrival order."""

    def __init__(self, bridge: Bridge, name: str = "") -> None:
        super().__init__(bridge.loop, 0, name)
        self.session = bridge.session
        self._subs: list[Any] = []

    def add(self, key_expr: str) -> None:
        push = self._push
        put_kind = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            push(Received(str(sample.key_expr), sample.payload.to_bytes(), "put" if sample.kind == put_kind else "delete"))

        self._subs.append(self.session.declare_subscriber(key_expr, direct_callback(on_sample)))

    def add_alive(self, key_expr: str, history: bool = True) -> None:
        push = self._push
        put_kind = zenoh.SampleKind.PUT

        def on_change(sample: zenoh.Sample) -> None:
            push(AliveEvent(str(sample.key_expr), sample.kind == put_kind))

        self._subs.append(self.session.liveliness().declare_subscriber(key_expr, on_change, history=history))

    def inject(self, item: Any) -> None:
        """Put ``item`` into the queue from the loop's thread (e.g. :data:`STOP`)."""
        self.queue.put_nowait(item)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # session already closed
                pass
        self._subs.clear()
        super().close()


class NodeShell:
    """The asyncio side of a node: session, bridge, merged inbox, signals, supervisor watch.

    Use ``async with NodeShell(opts, role) as shell:``; ``await shell.next(timeout)`` returns
    the next inbox item, ``None`` on timeout, or :data:`STOP`.
    """

    def __init__(self, opts: NodeOptions, name: str, log: logging.Logger) -> None:
        self.opts = opts
        self.name = name
        self.log = log
        self.keys = Keys(opts.run_id)
        self.stopping = False
        self.bytes_out = 0
        self.msgs_out = 0

    async def __aenter__(self) -> NodeShell:
        loop = asyncio.get_running_loop()
        self._session_cm = open_session(node_config(self.opts.transport, self.opts.security))
        self.session = self._session_cm.__enter__()
        # express=False lets zenoh batch what a node puts on one link in one tick (a sensor frame and
        # the MAVLink stream of a robot; the radio's bundles): measured 15-20 % more lockstep ticks/s
        # for N = 20 than express=True.  A batch goes out when the link's transmit task runs;
        # zenoh holds messages back for batching only under back-pressure (its 1 ms time limit).
        self.bridge = Bridge(self.session, loop, express=False)
        self.inbox = MergedInbox(self.bridge, self.name)
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, self._on_signal, sig)
            except (NotImplementedError, RuntimeError):  # not the main thread
                pass
        self._watch = None
        if self.opts.supervised:
            # the launcher says who it is (it may be gone already, before this process got here)
            parent = int(os.environ.get("SWARM_SUPERVISOR_PID") or os.getppid())
            self._watch = loop.create_task(self._watch_parent(parent))
        # what start-up made (modules, the scenario, the mind) lives as long as the node: frozen,
        # the cyclic collector stops re-scanning it at every full collection during the run
        gc.freeze()
        return self

    def _on_signal(self, sig: int) -> None:
        self.log.info("got signal %d: stopping", sig)
        self.stopping = True
        self.inbox.inject(STOP)

    async def _watch_parent(self, parent: int) -> None:
        while True:
            if os.getppid() != parent:
                self.log.warning("the launcher (pid %d) is gone: stopping", parent)
                self.stopping = True
                self.inbox.inject(STOP)
                return
            await asyncio.sleep(0.5)

    async def __aexit__(self, *exc: Any) -> None:
        if self._watch is not None:
            self._watch.cancel()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError):
                pass
        self.inbox.close()
        self.bridge.close()
        self._session_cm.__exit__(None, None, None)

    def put(self, key: str, payload: bytes) -> None:
        """Publish (counting messages and payload bytes this node put on the wire)."""
        self.bytes_out += len(payload)
        self.msgs_out += 1
        self.bridge.put(key, payload)

    async def next(self, timeout: float | None) -> Any:
        """Next item (fast path without a timer when one is queued), None on timeout."""
        try:
            return self.inbox.get_nowait()
        except asyncio.QueueEmpty:
            pass
        if timeout is None:
            return await self.inbox.get()
        if timeout <= 0:
            return None
        try:
            async with asyncio.timeout(timeout):  # a timer on this task (wait_for makes a task per call)
                return await self.inbox.get()
        except TimeoutError:
            return None

    async def wait_subscribers_forever(self, keys: list[str], what: str, timeout: float | None) -> bool:
        """Wait for subscribers of ``keys`` (logging every few seconds); False on timeout/stop."""
        start = time.monotonic()
        while True:
            if await self.bridge.wait_subscribers(keys, timeout=2.0):
                return True
            if self.stopping:
                return False
            waited = time.monotonic() - start
            if timeout is not None and waited >= timeout:
                return False
            self.log.info("still waiting for %s (%.0f s)", what, waited)
