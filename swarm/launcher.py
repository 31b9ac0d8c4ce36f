"""``swarm run --runtime distributed``: start the sim, the radio and N agents as OS processes,
supervise them, show progress, stop them cleanly, and assemble the run's outputs.

Each process is ``python -m swarm.cli {sim|radio|agent --id K} --run-dir DIR --run-id ID ...``
(:func:`node_commands`; ``compose.yaml`` uses the same commands), in its own process group,
with its log in ``DIR/logs/<name>.log``.  The sim and the radio listen on fixed loopback ports
(``DIR/endpoints.json``); the radio dials the sim, every agent dials both and listens on
nothing (zenoh peers do not forward for each other, and gossip is off in the nodes: every link
is explicit).  ``--connect ENDPOINT`` is passed to every process too, so an outside zenoh
client (a watcher that listens there, a router) can join the run.

``--secure`` (peer mode only): the launcher writes the service secret and the zenoh usrpwd
dictionary into ``DIR/keys`` and every node gets ``--secure`` (its own credential; the sim and
the radio hold the ACL; see :mod:`swarm.acl` and docs/distributed.md, "Security").

``--hold K`` starts everything but robot K and prints the exact command to start it by hand
(e.g. under a debugger; also in ``DIR/hold.json``): the world waits for it before tick 0 and,
unless ``--deadline`` is given, at every tick.

``--restart-agents [N]`` (:class:`AgentRestarter`): an agent that crashes after tick 0 is
started again with ``--resume`` (maps from its last checkpoint), at most N times per robot;
each restart is logged and listed in ``DIR/restarts.json``.  Without it a crashed robot stays
lost and the run goes on.

``--faults FILE`` (:mod:`swarm.faultplan`): the radio applies the radio events on their ticks;
the process events (``kill``, ``pause``, ``restart_after``, ``resume_after``) are applied here
(:class:`PlanProcesses`) as soon as the sim's progress reports their tick: SIGKILL or SIGSTOP of
the process group, a restart with the same command (agents and the sim with ``--resume``), SIGCONT.
A planned exit is neither reported as a crash nor restarted by ``--restart-agents``.  Every event
as it landed goes into ``DIR/faults_timeline.jsonl`` and ``metrics["faults_timeline"]``.

Ctrl-C or the end: SIGTERM to every process group (each node writes what it has), SIGKILL
after ``--grace`` seconds, and every exit code into ``DIR/processes.json``.  The outputs are
those of the embedded run, built from the nodes' files by :func:`swarm.collect.collect_results`
(``swarm collect --run-dir DIR`` writes the same ones without a launcher, e.g. after a compose run).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import secrets
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from .args import argv_word
from .collect import CollectError, collect_results, run_facts
from .errors import UsageError
from .scenario import Scenario

__all__ = ["add_distributed_args", "run_distributed", "node_commands", "distributed_options", "collect_results",
           "ProcessGroup", "DistributedRunError", "AgentRestarter", "DEFAULT_AGENT_RESTARTS"]

log = logging.getLogger("swarm.launcher")


NODE_ZENOH_RUNTIME = ("(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app), "
                      "app: (worker_threads: 1))")
"""zenoh's thread pools of a node process (``ZENOH_RUNTIME``, unless set): every pool handed over to
one worker thread.  With N + 2 processes on a few cores this saves ~10-15 % CPU per tick
(fewer threads to wake per message); a node does little work on zenoh's threads."""


DEFAULT_AGENT_RESTARTS = 3
"""``--restart-agents`` without a number: restarts per robot before it is left lost."""


class DistributedRunError(RuntimeError):
    """The distributed run could not complete (a process failed, a timeout)."""


