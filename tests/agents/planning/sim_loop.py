"""Test-only closed loop: the real kinematics and sensing, minds reduced to map unions.

Each robot's self maps are what it sensed; its fused maps are the union of every robot's
self maps when ``shared`` (a perfect radio), else its own.  Peers' states reach each other
one tick late, as over a lossless radio.  Good enough to exercise the planners end to end
without the project's radio and fusion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents import bitmaps
from agents.types import MindView, NeighbourSet, PeerMemory
from sim import kinematics, sensing
from sim.config import WorldConfig


def generated_spots(seed: int, k: int, size: int = 128, difficulty: float = 0.4) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    """A seeded generated map (size, size) bool, ``k`` distinct free spots (k, 2) ``(x, y)`` px
    of its largest free component, and the generator after drawing them."""
    from scipy import ndimage

    from sim import mapgen

    rng = np.random.default_rng(seed)
    g = mapgen.generate_map(size, difficulty, rng, clearing_radius=16)
    lab, _ = ndimage.label(~kinematics.forbidden_grid(g, WorldConfig(size=size).collision_radius))
    cells = np.argwhere(lab == np.argmax(np.bincount(lab.ravel())[1:]) + 1)[:, ::-1] + 0.5
    return g, cells[rng.choice(len(cells), k, replace=False)], rng


def room_map(size: int = 128) -> np.ndarray:
    """A hand-made map: border, two walls with doorways, a few boxes. (size, size) bool."""
    g = np.zeros((size, size), dtype=bool)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = True
    a, b = size // 3, 2 * size // 3
    g[:, a : a + 3] = True
    g[a - 10 : a + 10, a : a + 3] = False  # doorway 20 px
    g[b + 5 : b + 25, a : a + 3] = False
    g[b : b + 3, a:] = True
    g[b : b + 3, b - 10 : b + 10] = False
    g[20:30, b : b + 12] = True
    g[size - 25 : size - 15, 10:20] = True
    return g


@dataclass
class LoopResult:
    coverage: float
    obstacle_collisions: int
    robot_collisions: int
    distance: np.ndarray
    positions: np.ndarray
    targets: np.ndarray
    ticks: int


def make_view(
    tick: int, pos: np.ndarray, vel: np.ndarray, obs: np.ndarray, exp: np.ndarray,
    fused_obs: np.ndarray, fused_exp: np.ndarray, peers: PeerMemory, rows: np.ndarray | None = None,
) -> MindView:
    """A MindView of robots ``rows`` (default all) from bool maps (n, H, W)."""
    n = pos.shape[0]
    rows = np.arange(n) if rows is None else np.asarray(rows)
    m = 3
    nb = NeighbourSet(
        ids=np.full((rows.size, m), -1, dtype=np.int64), position=np.zeros((rows.size, m, 2)),
        velocity=np.zeros((rows.size, m, 2)), target=np.zeros((rows.size, m, 2)),
    )
    sub = PeerMemory(peers.last_tick[rows], peers.position[rows], peers.velocity[rows], peers.target[rows])
    return MindView(
        tick=tick, ids=rows.astype(np.int64), pos=pos[rows], vel=vel[rows], shape=obs.shape[1:],
        fused_obs=bitmaps.pack(fused_obs[rows]), fused_exp=bitmaps.pack(fused_exp[rows]),
        self_obs=bitmaps.pack(obs[rows]), self_exp=bitmaps.pack(exp[rows]), neighbours=nb, peers=sub,
    )


def run_loop(
    grid: np.ndarray, starts: np.ndarray, controller, steps: int, cfg: WorldConfig | None = None,
    shared: bool = True, stop_coverage: float = 1.01, seed: int = 0, on_tick=None,
) -> LoopResult:
    """Run ``controller`` (reset with ids 0..n-1) for ``steps`` ticks or to ``stop_coverage``;
    ``on_tick(view, accel, targets)`` sees every tick."""
    cfg = cfg or WorldConfig(size=grid.shape[0])
    n = starts.shape[0]
    h, w = grid.shape
    state = kinematics.RobotState.at_rest(starts)
    forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    obs = np.zeros((n, h, w), dtype=bool)
    exp = np.zeros((n, h, w), dtype=bool)
    peers = PeerMemory.empty(n, n)
    controller.reset(np.arange(n), seed)
    targets = starts.copy()
    tick = 0
    coverage = 0.0
    for tick in range(steps):
        origin, sensed, seen_obs = sensing.sense(grid, state.pos, cfg.sensing_radius)
        exp |= sensing.scatter_patches((h, w), origin, sensed)
        obs |= sensing.scatter_patches((h, w), origin, seen_obs)
        if shared:
            fo = np.broadcast_to(obs.any(0), obs.shape)
            fe = np.broadcast_to(exp.any(0), exp.shape)
        else:
            fo, fe = obs, exp
        coverage = float(exp.any(0).mean())
        if coverage >= stop_coverage:
            break
        view = make_view(tick, state.pos.copy(), state.vel.copy(), obs, exp, fo, fe, peers)
        accel, targets = controller.act(view)
        if on_tick is not None:
            on_tick(view, np.array(accel), np.array(targets))
        if shared:
            # What each robot sent at this tick arrives at the next one.
            for i in range(n):
                for j in range(n):
                    if i != j:
                        peers.last_tick[i, j] = tick
                        peers.position[i, j] = state.pos[j]
                        peers.velocity[i, j] = state.vel[j]
                        peers.target[i, j] = targets[j]
        state = kinematics.step(state, accel, grid, cfg, forbidden).state
    return LoopResult(
        coverage=coverage, obstacle_collisions=int(state.obstacle_collisions.sum()),
        robot_collisions=int(state.robot_collisions.sum()), distance=state.distance.copy(),
        positions=state.pos.copy(), targets=np.asarray(targets).copy(), ticks=tick + 1,
    )


@dataclass
class DriveResult:
    positions: np.ndarray  # (T + 1, n, 2)
    stuck: np.ndarray  # (T, n) bool
    accel: np.ndarray  # (T, n, 2)
    obstacle_collisions: int
    robot_collisions: int
    views: list


def drive(
    grid: np.ndarray, starts: np.ndarray, targets: np.ndarray, navigator, steps: int,
    cfg: WorldConfig | None = None, known: bool = True, record: bool = False,
) -> DriveResult:
    """Navigator alone toward fixed ``targets`` (n, 2); the map is fully known when
    ``known``, else revealed by sensing.  Peers hear each other one tick late."""
    cfg = cfg or WorldConfig(size=grid.shape[0])
    n = starts.shape[0]
    h, w = grid.shape
    state = kinematics.RobotState.at_rest(starts)
    forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    obs = np.broadcast_to(grid, (n, h, w)).copy() if known else np.zeros((n, h, w), bool)
    exp = np.ones((n, h, w), bool) if known else np.zeros((n, h, w), bool)
    peers = PeerMemory.empty(n, n)
    navigator.reset(np.arange(n), 0)
    pos_hist, stuck_hist, acc_hist, views = [state.pos.copy()], [], [], []
    for tick in range(steps):
        if not known:
            origin, sensed, seen = sensing.sense(grid, state.pos, cfg.sensing_radius)
            exp |= sensing.scatter_patches((h, w), origin, sensed)
            obs |= sensing.scatter_patches((h, w), origin, seen)
        view = make_view(tick, state.pos.copy(), state.vel.copy(), obs, exp, obs, exp, peers)
        if record:
            views.append(view)
        accel, stuck = navigator.accelerate(view, targets, np.full(n, tick == 0))
        for i in range(n):
            for j in range(n):
                if i != j:
                    peers.last_tick[i, j] = tick
                    peers.position[i, j] = state.pos[j]
                    peers.velocity[i, j] = state.vel[j]
                    peers.target[i, j] = targets[j]
        peers = PeerMemory(peers.last_tick.copy(), peers.position.copy(), peers.velocity.copy(), peers.target.copy())
        state = kinematics.step(state, accel, grid, cfg, forbidden).state
        pos_hist.append(state.pos.copy())
        stuck_hist.append(np.asarray(stuck).copy())
        acc_hist.append(np.asarray(accel).copy())
    return DriveResult(
        np.array(pos_hist), np.array(stuck_hist), np.array(acc_hist),
        int(state.obstacle_collisions.sum()), int(state.robot_collisions.sum()), views,
    )


def row_view(view: MindView, i: int) -> MindView:
    """Batch row ``i`` of ``view`` as a view of one robot (what an agent process sees)."""
    nb = view.neighbours
    return MindView(
        tick=view.tick, ids=view.ids[i : i + 1], pos=view.pos[i : i + 1], vel=view.vel[i : i + 1], shape=view.shape,
        fused_obs=view.fused_obs[i : i + 1], fused_exp=view.fused_exp[i : i + 1],
        self_obs=view.self_obs[i : i + 1], self_exp=view.self_exp[i : i + 1],
        neighbours=NeighbourSet(nb.ids[i : i + 1], nb.position[i : i + 1], nb.velocity[i : i + 1], nb.target[i : i + 1]),
        peers=PeerMemory(view.peers.last_tick[i : i + 1], view.peers.position[i : i + 1], view.peers.velocity[i : i + 1],
            view.peers.target[i : i + 1]),
    )
