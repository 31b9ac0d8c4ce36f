"""The observation vectors of the paper's two policies (Sec. 6.2 / 6.3), batched over robots.

Navigation (length ``D + 4 + 2 + 4 M``, D = 2048 latent, M = 3 neighbours -> 2066)::

    [0, D)          latent of the dilated crop of the fused obstacle map      in (-1, 1) (tanh)
    [D, D+2)        own position / map size (x / W, y / H)                     in [0, 1]
    [D+2, D+4)      own velocity / vmax                                        in [-1, 1]
    [D+4, D+6)      target / map size                                          in [0, 1]
    [D+6, ...)      per neighbour j: position / map size (2), velocity / vmax (2)

Exploration (length ``D + 4 + 4 M``, 2064): the latent of the whole fused exploration map,
own position / velocity, then the neighbours as above.

Neighbours are this tick's Algorithm 2 choice (``view.neighbours``): real ones first, nearest
first, then virtual agents at the opposite corner with zero velocity.  With robot sensing on,
the robots the range sensor sees and the radio did not deliver join them
(:func:`agents.neighbours.with_sensed` with ``replace_heard=False``: the M nearest of both),
so the policy sees a robot beside it even when the radio is silent, while with a working
radio (range = Rs) it observes what it was trained on.

The crop (paper: "centered on the agent and has a radius of 0.6 x Rs. The obstacles are dilated
to help the encoder"): the square window of half-side ``round(0.6 Rs)`` cells (18 px with
both presets -> 37 x 37) around the robot's cell, cells outside the map counted as obstacles
(the world forbids them too); obstacles dilated by a disk of ``dilate_px`` (ours: the
collision radius, 3 px, so the image shows where the robot may not stand); then resized to
the encoder's input side with nearest-neighbour (block) upsampling.  At most one encoder call per
tick for all robots, on the crops not seen before (:meth:`ObservationBuilder.crop_latents`, an
exact cache: :mod:`policies.inference`).
"""

from __future__ import annotations

import math

import numpy as np

from agents import bitmaps
from agents.neighbours import with_sensed
from agents.types import MindView
from sim.config import Preset

from .inference import LatentCache

__all__ = ["ObservationBuilder", "nav_layout", "expl_layout", "nav_bounds", "expl_bounds", "disk_offsets"]


def nav_layout(latent_dim: int, m: int) -> dict[str, slice]:
    """Named slices of the navigation vector."""
    d = int(latent_dim)
    return {
        "latent": slice(0, d), "pos": slice(d, d + 2), "vel": slice(d + 2, d + 4),
        "target": slice(d + 4, d + 6), "neighbours": slice(d + 6, d + 6 + 4 * m),
    }


def expl_layout(latent_dim: int, m: int) -> dict[str, slice]:
    """Named slices of the exploration vector."""
    d = int(latent_dim)
    return {"latent": slice(0, d), "pos": slice(d, d + 2), "vel": slice(d + 2, d + 4),
            "neighbours": slice(d + 4, d + 4 + 4 * m)}


def _nbr_bounds(m: int) -> tuple[np.ndarray, np.ndarray]:
    lo = np.tile(np.array([0.0, 0.0, -1.0, -1.0], dtype=np.float32), m)
    return lo, np.ones(4 * m, dtype=np.float32)


