"""Training data of the map autoencoder: generated maps (paper Sec. 4) and partial self maps.

**Generated maps.**  ``count`` (2000) Algorithm 1 maps (:func:`sim.mapgen.generate_map`) of
difficulty uniform in [0.1, 0.4], split 9:1 into train / test as in the paper.  Map ``i`` is
drawn from ``np.random.default_rng([seed, i])`` (first its difficulty, then the map), so any
map can be regenerated alone from ``(seed, i)``; the split is a permutation drawn from
``default_rng([seed, SPLIT_STREAM])``.  The maps are cached bit-packed
(:mod:`agents.bitmaps`) in one ``.npz`` under the cache dir (``$SWARM_CACHE_DIR`` or
``~/.cache/swarm-explore``, never the repository); a cache whose recorded parameters differ is
regenerated.

**Partial self maps.**  At run time the codec carries a robot's *self* obstacle map (obstacles
it sensed) and *self* exploration map (cells it sensed), which look nothing like a full map
early in an episode.  A :class:`PartialMapSource` turns a ground map and a Generator into one
``(self_obstacles, self_explored)`` pair; :class:`RandomWalkPartials` is the built-in one (a
smoothed random walk from the centre clearing with a disk sensor of radius Rs; obstacles are
the ground truth inside the sensed area).  A source built from classical-planner rollouts
plugs in through the same protocol (or through :class:`PackedPairPool` for pre-recorded maps).

**Mixing.**  :class:`AEDataset` yields ``(1, S, S)`` float32 images; item ``k`` of epoch ``e``
is drawn from ``default_rng([seed, e, k])``: with probability ``mix.full`` the full map, else
a partial obstacle or exploration map of the same ground map.  Deterministic given
``(seed, epoch)``, so a resumed run sees the same data.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from agents import bitmaps

__all__ = [
    "SPLIT_STREAM",
    "DataSpec",
    "GeneratedMaps",
    "PartialMapSource",
    "RandomWalkPartials",
    "PackedPairPool",
    "Mix",
    "AEDataset",
    "default_cache_dir",
    "evaluation_sets",
]

SPLIT_STREAM = 1_000_003
"""Second seed word of the split permutation's Generator (distinct from every map index)."""
PARTIAL_EVAL_STREAM = 2_000_003
"""Stream of the fixed partial maps of the held-out evaluation set."""


def default_cache_dir() -> Path:
    env = os.environ.get("SWARM_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "swarm-explore"


@dataclass(frozen=True)
class DataSpec:
    """What the generated data set is; recorded in the weights' metadata."""

    size: int = 256
    """Side of the maps (px): the autoencoder's input size."""
    count: int = 2000
    """Number of generated maps (paper Sec. 4: 2000)."""
    seed: int = 20240
    """Data seed: map ``i`` comes from ``default_rng([seed, i])``."""
    difficulty_min: float = 0.1
    difficulty_max: float = 0.4
    test_fraction: float = 0.1
    """Held-out share (paper: train:test = 9:1)."""
    clearing_radius: int = 32

    def key(self) -> str:
        blob = json.dumps(asdict(self), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]


class GeneratedMaps:
    """The seeded generated maps, bit-packed in memory, with their train/test split."""

    def __init__(self, spec: DataSpec, packed: np.ndarray, difficulties: np.ndarray) -> None:
        self.spec = spec
        self.packed = packed
        self.difficulties = difficulties
        perm = np.random.default_rng([spec.seed, SPLIT_STREAM]).permutation(spec.count)
        n_test = int(round(spec.count * spec.test_fraction))
        self.test_idx = np.sort(perm[:n_test])
        self.train_idx = np.sort(perm[n_test:])

    def __len__(self) -> int:
        return self.spec.count

    def map(self, i: int) -> np.ndarray:
        """Bool (S, S) map ``i``."""
        return bitmaps.unpack(self.packed[i], self.spec.size)

    @staticmethod
    def generate_one(spec: DataSpec, i: int) -> tuple[np.ndarray, float]:
        from sim.mapgen import generate_map

        rng = np.random.default_rng([spec.seed, i])
        d = float(rng.uniform(spec.difficulty_min, spec.difficulty_max))
        return generate_map(spec.size, d, rng, spec.clearing_radius), d

    @classmethod
    def generate(cls, spec: DataSpec, progress: bool = False) -> GeneratedMaps:
        wq = bitmaps.words_per_row(spec.size)
        packed = np.empty((spec.count, spec.size, wq), dtype=np.uint64)
        ds = np.empty(spec.count, dtype=np.float64)
        it: Sequence[int] | Iterator[int] = range(spec.count)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=f"generating {spec.count} maps {spec.size}px", unit="map")
        for i in it:
            m, d = cls.generate_one(spec, i)
            packed[i] = bitmaps.pack(m)
            ds[i] = d
        return cls(spec, packed, ds)

    @classmethod
    def load_or_generate(cls, spec: DataSpec, cache_dir: Path | str | None = None, progress: bool = False) -> GeneratedMaps:
        """From ``cache_dir/ae_maps_<size>_<key>.npz`` if it matches ``spec``, else generate
        and write it (``cache_dir=None``: the default cache dir; pass ``""`` to skip caching)."""
        if cache_dir == "":
            return cls.generate(spec, progress)
        root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        path = root / f"ae_maps_{spec.size}_{spec.key()}.npz"
        if path.exists():
            try:
                with np.load(path, allow_pickle=False) as z:
                    if json.loads(str(z["spec"])) == asdict(spec):
                        return cls(spec, z["packed"], z["difficulties"])
            except (OSError, ValueError, KeyError):
                pass
        data = cls.generate(spec, progress)
        root.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, packed=data.packed, difficulties=data.difficulties, spec=json.dumps(asdict(spec)))
        os.replace(tmp, path)
        return data