def add_distributed_args(p: argparse.ArgumentParser) -> None:
    from .args import nonneg_int
    from .nodes.common import CLOCKS
    from .transport import add_transport_args

    g = p.add_argument_group("distributed runtime (--runtime distributed)")
    g.add_argument("--clock", choices=CLOCKS, default="lockstep",
                   help="lockstep (bit-for-bit the embedded run) or realtime (dt of wall time per tick)")
    g.add_argument("--deadline", type=float, default=None, metavar="S",
                   help="lockstep per-tick deadline for setpoints, 0 = none (default 10; none with --hold)")
    g.add_argument("--hold", type=int, default=None, metavar="K",
                   help="start everything but robot K and print the command to start it by hand")
    g.add_argument("--run-id", default=None, help="zenoh run id (default: random)")
    g.add_argument("--record", action="store_true", help="every agent records its inputs (DIR/nodes/agent-K.rec)")
    g.add_argument("--grace", type=float, default=5.0, metavar="S", help="SIGTERM -> SIGKILL grace period")
    g.add_argument("--run-timeout", type=float, default=None, metavar="S", help="give up after S seconds of wall time")
    g.add_argument("--startup-timeout", type=float, default=120.0, metavar="S",
                   help="how long the nodes wait for each other before tick 0")
    g.add_argument("--restart-agents", type=nonneg_int, nargs="?", const=DEFAULT_AGENT_RESTARTS, default=0, metavar="N",
                   help=f"restart a crashed agent (non-zero exit or signal, after tick 0) with --resume, at most N "
                        f"times per robot (default N {DEFAULT_AGENT_RESTARTS}): it restores its maps from its last "
                        f"checkpoint (every 10 ticks) and rejoins; each restart is logged and listed in "
                        f"DIR/restarts.json. Without it a crashed robot stays lost and the run goes on")
    g.add_argument("--secure", action="store_true",
                   help="zenoh user/password authentication + access control (swarm.acl): robot K may publish "
                        "only its own keys; peer mode only (see docs/distributed.md, Security)")
    add_transport_args(p)
    try:  # --mqtt / --mavlink-udp: the launcher also starts `swarm telemetry`
        from .telemetry.launch import add_telemetry_run_args
    except ImportError:  # pragma: no cover - telemetry not in this checkout
        return
    add_telemetry_run_args(p)


def distributed_options(**kw) -> argparse.Namespace:
    """The options of :func:`add_distributed_args` with their defaults (for tests, benches)."""
    base = dict(clock="lockstep", deadline=None, hold=None, run_id=None, record=False, grace=5.0, run_timeout=None,
                startup_timeout=120.0, zenoh_mode=None, connect=None, listen=None, zenoh_config=None, watch=0,
                progress=False, secure=False, restart_agents=0, mcap=None, mcap_map_every=10)
    unknown = set(kw) - set(base)
    if unknown:
        raise TypeError(f"unknown options {sorted(unknown)}")
    base.update(kw)
    return argparse.Namespace(**base)


def node_commands(run_dir: Path, run_id: str, n_agents: int, hub: str | None, connect=(), *, mode: str | None = None,
                  radio_hub: str | None = None, clock: str = "lockstep", deadline: float | None = None,
                  startup_timeout: float | None = 120.0, record: bool = False, frame_every: int = 0, watch: int = 0,
                  supervised: bool = True, python: str | None = None, map_every: int = 0,
                  zenoh_config: str | None = None, secure: bool = False) -> dict[str, list[str]]:
    """The command of every process of a run: ``{"sim": [...], "radio": [...], "agent-0": [...], ...}``.

    ``hub``: the endpoint the sim listens on; ``radio_hub``: the one the radio listens on.  The
    radio connects to the sim, every agent to both (explicit links, no gossip).  ``connect``:
    more endpoints every process connects to (a router, an outside watcher).  In client mode
    (``hub`` None) every process connects to ``connect`` only.  ``secure``: every node gets
    ``--secure`` (its credential from ``RUN_DIR/keys``, see :mod:`swarm.acl`).  ``map_every``
    > 0 (an MCAP recording): every agent snapshots its maps that often
    (:func:`swarm.mcap_merge.snapshot_every`).
    """
    py = python or sys.executable
    base = [py, "-m", "swarm.cli"]
    common = ["--run-dir", str(run_dir), "--run-id", run_id, "--clock", clock,
              "--deadline", "0" if deadline is None else argv_word(deadline),
              "--startup-timeout", "0" if startup_timeout is None else argv_word(startup_timeout)]
    if mode:
        common += ["--zenoh-mode", mode]
    if zenoh_config:
        common += ["--zenoh-config", zenoh_config]
    if supervised:
        common += ["--supervised"]
    if secure:
        common += ["--secure"]
    extra: list[str] = []
    for ep in connect:
        extra += ["--connect", ep]
    cmds = {"sim": base + ["sim"] + common + (["--listen", hub] if hub else []) + extra
            + (["--frame-every", str(frame_every)] if frame_every else [])}
    cmds["radio"] = (base + ["radio"] + common + (["--listen", radio_hub] if radio_hub else [])
                     + (["--connect", hub] if hub else []) + extra)
    to_hubs = [a for ep in (hub, radio_hub) if ep for a in ("--connect", ep)]
    for r in range(n_agents):  # an agent only dials (it listens on nothing unless told to)
        cmd = base + ["agent", "--id", str(r)] + common + to_hubs + extra
        if record:
            cmd.append("--record")
        if map_every:  # an MCAP recording: every robot's maps (swarm.mcap_merge)
            from .mcap_merge import snapshot_every

            cmd += ["--snapshot-every", str(snapshot_every(map_every, frame_every, r == watch))]
        elif frame_every and r == watch:
            cmd += ["--snapshot-every", str(frame_every)]
        cmds[f"agent-{r}"] = cmd
    return cmds