def nav_bounds(latent_dim: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 of each navigation element ([-1, 1] latent / velocities, [0, 1] positions)."""
    nlo, nhi = _nbr_bounds(m)
    lo = np.concatenate([-np.ones(latent_dim, np.float32), [0, 0, -1, -1, 0, 0], nlo]).astype(np.float32)
    hi = np.concatenate([np.ones(latent_dim, np.float32), np.ones(6, np.float32), nhi]).astype(np.float32)
    return lo, hi


def expl_bounds(latent_dim: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    nlo, nhi = _nbr_bounds(m)
    lo = np.concatenate([-np.ones(latent_dim, np.float32), [0, 0, -1, -1], nlo]).astype(np.float32)
    hi = np.concatenate([np.ones(latent_dim, np.float32), np.ones(4, np.float32), nhi]).astype(np.float32)
    return lo, hi


def disk_offsets(radius: float) -> np.ndarray:
    """(K, 2) ``(drow, dcol)`` of a disk of ``radius`` cells (centre distance ``<= radius``)."""
    r = int(math.floor(radius))
    d = np.arange(-r, r + 1)
    dr, dc = np.meshgrid(d, d, indexing="ij")
    keep = dr * dr + dc * dc <= radius * radius + 1e-9
    return np.stack([dr[keep], dc[keep]], axis=1)


class ObservationBuilder:
    """Builds both observation vectors for a batch of robots from a :class:`MindView`.

    ``encoder``: anything with ``input_size``, ``latent_dim`` and ``encode(maps (n, S, S)) ->
    (n, D) float32`` (a :class:`policies.autoencoder.MapAutoencoder`).  ``crop_factor``: the
    paper's 0.6; ``dilate_px``: obstacle dilation of the crop (default: collision radius);
    ``cache_size``: crop latents kept by :meth:`crop_latents` (0: none kept).  The encoder's
    weights are taken as fixed: assigning another encoder empties the cache.
    """

    def __init__(self, encoder, preset: Preset, crop_factor: float = 0.6, dilate_px: float | None = None,
                 cache_size: int = 2048) -> None:
        self.cache = LatentCache(cache_size)
        self.encoder = encoder
        self.preset = preset
        self.size_in = int(encoder.input_size)
        self.latent_dim = int(encoder.latent_dim)
        self.m = int(preset.mind.max_neighbours)
        self.vmax = float(preset.world.max_velocity)
        self.half = int(round(crop_factor * preset.world.sensing_radius))
        self.dilate_px = float(preset.world.collision_radius if dilate_px is None else dilate_px)
        self._disk = disk_offsets(self.dilate_px)
        side = 2 * self.half + 1
        # nearest-neighbour upsampling index: output pixel u reads crop pixel floor(u * side / S)
        self._up = (np.arange(self.size_in) * side) // self.size_in
        self.nav_dim = self.latent_dim + 6 + 4 * self.m
        self.expl_dim = self.latent_dim + 4 + 4 * self.m

    @property
    def encoder(self):
        return self._encoder

    @encoder.setter
    def encoder(self, encoder) -> None:
        self._encoder = encoder
        self.cache.clear()

    # ------------------------------------------------------------------ pieces
    def crops(self, view: MindView) -> np.ndarray:
        """(n, 2h+1, 2h+1) bool dilated crops of each robot's fused obstacle map."""
        h, w = view.shape
        half, pad = self.half, self.half + int(math.ceil(self.dilate_px))
        side, big = 2 * half + 1, 2 * pad + 1
        win = np.ones((view.n, big, big), dtype=bool)
        for i in range(view.n):
            row, col = int(np.floor(view.pos[i, 1])), int(np.floor(view.pos[i, 0]))
            r0, r1 = max(row - pad, 0), min(row + pad + 1, h)
            c0, c1 = max(col - pad, 0), min(col + pad + 1, w)
            if r0 < r1 and c0 < c1:
                win[i, r0 - (row - pad): r1 - (row - pad), c0 - (col - pad): c1 - (col - pad)] = (
                    bitmaps.unpack_region(view.fused_obs[i], slice(r0, r1), c0, c1))
        out = np.zeros((view.n, side, side), dtype=bool)
        e = pad - half
        for dr, dc in self._disk:
            out |= win[:, e + dr: e + dr + side, e + dc: e + dc + side]
        return out

    def upsample(self, crops: np.ndarray) -> np.ndarray:
        """(n, 2h+1, 2h+1) bool crops -> (n, S, S) float32 encoder inputs (nearest neighbour)."""
        return crops[:, self._up][:, :, self._up].astype(np.float32)

    def crop_latents(self, view: MindView) -> np.ndarray:
        """(n, D) float32 latents of the robots' crops, through the exact crop cache
        (:class:`policies.inference.LatentCache`): a crop seen before is not encoded again."""
        return self.cache.encode(self.crops(view), lambda c: self.encoder.encode(self.upsample(c)))

    def crop_images(self, view: MindView) -> np.ndarray:
        """(n, S, S) float32 encoder inputs: the crops upsampled to the encoder side."""
        return self.upsample(self.crops(view))

    def exploration_images(self, view: MindView) -> np.ndarray:
        """(n, S, S) float32: each robot's fused exploration map at the encoder side.

        Each axis is scaled by its own factor (block means down, nearest-neighbour up), so a
        map that is not square is stretched, not padded: image pixel (r, c) is the map's point
        (x, y) = (c W / S, r H / S), the same normalisation as the observation's position
        (x / W, y / H).  Padding would show the pad as unexplored land (a phantom frontier)
        and put the robot off its place on the decoded map (:mod:`policies.features`)."""
        h, w = view.shape
        maps = bitmaps.unpack(view.fused_exp, w)
        s = self.size_in
        if (h, w) == (s, s):
            return maps.astype(np.float32)
        import torch
        import torch.nn.functional as F
        t = torch.from_numpy(maps.astype(np.float32))[:, None]
        if h <= s and w <= s:
            t = F.interpolate(t, size=(s, s), mode="nearest")
        else:
            t = F.adaptive_avg_pool2d(t, (s, s))
        return t[:, 0].numpy()

    def own_state(self, view: MindView) -> np.ndarray:
        """(n, 4): position / map size, velocity / vmax."""
        h, w = view.shape
        scale = np.array([w, h], dtype=np.float64)
        return np.concatenate([view.pos / scale, view.vel / self.vmax], axis=1)

    def neighbour_state(self, view: MindView) -> np.ndarray:
        """(n, 4M): per neighbour position / map size, velocity / vmax (virtual ones included)."""
        h, w = view.shape
        # A robot the radio delivered keeps its radio report: the policies were trained on those,
        # and replacing them by the sensed state slowed the learned team down (learned-shield,
        # small preset, N = 5: T80 +23 s mean over 5 seeds).  Robots only the sensor sees fill
        # the slots the radio left virtual.
        nb = with_sensed(view.neighbours, view.sensed, view.pos, view.ids, view.shape, replace_heard=False)
        p = nb.position / np.array([w, h], dtype=np.float64)
        v = nb.velocity / self.vmax
        return np.concatenate([p, v], axis=2).reshape(view.n, 4 * self.m)

    def _finish(self, parts: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        obs = np.concatenate(parts, axis=1).astype(np.float32)
        obs = np.nan_to_num(obs, nan=0.0, posinf=1.0, neginf=-1.0)
        return np.clip(obs, lo, hi)

    # ------------------------------------------------------------------ vectors
    def navigation(self, view: MindView, targets: np.ndarray, latents: np.ndarray | None = None) -> np.ndarray:
        """(n, D + 6 + 4M) float32 navigation observations; ``targets`` (n, 2) px."""
        h, w = view.shape
        if latents is None:
            latents = self.crop_latents(view)
        tgt = np.asarray(targets, dtype=np.float64) / np.array([w, h], dtype=np.float64)
        lo, hi = nav_bounds(self.latent_dim, self.m)
        return self._finish([latents, self.own_state(view), tgt, self.neighbour_state(view)], lo, hi)

    def exploration(self, view: MindView, latents: np.ndarray | None = None) -> np.ndarray:
        """(n, D + 4 + 4M) float32 exploration observations."""
        if latents is None:
            latents = self.encoder.encode(self.exploration_images(view))
        lo, hi = expl_bounds(self.latent_dim, self.m)
        return self._finish([latents, self.own_state(view), self.neighbour_state(view)], lo, hi)
