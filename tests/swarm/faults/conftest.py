"""Fixtures of the fault-injection suite over the distributed runtime.

Run it alone with ``pytest -m faults tests/swarm/faults`` (the ``faults`` marker is in
pyproject's markers list; registered here too when missing).  Every run ends with
:func:`finish`, which asserts that every surviving process is alive until the end and exited
cleanly, and records a status per robot and the final map accuracy in
``$SWARM_FAULTS_REPORT`` (default ``runs/faults-report.jsonl``) and in the test's
``record_property`` (JUnit XML).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

from swarm import cli  # noqa: E402
from swarm.scenario import small_scenario  # noqa: E402
from tests.swarm.helpers import BackgroundRun, load_run, pids_alive, wait_for_progress  # noqa: E402

REPORT = Path(os.environ.get("SWARM_FAULTS_REPORT", "runs/faults-report.jsonl"))


def pytest_configure(config):
    markers = config.getini("markers")
    if not any(str(m).startswith("faults:") for m in markers):
        config.addinivalue_line("markers", "faults: fault-injection suite over the distributed runtime")


def pytest_collection_modifyitems(items):
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.faults)
            item.add_marker(pytest.mark.distributed)


def faults_cli(out: Path, *argv: str) -> None:
    """``swarm faults ARGV --run-dir OUT`` (returns once the radio holds the command)."""
    assert cli.main(["faults", *argv, "--run-dir", str(out)]) == 0


def _kill_leftovers(out: Path) -> list[int]:
    left = pids_alive(out)
    for pid in left:
        try:
            os.killpg(pid, signal.SIGKILL)
        except OSError:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
    return left


class FaultRun:
    """One distributed run under faults: start it, disturb it, finish it, report it."""

    def __init__(self, tmp_path: Path, request, n: int, steps: int, **options) -> None:
        self.sc = small_scenario(n=n, steps=steps, planner=options.pop("planner", "random"))
        self.out = tmp_path / "run"
        self.request = request
        self.n = n
        options.setdefault("run_timeout", 240)
        self.bg = BackgroundRun(self.sc, self.out, **options)
        self.extra: list[subprocess.Popen] = []
        self.result = None

    def start(self) -> FaultRun:
        self.bg.start()
        return self

    def alive(self) -> bool:
        return self.bg.thread.is_alive()

    def wait_tick(self, tick: int, timeout: float = 90.0) -> int:
        return wait_for_progress(self.out, tick, timeout=timeout, alive=self.alive)

    def faults(self, *argv: str) -> None:
        faults_cli(self.out, *argv)

    def processes(self) -> dict:
        return json.loads((self.out / "processes.json").read_text())

    def finish(self, timeout: float = 240.0, lost: tuple[int, ...] = ()) -> dict:
        """Join the run; assert every robot not in ``lost`` and the services ended cleanly;
        record and return ``{"status": {robot: status}, "accuracy": ..., ...}``."""
        _, metrics, curve, _ = self.result = self.bg.join(timeout)
        for p in self.extra:  # a held robot started by hand
            p.wait(timeout=60)
        run = load_run(self.out, self.n)
        status = {r: run["agents_json"].get(r, {}).get("status", "missing") for r in range(self.n)}
        codes = metrics["distributed"]["processes"]
        report = {
            "test": self.request.node.nodeid, "status": status, "accuracy": metrics.get("accuracy"),
            "coverage": metrics.get("coverage"), "ticks": metrics.get("steps"),
            "failsafe": metrics["distributed"].get("failsafe"), "radio": metrics.get("radio"),
            "rejects": metrics["distributed"].get("rejects"), "exit_codes": codes,
            "lost_robots": metrics["distributed"].get("lost_robots"), "time": time.time(),
        }
        REPORT.parent.mkdir(parents=True, exist_ok=True)
        with REPORT.open("a") as fh:
            fh.write(json.dumps(report, default=str) + "\n")
        for k in ("status", "accuracy", "coverage", "failsafe"):
            self.request.node.user_properties.append((k, json.dumps(report[k], default=str)))
        for r in range(self.n):
            if r not in lost:
                assert status[r] == "stopped", f"robot {r}: {status[r]}"
                code = codes.get(f"agent-{r}", 0 if all(p.returncode == 0 for p in self.extra) else None)
                assert code == 0, f"robot {r} exited {code}"
        assert codes.get("sim") == 0 and codes.get("radio") == 0, codes
        assert not pids_alive(self.out)
        assert report["accuracy"] is not None and 0.0 <= report["accuracy"] <= 1.0
        self.report = report
        return report

    def cleanup(self) -> list[int]:
        for p in self.extra:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        if self.bg.thread.is_alive():
            _kill_leftovers(self.out)
            self.bg.thread.join(30)
        return _kill_leftovers(self.out)


@pytest.fixture
def fault_run(tmp_path, request) -> Iterator:
    """Factory: ``run = fault_run(n=3, steps=200, **distributed_options)``; every run started
    through it is cleaned up (process groups SIGKILLed) whatever the test did."""
    runs: list[FaultRun] = []

    def make(n: int = 3, steps: int = 200, **options) -> FaultRun:
        r = FaultRun(tmp_path / f"r{len(runs)}", request, n, steps, **options)
        runs.append(r)
        return r

    yield make
    leftovers = [pid for r in runs for pid in r.cleanup()]
    assert not leftovers, f"processes still running after the test: {leftovers}"


@pytest.fixture
def held_run(fault_run):
    """Factory: a run with robot ``hold`` held; ``faults`` are set before tick 0 (deterministic),
    then the held robot starts with the printed command."""
    from tests.swarm.helpers import wait_for_file

    def make(fault_argv: list | None = None, n: int = 3, steps: int = 150, hold: int = 0, **options) -> FaultRun:
        run = fault_run(n=n, steps=steps, hold=hold, **options).start()
        held = json.loads(wait_for_file(run.out / "hold.json", 90).read_text())
        if fault_argv:
            run.faults("set", *fault_argv)
        log = open(run.out.parent / "held.log", "wb")
        proc = subprocess.Popen(held["command"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        run.extra.append(proc)
        return run

    return make
