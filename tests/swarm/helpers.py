"""Helpers for the tests of the distributed runtime (no pytest dependency).

- :func:`embedded_reference`: the embedded run of a scenario, tick by tick, with what the
  distributed run must reproduce (trajectory, every robot's final maps, targets, metrics);
- :func:`load_run` / :func:`compare_with_reference`: the distributed run's files against it;
- :class:`BackgroundRun`: :func:`swarm.launcher.run_distributed` in a thread (for ``--hold``
  and runs that a test disturbs while they go on);
- :func:`wait_for_progress`: an outside zenoh session following ``ctl/progress``.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from swarm.scenario import Scenario, build_grid, make_codec, make_controller

__all__ = ["embedded_reference", "load_run", "compare_with_reference", "BackgroundRun", "wait_for_progress",
           "wait_for_file", "pids_alive", "MAP_FIELDS", "ManualRun", "wait_until", "maps_accuracy",
           "restart_command", "stop_run"]

MAP_FIELDS = ("self_obs", "self_exp", "fused_obs", "fused_exp", "peer_last_tick", "peer_position", "peer_velocity",
              "peer_target")


def embedded_reference(sc: Scenario, faults=None) -> dict[str, Any]:
    """Run ``sc`` embedded (``faults``: :class:`sim.radio.LinkFaults` from tick 0)."""
    from agents.team import EmbeddedTeam

    team = EmbeddedTeam(build_grid(sc), sc.preset, sc.n_agents, make_controller(sc), make_codec(sc), seed=sc.seed,
                        spawn=sc.spawn)
    if faults is not None:
        team.radio.set_faults(faults)
    pos = [team.state.pos.copy()]
    targets = []
    while not team.done():
        team.step()
        pos.append(team.state.pos.copy())
        targets.append(team.targets.copy())
    return {"pos": np.asarray(pos), "targets": np.asarray(targets), "state": team.minds.state_dict(),
            "metrics": team.summary(), "curve": list(team.recorder.curve), "team": team}


def load_run(out: Path, n: int) -> dict[str, Any]:
    nodes = Path(out) / "nodes"
    run: dict[str, Any] = {"sim": dict(np.load(nodes / "sim.npz")), "sim_json": json.loads((nodes / "sim.json").read_text())}
    run["radio_json"] = json.loads((nodes / "radio.json").read_text()) if (nodes / "radio.json").is_file() else None
    run["agents"], run["agents_json"] = {}, {}
    for r in range(n):
        if (nodes / f"agent-{r}.npz").is_file():
            run["agents"][r] = dict(np.load(nodes / f"agent-{r}.npz"))
            run["agents_json"][r] = json.loads((nodes / f"agent-{r}.json").read_text())
    return run


def compare_with_reference(ref: dict[str, Any], run: dict[str, Any]) -> list[str]:
    """Every difference between the embedded reference and a distributed run (empty: same)."""
    diffs = []
    if ref["pos"].shape != run["sim"]["pos"].shape:
        return [f"trajectory shapes differ: {ref['pos'].shape} vs {run['sim']['pos'].shape}"]
    bad = np.flatnonzero(~(ref["pos"] == run["sim"]["pos"]).all(axis=(1, 2)))
    if bad.size:
        diffs.append(f"trajectories differ from tick {int(bad[0])}")
    n = ref["pos"].shape[1]
    for r in range(n):
        a = run["agents"].get(r)
        if a is None:
            diffs.append(f"robot {r} wrote no maps")
            continue
        for name in MAP_FIELDS:
            if not np.array_equal(ref["state"][name][r], a[name][0]):
                diffs.append(f"robot {r}: {name} differs")
        if not np.array_equal(ref["targets"][:, r], a["targets"]):
            diffs.append(f"robot {r}: targets differ")
    return diffs


class BackgroundRun:
    """``run_distributed`` in a daemon thread; ``join()`` returns its result or raises its error."""

    def __init__(self, sc: Scenario, out: Path, frame_every: int = 0, **options) -> None:
        from swarm.launcher import distributed_options

        self.sc, self.out = sc, Path(out)
        self.args = distributed_options(**options)
        self.result = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(frame_every,), daemon=True)

    def _run(self, frame_every: int) -> None:
        from swarm.launcher import run_distributed

        try:
            self.result = run_distributed(self.sc, self.out, self.args, frame_every=frame_every)
        except BaseException as exc:  # handed to join()
            self.error = exc

    def start(self) -> BackgroundRun:
        self.thread.start()
        return self

    def join(self, timeout: float):
        self.thread.join(timeout)
        if self.thread.is_alive():
            raise TimeoutError(f"the distributed run in {self.out} did not finish within {timeout:g} s")
        if self.error is not None:
            raise self.error
        return self.result


def wait_for_file(path: Path, timeout: float) -> Path:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if Path(path).is_file():
            return Path(path)
        time.sleep(0.05)
    raise TimeoutError(f"{path} did not appear within {timeout:g} s")


def wait_for_progress(out: Path, tick: int, timeout: float, session=None, alive=None) -> int:
    """Block until the sim of the run in ``out`` reports ``tick`` ticks done; returns the tick.
    ``alive``: a callable, False when the run is over (fail fast instead of timing out)."""
    import asyncio

    from swarm.keys import Keys
    from swarm.transport import Bridge, TransportSettings, open_session
    from swarm.wire.runtime import decode_progress

    ep = json.loads(wait_for_file(Path(out) / "endpoints.json", timeout).read_text())
    keys = Keys(ep["run_id"])

    async def follow(sess) -> int:
        with Bridge(sess) as bridge:
            inbox = bridge.subscribe(keys.progress)
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                if alive is not None and not alive():
                    raise RuntimeError(f"the run in {out} ended before tick {tick}")
                try:
                    async with asyncio.timeout(min(0.5, max(0.01, end - time.monotonic()))):
                        item = await inbox.get()
                except TimeoutError:
                    continue
                p = decode_progress(item.payload)
                if p.tick >= tick or p.done:
                    return p.tick
        raise TimeoutError(f"the run in {out} did not reach tick {tick} within {timeout:g} s")

    if session is not None:
        return asyncio.run(follow(session))
    with open_session(TransportSettings(connect=tuple(ep["connect"]))) as sess:
        return asyncio.run(follow(sess))


def pids_alive(out: Path) -> list[int]:
    """Pids from ``out/processes.json`` that still run (zombies count as gone)."""
    try:
        procs = json.loads((Path(out) / "processes.json").read_text())
    except (OSError, ValueError):
        return []
    alive = []
    for info in procs.values():
        pid = int(info["pid"])
        try:
            with open(f"/proc/{pid}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]
            if state != "Z":
                alive.append(pid)
        except OSError:
            pass
    return alive


# ----------------------------------------------------------------------------------------------
# runs without the launcher's supervision (restarting the sim), waiting for conditions


def wait_until(cond, timeout: float, what: str, poll: float = 0.05):
    """Poll ``cond()`` until it returns something truthy (returned) or ``timeout`` s pass
    (TimeoutError naming ``what``)."""
    end = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() >= end:
            raise TimeoutError(f"{what} within {timeout:g} s")
        time.sleep(poll)


def happens_within(cond, bound: float, poll: float = 0.05) -> bool:
    """Poll ``cond()`` for ``bound`` s: True as soon as it holds, False if it never did.  For
    what no ordering can prove absent (a link that must never form, a world that must wait):
    ``assert not happens_within(forbidden, bound)`` fails at once when it happens, and says
    that the bound, not an ordering, is the evidence."""
    end = time.monotonic() + bound
    while True:
        if cond():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(poll)


def restart_command(cmd: list[str], *extra: str) -> list[str]:
    """A process's command from ``processes.json`` to start it again by hand: without
    ``--supervised`` (the launcher is not its parent), plus ``extra`` flags."""
    return [c for c in cmd if c != "--supervised"] + list(extra)


def maps_accuracy(out: Path, sc: Scenario) -> float | None:
    """Map accuracy (paper Sec. 7.3) of the agents' collective fused maps in ``out/nodes`` against
    the ground truth, as :func:`swarm.collect.collect_results` computes it (None: no maps);
    for runs whose sim wrote no results."""
    from agents import bitmaps
    from sim.metrics import map_accuracy

    grid = np.asarray(build_grid(sc), bool)
    h, w = grid.shape
    obs = np.zeros((h, bitmaps.words_per_row(w)), np.uint64)
    exp = np.zeros_like(obs)
    found = False
    for r in range(sc.n_agents):
        f = Path(out) / "nodes" / f"agent-{r}.npz"
        if f.is_file():
            a = np.load(f)
            obs |= a["fused_obs"][0]
            exp |= a["fused_exp"][0]
            found = True
    return float(map_accuracy(grid, bitmaps.unpack(obs, w), bitmaps.unpack(exp, w))) if found else None


class ManualRun:
    """The processes of a distributed run started the launcher's way (same commands, logs,
    ``processes.json``, ``endpoints.json``) but not supervised by it: a test may SIGKILL and
    restart any of them, the sim included (the launcher ends a run when its sim exits).

    ``node_args``: extra flags per role (``{"sim": [...], "radio": [...], "agent": [...]}``).
    """

    def __init__(self, sc: Scenario, out: Path, clock: str = "lockstep", deadline: float | None = 10.0,
                 node_args: dict[str, list[str]] | None = None) -> None:
        from swarm.launcher import ProcessGroup

        self.sc, self.out = sc, Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.clock, self.deadline = clock, deadline
        self.node_args = node_args or {}
        self.group = ProcessGroup(self.out)
        self.cmds: dict[str, list[str]] = {}
        self.run_id = f"manual-{int(time.time() * 1000) % 10**8}"

    def start(self, timeout: float = 60.0) -> ManualRun:
        from swarm.keystore import write_keys
        from swarm.launcher import node_commands
        from swarm.nodes.common import write_json
        from swarm.transport import free_tcp_port, tcp_endpoint

        (self.out / "scenario.json").write_text(json.dumps(self.sc.to_dict(), indent=2) + "\n")
        write_keys(self.out / "keys", self.sc.n_agents, overwrite=True)
        hub, radio_hub = tcp_endpoint(free_tcp_port()), tcp_endpoint(free_tcp_port())
        self.cmds = node_commands(self.out, self.run_id, self.sc.n_agents, hub, radio_hub=radio_hub, clock=self.clock,
                                  deadline=self.deadline, startup_timeout=120.0, supervised=False)
        for name, cmd in self.cmds.items():
            cmd += self.node_args.get(name.split("-")[0], [])
        for role in ("sim", "radio"):
            self.group.start(role, self.cmds[role])
        for role in ("sim", "radio"):
            wait_until(lambda role=role: (self.out / "nodes" / f"{role}.ready").is_file() or self._died(role), timeout,
                       f"the {role} did not get ready")
            if self._died(role):
                raise RuntimeError(f"the {role} exited: {self.group.tail(role)}")
        write_json(self.out / "endpoints.json", {"run_id": self.run_id, "hub": hub, "radio": radio_hub,
                                                 "connect": [hub, radio_hub], "n_agents": self.sc.n_agents})
        for r in range(self.sc.n_agents):
            self.group.start(f"agent-{r}", self.cmds[f"agent-{r}"])
        return self

    def _died(self, name: str) -> bool:
        return self.group.procs[name].poll() is not None

    def wait_tick(self, tick: int, timeout: float = 90.0) -> int:
        return wait_for_progress(self.out, tick, timeout=timeout, alive=lambda: not self._died("sim"))

    def kill(self, name: str) -> int:
        """SIGKILL ``name``'s process group; returns its exit code (-9)."""
        import os
        import signal

        p = self.group.procs[name]
        os.killpg(p.pid, signal.SIGKILL)
        return p.wait(timeout=30)

    def restart(self, name: str, *extra: str):
        """Start ``name`` again with its command plus ``extra`` flags (e.g. ``--resume``)."""
        return self.group.start(name, restart_command(self.cmds[name], *extra))

    def wait(self, timeout: float) -> dict[str, int | None]:
        """Wait until every process exited (TimeoutError naming the ones still running)."""
        if not self.group.wait(list(self.group.procs), timeout):
            raise TimeoutError(f"still running after {timeout:g} s: {self.group.running()} (logs in {self.group.logs})")
        return self.group.returncodes()

    def results(self):
        """(grid, metrics, curve, frames) of :func:`swarm.collect.collect_results`."""
        from swarm.collect import collect_results

        return collect_results(self.out, self.sc)

    def cleanup(self) -> list[str]:
        """Stop whatever still runs (SIGTERM, then SIGKILL); returns their names."""
        left = self.group.running()
        self.group.stop(grace=2.0)
        return left


def stop_run(out: Path, reason: str = "test over") -> None:
    """End the run of ``out`` early as any outside client may: ``ctl/run`` stop with ``reason``
    (through the endpoints in ``out/endpoints.json``)."""
    import asyncio

    from swarm.keys import Keys
    from swarm.transport import Bridge, TransportSettings, open_session
    from swarm.wire.control import RunCommand, encode_control

    ep = json.loads((Path(out) / "endpoints.json").read_text())
    keys = Keys(ep["run_id"])
    with open_session(TransportSettings(connect=tuple(ep["connect"]))) as session:
        async def send() -> None:
            with Bridge(session) as bridge:
                if not await bridge.wait_subscribers([keys.run], timeout=20):
                    raise TimeoutError(f"nobody subscribes to {keys.run} (is the run of {out} up?)")
                bridge.put(keys.run, encode_control(RunCommand(op="stop", reason=reason)))
                await asyncio.sleep(0.3)

        asyncio.run(send())
