"""Typed configuration of a run and the two presets, ``paper`` and ``small``.

Every number here is plain data: the world (``sim``), the robots' minds (``agents``) and
the learned parts (``policies``) read the fields they need.  Units are pixels (px), seconds
(s) and ticks (one tick = ``dt`` seconds of simulated time).  Values that the paper gives
(Tables 1 and 3) are marked with their source; values the paper leaves open are marked
"ours" with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

__all__ = [
    "WorldConfig",
    "RadioConfig",
    "MindConfig",
    "EpisodeConfig",
    "AutoencoderConfig",
    "Preset",
    "PRESETS",
    "get_preset",
]


@dataclass(frozen=True)
class WorldConfig:
    """The ground map and the robots' physics."""

    size: int = 512
    """L: side of the square generated map (px). Paper Table 1: 512."""
    sensing_radius: float = 30.0
    """Rs: range-sensor disk radius (px). Paper Table 1: 30."""
    collision_radius: float = 3.0
    """Robot collision radius (px). Paper Table 1: 3."""
    max_velocity: float = 10.0
    """vmax (px/s). Paper Table 1: 10."""
    max_acceleration: float = 5.0
    """amax (px/s^2). Paper Table 1: 5."""
    dt: float = 0.1
    """Tick length (s). Paper Table 1: 0.1."""
    clearing_radius: int = 32
    """c: radius of the obstacle-free centre clearing of Algorithm 1 (px). Ours: the paper
    gives none; 32 px holds 20 non-overlapping robots with room to spare."""
    line_of_sight: bool = False
    """False: the paper's disk sensor (sees through obstacles). True: ray-cast visibility."""
    robot_sensing: bool = True
    """The range sensor also reports the other robots within Rs (their true position and
    velocity, :func:`sim.sensing.sense_robots`), so robots avoid each other without the radio.
    Ours: the paper's robots know each other only through the radio; False restores that."""
    sensor_fp: float = 0.0
    """False-positive rate in [0, 1): probability that a sensed free cell is reported as an
    obstacle, drawn per cell and tick (:func:`sim.sensing.corrupt`). Ours: the paper's
    sensors are exact (0)."""
    sensor_fn: float = 0.0
    """False-negative rate in [0, 1): probability that a sensed obstacle cell is reported
    free. Ours: 0, exact."""


@dataclass(frozen=True)
class RadioConfig:
    """The shared radio medium between robots (applied per directed link)."""

    range_px: float | None = None
    """Communication range (px); None means the sensing radius (paper: Rs for both)."""
    loss: float = 0.0
    """Bernoulli drop probability per message and link."""
    latency_ticks: int = 0
    """Extra delay: a message sent at tick k is delivered at k + 1 + latency_ticks."""
    noise_sigma: float = 0.0
    """Std of the Gaussian noise added to latent payload vectors (paper Sec. 7.3)."""
    bandwidth: float | None = None
    """Airtime budget of each transmitter (bytes/s); None: unlimited (the paper's radio).
    A token bucket per robot (see :mod:`sim.radio`); a message that does not fit is dropped."""
    channel: float | None = None
    """Capacity of the channel around each receiver (bytes/s), shared by every transmitter
    within its range; None: unlimited (the paper's radio).  A token bucket per receiver."""
    airtime_burst_s: float = 1.0
    """Depth of both token buckets, in seconds of their rate: a message larger than
    ``rate * airtime_burst_s`` bytes never fits.  Ours: 1 s lets a map larger than one tick's
    budget through at a lower rate instead of never."""


@dataclass(frozen=True)
class MindConfig:
    """One robot's map keeping and fusion."""

    max_neighbours: int = 3
    """M: communicating neighbours per robot (Algorithm 2). Paper Table 1: 3."""
    trust: float = 0.8
    """beta: trust parameter of the weighted consensus (Sec. 5). Paper Table 1: 0.8."""
    soft_fusion: bool = True
    """With a codec that decodes to probabilities (the latent one), neighbours' obstacle maps
    enter the fusion as the decoder's probabilities (Sec. 5's float intermediate maps);
    False thresholds them first.  Lossless maps are binary either way."""


@dataclass(frozen=True)
class EpisodeConfig:
    """When a run stops and how often the high-level planner acts."""

    max_steps: int = 9000
    """Tick limit (paper Sec. 7.1: 9000 ticks = 15 min)."""
    stop_coverage: float = 0.8
    """Soft termination at this collective explored fraction (paper Sec. 2: 80 %)."""
    macro_step: int = 50
    """Ticks between waypoint choices (paper Sec. 6.4: 50)."""


@dataclass(frozen=True)
class AutoencoderConfig:
    """Shape of the map autoencoder (paper Table 2)."""

    input_size: int = 512
    """Side of the square map the encoder takes (px)."""
    blocks: int = 7
    """Stride-2 conv blocks; input_size / 2**blocks = 4 so that 128 x 4 x 4 = 2048."""
    latent_dim: int = 2048
    base_channels: int = 16
    """Channels of the first block; block i has min(base * 2**i, max_channels) (Table 2: 16)."""
    max_channels: int = 128
    """Cap on inner block channels (Table 2: 128); the last block has latent_dim / side**2."""


@dataclass(frozen=True)
class Preset:
    """A named bundle of every config a run needs."""

    name: str
    world: WorldConfig = field(default_factory=WorldConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    mind: MindConfig = field(default_factory=MindConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)

    @property
    def radio_range(self) -> float:
        """Effective communication range (px)."""
        r = self.radio.range_px
        return self.world.sensing_radius if r is None else float(r)

    def with_overrides(self, **sections: dict[str, Any]) -> Preset:
        """A copy with fields replaced per section, e.g. ``world={"size": 128}``."""
        changes = {name: replace(getattr(self, name), **values) for name, values in sections.items()}
        return replace(self, **changes)


PRESETS: dict[str, Preset] = {
    "paper": Preset(name="paper"),
    "small": Preset(
        name="small",
        world=WorldConfig(size=256),
        autoencoder=AutoencoderConfig(input_size=256, blocks=5),
    ),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; a ValueError naming the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        known = ", ".join(sorted(PRESETS))
        raise ValueError(f"unknown preset {name!r} (known: {known})") from None
