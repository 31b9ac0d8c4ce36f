"""Features extractors of the small preset's SAC networks (SB3 ``BaseFeaturesExtractor``).

The paper's networks are plain MLPs on the concatenated observation (``policies.observations``),
and the ``paper`` preset keeps them.  On 2 CPU cores that MLP has to discover from a few
hundred thousand transitions that the target and the neighbours matter *relative to the
robot*, from absolute coordinates normalised by the map side (a neighbour 7 px away is 0.03
next to 2048 latent values).  :class:`RelativeFeatures` gives the first layer that geometry
as fixed arithmetic on the same observation, so the policy sees exactly what the paper's does
and only the network differs:

- target: ``(t - p) * W / target_scale`` (x, y), its norm and unit direction;
- each neighbour: ``(q_j - p) * W / neighbour_scale`` clipped to ``+-clip``, its norm (clipped),
  and its velocity (already / vmax); virtual neighbours sit far away and saturate the clip;
- own velocity (/ vmax) and position (/ map side) as given;
- the latent through one learned ``Linear(D, latent_features)`` + LeakyReLU;
- navigation, ``probe_side > 0``: a *crop probe*, a fixed linear map from the latent back to
  the robot's dilated obstacle crop at ``probe_side x probe_side`` (fitted by ridge regression
  on crops seen in training, :func:`fit_crop_probe`, and stored in the weights file as a
  buffer), its occupancy through a learned ``Linear(side^2, 64)``, and the free run from the
  robot's cell along 8 directions (cells, differentiable: the sum of the running product of
  ``1 - occupancy``).

- navigation, ``decoder_config`` given (``--crop-decoder``): instead of the ridge probe, the
  map autoencoder's own decoder, frozen (:class:`CropDecoder`), turns the latent back into the
  full-resolution crop (37 x 37 occupancy in [0, 1]), read by a small CNN, plus the same 8
  free-run rays at full resolution.

- exploration, ``decoder_config`` given (``--map-decoder``): the frozen decoder turns the
  latent back into the fused exploration map, block-averaged to ``map_grid x map_grid`` cells,
  and :func:`centre_on_robot` shifts it onto a ``(2 g - 1)``-cell canvas with the robot's cell
  in the middle (cells off the map read as explored, plus a channel that marks the map), read
  by a small CNN; and a *waypoint proposal*: per canvas cell a local frontier score (two 3 x 3
  convolutions) plus a learned score per offset from the robot, whose arg max cell is the
  proposed waypoint (2 features, and the actor's mean with
  :class:`policies.waypoint_policy.ProposalActor`).  The scores are trained by cross-entropy
  on the teacher's waypoint cell (:meth:`RelativeFeatures.proposal_loss`).

``W`` is the map side in px, so ``* W`` undoes the observation's normalisation.

Why the probe: on held-out states a ridge fit of the latent predicts the 37 x 37 crop's centre
with IoU 0.93, so the latent carries where the walls are, yet a policy cloned from a few tens
of thousands of teacher labels did not learn to brake for them from the 2048 raw values.  The
probe is part of the network (it reads only the latent); it gives the first layer the
obstacle geometry the braking decision needs.

Why the decoder: the ridge probe is least accurate right around the robot (held-out IoU 0.89
on the crop's centre 11 x 11 cells, 0.94 on the whole crop), where a skim of one pixel is a
collision under the paper's rule; the decoder the latent was trained with gives 0.996 and
0.994 on the same states (``test_shipped_decoder_recovers_the_robots_crop``).  It costs one
decoder pass per robot and tick (about 7 ms on one core at 256 x 256).

Why the robot-centred map for exploration: the waypoint the nearest-frontier teacher picks is
the closest boundary between explored and unexplored cells, a function of the map *relative
to the robot*.  From the 2048 raw latent values (absolute layout) the cloned MLP learned it
poorly: over the shipped shielded navigator it reached 80 % coverage in 3 of the results
page's 8 cells.  Centred on the robot, "where is the nearest unexplored region" is the same
pattern wherever the robot is, which a convolution learns from few labels.  And "nearest" is
a preference over offsets from the robot, which the per-offset score holds directly (it starts
at -0.1 per cell of distance). As a classification the choice stays decisive where two
frontiers compete; a regression averages them into explored space. Measured: the proposal
alone, trained by cross-entropy on ~3800 teacher labels from three training worlds, explores
the held-out worlds 91001 / 91002 to 80 % in 103 s / 78 s (5 robots, classical navigator; the
teacher 43 s / 77 s), where the regression clone of the raw latent never reached 80 % on 91001.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

__all__ = ["RelativeFeatures", "CropDecoder", "centre_on_robot", "robot_cell", "fit_crop_probe", "pool_crops", "RAY_DIRECTIONS"]

NEIGHBOUR_LEAD = 30.0
"""px ahead of a neighbour, along its velocity / vmax, where the proposal's neighbour term
also measures distance (about 3 s at vmax: where it is heading within one macro step)."""

RAY_DIRECTIONS = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))
"""(drow, dcol) of the 8 free-run rays (east first, clockwise in image coordinates)."""


def pool_crops(crops, side: int):
    """(n, c, c) bool crops -> (n, side, side) float64 block maxima (zero-padded to a multiple)."""
    import numpy as np

    crops = np.asarray(crops, dtype=bool)
    n, c, _ = crops.shape
    k = -(-c // int(side))
    pad = np.zeros((n, k * side, k * side), dtype=bool)
    off = (k * side - c) // 2
    pad[:, off:off + c, off:off + c] = crops
    return pad.reshape(n, side, k, side, k).max(axis=(2, 4)).astype(np.float64)


def fit_crop_probe(latents, crops, side: int, ridge: float = 10.0):
    """Ridge regression latent -> pooled crop: (D + 1, side^2) float32 (last row = bias).

    ``latents`` (n, D); ``crops`` (n, c, c) bool, the observation builder's dilated crops."""
    import numpy as np

    x = np.c_[np.asarray(latents, dtype=np.float64), np.ones(len(latents))]
    y = pool_crops(crops, side).reshape(len(latents), -1)
    a = x.T @ x + float(ridge) * np.eye(x.shape[1])
    return np.linalg.solve(a, x.T @ y).astype(np.float32)


