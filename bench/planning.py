"""Timing of the classical planners: ms per waypoint replan and ms per navigator tick.

Run: ``.venv/bin/python bench/planning.py [--sizes 256 512] [--repeats 20] [--ticks 100]``.

The scene: an Algorithm-1 map (d = 0.3) of which about half is explored (sensor disks
around points of a random walk through free space), the fused maps equal to the ground
truth on the explored cells.  Replans: robots at random explored free cells.  Navigator:
N = 20 robots with targets from the frontier planner, moving under the real kinematics;
closed loop: the whole controller for N = 20 from the spawn in the centre clearing;
the explored map grows with what they sense; times are CPU time of this process (``time.process_time``: the machine is shared, wall
time varies with the load of others); the reported tick time includes the path plans
triggered by the new targets (first tick) and by newly seen obstacles.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents import bitmaps  # noqa: E402
from agents.planning import make_controller  # noqa: E402
from agents.types import MindView, NeighbourSet, PeerMemory  # noqa: E402
from sim import kinematics, mapgen, sensing  # noqa: E402
from sim.config import EpisodeConfig, WorldConfig  # noqa: E402


def half_explored(size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground map and an explored mask covering about half of it, both (size, size) bool."""
    rng = np.random.default_rng(seed)
    grid = mapgen.generate_map(size, 0.3, rng)
    free = ~kinematics.forbidden_grid(grid, 3.0)
    explored = np.zeros_like(grid)
    yy, xx = np.mgrid[0:size, 0:size]
    pos = np.array([size / 2, size / 2])
    while explored.mean() < 0.5:
        step = rng.normal(0, 25, 2)
        cand = np.clip(pos + step, 1, size - 2)
        if free[int(cand[1]), int(cand[0])]:
            pos = cand
            explored |= (xx + 0.5 - pos[0]) ** 2 + (yy + 0.5 - pos[1]) ** 2 <= 30.0**2
    return grid, explored


def view_of(
    grid: np.ndarray, explored: np.ndarray, pos: np.ndarray, vel: np.ndarray, tick: int,
    targets: np.ndarray | None = None,
) -> MindView:
    """Every robot with the same fused maps; peers heard last tick (a lossless radio)."""
    n = pos.shape[0]
    obs = np.broadcast_to(bitmaps.pack(grid & explored), (n,) + (grid.shape[0], bitmaps.words_per_row(grid.shape[1])))
    exp = np.broadcast_to(bitmaps.pack(explored), obs.shape)
    nb = NeighbourSet(np.full((n, 3), -1, np.int64), np.zeros((n, 3, 2)), np.zeros((n, 3, 2)), np.zeros((n, 3, 2)))
    peers = PeerMemory.empty(n, n)
    if tick > 0:
        off = ~np.eye(n, dtype=bool)
        peers.last_tick[off] = tick - 1
        peers.position[:] = pos[None, :, :]
        peers.velocity[:] = vel[None, :, :]
        peers.target[:] = (pos if targets is None else targets)[None, :, :]
    return MindView(tick, np.arange(n, dtype=np.int64), pos, vel, grid.shape, obs, exp, obs, exp, nb, peers)


