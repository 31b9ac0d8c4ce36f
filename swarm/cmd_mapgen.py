"""``swarm mapgen``: maps from Algorithm 1 (masked Perlin layers) or the unfamiliar family.

One map: ``--out map.png`` (or ``.npy``).  Several: ``--count K --out maps.npz`` (arrays
``maps`` (K, L, L) bool and ``difficulties`` (K,)), plus a preview sheet ``maps.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .args import difficulty, nonneg_int, positive_int, preset_name
from .errors import UsageError

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mapgen", help="generate ground maps", description=__doc__)
    p.add_argument("--preset", type=preset_name, default="small")
    p.add_argument("--difficulty", type=difficulty, default=None,
        help="d in [0, 1] (default: 0.3 for one map, random in [0.1, 0.4] for --count)")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--count", type=positive_int, default=None, help="number of maps (writes an .npz)")
    p.add_argument("--size", type=positive_int, default=None, help="map side in px (default: the preset's L)")
    p.add_argument("--unfamiliar", default=None, metavar="KIND", help="a handcrafted unfamiliar map instead ('random' or a kind)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=main)


def _preview(maps: np.ndarray, path: Path, labels) -> None:
    from .plots import plt

    k = min(len(maps), 8)
    fig, axes = plt.subplots(1, k, figsize=(2.2 * k, 2.4), dpi=100, squeeze=False)
    for ax, m, lab in zip(axes[0], maps[:k], labels[:k]):
        ax.imshow(m, cmap="gray_r", interpolation="nearest")
        ax.set_title(lab, fontsize=8)
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    from sim.config import get_preset
    from sim.mapgen import generate_map, generate_maps

    from .mapio import save_grid_png

    preset = get_preset(args.preset)
    size = args.size or preset.world.size
    if size < 16:
        raise UsageError(f"--size must be at least 16 px, got {size}")
    clearing = min(preset.world.clearing_radius, size // 4)
    out = Path(args.out)
    rng = np.random.default_rng(args.seed)
    if args.count is None:
        if out.suffix.lower() not in (".png", ".npy"):
            raise UsageError(f"--out for one map must end in .png or .npy, got {out.name!r}")
        if args.unfamiliar:
            from sim import unfamiliar

            kind = args.unfamiliar
            if kind != "random" and kind not in unfamiliar.UNFAMILIAR_KINDS:
                raise UsageError(f"unknown unfamiliar map kind {kind!r} (known: random, {', '.join(unfamiliar.UNFAMILIAR_KINDS)})")
            grid = (unfamiliar.random_unfamiliar_map(size, rng, clearing_radius=clearing) if kind == "random"
                    else unfamiliar.unfamiliar_map(kind, size, rng, clearing_radius=clearing))
        else:
            d = 0.3 if args.difficulty is None else args.difficulty
            grid = generate_map(size, d, rng, clearing_radius=clearing)
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix.lower() == ".npy":
            np.save(out, grid)
        else:
            save_grid_png(grid, out)
        print(f"map {size}x{size}: {grid.mean():.1%} obstacles -> {out}")
        return 0
    if out.suffix.lower() != ".npz":
        raise UsageError(f"--out for --count must end in .npz, got {out.name!r}")
    if args.unfamiliar:
        raise UsageError("--count works with Algorithm 1 maps only; drop --unfamiliar")
    maps = np.empty((args.count, size, size), dtype=bool)
    ds = np.empty(args.count)
    for k in tqdm(range(args.count), desc="mapgen", unit="map"):
        m, d = generate_maps(1, size, args.difficulty, rng, clearing_radius=clearing)
        maps[k], ds[k] = m[0], d[0]
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, maps=maps, difficulties=ds)
    _preview(maps, out.with_suffix(".png"), [f"d={d:.2f}" for d in ds])
    print(f"{args.count} maps {size}x{size}: obstacles {maps.mean():.1%} on average, d in [{ds.min():.2f}, {ds.max():.2f}] -> {out}")
    return 0