class CropDecoder(nn.Module):
    """The map autoencoder's decoder, frozen, then block averages back to the crop grid.

    ``ae_config``: :func:`policies.autoencoder.config_to_dict` of the autoencoder whose
    latents the observations hold; ``crop_side``: cells of the crop (2h + 1).  The decoder's
    weights start random: :meth:`load_from` copies them from that autoencoder (they are then
    saved with the policy).  Its batch norms stay in eval mode whatever ``train()`` is told,
    and no gradient flows through it.  ``forward``: latents (B, D) -> occupancy (B, c, c).
    """

    pool: torch.Tensor

    def __init__(self, ae_config: dict, crop_side: int) -> None:
        super().__init__()
        from .autoencoder import MapAutoencoder, config_from_dict

        ae = MapAutoencoder(config_from_dict(ae_config))
        self.decoder = ae.decoder
        self.bottleneck = (int(ae.channels[-1]), int(ae.bottleneck_side))
        size, c = int(ae.input_size), int(crop_side)
        # The observation builder upsamples crop cell floor(u * c / S) to image pixel u.
        owner = (torch.arange(size) * c) // size
        pool = torch.zeros(c, size)
        pool[owner, torch.arange(size)] = 1.0
        self.register_buffer("pool", pool / pool.sum(dim=1, keepdim=True))
        self.requires_grad_(False)
        self.train(False)

    def train(self, mode: bool = True) -> CropDecoder:
        return super().train(False)

    def load_from(self, autoencoder) -> None:
        """Copy the decoder of ``autoencoder`` (a :class:`policies.autoencoder.MapAutoencoder`)."""
        self.decoder.load_state_dict(autoencoder.decoder.state_dict())

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        ch, side = self.bottleneck
        with torch.no_grad():
            h = latent.reshape(latent.shape[0], ch, side, side).contiguous(memory_format=torch.channels_last)
            img = torch.sigmoid(self.decoder(h))[:, 0]
            return self.pool @ img @ self.pool.T