def random_free(grid: np.ndarray, explored: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    ok = explored & ~kinematics.forbidden_grid(grid, 4.5)
    rr, cc = np.nonzero(ok)
    k = rng.choice(rr.size, size=n, replace=False)
    return np.stack([cc[k] + 0.5, rr[k] + 0.5], axis=1)


def bench_replans(size: int, repeats: int) -> dict[str, list[float]]:
    grid, explored = half_explored(size, seed=1)
    rng = np.random.default_rng(2)
    out: dict[str, list[float]] = {}
    cfg = WorldConfig(size=size)
    for name in ("frontier", "utility"):
        ctl = make_controller(name, cfg, EpisodeConfig())
        ctl.reset(np.arange(1), 0)
        times = []
        for pos in random_free(grid, explored, repeats, rng):
            view = view_of(grid, explored, pos[None, :], np.zeros((1, 2)), 0)
            view.map("fused_obs", 0), view.map("fused_exp", 0)  # unpacking is the mind's cost
            t0 = time.process_time()
            ctl.planner.choose(view, np.ones(1, dtype=bool))
            times.append((time.process_time() - t0) * 1e3)
        out[name] = times
    return out


def bench_navigator(size: int, ticks: int, n: int = 20) -> tuple[list[float], int]:
    grid, explored = half_explored(size, seed=1)
    cfg = WorldConfig(size=size)
    rng = np.random.default_rng(3)
    ctl = make_controller("frontier", cfg, EpisodeConfig())
    ctl.reset(np.arange(n), 0)
    pos = random_free(grid, explored, n, rng)
    state = kinematics.RobotState.at_rest(pos)
    view = view_of(grid, explored, state.pos, state.vel, 0)
    targets = ctl.planner.choose(view, np.ones(n, dtype=bool))
    forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    times = []
    new = np.ones(n, dtype=bool)
    for k in range(ticks):
        view = view_of(grid, explored, state.pos.copy(), state.vel.copy(), k, targets)
        t0 = time.process_time()
        accel, _ = ctl.navigator.accelerate(view, targets, new)
        times.append((time.process_time() - t0) * 1e3)
        new = np.zeros(n, dtype=bool)
        state = kinematics.step(state, accel, grid, cfg, forbidden).state
        explored = explored | sensing.sensed_mask(grid, state.pos, cfg.sensing_radius).any(0)
    return times, (int(state.obstacle_collisions.sum()), int(state.robot_collisions.sum()))


def bench_closed_loop(size: int, name: str, ticks: int, n: int = 20) -> tuple[list[float], int, tuple[int, int], float]:
    """The whole controller (planner + navigator) from the spawn, robots sharing one map
    (a perfect radio).  Returns CPU ms per tick, choices, collisions, final coverage."""
    cfg = WorldConfig(size=size)
    grid = mapgen.generate_map(size, 0.3, np.random.default_rng(4))
    state = kinematics.RobotState.at_rest(kinematics.spawn(n, grid, cfg, np.random.default_rng(5)))
    forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    ctl = make_controller(name, cfg, EpisodeConfig())
    ctl.reset(np.arange(n), 0)
    obs = np.zeros_like(grid)
    exp = np.zeros_like(grid)
    targets = state.pos.copy()
    times = []
    for k in range(ticks):
        origin, sensed, seen = sensing.sense(grid, state.pos, cfg.sensing_radius)
        exp |= sensing.scatter_patches(grid.shape, origin, sensed).any(0)
        obs |= sensing.scatter_patches(grid.shape, origin, seen).any(0)
        if exp.mean() >= 0.8:
            break
        view = view_of(grid, exp, state.pos.copy(), state.vel.copy(), k, targets)
        t0 = time.process_time()
        accel, targets = ctl.act(view)
        times.append((time.process_time() - t0) * 1e3)
        state = kinematics.step(state, accel, grid, cfg, forbidden).state
    hits = (int(state.obstacle_collisions.sum()), int(state.robot_collisions.sum()))
    return times, ctl.choices, hits, float(exp.mean())


def summary(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"mean {a.mean():6.2f}  median {np.median(a):6.2f}  p90 {np.percentile(a, 90):6.2f}  max {a.max():6.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument("--loop-ticks", type=int, default=300)
    args = ap.parse_args()
    for size in args.sizes:
        for name, ms in bench_replans(size, args.repeats).items():
            print(f"{size:4d}  replan {name:8s}  ms: {summary(ms)}")
        ms, hits = bench_navigator(size, args.ticks)
        print(f"{size:4d}  navigator N=20 tick  ms: {summary(ms)}  (first tick plans 20 paths: {ms[0]:.1f} ms; collisions "
              f"obstacle/robot {hits})")
        print(f"{size:4d}  navigator N=20 tick, steady (ticks 2+) ms: {summary(ms[1:])}")
        for name in ("frontier", "utility"):
            ms, choices, hits, cov = bench_closed_loop(size, name, args.loop_ticks)
            print(
                f"{size:4d}  controller {name:8s} N=20 tick ms: {summary(ms)}  "
                f"({len(ms)} ticks from spawn, {choices / max(len(ms), 1):.2f} choices/tick, "
                f"coverage {cov:.2f}, collisions obstacle/robot {hits})"
            )


if __name__ == "__main__":
    main()
