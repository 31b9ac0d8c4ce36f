"""The fault-injection suite: loss, noise, latency from tick 0; link flaps and
partitions that heal while the run goes on.  Each run ends with every surviving process alive
until the end and exiting cleanly, a status per robot, and the final map accuracy recorded
(``runs/faults-report.jsonl``).  ``pytest -m faults tests/swarm/faults``.

SIGKILL of an agent / the radio with restart and checkpoint restore, and sim restart, need the
nodes' restart support: see test_restart_agent.py and test_restart_services.py."""

import pytest

pytestmark = [pytest.mark.faults, pytest.mark.distributed, pytest.mark.timeout(300)]


@pytest.mark.parametrize("loss", [0.0, 0.1, 0.3, 0.5, 0.9])
def test_loss(held_run, loss):
    run = held_run(["--loss", str(loss)], steps=120)
    rep = run.finish()
    radio = rep["radio"]
    if loss == 0.0:
        assert radio["dropped_loss"] == 0
    else:
        assert radio["dropped_loss"] > 0
    assert rep["coverage"] > 0


@pytest.mark.parametrize("sigma", [0.001, 0.01])
def test_noise(held_run, sigma):
    rep = held_run(["--noise", str(sigma)], steps=120).finish()
    assert rep["coverage"] > 0


@pytest.mark.parametrize("latency", [1, 5, 10])
def test_latency(held_run, latency):
    rep = held_run(["--latency", str(latency)], steps=120).finish()
    assert rep["coverage"] > 0


def test_link_flaps(fault_run):
    # real-time clock (10 ticks/s): lockstep on a quiet machine outruns the fault commands
    run = fault_run(n=3, steps=200, clock="realtime").start()
    tick = run.wait_tick(10)
    for _ in range(3):
        run.faults("set", "--down", "--link", "0:1")
        tick = run.wait_tick(tick + 10)
        run.faults("set", "--up", "--link", "0:1")
        tick = run.wait_tick(tick + 10)
    run.faults("set", "--down")          # every link down ...
    tick = run.wait_tick(tick + 10)
    run.faults("clear")                  # ... and back to the configured radio
    rep = run.finish()
    assert rep["coverage"] > 0


def test_partition_heals(fault_run):
    run = fault_run(n=3, steps=150, clock="realtime").start()
    tick = run.wait_tick(10)
    run.faults("set", "--partition", "0:1,2")
    tick = run.wait_tick(tick + 30)
    run.faults("set", "--partition", "none")
    rep = run.finish()
    assert rep["coverage"] > 0