def robot_cell(pos: torch.Tensor, g: int) -> torch.Tensor:
    """(B, 2) positions / map side (x, y) in [0, 1] -> (B, 2) integer (row, col) cells of a
    ``g x g`` grid over the map."""
    return (pos.clamp(0.0, 1.0) * g).long().clamp(0, g - 1).flip(1)


def centre_on_robot(grid: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Global maps (B, g, g) in [0, 1] -> robot-centred canvases (B, 2, 2g - 1, 2g - 1).

    ``pos`` (B, 2): the robot's position / map side (x, y) in [0, 1]; its cell
    ``(floor(y g), floor(x g))`` lands on the canvas centre ``(g - 1, g - 1)``.  Channel 0 is
    the map shifted there, cells off the map set to 1 (explored: nothing to find there);
    channel 1 is 1 on the map and 0 off it.  Pure indexing: exact, no interpolation."""
    b, g = grid.shape[0], grid.shape[-1]
    cell = robot_cell(pos, g)
    off = torch.arange(-(g - 1), g, device=grid.device)
    rows = cell[:, 0:1] + off  # (B, 2g - 1)
    cols = cell[:, 1:2] + off
    inside = ((rows >= 0) & (rows < g))[:, :, None] & ((cols >= 0) & (cols < g))[:, None, :]
    r, c = rows.clamp(0, g - 1), cols.clamp(0, g - 1)
    shifted = grid[torch.arange(b, device=grid.device)[:, None, None], r[:, :, None], c[:, None, :]]
    mask = inside.to(grid.dtype)
    return torch.stack([shifted * mask + (1.0 - mask), mask], dim=1)


class RelativeFeatures(BaseFeaturesExtractor):
    """Observation (B, D + 4 [+ 2] + 4M) -> features (B, latent_features + extra).

    ``task``: ``"navigation"`` (layout latent, pos, vel, target, neighbours) or
    ``"exploration"`` (latent, pos, vel, neighbours).  ``map_side`` px; scales in px.
    """

    crop_rays: torch.Tensor
    canvas_offsets: torch.Tensor
    probe_w: torch.Tensor
    probe_fitted: torch.Tensor
    ray_index: torch.Tensor

    def __init__(self, observation_space: gym.spaces.Box, *, task: str, latent_dim: int, max_neighbours: int,
                 map_side: float, target_scale: float = 50.0, neighbour_scale: float = 30.0,
                 clip: float = 3.0, latent_features: int = 128, probe_side: int = 0,
                 decoder_config: dict | None = None, crop_side: int = 37, map_grid: int = 32,
                 neighbour_knots: int = 0) -> None:
        if task not in ("navigation", "exploration"):
            raise ValueError(f"task must be 'navigation' or 'exploration', got {task!r}")
        d, m = int(latent_dim), int(max_neighbours)
        has_target = task == "navigation"
        want = d + 4 + (2 if has_target else 0) + 4 * m
        if observation_space.shape != (want,):
            raise ValueError(f"RelativeFeatures({task}) expects observations of shape ({want},), "
                             f"got {observation_space.shape}")
        extra = 4 + (5 if has_target else 0) + 5 * m
        side = int(probe_side) if has_target else 0
        if side < 0 or (side and side % 2 == 0):
            raise ValueError(f"probe_side must be 0 (off) or odd, got {probe_side}")
        use_decoder = has_target and decoder_config is not None
        use_map = not has_target and decoder_config is not None
        if use_decoder and side:
            raise ValueError("use either the crop probe (probe_side) or the crop decoder, not both")
        extra += (64 + len(RAY_DIRECTIONS)) if side else 0
        extra += (128 + len(RAY_DIRECTIONS)) if use_decoder else 0
        extra += (256 + 2) if use_map else 0
        super().__init__(observation_space, features_dim=int(latent_features) + extra)
        self.side_cells = side
        self.crop: CropDecoder | None = None
        self.occupancy_override: torch.Tensor | None = None
        """Decoded crops (B, c, c) (exploration: global maps (B, g, g)) of the next forward's
        batch, set by behaviour cloning so that each labelled state is decoded once rather than
        once per epoch."""
        if use_decoder:
            assert decoder_config is not None
            c = int(crop_side)
            self.crop = CropDecoder(decoder_config, c)
            q = -(-c // 4)
            self.cnn = nn.Sequential(
                nn.Conv2d(1, 16, 3, padding=1), nn.LeakyReLU(),
                nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.LeakyReLU(),
                nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.LeakyReLU(),
                nn.Flatten(), nn.Linear(32 * q * q, 128), nn.LeakyReLU())
            h = c // 2
            rays = [[(h + k * dr) * c + (h + k * dc) for k in range(1, h + 1)] for dr, dc in RAY_DIRECTIONS]
            self.register_buffer("crop_rays", torch.tensor(rays, dtype=torch.long))
        if use_map:
            g = int(map_grid)
            if g < 4:
                raise ValueError(f"map_grid must be at least 4 cells, got {map_grid}")
            assert decoder_config is not None
            self.crop = CropDecoder(decoder_config, g)
            q = -(-(2 * g - 1) // 8)
            self.cnn = nn.Sequential(
                nn.Conv2d(2, 16, 3, stride=2, padding=1), nn.LeakyReLU(),
                nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.LeakyReLU(),
                nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.LeakyReLU(),
                nn.Flatten(), nn.Linear(32 * q * q, 256), nn.LeakyReLU())
            # The waypoint proposal: a local "is this a frontier" score per canvas cell plus a
            # learned score per offset from the robot (initialised to prefer near cells), i.e.
            # "the nearest frontier" as a classification over cells (trained by cross-entropy
            # on the teacher's cell, :meth:`proposal_loss`), read out as its arg max.
            self.frontier = nn.Sequential(nn.Conv2d(2, 8, 3, padding=1), nn.LeakyReLU(),
                                          nn.Conv2d(8, 8, 3, padding=1), nn.LeakyReLU(), nn.Conv2d(8, 1, 1))
            off = torch.arange(-(g - 1), g, dtype=torch.float32)
            self.offset_score = nn.Parameter(-0.1 * torch.sqrt(off[:, None] ** 2 + off[None, :] ** 2))
            self.register_buffer("canvas_offsets", torch.stack(torch.meshgrid(off, off, indexing="ij"), dim=-1).reshape(-1, 2))
            self.map_grid = g
            # Optional: a learned score of each cell's distance (px) to each neighbour and to the
            # point it is heading for (NEIGHBOUR_LEAD px ahead along its velocity), piecewise
            # linear over knots every map-cell (``neighbour_knots`` of them, 0 beyond), zero at
            # the start so the proposal begins as the plain one.  It lets a clone of the
            # coordinated cost-utility teacher (which discounts cells near the targets other
            # robots announced) learn "leave that frontier to the robot already near it".
            k = int(neighbour_knots)
            if k < 0:
                raise ValueError(f"neighbour_knots must be >= 0, got {neighbour_knots}")
            self.neighbour_knots = k
            if k:
                self.neighbour_score = nn.Parameter(torch.zeros(2, k))
            self.proposal_logits: torch.Tensor | None = None
            """(B, (2g - 1)^2) scores of the last forward's batch (for :meth:`proposal_loss`)."""
            self.blocked: torch.Tensor | None = None
            """(B, g, g) bool map cells the next forward's proposals may not pick (the
            learned planner's blacklist, :class:`policies.controllers.LearnedPlanner`)."""
            self.last_proposal: torch.Tensor | None = None
            """(B, 2) the last forward's proposed waypoints, as actions in [-1, 1]
            (:class:`policies.waypoint_policy.ProposalActor` uses them as its mean)."""
        if side:
            self.register_buffer("probe_w", torch.zeros(d + 1, side * side))
            self.register_buffer("probe_fitted", torch.zeros((), dtype=torch.bool))
            self.occ = nn.Sequential(nn.Linear(side * side, 64), nn.LeakyReLU())
            c = side // 2
            rays = [[(c + k * dr) * side + (c + k * dc) for k in range(1, c + 1)] for dr, dc in RAY_DIRECTIONS]
            self.register_buffer("ray_index", torch.tensor(rays, dtype=torch.long))
        self.d, self.m, self.has_target = d, m, has_target
        self.side = float(map_side)
        self.t_gain = self.side / float(target_scale)
        self.n_gain = self.side / float(neighbour_scale)
        self.clip = float(clip)
        self.latent = nn.Sequential(nn.Linear(d, int(latent_features)), nn.LeakyReLU())

    def set_probe(self, weights) -> None:
        """Install a fitted probe, (D + 1, side^2) from :func:`fit_crop_probe`."""
        w = torch.as_tensor(weights, dtype=torch.float32)
        if not self.side_cells or tuple(w.shape) != tuple(self.probe_w.shape):
            raise ValueError(f"probe of shape {tuple(w.shape)} does not fit "
                             f"{tuple(self.probe_w.shape) if self.side_cells else 'an extractor without a probe'}")
        self.probe_w.copy_(w)
        self.probe_fitted.fill_(True)

    def occupancy(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, D) latents -> (B, side^2) probe occupancy in [0, 1]."""
        return (latent @ self.probe_w[:-1] + self.probe_w[-1]).clamp(0.0, 1.0)

    @property
    def has_proposal(self) -> bool:
        """Whether this extractor proposes waypoints (exploration with the map read-out)."""
        return getattr(self, "map_grid", None) is not None

    def neighbour_term(self, pos: torch.Tensor, nb: torch.Tensor) -> torch.Tensor:
        """Proposal scores (B, 2g-1, 2g-1) from the neighbours: ``pos`` (B, 2) and ``nb``
        (B, M, 4) as in the observation (position / map side, velocity / vmax).  Per canvas
        cell, the sum over neighbours of the learned piecewise-linear score of its distance to
        the neighbour and to the neighbour's lead point; 0 beyond the last knot.  The virtual
        neighbours of Algorithm 2 (at rest on a map corner) add nothing."""
        g, k = self.map_grid, self.neighbour_knots
        cell_px = self.side / g
        centre = (robot_cell(pos, g).to(pos.dtype)[:, None, :] + self.canvas_offsets[None] + 0.5) * cell_px  # (B, C, 2) (row, col) px
        here = nb[:, :, :2].flip(2) * self.side                                                               # (B, M, 2) (row, col) px
        lead = here + nb[:, :, 2:4].flip(2) * NEIGHBOUR_LEAD
        on_corner = ((nb[:, :, :2] < 1e-6) | (nb[:, :, :2] > 1.0 - 1e-6)).all(dim=2)
        real = (~(on_corner & (nb[:, :, 2:4] == 0).all(dim=2))).to(pos.dtype)                                 # (B, M)
        w = torch.cat([self.neighbour_score, self.neighbour_score.new_zeros(2, 1)], dim=1)                    # (2, k + 1)
        total = centre.new_zeros(centre.shape[:2])
        for kind, pts in enumerate((here, lead)):
            dist = torch.linalg.vector_norm(centre[:, None, :, :] - pts[:, :, None, :], dim=3)               # (B, M, C)
            t = (dist / cell_px).clamp(max=float(k))
            i = t.floor().long().clamp(max=k - 1)
            frac = t - i.to(t.dtype)
            total = total + ((w[kind][i] * (1.0 - frac) + w[kind][i + 1] * frac) * real[:, :, None]).sum(dim=1)
        return total.reshape(-1, 2 * g - 1, 2 * g - 1)

    def _propose(self, canvas: torch.Tensor, pos: torch.Tensor, nb: torch.Tensor) -> torch.Tensor:
        """Canvases (B, 2, 2g-1, 2g-1) -> the arg max cell's centre as an action (B, 2) in [-1, 1]
        (x, y), i.e. a waypoint in the observation's normalised map coordinates; ``nb``
        (B, M, 4) the observation's neighbours (used with ``neighbour_knots``)."""
        logits = self.frontier(canvas)[:, 0] + self.offset_score
        if self.neighbour_knots:
            logits = logits + self.neighbour_term(pos, nb)
        mask = canvas[:, 1] < 0.5
        if self.blocked is not None:
            mask = mask | (centre_on_robot(self.blocked.to(canvas.dtype), pos)[:, 0] > 0.5)
        logits = logits.masked_fill(mask, -1e4).reshape(canvas.shape[0], -1)
        self.proposal_logits = logits
        best = self.canvas_offsets[logits.argmax(dim=1)]           # (B, 2) (drow, dcol) cells
        cell = robot_cell(pos, self.map_grid).to(best.dtype) + best
        self.last_proposal = (2.0 * (cell.flip(1) + 0.5) / self.map_grid - 1.0).detach()
        return self.last_proposal

    def proposal_loss(self, pos: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the last forward's proposal scores against the cells of the
        teacher's waypoints ``actions`` (B, 2) in [-1, 1]; ``pos`` (B, 2) as in the observation."""
        if self.proposal_logits is None:
            raise RuntimeError("proposal_loss needs a forward pass of an exploration map read-out first")
        g = self.map_grid
        target = ((actions.clamp(-1.0, 1.0) + 1.0) / 2.0 * g).long().clamp(0, g - 1).flip(1)  # (row, col)
        rel = target - robot_cell(pos, g) + (g - 1)
        return nn.functional.cross_entropy(self.proposal_logits, rel[:, 0] * (2 * g - 1) + rel[:, 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        d, m = self.d, self.m
        latent = obs[:, :d]
        pos, vel = obs[:, d:d + 2], obs[:, d + 2:d + 4]
        k = d + 4
        parts = [self.latent(latent), pos, vel]
        if self.crop is not None and not self.has_target:
            grid = self.occupancy_override if self.occupancy_override is not None else self.crop(latent)
            canvas = centre_on_robot(grid, pos)
            parts += [self.cnn(canvas), self._propose(canvas, pos, obs[:, k:k + 4 * m].reshape(-1, m, 4))]
        elif self.crop is not None:
            occ = self.occupancy_override if self.occupancy_override is not None else self.crop(latent)
            flat = occ.reshape(occ.shape[0], -1)
            free = torch.cumprod(1.0 - flat[:, self.crop_rays], dim=2).sum(dim=2)
            parts += [self.cnn(occ[:, None]), free / float(self.crop_rays.shape[1])]
        if self.side_cells:
            occ = self.occupancy(latent)
            free = torch.cumprod(1.0 - occ[:, self.ray_index], dim=2).sum(dim=2)  # (B, 8) cells
            parts += [self.occ(occ), free / float(self.side_cells // 2)]
        if self.has_target:
            rel = (obs[:, k:k + 2] - pos) * self.t_gain
            dist = torch.linalg.vector_norm(rel, dim=1, keepdim=True)
            parts += [rel.clamp(-self.clip, self.clip), dist.clamp(max=self.clip), rel / (dist + 1e-6)]
            k += 2
        nb = obs[:, k:k + 4 * m].reshape(-1, m, 4)
        rel_n = ((nb[:, :, :2] - pos[:, None, :]) * self.n_gain).clamp(-self.clip, self.clip)
        dist_n = torch.linalg.vector_norm(rel_n, dim=2, keepdim=True).clamp(max=self.clip)
        parts.append(torch.cat([rel_n, dist_n, nb[:, :, 2:]], dim=2).reshape(-1, 5 * m))
        return torch.cat(parts, dim=1)
