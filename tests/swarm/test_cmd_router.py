"""``swarm router``: a zenoh router from the wheel that client-mode sessions meet through."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time

import pytest

from swarm.transport import Bridge, TransportSettings, free_tcp_port, open_session, tcp_endpoint

pytestmark = [pytest.mark.distributed, pytest.mark.timeout(120)]


def test_bad_endpoint_is_one_line_and_exit_2():
    r = subprocess.run([sys.executable, "-m", "swarm.cli", "router", "--listen", "nonsense"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "nonsense" in lines[0]


def test_two_clients_meet_through_the_router_and_it_stops_on_sigterm(tmp_path):
    ep = tcp_endpoint(free_tcp_port())
    ready = tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-m", "swarm.cli", "router", "--listen", ep, "--ready-file", str(ready)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        end = time.monotonic() + 30
        while not ready.is_file() and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.05)
        assert ready.is_file(), proc.stdout.read() if proc.poll() is not None else "router not ready in 30 s"

        async def main() -> bytes:
            with open_session(TransportSettings(mode="client", connect=(ep,))) as a, \
                    open_session(TransportSettings(mode="client", connect=(ep,))) as b:
                ba, bb = Bridge(a), Bridge(b)
                inbox = bb.subscribe("swarm/router-test/**")
                assert await ba.wait_subscribers(["swarm/router-test/x"], timeout=10)
                ba.put("swarm/router-test/x", b"through the router")
                return (await asyncio.wait_for(inbox.get(), 10)).payload

        assert asyncio.run(main()) == b"through the router"
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        out = proc.stdout.read()
        assert f"listening on {ep}" in out and "stopped" in out
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
