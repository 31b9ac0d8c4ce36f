"""``swarm figure``: figures people would rather see than read.

- ``swarm figure reconstruction --preset small --out fig5.png``: the paper's Fig. 5, inputs
  above and the autoencoder's reconstructions below, with pixel accuracy and obstacle IoU
  per column: held-out Algorithm 1 maps, an unfamiliar handcrafted map, a partial self map
  from a classical-planner rollout, and images unlike any training data (text, a spiral).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .args import nonneg_int, preset_name
from .errors import UsageError

__all__ = ["register", "reconstruction_inputs"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("figure", help="figures: autoencoder reconstructions (Fig. 5)", description=__doc__)
    fsub = p.add_subparsers(dest="figure", required=True, metavar="FIGURE")
    r = fsub.add_parser("reconstruction", help="inputs above, reconstructions below (Fig. 5)")
    r.add_argument("--preset", type=preset_name, default="small")
    r.add_argument("--weights", default=None, help="autoencoder weights (default: the preset's shipped ones)")
    r.add_argument("--seed", type=nonneg_int, default=12345, help="seed of the held-out maps shown")
    r.add_argument("--out", required=True)
    r.set_defaults(func=main_reconstruction)


def _text_image(size: int, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw, ImageFont

    img = Image.new("L", (size, size), 255)
    draw = ImageDraw.Draw(img)
    try:
        font = ImageFont.load_default(size=size // 4)
    except TypeError:  # Pillow < 10.1 has no sized default font
        font = ImageFont.load_default()
    draw.text((size // 12, size // 3), text, fill=0, font=font)
    return np.asarray(img) < 128


def _spiral(size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size] - size / 2.0
    r, t = np.hypot(xx, yy), np.arctan2(yy, xx)
    return (np.sin(r / (size / 40.0) - t) > 0.6) & (r < size * 0.45)


def _rollout_self_map(size: int, preset, seed: int) -> np.ndarray:
    """Robot 0's self obstacle map after 250 ticks of a 4-robot utility-planner run."""
    from agents import bitmaps
    from agents.codec import LosslessCodec
    from agents.planning.controller import make_controller
    from agents.team import EmbeddedTeam
    from sim.mapgen import generate_map

    grid = generate_map(size, 0.35, np.random.default_rng(seed + 7))
    team = EmbeddedTeam(grid, preset, 4, make_controller("utility", preset.world, preset.episode), LosslessCodec(), seed=seed)
    for _ in range(250):
        team.step()
    return bitmaps.unpack(team.minds.self_obs[0], size)


def reconstruction_inputs(preset, seed: int) -> list[tuple[str, np.ndarray]]:
    """(label, (S, S) bool) columns of the figure, S = the preset's autoencoder input."""
    from sim.mapgen import generate_map
    from sim.unfamiliar import unfamiliar_map

    s = preset.autoencoder.input_size
    rng = np.random.default_rng(seed)
    return [
        ("Alg. 1, d=0.2", generate_map(s, 0.2, rng)),
        ("Alg. 1, d=0.4", generate_map(s, 0.4, rng)),
        ("unfamiliar", unfamiliar_map("mixed", s, rng)),
        ("self obstacles (rollout)", _rollout_self_map(s, preset, seed)),
        ("text", _text_image(s, "SWARM")),
        ("spiral", _spiral(s)),
    ]


def main_reconstruction(args: argparse.Namespace) -> int:
    from policies.latent_codec import load_autoencoder
    from sim.config import get_preset

    from .plots import plt

    preset = get_preset(args.preset)
    try:
        model = load_autoencoder(args.weights or args.preset)
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    columns = reconstruction_inputs(preset, args.seed)
    maps = np.stack([m for _, m in columns])
    recon = model.reconstruct(maps) >= 0.5
    fig, axes = plt.subplots(2, len(columns), figsize=(2.3 * len(columns), 5), dpi=110)
    lines = []
    for j, ((label, m), r) in enumerate(zip(columns, recon)):
        acc = float((m == r).mean())
        union = (m | r).sum()
        iou = float((m & r).sum() / union) if union else 1.0
        lines.append(f"{label:26s} pixel accuracy {acc:.4f}  obstacle IoU {iou:.3f}")
        axes[0, j].imshow(m, cmap="gray_r", interpolation="nearest")
        axes[0, j].set_title(label, fontsize=8)
        axes[1, j].imshow(r, cmap="gray_r", interpolation="nearest")
        axes[1, j].set_title(f"acc {acc:.3f}  IoU {iou:.2f}", fontsize=8)
        for a in axes[:, j]:
            a.set_xticks([])
            a.set_yticks([])
    axes[0, 0].set_ylabel("input")
    axes[1, 0].set_ylabel("reconstruction")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    print("\n".join(lines))
    print(f"-> {out}")
    return 0
