"""Multi-host rehearsal on one machine: every agent in its own Linux network namespace.

The sim and the radio run in the root namespace, listening on the address of a bridge
(``10.X.Y.1``); each robot's process runs in its own namespace (``ip netns exec``) with its own
address (``10.X.Y.(10+K)``) on a veth pair whose other end is on that bridge, and reaches the
sim and the radio only through the explicit Zenoh endpoints ``tcp/10.X.Y.1:PORT`` (it cannot
see the root namespace's loopback, where an ordinary run lives).  A short lockstep episode
must finish with every process's status ok and every trajectory and map equal to the
embedded reference; once with plain links, once with ``--secure`` (usrpwd + ACL across the
"hosts").  A third test is the compose topology at the paper's team size: 20 robots in 20
namespaces, every process (sim and radio too) a zenoh *client* of one router (``swarm router``)
on the bridge, so all traffic crosses it.  The recipe is in docs/distributed.md ("Several hosts").

Needs root and iproute2 (``ip``); skips with the reason otherwise.  Names are unique per test
(pid + counter) and every namespace, veth and bridge made is removed, whatever happens.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from swarm import acl  # noqa: E402
from swarm.keystore import write_keys  # noqa: E402
from swarm.launcher import NODE_ZENOH_RUNTIME, node_commands  # noqa: E402
from swarm.scenario import small_scenario  # noqa: E402
from swarm.transport import free_tcp_port  # noqa: E402
from tests.swarm.helpers import compare_with_reference, embedded_reference, load_run  # noqa: E402

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(240)]

N_AGENTS = 3
ROUTER_AGENTS = 20
_COUNTER = itertools.count()


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


class NetnsLab:
    """One bridge in the root namespace and one namespace + veth per agent (see module doc)."""

    def __init__(self, n: int) -> None:
        tag = f"{os.getpid() % 10000}{next(_COUNTER)}"
        self.bridge = f"swbr{tag}"[:15]
        self.subnet = f"10.{200 + os.getpid() % 50}.{(os.getpid() // 50 + next(_COUNTER)) % 250}"
        self.hub_ip = f"{self.subnet}.1"
        self.namespaces = [f"swarm-ns{tag}-{k}" for k in range(n)]
        self.veths = [(f"swh{tag}{k}"[:15], f"swn{tag}{k}"[:15]) for k in range(n)]
        self.made_ns: list[str] = []
        self.made_bridge = False

    def up(self) -> None:
        _ip("link", "add", self.bridge, "type", "bridge")
        self.made_bridge = True
        _ip("addr", "add", f"{self.hub_ip}/24", "dev", self.bridge)
        _ip("link", "set", self.bridge, "up")
        for k, (ns, (host, inner)) in enumerate(zip(self.namespaces, self.veths)):
            _ip("netns", "add", ns)
            self.made_ns.append(ns)
            _ip("link", "add", host, "type", "veth", "peer", "name", inner)
            _ip("link", "set", inner, "netns", ns)
            _ip("link", "set", host, "master", self.bridge)
            _ip("link", "set", host, "up")
            _ip("-n", ns, "addr", "add", f"{self.agent_ip(k)}/24", "dev", inner)
            _ip("-n", ns, "link", "set", inner, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def agent_ip(self, k: int) -> str:
        return f"{self.subnet}.{10 + k}"

    def down(self) -> None:
        for ns in self.made_ns:  # deleting a namespace deletes its veth end, and so the pair
            _ip("netns", "del", ns, check=False)
        for host, _ in self.veths:
            _ip("link", "del", host, check=False)
        if self.made_bridge:
            _ip("link", "del", self.bridge, check=False)

    def leftovers(self) -> list[str]:
        names = set(_ip("netns", "list", check=False).stdout.split())
        links = _ip("-o", "link", "show", check=False).stdout
        return [ns for ns in self.namespaces if ns in names] + [x for x in [self.bridge] if f" {x}:" in links]


def _make_lab(n: int):
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    if shutil.which("ip") is None:
        pytest.skip("iproute2's `ip` is not installed (Debian: apt-get install iproute2)")
    lab = NetnsLab(n)
    try:
        try:
            lab.up()
        except subprocess.CalledProcessError as exc:
            msg = (exc.stderr or "").strip()
            if "Operation not permitted" in msg or "Permission denied" in msg or "EPERM" in msg:
                pytest.skip(f"cannot make network namespaces here: {msg}")
            raise
        yield lab
    finally:
        lab.down()
        assert lab.leftovers() == [], "namespaces / links left behind"


@pytest.fixture
def lab():
    yield from _make_lab(N_AGENTS)


@pytest.fixture
def lab20():
    yield from _make_lab(ROUTER_AGENTS)


def _start(cmd: list[str], log: Path, netns: str | None = None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", ZENOH_RUNTIME=os.environ.get("ZENOH_RUNTIME") or NODE_ZENOH_RUNTIME,
               OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    argv = (["ip", "netns", "exec", netns] if netns else []) + cmd
    with open(log, "wb") as fh:
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env)


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:  # pragma: no cover
            pass


def _wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_agents_in_their_own_network_namespaces(lab, tmp_path, secure):
    sc = small_scenario(n=N_AGENTS, steps=120, planner="random")
    run_id = f"netns-{os.getpid()}-{int(secure)}"
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2) + "\n")
    keys = out / "keys"
    write_keys(keys, N_AGENTS, overwrite=True)  # secure: the sim and the radio make services.key + dictionary
    hub = f"tcp/{lab.hub_ip}:{free_tcp_port(lab.hub_ip)}"
    radio_hub = f"tcp/{lab.hub_ip}:{free_tcp_port(lab.hub_ip)}"
    (out / "endpoints.json").write_text(json.dumps({"run_id": run_id, "hub": hub, "radio": radio_hub,
                                                    "connect": [hub, radio_hub], "mode": "peer", "secure": secure}))
    cmds = node_commands(out, run_id, N_AGENTS, hub, [], radio_hub=radio_hub, deadline=10.0, startup_timeout=90.0,
                         supervised=False, secure=secure)
    for k in range(N_AGENTS):  # each "host" dials the sim and the radio at the bridge address
        assert cmds[f"agent-{k}"].count("--connect") == 2 and hub in cmds[f"agent-{k}"]
    procs: dict[str, subprocess.Popen] = {}
    try:
        for role in ("sim", "radio"):
            procs[role] = _start(cmds[role], out / "logs" / f"{role}.log")
        assert _wait(lambda: all((out / "nodes" / f"{r}.ready").is_file() for r in ("sim", "radio")), 60), \
            (out / "logs" / "sim.log").read_text()[-2000:]
        _start_agents_in_namespaces(procs, cmds, lab, out, settle=10)
        _wait_for_sim(procs, out, 180)
        assert _wait(lambda: all(p.poll() is not None for p in procs.values()), 30), "a node did not stop"
        codes = {name: p.returncode for name, p in procs.items()}
    finally:
        _stop(procs)
    assert codes == {name: 0 for name in procs}, codes
    run = load_run(out, N_AGENTS)
    assert run["sim_json"]["status"] == "ok" and run["sim_json"]["failsafe"] == 0
    assert run["radio_json"]["status"] in ("ok", "stopped"), run["radio_json"]["status"]
    for k in range(N_AGENTS):
        assert run["agents_json"][k]["status"] == "stopped", (k, run["agents_json"][k]["status"])
    assert compare_with_reference(embedded_reference(sc), run) == []
    if secure:
        assert (keys / acl.SERVICE_SECRET_FILE).is_file() and (keys / acl.DICTIONARY_FILE).is_file()


def _start_agents_in_namespaces(procs: dict[str, subprocess.Popen], cmds: dict[str, list[str]], lab: NetnsLab,
                                out: Path, settle: float) -> None:
    """Start agent K in namespace K and check it really runs elsewhere than the root namespace."""
    for k, ns in enumerate(lab.namespaces):
        procs[f"agent-{k}"] = _start(cmds[f"agent-{k}"], out / "logs" / f"agent-{k}.log", netns=ns)
    own = os.readlink("/proc/self/ns/net")
    for k in range(len(lab.namespaces)):
        p = procs[f"agent-{k}"]
        assert _wait(lambda p=p: p.poll() is not None or _netns_of(p.pid) not in (None, own), settle), f"agent-{k}"
        assert _netns_of(p.pid) != own, f"agent-{k} runs in the root namespace"


def _wait_for_sim(procs: dict[str, subprocess.Popen], out: Path, timeout: float) -> None:
    """The sim ends with exit code 0 within ``timeout`` seconds (its log's tail otherwise)."""
    try:
        assert procs["sim"].wait(timeout=timeout) == 0, (out / "logs" / "sim.log").read_text()[-3000:]
    except subprocess.TimeoutExpired:
        pytest.fail("the sim did not finish: " + (out / "logs" / "sim.log").read_text()[-3000:])


def _netns_of(pid: int) -> str | None:
    try:
        return os.readlink(f"/proc/{pid}/ns/net")
    except OSError:
        return None


@pytest.mark.timeout(600)
def test_twenty_agents_as_clients_of_one_router_across_namespaces(lab20, tmp_path):
    n = ROUTER_AGENTS
    sc = small_scenario(n=n, steps=80, planner="utility")
    run_id = f"netns-router-{os.getpid()}"
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2) + "\n")
    write_keys(out / "keys", n, overwrite=True)
    router = f"tcp/{lab20.hub_ip}:{free_tcp_port(lab20.hub_ip)}"
    (out / "endpoints.json").write_text(json.dumps({"run_id": run_id, "hub": None, "radio": None,
                                                    "connect": [router], "mode": "client", "secure": False}))
    cmds = node_commands(out, run_id, n, None, [router], mode="client", deadline=30.0, startup_timeout=240.0,
                         supervised=False)
    for name, cmd in cmds.items():  # nobody listens or dials anything but the router
        assert "--listen" not in cmd and cmd.count("--connect") == 1 and router in cmd, name
    procs: dict[str, subprocess.Popen] = {}
    ready = out / "router.ready"
    try:
        procs["router"] = _start([sys.executable, "-m", "swarm.cli", "router", "--listen", router,
                                  "--ready-file", str(ready)], out / "logs" / "router.log")
        assert _wait(ready.is_file, 30), (out / "logs" / "router.log").read_text()[-2000:]
        for role in ("sim", "radio"):
            procs[role] = _start(cmds[role], out / "logs" / f"{role}.log")
        _start_agents_in_namespaces(procs, cmds, lab20, out, settle=20)
        _wait_for_sim(procs, out, 480)
        nodes = [name for name in procs if name != "router"]
        assert _wait(lambda: all(procs[x].poll() is not None for x in nodes), 60), "a node did not stop"
        codes = {name: procs[name].returncode for name in nodes}
        assert procs["router"].poll() is None, "the router died during the run"
    finally:
        _stop(procs)
    assert codes == {name: 0 for name in codes}, codes
    run = load_run(out, n)
    assert run["sim_json"]["status"] == "ok" and run["sim_json"]["failsafe"] == 0
    for k in range(n):
        assert run["agents_json"][k]["status"] == "stopped", (k, run["agents_json"][k]["status"])
    assert compare_with_reference(embedded_reference(sc), run) == []
