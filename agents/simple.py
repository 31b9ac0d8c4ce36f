"""The cheapest controllers: no planning, a few vector operations per tick.

Used for middleware benchmarks and load tests (the cost per tick is the runtime's, not the
planner's), and as a baseline a learned policy must beat.
"""

from __future__ import annotations

import numpy as np

from .types import MindView, robot_rng

__all__ = ["RandomWaypointController"]


class RandomWaypointController:
    """Every ``macro_step`` ticks each robot draws a uniform random waypoint (from its own
    stream, so a robot alone draws what it draws in a batch) and flies straight at it at
    up to ``speed`` px/s, braking on arrival.  It ignores obstacles: collisions happen and
    are counted by the world."""

    def __init__(self, shape: tuple[int, int], macro_step: int = 50, speed: float = 10.0, dt: float = 0.1) -> None:
        self.shape = shape
        self.macro_step = int(macro_step)
        self.speed = float(speed)
        self.dt = float(dt)

    def reset(self, ids: np.ndarray, seed: int) -> None:
        self.ids = np.asarray(ids, dtype=np.int64)
        self.rngs = [robot_rng(seed, int(r)) for r in self.ids]
        self.targets = np.zeros((self.ids.size, 2))
        self.last = np.full(self.ids.size, -10**9, dtype=np.int64)

    def act(self, view: MindView) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.shape
        due = view.tick - self.last >= self.macro_step
        for i in np.flatnonzero(due):
            self.targets[i] = self.rngs[i].uniform((1.0, 1.0), (w - 1.0, h - 1.0))
            self.last[i] = view.tick
        delta = self.targets - view.pos
        dist = np.linalg.norm(delta, axis=1, keepdims=True)
        # Speed that still lets the robot stop at the target (v^2 = 2 a d with a = 5 px/s^2).
        v_max = np.minimum(self.speed, np.sqrt(2.0 * 5.0 * dist))
        v_des = np.where(dist > 1e-9, delta / np.maximum(dist, 1e-9) * v_max, 0.0)
        return (v_des - view.vel) / self.dt, self.targets.copy()
