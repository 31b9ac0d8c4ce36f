"""bench/soak.py: many agent processes, a long lockstep run, their memory sampled.

``test_soak_smoke`` (default suite): the same script with N = 5 and 300 ticks.
``test_soak_full`` (marker ``soak``, excluded from the default run; ``make soak``): N = 50,
5000 ticks, several minutes; passes when every tick ran, no setpoint was missed (failsafe 0),
the radio's and every agent's RSS at the end is within 10 % of its RSS after warm-up, and the
sim's grows no faster than twice its per-tick episode record (which it keeps by design).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh  # noqa: F401  (a hard dependency: a broken install fails here)

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "soak.py"


def _soak(tmp_path: Path, *argv: str, timeout: float) -> dict:
    report = tmp_path / "soak.json"
    res = subprocess.run([sys.executable, str(SCRIPT), *argv, "--out", str(tmp_path / "run"), "--json", str(report)],
                         capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert report.is_file(), res.stdout[-3000:] + res.stderr[-3000:]
    data = json.loads(report.read_text())
    data["_rc"], data["_stdout"] = res.returncode, res.stdout
    return data


def _check(r: dict, agents: int, ticks: int, max_drift: float) -> None:
    assert r["_rc"] == 0 and r["ok"], r["_stdout"][-3000:]
    assert (r["agents"], r["steps"], r["ticks"]) == (agents, ticks, ticks)
    assert r["failsafe"] == 0 and r["lost_robots"] == []
    assert r["ticks_per_s_sim"] > 0 and r["ticks_per_s_steady"] > 0
    names = {"sim", "radio", *(f"agent-{k}" for k in range(agents))}
    assert set(r["per_process"]) == names
    for name, p in r["per_process"].items():
        assert p["warm_kib"] > 10_000 and p["end_kib"] > 10_000, (name, p)  # real processes, not zombies
        assert p["end_tick"] > p["warm_tick"] >= r["warmup_tick"], (name, p)
        assert abs(p["drift_pct"]) <= max_drift, (name, p)  # the sim too: it journals its record
    assert set(r["roles"]) == {"sim", "radio", "agents"} and r["roles"]["agents"]["processes"] == agents
    assert "soak: N=" in r["_stdout"] and "max |RSS drift|" in r["_stdout"]


@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_soak_smoke(tmp_path):
    _check(_soak(tmp_path, "--smoke", timeout=280), agents=5, ticks=300, max_drift=10.0)


@pytest.mark.soak
@pytest.mark.distributed
@pytest.mark.timeout(3600)
def test_soak_full(tmp_path):
    _check(_soak(tmp_path, "--agents", "50", "--ticks", "5000", timeout=3500), agents=50, ticks=5000, max_drift=10.0)