# --------------------------------------------------------------------------- partial maps
@runtime_checkable
class PartialMapSource(Protocol):
    """Makes one robot's partial self maps for a ground map."""

    name: str

    def sample(self, ground: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``ground`` bool (S, S) -> ``(self_obstacles, self_explored)`` bool (S, S) each."""


def _disk(radius: float) -> np.ndarray:
    r = int(math.ceil(radius))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return (yy * yy + xx * xx) <= radius * radius


class RandomWalkPartials:
    """Self maps of a robot that wandered from the centre clearing with a disk sensor.

    The walk: start within ``start_radius`` of the centre, heading turns by a Gaussian of
    ``turn_sigma`` rad per step of ``step_px``, reflects off obstacles and edges; the path
    length is uniform in ``[min_len, max_len]`` px (up to a few thousand px: a robot's
    lifetime at 10 px/s is at most 9000 px).  Every ``step_px`` the disk of ``sensing_radius``
    around the robot is marked explored (the paper's sensor sees through obstacles).
    """

    name = "random_walk"

    def __init__(
        self,
        sensing_radius: float = 30.0,
        step_px: float = 6.0,
        min_len: float = 0.0,
        max_len: float = 4000.0,
        turn_sigma: float = 0.35,
        start_radius: float = 24.0,
    ) -> None:
        self.sensing_radius = float(sensing_radius)
        self.step_px = float(step_px)
        self.min_len = float(min_len)
        self.max_len = float(max_len)
        self.turn_sigma = float(turn_sigma)
        self.start_radius = float(start_radius)
        self._disk = _disk(self.sensing_radius)

    def sample(self, ground: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        h, w = ground.shape
        # scale the path to the map (a 256 map is a quarter of the paper's area)
        scale = min(h, w) / 512.0
        length = rng.uniform(self.min_len, self.max_len * max(scale, 0.25))
        steps = int(length // self.step_px) + 1
        a = rng.uniform(0, 2 * math.pi)
        rad = self.start_radius * math.sqrt(rng.uniform())
        y, x = h / 2 + rad * math.sin(a), w / 2 + rad * math.cos(a)
        heading = rng.uniform(0, 2 * math.pi)
        explored = np.zeros((h, w), dtype=bool)
        r = self._disk.shape[0] // 2
        turns = rng.normal(0.0, self.turn_sigma, size=steps)
        for k in range(steps):
            iy, ix = int(y), int(x)
            y0, y1, x0, x1 = iy - r, iy + r + 1, ix - r, ix + r + 1
            dy0, dx0 = max(0, -y0), max(0, -x0)
            dy1, dx1 = self._disk.shape[0] - max(0, y1 - h), self._disk.shape[1] - max(0, x1 - w)
            explored[max(0, y0) : min(h, y1), max(0, x0) : min(w, x1)] |= self._disk[dy0:dy1, dx0:dx1]
            heading += turns[k]
            for _ in range(8):
                ny, nx = y + self.step_px * math.sin(heading), x + self.step_px * math.cos(heading)
                if 1 <= ny < h - 1 and 1 <= nx < w - 1 and not ground[int(ny), int(nx)]:
                    y, x = ny, nx
                    break
                heading += math.pi / 2 + rng.uniform(-0.5, 0.5)
        return ground & explored, explored


class PackedPairPool:
    """A fixed pool of recorded partial maps (e.g. from classical-planner rollouts).

    ``obstacles`` / ``explored``: packed (k, S, Wq) uint64.  ``sample`` ignores the ground
    map and returns pool entry ``rng.integers(k)``.
    """

    name = "pool"

    def __init__(self, obstacles: np.ndarray, explored: np.ndarray, size: int) -> None:
        if obstacles.shape != explored.shape or obstacles.ndim != 3 or obstacles.shape[0] == 0:
            raise ValueError(f"pool maps disagree or are empty: {obstacles.shape} vs {explored.shape}")
        self.obstacles, self.explored, self.size = obstacles, explored, int(size)

    @classmethod
    def load(cls, path: str | Path, size: int) -> PackedPairPool:
        with np.load(path, allow_pickle=False) as z:
            return cls(z["obstacles"], z["explored"], size)

    def sample(self, ground: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        j = int(rng.integers(self.obstacles.shape[0]))
        return bitmaps.unpack(self.obstacles[j], self.size), bitmaps.unpack(self.explored[j], self.size)


# --------------------------------------------------------------------------- the dataset
@dataclass(frozen=True)
class Mix:
    """Share of each kind of training image (the rest after ``full`` is split evenly
    between partial obstacle and partial exploration maps)."""

    full: float = 0.6

    def __post_init__(self) -> None:
        if not 0.0 <= self.full <= 1.0:
            raise ValueError(f"full-map share must be in [0, 1], got {self.full}")


class AEDataset:
    """Images for one epoch: ``dataset.batches(epoch, batch)`` yields float32 ``(b, 1, S, S)``.

    Not a torch Dataset on purpose: single-process numpy generation is cheap next to a
    training step, and keeping torch out keeps the item stream trivially reproducible.
    """

    def __init__(
        self,
        maps: GeneratedMaps,
        indices: np.ndarray,
        seed: int,
        mix: Mix = Mix(),
        partials: PartialMapSource | None = None,
    ) -> None:
        self.maps, self.indices, self.seed, self.mix = maps, np.asarray(indices), int(seed), mix
        self.partials = partials if partials is not None else RandomWalkPartials()

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def item(self, epoch: int, k: int, i: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, epoch, k])
        ground = self.maps.map(int(i))
        u = rng.uniform()
        if u < self.mix.full:
            img = ground
        else:
            obs, exp = self.partials.sample(ground, rng)
            img = obs if u < self.mix.full + (1 - self.mix.full) / 2 else exp
        return img.astype(np.float32)

    def batches(self, epoch: int, batch: int, drop_last: bool = True) -> Iterator[np.ndarray]:
        order = np.random.default_rng([self.seed, epoch, SPLIT_STREAM]).permutation(self.indices)
        stop = len(order) - (len(order) % batch if drop_last else 0)
        for b0 in range(0, stop, batch):
            idx = order[b0 : b0 + batch]
            yield np.stack([self.item(epoch, b0 + j, i) for j, i in enumerate(idx)])[:, None]

    def steps_per_epoch(self, batch: int, drop_last: bool = True) -> int:
        return len(self) // batch if drop_last else math.ceil(len(self) / batch)


def evaluation_sets(
    maps: GeneratedMaps, indices: np.ndarray, partials: PartialMapSource | None = None, seed: int = 0
) -> dict[str, np.ndarray]:
    """Fixed held-out images per kind: ``{"full", "partial_obstacles", "partial_explored"}``,
    each bool (k, S, S).  Partial maps of map ``i`` come from ``default_rng([seed, STREAM, i])``."""
    partials = partials if partials is not None else RandomWalkPartials()
    full, obs, exp = [], [], []
    for i in np.asarray(indices):
        g = maps.map(int(i))
        o, e = partials.sample(g, np.random.default_rng([seed, PARTIAL_EVAL_STREAM, int(i)]))
        full.append(g)
        obs.append(o)
        exp.append(e)
    return {"full": np.stack(full), "partial_obstacles": np.stack(obs), "partial_explored": np.stack(exp)}
