"""Episode metrics: coverage, map accuracy (paper Sec. 7.3), times to a coverage fraction,
area under the coverage curve, overlap, and a per-tick recorder that summarises an episode.

Time convention: ``curve[k]`` is the collective coverage recorded at tick ``k`` (k = 0 is
the first tick, whose sensing happens before any move), i.e. what the robots had sensed at
simulated time ``k * dt``.  So a team that covers 80 % with its initial sensing has T80 = 0 s,
and T80 = k * dt means k moves were made before the sensing that reached 80 %.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "coverage",
    "collective_explored",
    "map_accuracy",
    "time_to_fraction",
    "curve_area",
    "overlap_ratio",
    "EpisodeRecorder",
]


def coverage(explored_any: np.ndarray) -> float:
    """Fraction of all cells (obstacles and border included) explored: (H, W) bool -> [0, 1].

    The paper's completion condition (eq. 2) asks for every cell, so the denominator is H * W.
    """
    explored_any = np.asarray(explored_any, dtype=bool)
    return float(explored_any.mean()) if explored_any.size else 0.0


def collective_explored(fused_exp: np.ndarray) -> np.ndarray:
    """OR over robots: (N, H, W) bool -> (H, W) bool.  Works for any per-robot map stack
    (e.g. the collective obstacle map from the fused obstacle maps)."""
    return np.any(np.asarray(fused_exp, dtype=bool), axis=0)


def map_accuracy(ground: np.ndarray, obstacles: np.ndarray, explored: np.ndarray) -> float:
    """Paper Sec. 7.3: fraction of explored cells where the collective obstacle map agrees
    with the ground truth.  All three (H, W) bool.  Returns 1.0 when nothing is explored
    (no cell is claimed, so none is wrong; keeps the value a float for JSON)."""
    ground = np.asarray(ground, dtype=bool)
    obstacles = np.asarray(obstacles, dtype=bool)
    explored = np.asarray(explored, dtype=bool)
    total = int(explored.sum())
    if total == 0:
        return 1.0
    return float(((ground == obstacles) & explored).sum() / total)


def time_to_fraction(curve: np.ndarray, fraction: float, dt: float) -> float | None:
    """Simulated seconds ``k * dt`` of the first tick k with ``curve[k] >= fraction``;
    None if the curve (T,) never gets there."""
    curve = np.asarray(curve, dtype=np.float64).reshape(-1)
    hit = np.flatnonzero(curve >= fraction)
    return float(hit[0] * dt) if hit.size else None


def curve_area(curve: np.ndarray, dt: float, horizon_s: float | None = None) -> float:
    """Mean coverage over ``[0, horizon_s]``: the trapezoid area under coverage vs time
    (coverage * s) divided by the horizon, so it lies in [0, 1] and higher means faster.

    ``horizon_s`` defaults to the curve's own span ``(T - 1) * dt``.  A longer horizon holds the
    last value (an episode that stopped early keeps its final coverage), so runs that stop at
    different ticks compare fairly when given the same horizon (e.g. ``max_steps * dt``).  A
    horizon shorter than the curve cuts it.  One sample: that value.  Empty curve: 0.0.
    """
    curve = np.asarray(curve, dtype=np.float64).reshape(-1)
    if curve.size == 0:
        return 0.0
    span = (curve.size - 1) * dt
    horizon = span if horizon_s is None else float(horizon_s)
    if horizon <= 0.0:
        return float(curve[0])
    t = np.arange(curve.size) * dt
    if horizon > span:
        t = np.append(t, horizon)
        curve = np.append(curve, curve[-1])
    elif horizon < span:
        value = np.interp(horizon, t, curve)
        keep = t < horizon
        t = np.append(t[keep], horizon)
        curve = np.append(curve[keep], value)
    area = float(np.sum((curve[1:] + curve[:-1]) * np.diff(t)) / 2.0)
    return area / horizon


def overlap_ratio(self_exp: np.ndarray) -> float:
    """Redundancy of exploration: sum of each robot's self-explored cell count divided by the
    size of their union, (N, H, W) bool -> float in [1, N].  1.0 means no cell was explored by
    two robots; N means all explored the same cells.  1.0 when nothing is explored."""
    self_exp = np.asarray(self_exp, dtype=bool)
    union = int(self_exp.any(axis=0).sum())
    if union == 0:
        return 1.0
    return float(self_exp.sum() / union)


class EpisodeRecorder:
    """Accumulates one episode tick by tick and summarises it as a JSON-ready dict.

    ``n_robots``: team size; ``dt``: tick length (s); ``horizon_s``: horizon of
    :func:`curve_area` (None: the episode's own span).  Call :meth:`record` once per tick.
    """

    def __init__(self, n_robots: int, dt: float, horizon_s: float | None = None) -> None:
        self.n_robots = int(n_robots)
        self.dt = float(dt)
        self.horizon_s = horizon_s
        self.curve: list[float] = []
        self.distance = np.zeros(self.n_robots)
        self.obstacle_collisions = np.zeros(self.n_robots, dtype=np.int64)
        self.robot_collisions = np.zeros(self.n_robots, dtype=np.int64)
        self.bytes_sent = 0

    def record(
        self,
        coverage: float,
        moved: np.ndarray | None = None,
        obstacle_hit: np.ndarray | None = None,
        robot_hit: np.ndarray | None = None,
        bytes_sent: int | np.ndarray = 0,
    ) -> None:
        """One tick: collective ``coverage`` [0, 1]; ``moved`` (N,) px this tick;
        ``obstacle_hit``/``robot_hit`` (N,) bool or counts; ``bytes_sent`` total or (N,)."""
        self.curve.append(float(coverage))
        if moved is not None:
            self.distance += np.asarray(moved, dtype=np.float64)
        if obstacle_hit is not None:
            self.obstacle_collisions += np.asarray(obstacle_hit, dtype=np.int64)
        if robot_hit is not None:
            self.robot_collisions += np.asarray(robot_hit, dtype=np.int64)
        self.bytes_sent += int(np.sum(bytes_sent))

    @property
    def steps(self) -> int:
        return len(self.curve)

    def summary(
        self,
        ground: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
        explored: np.ndarray | None = None,
        self_exp: np.ndarray | None = None,
        include_curve: bool = False,
    ) -> dict:
        """Episode summary.  ``ground``/``obstacles``/``explored``: (H, W) bool ground truth,
        collective obstacle map and collective explored map for ``accuracy``; ``self_exp``
        (N, H, W) bool for ``overlap_ratio``; either is None in the dict when not given.

        Keys: t80_s, t90_s (s or None), coverage (final), distance_px (summed over robots),
        distance_px_per_robot, steps (ticks recorded), duration_s (steps * dt), collisions
        (total), collisions_obstacle, collisions_robot, accuracy, bytes_sent,
        bytes_sent_per_robot_s (bytes / (N * duration_s)), curve_area, overlap_ratio, and
        ``curve`` (list) when ``include_curve``.
        """
        curve = np.asarray(self.curve, dtype=np.float64)
        duration = self.steps * self.dt
        obst = int(self.obstacle_collisions.sum())
        robot = int(self.robot_collisions.sum())
        accuracy = None
        if ground is not None and obstacles is not None and explored is not None:
            accuracy = map_accuracy(ground, obstacles, explored)
        per_robot_s = self.n_robots * duration
        out = {
            "t80_s": time_to_fraction(curve, 0.8, self.dt),
            "t90_s": time_to_fraction(curve, 0.9, self.dt),
            "coverage": float(curve[-1]) if curve.size else 0.0,
            "distance_px": float(self.distance.sum()),
            "distance_px_per_robot": [float(x) for x in self.distance],
            "steps": int(self.steps),
            "duration_s": float(duration),
            "collisions": obst + robot,
            "collisions_obstacle": obst,
            "collisions_robot": robot,
            "accuracy": accuracy,
            "bytes_sent": int(self.bytes_sent),
            "bytes_sent_per_robot_s": float(self.bytes_sent / per_robot_s) if per_robot_s > 0 else 0.0,
            "curve_area": curve_area(curve, self.dt, self.horizon_s),
            "overlap_ratio": overlap_ratio(self_exp) if self_exp is not None else None,
        }
        if include_curve:
            out["curve"] = [float(x) for x in curve]
        return out