class ProcessGroup:
    """Child processes, each in its own process group, logs in ``logs/``; always cleaned up."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.logs = self.run_dir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.cmds: dict[str, list[str]] = {}
        self.reported: set[str] = set()

    def start(self, name: str, cmd: list[str], append_log: bool = False) -> subprocess.Popen:
        """Start ``cmd`` as ``name`` (``append_log``: a restart, after the old process's log)."""
        logf = open(self.logs / f"{name}.log", "ab" if append_log else "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", SWARM_SUPERVISOR_PID=str(os.getpid()))
        if not env.get("ZENOH_RUNTIME"):
            env["ZENOH_RUNTIME"] = NODE_ZENOH_RUNTIME
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")  # N + 2 processes on a few cores: no thread pools per process
        try:
            proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True, env=env)
        finally:
            logf.close()
        self.procs[name] = proc
        self.cmds[name] = cmd
        self.write_index()
        return proc

    def write_index(self) -> None:
        """``processes.json``: pid, command, log and exit code (None while running) per process."""
        from .nodes.common import write_json

        write_json(self.run_dir / "processes.json", {
            name: {"pid": p.pid, "cmd": self.cmds[name], "log": str(self.logs / f"{name}.log"), "returncode": p.poll()}
            for name, p in self.procs.items()})

    def returncodes(self) -> dict[str, int | None]:
        return {name: p.poll() for name, p in self.procs.items()}

    def running(self) -> list[str]:
        return [name for name, p in self.procs.items() if p.poll() is None]

    def wait(self, names: list[str], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(self.procs[n].poll() is not None for n in names):
                return True
            time.sleep(0.05)
        return all(self.procs[n].poll() is not None for n in names)

    def stop(self, grace: float = 5.0, names: list[str] | None = None) -> None:
        """SIGTERM each process group, SIGKILL what is left after ``grace`` seconds."""
        names = [n for n in (names or list(self.procs)) if self.procs[n].poll() is None]
        for n in names:
            _signal_group(self.procs[n], signal.SIGTERM)
        if not self.wait(names, grace):
            for n in names:
                if self.procs[n].poll() is None:
                    log.warning("%s did not stop after SIGTERM: SIGKILL", n)
                _signal_group(self.procs[n], signal.SIGKILL)
            self.wait(names, 5.0)
        for n in names:  # whatever the process left in its group (it has no children; be sure)
            _signal_group(self.procs[n], signal.SIGKILL)
            try:
                self.procs[n].wait(timeout=1.0)
            except subprocess.TimeoutExpired:  # pragma: no cover
                pass

    def tail(self, name: str, lines: int = 5) -> str:
        try:
            text = (self.logs / f"{name}.log").read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _check_mqtt_auth(mqtt: str | None, mqtt_auth: str | None) -> None:
    """``--mqtt-auth FILE`` refused in one line before any process starts: without ``--mqtt``
    it would log in to no broker, and an unreadable file would fail in the telemetry process
    only, after the nodes started."""
    if not mqtt_auth:
        return
    if not mqtt:
        raise UsageError("--mqtt-auth needs --mqtt HOST:PORT (the broker it logs in to)")
    from .broker import read_auth_file

    try:
        read_auth_file(mqtt_auth)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _telemetry_command(run_id: str, opt, hub, connect, mode) -> list[str] | None:
    if not (opt("mqtt") or opt("mavlink_udp")):
        return None
    from .telemetry.launch import telemetry_command

    return telemetry_command(run_id, mqtt=opt("mqtt"), mavlink_udp=opt("mavlink_udp"), hub=hub, connect=connect,
                             mode=mode, zenoh_config=opt("zenoh_config"), mqtt_auth=opt("mqtt_auth"))


def _wait_ready(group: ProcessGroup, role: str, flag: Path, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if flag.is_file():
            return True
        if group.procs[role].poll() is not None:
            return False
        time.sleep(0.02)
    return False


def _ensure_credentials(keys_dir: Path, n: int, mode: str | None) -> Path:
    """``--secure``: the service secret and the usrpwd dictionary of a run of ``n`` robots in
    ``keys_dir`` (the listeners rewrite the same dictionary; see :mod:`swarm.acl`)."""
    from . import acl

    if mode == "client":
        raise UsageError("--secure works in peer mode only (in client mode the router would have to hold the ACL)")
    acl.ensure_service_secret(keys_dir)
    return acl.write_dictionary(keys_dir, n)


def _ensure_keys(out: Path, n: int) -> Path:
    from .keystore import key_path, load_key, write_keys

    keys = out / "keys"
    try:
        for r in range(n):
            load_key(key_path(keys, r))
    except Exception:
        write_keys(keys, n, overwrite=True)
    return keys


def raise_open_files_limit(n_agents: int) -> int:
    """Raise this process's soft limit on open files toward the hard one (children inherit it);
    returns the soft limit in force.  The sim holds a zenoh link (a socket, a few descriptors)
    per agent, and 1024, a common default, is near what 100 agents and the logs need."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not on POSIX
        return -1
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = max(4096, 64 * (n_agents + 2))
    if hard != resource.RLIM_INFINITY:
        want = min(want, hard)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):
            pass
    return int(soft)


def run_distributed(sc: Scenario, out: Path, args: argparse.Namespace, frame_every: int = 0):
    """Run ``sc`` over processes; returns (grid, metrics, coverage curve, frames) like the
    embedded run (see the module docstring)."""
    from .nodes.common import write_json
    from .nodes.timing import DEFAULT_DEADLINE_S
    from .transport import free_tcp_port, tcp_endpoint

    def opt(name: str, default: Any = None) -> Any:
        return getattr(args, name, default)

    from .scenario import check_spawn

    check_spawn(sc)  # the sim's start positions: impossible ones end here, before any file or process
    raise_open_files_limit(sc.n_agents)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = sc.n_agents
    hold = opt("hold")
    if hold is not None and not 0 <= hold < n:
        raise UsageError(f"--hold {hold} names no robot (robots are 0..{n - 1})")
    watch = int(opt("watch", 0) or 0)
    run_id = opt("run_id") or f"run-{secrets.token_hex(4)}"
    from .keys import Keys

    try:
        Keys(run_id)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    deadline = opt("deadline")
    if deadline is None:
        deadline = None if hold is not None else DEFAULT_DEADLINE_S
    elif deadline == 0:
        deadline = None
    startup_timeout = None if hold is not None else opt("startup_timeout", 120.0)
    # what the agents will build: fail here, in one line, rather than in N processes
    from .scenario import make_codec, make_controller

    make_codec(sc)
    make_controller(sc)
    mode = opt("zenoh_mode")
    connect = list(opt("connect") or [])
    listen = list(opt("listen") or [])
    if mode == "client" and not connect:
        raise UsageError("--zenoh-mode client needs --connect ROUTER")
    _check_mqtt_auth(opt("mqtt"), opt("mqtt_auth"))
    # clean outputs of an earlier run in the same directory
    for stale in list((out / "nodes").glob("*")) if (out / "nodes").is_dir() else []:
        stale.unlink()
    for name in ("faults.jsonl", "endpoints.json", "hold.json", "restarts.json", "faults_timeline.jsonl"):
        (out / name).unlink(missing_ok=True)
    (out / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2) + "\n")
    keys_dir = _ensure_keys(out, n)
    secure = bool(opt("secure", False))
    if secure:
        _ensure_credentials(keys_dir, n, mode)
    clock = opt("clock", "lockstep")
    if sc.faults is not None:
        sc.faults.check(n, sc.preset.episode.max_steps, "distributed")
    group = ProcessGroup(out)
    planned = PlanProcesses(group, out, sc.faults)
    t0 = time.monotonic()
    try:
        # the hubs first (the sim and the radio, at once): once they listen, the agents connect
        def fresh(role: str) -> str | None:
            if mode == "client":
                return None
            return listen[0] if (listen and role == "sim") else tcp_endpoint(free_tcp_port())

        eps = {"sim": fresh("sim"), "radio": fresh("radio")}
        for attempt in range(4):
            hub, radio_hub = eps["sim"], eps["radio"]
            cmds = node_commands(out, run_id, n, hub, connect, mode=mode, radio_hub=radio_hub, clock=clock,
                                 deadline=deadline, startup_timeout=startup_timeout, record=bool(opt("record")),
                                 frame_every=frame_every, watch=watch, zenoh_config=opt("zenoh_config"),
                                 map_every=int(opt("mcap_map_every", 10)) if opt("mcap") else 0,
                                 secure=secure)
            for role in ("sim", "radio"):
                group.start(role, cmds[role])
            failed = [role for role in ("sim", "radio") if not _wait_ready(group, role, out / "nodes" / f"{role}.ready", 60.0)]
            if not failed:
                break
            why = {role: group.tail(role, 3) for role in failed}
            group.stop(grace=1.0, names=["sim", "radio"])
            for role in failed:
                if (listen and role == "sim") or mode == "client" or "Address already in use" not in why[role] or attempt == 3:
                    raise DistributedRunError(f"the {role} did not start: {why[role]} (see {group.logs}/{role}.log)")
                log.info("port %s of the %s was taken: trying another", eps[role], role)
                eps[role] = fresh(role)
            for role in ("sim", "radio"):
                (out / "nodes" / f"{role}.ready").unlink(missing_ok=True)
        watch_eps = [ep for ep in (hub, radio_hub) if ep] + connect
        write_json(out / "endpoints.json", {
            "run_id": run_id, "key_prefix": f"swarm/{run_id}/", "hub": hub, "radio": radio_hub, "connect": watch_eps,
            "mode": mode or "peer", "n_agents": n, "clock": clock, "deadline_s": deadline,
            "join": (f"connect a zenoh session to {' and '.join(watch_eps)} (sim: world, sensors, MAVLink, progress; "
                     f"radio: faults); agents do not accept connections: to hear them, listen and pass your "
                     f"endpoint to swarm run --connect; keys under swarm/{run_id}/"
                     + (f"; --secure: authenticate with a credential from {keys_dir} (swarm.acl)" if secure else "")),
            "secure": secure,
        })
        telemetry = _telemetry_command(run_id, opt, hub, [ep for ep in [radio_hub] if ep] + connect, mode)
        if telemetry is not None and secure:
            telemetry += ["--secure", "--keys", str(keys_dir)]
        if telemetry is not None:
            group.start("telemetry", telemetry)
        for r in range(n):
            if r != hold:
                group.start(f"agent-{r}", cmds[f"agent-{r}"])
        if hold is not None:
            held = [c for c in cmds[f"agent-{hold}"] if c != "--supervised"]
            text = shlex.join(held)
            write_json(out / "hold.json", {"robot": hold, "command": held, "shell": text,
                                           "resume_command": held + ["--resume"]})  # after a crash of it
            print(f"holding robot {hold}: the world waits for it. Start it with:\n  {text}", flush=True)
        status = _supervise(group, sc, out, watch_eps, mode, opt, t0, planned)
    except BaseException:
        planned.resume_all()
        group.stop(grace=float(opt("grace", 5.0)))
        raise
    planned.resume_all()  # a stopped process does not act on SIGTERM
    group.stop(grace=float(opt("grace", 5.0)))
    group.write_index()  # now with every exit code: run_facts reads them back
    if status != "ok":
        raise DistributedRunError(status)
    try:
        result = collect_results(out, sc, frame_every=frame_every, watch=watch)
    except CollectError as exc:
        raise DistributedRunError(str(exc)) from None
    result[1]["distributed"].update(run_facts(out))
    if sc.faults is not None:
        from .faultplan import write_timeline
        from .nodes.common import read_json

        radio = read_json(out / "nodes" / "radio.json") or {}
        timeline = sorted(list(radio.get("plan_applied", [])) + planned.records, key=lambda r: (r["tick"], r["kind"]))
        result[1]["faults_timeline"] = timeline
        write_timeline(out / "faults_timeline.jsonl", timeline)
    if opt("mcap"):
        from .mcap_merge import write_distributed_mcap

        write_distributed_mcap(out, sc, Path(opt("mcap")), int(opt("mcap_map_every", 10)))
    return result


class AgentRestarter:
    """``--restart-agents N``: the supervisor's restart policy for agent processes.

    An agent that exits with a non-zero code or is killed by a signal while the run goes on
    (after tick 0) is started again with its command plus ``--resume`` (it restores its
    checkpoint and rejoins), at most ``limit`` times per robot; then it stays lost.  Every
    restart is logged (the new process appends to the same ``logs/agent-K.log``) and appended
    to ``DIR/restarts.json`` (``{"events": [...]}``: name, robot, attempt, exit code, signal,
    the run's tick, old and new pid, wall time)."""

    def __init__(self, group: ProcessGroup, out: Path, limit: int) -> None:
        self.group, self.out, self.limit = group, Path(out), max(0, int(limit))
        self.count: dict[str, int] = {}
        self.events: list[dict] = []

    def maybe_restart(self, name: str, code: int, tick: int) -> bool:
        """Restart ``name`` (exited with ``code``, negative = signal) if the policy says so."""
        from .nodes.common import write_json

        if not self.limit or not name.startswith("agent-") or code == 0 or tick <= 0:
            return False
        done = self.count.get(name, 0)
        if done >= self.limit:
            log.warning("%s exited with code %s: not restarted (%d restarts already)", name, code, done)
            return False
        old = self.group.procs[name]
        cmd = list(self.group.cmds[name])
        if "--resume" not in cmd:
            cmd.append("--resume")
        self.count[name] = done + 1
        new = self.group.start(name, cmd, append_log=True)
        event = {"name": name, "robot": int(name.split("-", 1)[1]), "attempt": done + 1, "exit_code": code,
                 "signal": signal.Signals(-code).name if code < 0 and -code in signal.valid_signals() else None,
                 "tick": int(tick), "old_pid": old.pid, "pid": new.pid, "wall": time.time()}
        self.events.append(event)
        write_json(self.out / "restarts.json", {"limit": self.limit, "events": self.events})
        log.warning("%s exited with code %s at tick ~%d: restarted with --resume (attempt %d of %d, pid %d)", name,
                    code, tick, done + 1, self.limit, new.pid)
        return True


class PlanProcesses:
    """The process events of a fault plan (``plan``: :class:`swarm.faultplan.FaultPlan` or None),
    applied by the supervisor: :meth:`poll` with the tick the sim reported does what is due.

    ``kill``: SIGKILL of the process group (then, after ``restart_after`` ticks, the same command
    again, agents and the sim with ``--resume``; the sim's is 0: at once); ``pause``: SIGSTOP,
    SIGCONT after ``resume_after`` ticks.  ``planned``: the names down by the plan (not crashes);
    ``records``: what landed, as ``faults_timeline`` records (``kind = "process"``)."""

    def __init__(self, group: ProcessGroup, out: Path, plan) -> None:
        self.group, self.out = group, Path(out)
        self.todo: list[tuple[int, int, str, str, Any]] = []  # (tick, order, action, process name, event)
        for ev in (plan.process_events if plan is not None else ()):
            if ev.kill is not None:
                self.todo.append((ev.tick, ev.index, "kill", ev.kill, ev))
                if ev.restart_after is not None:
                    self.todo.append((ev.tick + ev.restart_after, ev.index, "restart", ev.kill, ev))
            else:
                self.todo.append((ev.tick, ev.index, "pause", ev.pause, ev))
                if ev.resume_after is not None:
                    self.todo.append((ev.tick + ev.resume_after, ev.index, "resume", ev.pause, ev))
        self.todo.sort(key=lambda t: (t[0], t[1], t[2] in ("restart", "resume")))
        self.planned: set[str] = set()
        self.paused: set[str] = set()
        self.records: list[dict] = []

    def poll(self, tick: int) -> list[str]:
        """Apply every action due at ``tick`` (the sim's progress); returns one line per action."""
        lines = []
        while self.todo and self.todo[0][0] <= tick:
            due, _, action, name, ev = self.todo.pop(0)
            lines.append(self._do(action, name, ev, due, tick))
        return lines

    def _do(self, action: str, name: str, ev, due: int, tick: int) -> str:
        proc = self.group.procs.get(name)
        record: dict[str, Any] = {"tick": int(due), "kind": "process", "events": [ev.index], "applied": [ev.to_json()],
                                  "action": action, "process": name, "at_tick": int(tick), "wall": time.time()}
        if proc is None:
            record["error"] = f"no process {name} in this run"
        elif action in ("kill", "pause"):
            if proc.poll() is not None:
                record["error"] = f"{name} had exited already (code {proc.returncode})"
            else:
                record["pid"] = proc.pid
                _signal_group(proc, signal.SIGKILL if action == "kill" else signal.SIGSTOP)
                if action == "kill":
                    self.planned.add(name)
                    try:
                        proc.wait(timeout=10.0)
                    except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL is not ignored
                        record["error"] = f"{name} did not exit after SIGKILL"
                else:
                    self.paused.add(name)
        elif action == "resume":
            _signal_group(proc, signal.SIGCONT)
            self.paused.discard(name)
            record["pid"] = proc.pid
        else:  # restart
            cmd = list(self.group.cmds[name])
            if name != "radio" and "--resume" not in cmd:  # a radio finds its saved state by itself
                cmd.append("--resume")
            new = self.group.start(name, cmd, append_log=True)
            self.planned.discard(name)
            self.group.reported.discard(name)
            record.update(old_pid=proc.pid, pid=new.pid)
        self.records.append(record)
        with open(self.out / "faults_timeline.jsonl", "a") as fh:  # live; rewritten sorted at the end
            fh.write(json.dumps(record) + "\n")
        what = f"fault plan: {action} {name} (event {ev.index}, tick {due}) at tick {tick}"
        if "error" in record:
            what += f": {record['error']}"
            log.warning("%s", what)
        else:
            log.info("%s", what)
        return what

    def sim_gone_for_good(self) -> bool:
        """The plan killed the sim and will not start it again."""
        return "sim" in self.planned and not any(a == "restart" and n == "sim" for _, _, a, n, _ in self.todo)

    def resume_all(self) -> None:
        for name in sorted(self.paused):
            _signal_group(self.group.procs[name], signal.SIGCONT)
        self.paused.clear()


def _supervise(group: ProcessGroup, sc: Scenario, out: Path, eps: list[str], mode, opt, t0: float,
               planned: PlanProcesses | None = None) -> str:
    """Wait for the sim to finish; progress bar; report processes that die.  Returns "ok" or why not."""
    timeout = opt("run_timeout")
    show = bool(opt("progress", True))
    restarter = AgentRestarter(group, out, int(opt("restart_agents", 0) or 0))
    plan = planned if planned is not None else PlanProcesses(group, out, None)

    async def main() -> str:
        from tqdm import tqdm

        from .keys import CTL_PROGRESS, Keys
        from .transport import Bridge, TransportSettings, open_session
        from .wire.rejects import WireError
        from .wire.runtime import decode_progress

        keys = Keys(json.loads((out / "endpoints.json").read_text())["run_id"])
        limit = sc.preset.episode.max_steps
        bar = tqdm(total=limit, desc=f"distributed {sc.planner} N={sc.n_agents}", unit="tick", disable=not show,
                   leave=False)
        settings = TransportSettings(mode="client" if mode == "client" else "peer", connect=tuple(eps),
                                     listen=() if mode == "client" else None)
        if opt("secure", False):
            from .acl import connector_config

            settings = connector_config(settings, out / "keys", "launcher")
        done_ticks = 0
        finished = False
        try:
            with open_session(settings) as session, Bridge(session) as bridge:
                inbox = bridge.subscribe(keys.ctl(CTL_PROGRESS), maxsize=1000)
                while True:
                    for item in inbox.drain_nowait():
                        try:
                            p = decode_progress(item.payload)
                        except WireError:
                            continue
                        if p.tick > done_ticks:
                            bar.update(p.tick - done_ticks)
                            done_ticks = p.tick
                            finished = finished or p.done
                            if p.tick % 25 == 0 or p.done:
                                lost = f", lost {list(p.lost)}" if p.lost else ""
                                bar.set_postfix_str(f"explored {p.coverage:.1%}{lost}")
                    if done_ticks > 0:  # the run has started: what the plan says is due
                        for line in plan.poll(done_ticks):
                            if show:
                                bar.write(line)
                    rc = group.returncodes()
                    if done_ticks == 0 and rc["sim"] is None:
                        early = [nm for nm, code in rc.items() if code not in (None, 0) and nm != "sim"]
                        if early:  # before tick 0: the world would wait for it until its startup timeout
                            nm = early[0]
                            return (f"{nm} exited with code {rc[nm]} before the run started: {group.tail(nm)} "
                                    f"(logs in {group.logs})")
                    for name, code in rc.items():
                        if (code is not None and name != "sim" and name not in group.reported and rc["sim"] is None
                                and not (finished and code == 0) and name not in plan.planned):
                            if restarter.maybe_restart(name, code, done_ticks):
                                if show:
                                    bar.write(f"{name} exited with code {code}: restarted with --resume")
                                continue
                            group.reported.add(name)
                            log.warning("%s exited with code %s while the run goes on (see %s)", name, code,
                                        group.logs / f"{name}.log")
                            if show:
                                bar.write(f"{name} exited with code {code}; the run goes on")
                    if rc["sim"] is not None and plan.sim_gone_for_good():
                        return (f"the fault plan killed the sim at tick {done_ticks} and does not restart it "
                                f"(restart_after = 0 would): the run ends without results (logs in {group.logs})")
                    if rc["sim"] is not None:
                        return "ok" if rc["sim"] == 0 else (
                            f"the sim exited with code {rc['sim']}: {group.tail('sim')} (logs in {group.logs})")
                    if timeout is not None and time.monotonic() - t0 > timeout:
                        return f"the run did not finish within {timeout:g} s (logs in {group.logs})"
                    if interrupted.is_set():
                        raise KeyboardInterrupt
                    await asyncio.sleep(0.1)
        finally:
            bar.close()

    # Ctrl-C sets a flag the loop reads every 0.1 s, rather than relying on asyncio.run cancelling
    # the task: under heavy load a SIGINT was once ignored for a minute that way.
    interrupted = threading.Event()
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, lambda signum, frame: interrupted.set()) if main_thread else None
    try:
        status = asyncio.run(main())
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    if status == "ok":
        # the sim told the others to stop; give them time to write their results
        others = [nm for nm in group.procs if nm != "sim"]
        group.wait(others, 15.0)
    return status

