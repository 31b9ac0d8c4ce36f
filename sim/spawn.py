"""Where the robots of a run start: the centre clearing, anywhere on the map, or given positions.

Conventions as in :mod:`sim.kinematics`: positions ``(x, y)`` px float64, a robot stands in cell
``(row, col) = (floor(y), floor(x))``; maps are (H, W) bool, True = obstacle.  Every mode keeps
the robots at least ``2 * collision_radius + margin`` px apart (7 px with the presets), so no
pair collides at tick 0, and off forbidden cells (:func:`sim.kinematics.forbidden_grid`).

- ``centre``: :func:`sim.kinematics.spawn`, the central clearing of Algorithm 1 (about 50
  robots fit in the presets' 32 px clearing); the evaluation tables use it.
- ``anywhere``: :func:`spawn_anywhere`, seeded positions across the largest 4-connected
  component of non-forbidden cells, as the paper's "random positions within the unknown
  environment".
- ``given``: :func:`check_given`, one position per robot in robot-id order (a user's file),
  checked against the map rather than drawn.

Impossible requests raise :class:`SpawnError` (a ValueError) with a one-line message.  Before a
sampler runs, :func:`packing_bound` rules out teams that cannot fit at all, so a request for
thousands of robots fails at once instead of after every rejection round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from . import kinematics
from .config import WorldConfig

__all__ = ["SpawnConfig", "SpawnError", "SPAWN_MODES", "json_point", "start_positions", "spawn_anywhere", "check_given",
           "packing_bound", "min_separation"]

SPAWN_MODES = ("centre", "anywhere", "given")
"""The values of :attr:`SpawnConfig.mode`."""


class SpawnError(ValueError):
    """The robots cannot start as asked; the message is one line.  ``index``: the offending
    given position (robot id), or None when the request as a whole is impossible."""

    def __init__(self, message: str, index: int | None = None) -> None:
        super().__init__(message)
        self.index = index


@dataclass(frozen=True)
class SpawnConfig:
    """How a run places its robots at tick 0 (see the module docstring for the modes).

    ``positions``: with ``mode="given"``, one ``(x, y)`` px per robot, robot 0 first.
    ``labels``: how messages name each given position (e.g. ``"line 4"`` of the file it came
    from); a hint for people, not part of what the run is (ignored by ``==`` and :meth:`to_json`).
    """

    mode: str = "centre"
    positions: tuple[tuple[float, float], ...] = ()
    labels: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if self.mode not in SPAWN_MODES:
            raise ValueError(f"unknown spawn mode {self.mode!r} (known: {', '.join(SPAWN_MODES)})")
        if (self.mode == "given") != bool(self.positions):
            raise ValueError("start positions are given exactly when the spawn mode is 'given'")
        pos = tuple((float(x), float(y)) for x, y in self.positions)
        if not all(math.isfinite(v) for p in pos for v in p):
            raise ValueError("start positions must be finite numbers")
        object.__setattr__(self, "positions", pos)
        if self.labels and len(self.labels) != len(pos):
            raise ValueError(f"{len(self.labels)} labels for {len(pos)} start positions")

    def to_json(self) -> str | list[list[float]]:
        """``"centre"``, ``"anywhere"`` or the given positions as ``[[x, y], ...]``."""
        return [list(p) for p in self.positions] if self.mode == "given" else self.mode

    @classmethod
    def from_json(cls, value: object) -> SpawnConfig:
        """The inverse of :meth:`to_json`; ValueError (one line) on anything else."""
        if value in ("centre", "anywhere"):
            return cls(str(value))
        if not isinstance(value, list) or not value:
            raise ValueError(f"spawn must be 'centre', 'anywhere' or a non-empty list of [x, y], got {value!r:.60}")
        points = []
        for i, p in enumerate(value):
            point = json_point(p)
            if point is None:
                raise ValueError(f"spawn position {i} must be [x, y] of finite numbers, got {p!r:.60}")
            points.append(point)
        return cls("given", tuple(points))

    def name(self, i: int) -> str:
        """How messages name given position ``i``: ``start position 3`` or ``start position 3 (line 5)``."""
        return f"start position {i}" + (f" ({self.labels[i]})" if self.labels else "")


def json_point(p: object) -> tuple[float, float] | None:
    """``p`` as (x, y) if it is a decoded JSON pair of finite numbers, else None.  A bool is
    no number, and an integer too large for a float is not finite (``float`` would raise)."""
    if not isinstance(p, list) or len(p) != 2:
        return None
    out: list[float] = []
    for v in p:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return None
        try:
            f = float(v)
        except OverflowError:
            return None
        if not math.isfinite(f):
            return None
        out.append(f)
    return out[0], out[1]


def min_separation(cfg: WorldConfig, margin: float = 1.0) -> float:
    """Smallest distance (px) between two start positions: two bodies plus ``margin``."""
    return 2.0 * cfg.collision_radius + margin


def packing_bound(region: np.ndarray, min_dist: float) -> int:
    """An upper bound on how many points ``min_dist`` apart fit in the cells of ``region`` (H, W) bool.

    The disks of radius ``r = min_dist / 2`` around such points are disjoint and lie within
    ``r`` of the region; every cell they touch has its centre within ``r + sqrt(2)`` of a region
    cell's centre.  So ``n * pi * r^2`` is at most the number of those cells.
    """
    r = 0.5 * float(min_dist)
    if r <= 0.0:
        return int(region.sum())
    pad = int(math.ceil(r + 2.0))
    dist = ndimage.distance_transform_edt(~np.pad(np.asarray(region, dtype=bool), pad))
    area = int((dist <= r + math.sqrt(2.0)).sum())
    return int(area / (math.pi * r * r))


def _sample(cells: np.ndarray, n: int, rng: np.random.Generator, min_dist: float, max_rounds: int) -> np.ndarray:
    """Up to ``n`` uniform points (x, y) in the cells (K, 2) (row, col), pairwise >= ``min_dist``.

    Rejection sampling in batches of ``8 * missing`` draws: a draw is kept when it is at least
    ``min_dist`` from every point kept so far, greedily in draw order (deterministic for a
    given ``rng`` state).  Neighbour queries go through k-d trees, so a batch costs about
    O(k log n) rather than O(k n).  Returns (m, 2), m < n when ``max_rounds`` ran out.
    """
    placed = np.zeros((0, 2))
    for _ in range(max_rounds):
        if len(placed) >= n:
            break
        k = max(8 * (n - len(placed)), 32)
        cand = cells[rng.integers(0, len(cells), size=k)][:, ::-1] + rng.random((k, 2))
        if len(placed):
            d, _ = cKDTree(placed).query(cand, k=1)
            cand = cand[d >= min_dist]
        if len(cand) == 0:
            continue
        pairs = cKDTree(cand).query_pairs(min_dist, output_type="ndarray")
        close = pairs[np.hypot(*(cand[pairs[:, 0]] - cand[pairs[:, 1]]).T) < min_dist] if len(pairs) else pairs
        earlier: list[list[int]] = [[] for _ in range(len(cand))]
        for a, b in close:
            lo, hi = (int(a), int(b)) if a < b else (int(b), int(a))
            earlier[hi].append(lo)
        kept = np.zeros(len(cand), dtype=bool)
        need = n - len(placed)
        for i in range(len(cand)):
            if not any(kept[j] for j in earlier[i]):
                kept[i] = True
                need -= 1
                if need == 0:
                    break
        placed = np.vstack([placed, cand[kept]])
    return placed[:n]


def spawn_anywhere(
    n: int,
    grid: np.ndarray,
    cfg: WorldConfig,
    rng: np.random.Generator,
    *,
    margin: float = 1.0,
    forbidden: np.ndarray | None = None,
    max_rounds: int = 200,
) -> np.ndarray:
    """Random start positions (n, 2) float64 (x, y) px across the largest free component.

    Uniform over the non-forbidden cells of the largest 4-connected component of the map (so
    every robot can reach every other one's start), at least ``2 * collision_radius + margin``
    px apart.  Deterministic for a given ``rng`` state.  SpawnError when ``n`` robots cannot
    fit there (:func:`packing_bound`) or were not placed after ``max_rounds`` batches.
    """
    if n < 0:
        raise SpawnError(f"n must be >= 0, got {n}")
    grid = np.asarray(grid, dtype=bool)
    if forbidden is None:
        forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    try:
        region = kinematics.largest_component(~forbidden)
    except ValueError as exc:
        raise SpawnError(str(exc)) from None
    min_dist = min_separation(cfg, margin)
    where = f"in the largest free region of the {grid.shape[1]} x {grid.shape[0]} px map ({int(region.sum())} cells)"
    bound = packing_bound(region, min_dist)
    if n > bound:
        raise SpawnError(f"cannot spawn {n} robots {min_dist} px apart {where}: at most {bound} fit there")
    placed = _sample(np.argwhere(region), n, rng, min_dist, max_rounds)
    if len(placed) < n:
        raise SpawnError(f"cannot spawn {n} robots {min_dist} px apart {where}: placed {len(placed)} in {max_rounds} rounds")
    return placed


def _spawn_centre(n: int, grid: np.ndarray, cfg: WorldConfig, rng: np.random.Generator, forbidden: np.ndarray) -> np.ndarray:
    """:func:`sim.kinematics.spawn` (same draws), failing at once when the team cannot fit."""
    h, w = grid.shape
    radius = float(cfg.clearing_radius)
    try:
        if n > 0:
            cells, centre = kinematics.spawn_region(~forbidden, np.array([w / 2.0, h / 2.0]), radius)
            region = np.zeros(grid.shape, dtype=bool)
            region[cells[:, 0], cells[:, 1]] = True
            min_dist = min_separation(cfg)
            bound = packing_bound(region, min_dist)
            if n > bound:
                raise SpawnError(f"cannot spawn {n} robots {min_dist} px apart within {radius} px of centre "
                                 f"{tuple(centre.tolist())}: at most {bound} fit there ({len(cells)} free cells)")
        return kinematics.spawn(n, grid, cfg, rng, forbidden=forbidden)
    except SpawnError:
        raise
    except ValueError as exc:
        raise SpawnError(str(exc)) from None


def check_given(
    spec: SpawnConfig,
    n: int,
    grid: np.ndarray,
    cfg: WorldConfig,
    *,
    margin: float = 1.0,
    forbidden: np.ndarray | None = None,
) -> np.ndarray:
    """``spec.positions`` as (n, 2) float64 once they are usable: exactly ``n`` of them, each
    inside the map, not in an obstacle nor in a forbidden cell, and pairwise at least
    ``2 * collision_radius + margin`` px apart.  SpawnError naming the first offending one."""
    pos = np.asarray(spec.positions, dtype=np.float64).reshape(-1, 2)
    if len(pos) != n:
        raise SpawnError(f"{len(pos)} start positions given for {n} robots")
    grid = np.asarray(grid, dtype=bool)
    h, w = grid.shape
    if forbidden is None:
        forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    for i, (x, y) in enumerate(pos):
        at = f"{spec.name(i)} ({x:g}, {y:g}) px"
        if not (0.0 <= x < w and 0.0 <= y < h):
            raise SpawnError(f"{at} is outside the {w} x {h} px map", i)
        if grid[int(y), int(x)]:
            raise SpawnError(f"{at} lies in an obstacle", i)
        if forbidden[int(y), int(x)]:
            raise SpawnError(f"{at} is within the collision radius ({cfg.collision_radius:g} px) of an obstacle "
                             f"or the map's edge", i)
    min_dist = min_separation(cfg, margin)
    if n > 1:
        pairs = cKDTree(pos).query_pairs(min_dist, output_type="ndarray")
        gaps = np.hypot(*(pos[pairs[:, 0]] - pos[pairs[:, 1]]).T) if len(pairs) else np.zeros(0)
        close = pairs[gaps < min_dist]
        if len(close):
            lo, hi = close.min(axis=1), close.max(axis=1)
            k = int(np.lexsort((lo, hi))[0])  # the first robot that stands too close to an earlier one
            a, b = int(lo[k]), int(hi[k])
            gap = float(np.hypot(*(pos[a] - pos[b])))
            what = "the same position" if gap == 0.0 else f"{gap:.3g} px apart"
            raise SpawnError(f"{spec.name(a)} and {spec.name(b)} are {what}; robots start at least {min_dist} px apart", b)
    return pos


def start_positions(
    spec: SpawnConfig,
    n: int,
    grid: np.ndarray,
    cfg: WorldConfig,
    rng: np.random.Generator,
    *,
    forbidden: np.ndarray | None = None,
) -> np.ndarray:
    """Start positions (n, 2) float64 (x, y) px of a run's ``n`` robots under ``spec``.

    ``rng``: the run's spawn stream (unused with given positions); ``forbidden``: the map's
    :func:`sim.kinematics.forbidden_grid`, when the caller has it.  SpawnError (one line) when
    the robots cannot start as asked.
    """
    grid = np.asarray(grid, dtype=bool)
    if forbidden is None:
        forbidden = kinematics.forbidden_grid(grid, cfg.collision_radius)
    if spec.mode == "anywhere":
        return spawn_anywhere(n, grid, cfg, rng, forbidden=forbidden)
    if spec.mode == "given":
        return check_given(spec, n, grid, cfg, forbidden=forbidden)
    return _spawn_centre(n, grid, cfg, rng, forbidden)

