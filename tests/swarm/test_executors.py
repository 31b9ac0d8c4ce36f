"""Sweeps on Ray: the same numbers as local workers, the flags on every sweep, one-line errors.

Ray is part of the dev extra, so these tests import it outright: an environment without it
fails here instead of skipping the check.
"""

import json
import socket
import time
from collections.abc import Callable, Generator
from pathlib import Path
from typing import Any

import pytest
import ray

from swarm.cli import main
from swarm.errors import UsageError
from swarm.evaluation import map_in_workers, run_all
from swarm.executors import Executor, LocalExecutor, RayExecutor

GRID = ["eval", "grid", "--planner", "frontier,utility", "--agents", "2", "--difficulty", "0.2", "--episodes", "2",
        "--max-steps", "100", "--workers", "2"]


def _closed_port() -> int:
    """A local TCP port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sweep_files(out: Path) -> dict[str, str]:
    """Every number a grid sweep writes: per-episode metrics, tables, summary."""
    return {str(p.relative_to(out)): p.read_text() for p in sorted(out.rglob("*"))
            if p.suffix in (".jsonl", ".csv", ".json", ".md")}


@pytest.mark.timeout(300)
def test_grid_on_a_local_ray_instance_equals_local_workers(tmp_path, capsys):
    assert main([*GRID, "--out", str(tmp_path / "local")]) == 0
    local_err = capsys.readouterr().err
    started = time.perf_counter()
    assert main([*GRID, "--executor", "ray", "--out", str(tmp_path / "ray")]) == 0
    ray_err = capsys.readouterr().err
    print(f"ray sweep (init included): {time.perf_counter() - started:.1f} s")
    assert not ray.is_initialized(), "the command left its Ray instance running"
    local, on_ray = _sweep_files(tmp_path / "local"), _sweep_files(tmp_path / "ray")
    assert set(local) >= {"frontier/episodes.jsonl", "utility/episodes.jsonl", "summary.json"}
    assert on_ray == local
    episodes = [json.loads(line) for line in local["utility/episodes.jsonl"].splitlines()]
    assert [e["scenario"]["seed"] for e in episodes] == [0, 1]
    assert episodes[0]["distance_px"] != episodes[1]["distance_px"]  # two different worlds, not one result twice
    for err in (local_err, ray_err):  # progress bars count every episode on either executor
        assert "eval frontier: 100%" in err and "2/2" in err


class _Reversed(Executor):
    """Finishes items last to first, in this process: the worst order for a sweep's log."""

    def imap(self, fn: Callable[[Any], Any], items: list) -> Generator[tuple[int, Any], None, None]:
        for i in reversed(range(len(items))):
            yield i, fn(items[i])

    def close(self) -> None:
        pass


class _Item:
    def __init__(self, seed: int) -> None:
        self.seed = seed

    def to_dict(self) -> dict:
        return {"seed": self.seed}


def _echo(sc: dict) -> dict:
    return {**sc, "t80_s": None}


def test_results_and_log_keep_the_sweep_order_whatever_order_episodes_finish(tmp_path):
    results = run_all([_Item(s) for s in range(4)], _Reversed(), tmp_path, "order", episode=_echo)
    assert [r["seed"] for r in results] == [0, 1, 2, 3]
    logged = [json.loads(line)["seed"] for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert logged == [0, 1, 2, 3]
    assert list(map_in_workers(_square, [1, 2, 3], _Reversed())) == [1, 4, 9]
    assert list(map_in_workers(_square, [1, 2, 3], 1)) == [1, 4, 9]


def _square(x: int) -> int:
    return x * x


def _slow_first(x: int) -> int:
    """Item 0 finishes last, so the executor must put the results back in order."""
    time.sleep(1.5 if x == 0 else 0.0)
    return x * x


@pytest.mark.timeout(180)
def test_results_runs_on_the_executor_its_flags_name(tmp_path, monkeypatch, capsys):
    """``swarm eval results --executor ray`` hands a live Ray executor to its sections (the
    first one is replaced here by a probe, which then stops the command) and shuts Ray down."""
    import policies.controllers as controllers
    import swarm.cmd_results as cmd_results

    monkeypatch.setattr(controllers, "load_learned_controller", lambda *a, **k: None)  # the weights are not under test

    seen: dict[str, Any] = {}

    def probe(preset_name: str, seeds: list[int], ticks: int, workers: Any = 1) -> tuple[list[str], dict]:
        seen["executor"] = workers
        seen["results"] = list(map_in_workers(_slow_first, [0, 1, 2], workers))
        seen["ray_up"] = ray.is_initialized()
        raise UsageError("stopped by the test")

    monkeypatch.setattr(cmd_results, "_nav_section", probe)
    started = time.perf_counter()
    rc = main(["eval", "results", "--executor", "ray", "--workers", "2", "--episodes", "1", "--out", str(tmp_path / "r.md")])
    print(f"ray init + 3 tasks: {time.perf_counter() - started:.1f} s")
    assert rc == 2 and "stopped by the test" in capsys.readouterr().err
    assert isinstance(seen["executor"], RayExecutor) and seen["executor"].workers == 2
    assert seen["results"] == [0, 1, 4] and seen["ray_up"]
    assert not ray.is_initialized()


@pytest.mark.parametrize("sweep", ["grid", "results"])
def test_an_unreachable_address_is_one_line_before_anything_runs(tmp_path, capsys, sweep):
    port = _closed_port()
    out = tmp_path / "out"
    started = time.perf_counter()
    rc = main(["eval", sweep, "--executor", "ray", "--address", f"127.0.0.1:{port}", "--episodes", "1", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and f"--address 127.0.0.1:{port}: cannot reach a Ray cluster there" in err
    assert len(err.splitlines()) == 1
    assert time.perf_counter() - started < 30 and not out.exists() and not ray.is_initialized()


@pytest.mark.parametrize("address", ["nowhere", "host:notaport", "ray://:10001"])
def test_a_malformed_address_is_one_line(tmp_path, capsys, address):
    assert main([*GRID, "--executor", "ray", "--address", address, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"--address {address}: expected host:port" in err and len(err.splitlines()) == 1


def test_an_unknown_executor_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*GRID, "--executor", "dask", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "--executor" in err and "'dask'" in err and len(err.splitlines()) == 1


def test_an_address_without_ray_is_one_line(tmp_path, capsys):
    assert main([*GRID, "--address", "auto", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("--address auto needs --executor ray") and len(err.splitlines()) == 1


def test_ray_missing_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # what `import ray` meets where it is not installed
    assert main([*GRID, "--executor", "ray", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--executor ray needs the ray package" in err and len(err.splitlines()) == 1


def test_local_is_the_default(tmp_path):
    from swarm.cli import build_parser
    from swarm.executors import executor_from_args

    args = build_parser().parse_args([*GRID, "--out", str(tmp_path)])
    executor = executor_from_args(args)
    assert isinstance(executor, LocalExecutor) and executor.workers == 2
