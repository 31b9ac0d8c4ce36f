"""Data that crosses the boundary of a robot's mind: sensor patches, share messages,
the view a controller gets, and the controller protocols.

Conventions (everywhere in the project):
- A position is ``(x, y)`` in px, float64; ``x`` is the column, ``y`` the row; the robot
  stands in cell ``(row, col) = (floor(y), floor(x))``.
- Maps are boolean ``(H, W)`` grids indexed ``[row, col]``; batches of robots lead: ``(n, H, W)``.
- ``n`` is the number of robots a batch holds (N in the embedded runtime, 1 in an agent process).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from . import bitmaps

__all__ = [
    "Payload",
    "SensedRobots",
    "SensorPatches",
    "ShareMessage",
    "NeighbourSet",
    "PeerMemory",
    "MindView",
    "WaypointPlanner",
    "Navigator",
    "Controller",
    "MapCodec",
    "robot_rng",
]

Payload = bytes | np.ndarray
"""What a map codec puts on the radio: ``bytes`` (lossless) or a float vector (latent)."""


def robot_rng(seed: int, robot_id: int, stream: int = 0) -> np.random.Generator:
    """Robot ``robot_id``'s own random stream ``stream`` for run seed ``seed``.

    Independent of which other robots share a batch, so both runtimes draw the same numbers.
    """
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1000 + int(stream), int(robot_id))))


@dataclass
class SensedRobots:
    """The other robots each robot's range sensor saw at one tick (:func:`sim.sensing.sense_robots`).

    ``ids``: (n, K) int64, ascending per row, -1 in the empty slots after them.
    ``position``/``velocity``: (n, K, 2) float64 px, px/s (true, now; zero in empty slots).
    K may differ between batches (the largest count of the batch): consumers treat empty
    slots as absent, so a robot alone and the same robot in a batch see the same robots.
    """

    ids: np.ndarray
    position: np.ndarray
    velocity: np.ndarray

    def __post_init__(self) -> None:
        n, k = self.ids.shape if self.ids.ndim == 2 else (-1, -1)
        if n < 0 or self.position.shape != (n, k, 2) or self.velocity.shape != (n, k, 2):
            raise ValueError(f"sensed robots disagree in shape: ids {self.ids.shape}, "
                             f"position {self.position.shape}, velocity {self.velocity.shape}")

    @classmethod
    def none(cls, n: int) -> SensedRobots:
        """n rows that see nobody."""
        return cls(np.full((n, 0), -1, dtype=np.int64), np.zeros((n, 0, 2)), np.zeros((n, 0, 2)))

    @property
    def valid(self) -> np.ndarray:
        return self.ids >= 0

    def select(self, index: np.ndarray | Sequence[int]) -> SensedRobots:
        idx = np.asarray(index, dtype=np.int64)
        return SensedRobots(self.ids[idx], self.position[idx], self.velocity[idx])


@dataclass
class SensorPatches:
    """What the range sensors saw at one tick, one square window per robot.

    ``origin``: (n, 2) int64, ``(row0, col0)`` of each window's top-left cell (may be
    negative or past the map edge: cells outside the map are never ``sensed``).
    ``sensed``: (n, P, P) bool, cells the sensor covered this tick (P = 2 * ceil(Rs) + 1).
    ``obstacles``: (n, P, P) bool, the obstacles reported in the sensed cells (ground truth
    with an exact sensor; False elsewhere).
    ``robots``: the other robots in range (:class:`SensedRobots`), None when robot sensing is
    off (the paper's model: robots know each other through the radio only).
    """

    origin: np.ndarray
    sensed: np.ndarray
    obstacles: np.ndarray
    robots: SensedRobots | None = None

    def __post_init__(self) -> None:
        n = self.origin.shape[0]
        if self.origin.shape != (n, 2) or self.sensed.shape[0] != n or self.sensed.shape != self.obstacles.shape:
            raise ValueError(
                f"sensor patches disagree in shape: origin {self.origin.shape}, "
                f"sensed {self.sensed.shape}, obstacles {self.obstacles.shape}"
            )
        if self.robots is not None and self.robots.ids.shape[0] != n:
            raise ValueError(f"sensed robots have {self.robots.ids.shape[0]} rows, the windows {n}")

    def select(self, index: np.ndarray | Sequence[int]) -> SensorPatches:
        idx = np.asarray(index, dtype=np.int64)
        robots = None if self.robots is None else self.robots.select(idx)
        return SensorPatches(self.origin[idx], self.sensed[idx], self.obstacles[idx], robots)


@dataclass
class ShareMessage:
    """What one robot broadcasts each tick (paper Sec. 5): only its *self* maps, encoded.

    ``position``/``velocity``/``target``: (2,) float64 in px and px/s.
    ``obstacles``/``explored``: the codec's payload for the self obstacle / exploration map.
    """

    sender: int
    tick: int
    position: np.ndarray
    velocity: np.ndarray
    target: np.ndarray
    obstacles: Payload
    explored: Payload
    codec: str

    def payload_bytes(self) -> int:
        """Bytes this message occupies on the radio (header fields + both payloads)."""
        def size(p: Payload) -> int:
            return len(p) if isinstance(p, (bytes, bytearray)) else int(np.asarray(p).nbytes)

        return 8 + 8 + 6 * 8 + size(self.obstacles) + size(self.explored)


@dataclass
class NeighbourSet:
    """Algorithm 2's M communicating neighbours per robot for one tick.

    ``ids``: (n, M) int64, the neighbour's robot id, -1 for a virtual agent.
    ``position``/``velocity``/``target``: (n, M, 2) float64 (virtual: the opposite corner,
    zero velocity, target = its position).  ``real``: (n, M) bool.  Real ones come first,
    nearest first; ties are broken by robot id.
    """

    ids: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    target: np.ndarray

    @property
    def real(self) -> np.ndarray:
        return self.ids >= 0


@dataclass
class PeerMemory:
    """The last thing each robot heard from each peer, over the radio only.

    ``last_tick``: (n, R) int64, tick of the last message from peer r (-1: never).
    ``position``/``velocity``/``target``: (n, R, 2) float64 as reported in that message.
    R is the team size; column r is the robot with id r.
    """

    last_tick: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    target: np.ndarray

    @classmethod
    def empty(cls, n: int, team_size: int) -> PeerMemory:
        return cls(
            last_tick=np.full((n, team_size), -1, dtype=np.int64),
            position=np.zeros((n, team_size, 2)),
            velocity=np.zeros((n, team_size, 2)),
            target=np.zeros((n, team_size, 2)),
        )


@dataclass
class MindView:
    """Everything a controller may look at for a batch of robots at one tick.

    It never holds ground truth beyond what the robot's own sensor measures: own state, own
    maps (built from own sensing and from what the radio delivered), what peers said about
    themselves, and the robots the range sensor sees this tick.

    ``ids``: (n,) int64 robot ids.  ``pos``/``vel``: (n, 2) float64 (px, px/s).
    ``fused_obs``/``fused_exp``/``self_obs``/``self_exp``: (n, H, Wq) uint64 packed maps
    (see :mod:`agents.bitmaps`); use :meth:`map` for a boolean (H, W) copy.
    ``shape``: (H, W).  ``neighbours``: this tick's Algorithm 2 choice.  ``peers``: memory.
    ``sensed``: the robots the range sensor sees now (None: robot sensing off).
    """

    tick: int
    ids: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    shape: tuple[int, int]
    fused_obs: np.ndarray
    fused_exp: np.ndarray
    self_obs: np.ndarray
    self_exp: np.ndarray
    neighbours: NeighbourSet
    peers: PeerMemory
    sensed: SensedRobots | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    def map(self, name: str, i: int) -> np.ndarray:
        """Boolean (H, W) copy of map ``name`` (e.g. ``"fused_obs"``) of batch row ``i``."""
        key = (name, i)
        if key not in self._cache:
            self._cache[key] = bitmaps.unpack(getattr(self, name)[i], self.shape[1])
        return self._cache[key]

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    def subset(self, rows: np.ndarray) -> MindView:
        """The view of batch rows ``rows`` (k,) int only, in that order (copies of the arrays)."""
        r = np.asarray(rows, dtype=np.int64).reshape(-1)
        nb, pm = self.neighbours, self.peers
        return MindView(
            tick=self.tick, ids=self.ids[r], pos=self.pos[r], vel=self.vel[r], shape=self.shape,
            fused_obs=self.fused_obs[r], fused_exp=self.fused_exp[r], self_obs=self.self_obs[r], self_exp=self.self_exp[r],
            neighbours=NeighbourSet(ids=nb.ids[r], position=nb.position[r], velocity=nb.velocity[r], target=nb.target[r]),
            peers=PeerMemory(last_tick=pm.last_tick[r], position=pm.position[r], velocity=pm.velocity[r], target=pm.target[r]),
            sensed=None if self.sensed is None else self.sensed.select(r),
        )


@runtime_checkable
class WaypointPlanner(Protocol):
    """High level: picks a waypoint per robot (every macro step, on arrival, or when stuck)."""

    def reset(self, ids: np.ndarray, seed: int) -> None:
        """Start of an episode for robots ``ids`` (n,).  A planner that draws random numbers
        takes robot r's stream from :func:`robot_rng` ``(seed, r)``, so a robot run alone (an
        agent process) draws exactly what it draws inside a batch (the embedded runtime)."""

    def choose(self, view: MindView, which: np.ndarray) -> np.ndarray:
        """New waypoints (n, 2) float64 (px); only rows where ``which`` (n,) bool are used."""


@runtime_checkable
class Navigator(Protocol):
    """Low level: turns the current waypoint into an acceleration every tick."""

    def reset(self, ids: np.ndarray, seed: int) -> None:
        """As :meth:`WaypointPlanner.reset`."""

    def accelerate(self, view: MindView, targets: np.ndarray, new_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations (n, 2) px/s^2 (any magnitude: the world clips to amax) and a
        ``stuck`` flag (n,) bool meaning "this target cannot be reached, pick another".
        ``new_target`` (n,) bool marks robots whose target changed this tick."""


class Controller(Protocol):
    """A whole team's controller: both levels, or anything else that turns views into commands."""

    def reset(self, ids: np.ndarray, seed: int) -> None:
        """As :meth:`WaypointPlanner.reset`."""

    def act(self, view: MindView) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations (n, 2) px/s^2 and current waypoints (n, 2) px for the batch."""


@runtime_checkable
class MapCodec(Protocol):
    """Turns packed self maps into radio payloads and back (batched over robots)."""

    name: str

    def encode(self, packed: np.ndarray, shape: tuple[int, int]) -> list[Payload]:
        """``packed``: (n, H, Wq) uint64 -> n payloads."""

    def decode(self, payloads: Sequence[Payload], shape: tuple[int, int]) -> np.ndarray:
        """n payloads -> (n, H, Wq) uint64 packed maps.  Raises ValueError on a bad payload."""
