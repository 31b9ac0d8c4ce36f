"""``swarm eval autoencoder``: held-out reconstruction metrics of autoencoder weights files.

    swarm eval autoencoder --weights small,runs/ae/b5.pt [--out docs/ae_small.json]

Each file is measured on the held-out split recorded in its own metadata (the maps its
training never saw; :func:`policies.train_autoencoder.evaluate_weights`): full generated
maps, and partial self maps (obstacles, explored) drawn from them.  Per set: pixel accuracy
at threshold 0.5, IoU of the "1" class, and the share of the wrong cells that lie on a 0/1
boundary.  Files trained on the same data spec (seed, count, split) meet the same held-out
maps.  The figures come from the weights, never from the metadata.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .errors import UsageError

__all__ = ["register_autoencoder_eval", "main_autoencoder"]

SETS = ("full", "partial_obstacles", "partial_explored")


def register_autoencoder_eval(esub: argparse._SubParsersAction) -> None:
    a = esub.add_parser("autoencoder", help="held-out reconstruction metrics of autoencoder weights")
    a.add_argument("--weights", default="small",
                   help="comma-separated presets (their shipped weights) or .pt files (default: small)")
    a.add_argument("--out", default=None, help="also write the metrics as JSON (.json) or a markdown table (.md)")
    a.set_defaults(func=main_autoencoder)


def _table(rows: dict[str, dict[str, dict[str, float]]]) -> str:
    head = "| weights | " + " | ".join(f"{s}: accuracy | {s}: IoU | {s}: edge share" for s in SETS) + " |"
    rule = "|---|" + "---|" * (3 * len(SETS))
    lines = [head, rule]
    for name, m in rows.items():
        cells = []
        for s in SETS:
            v = m.get(s, {})
            cells += [f"{v.get('pixel_accuracy', float('nan')):.4f}", f"{v.get('iou', float('nan')):.4f}",
                      f"{v.get('edge_error_share', float('nan')):.2f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main_autoencoder(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from policies.train_autoencoder import evaluate_weights

    names = [w.strip() for w in str(args.weights).split(",") if w.strip()]
    if not names:
        raise UsageError("--weights names no file")
    from sim.config import PRESETS

    for name in names:  # every file checked before the first is measured
        if name not in PRESETS and not Path(name).is_file():
            raise UsageError(f"--weights: {name!r} is neither a preset ({', '.join(sorted(PRESETS))}) nor a file")
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for name in tqdm(names, desc="autoencoders", unit="file"):
        try:
            rows[name] = evaluate_weights(name)
        except (FileNotFoundError, ValueError) as exc:
            raise UsageError(str(exc).splitlines()[0]) from None
    print(_table(rows))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix == ".md":
            out.write_text(_table(rows) + "\n")
        else:
            out.write_text(json.dumps(rows, indent=2) + "\n")
        print(f"wrote {out}")
    full = {n: m["full"] for n, m in rows.items() if "full" in m}
    summary = ", ".join(f"{n}: {v['pixel_accuracy']:.4f} / IoU {v['iou']:.3f}" for n, v in full.items())
    print(f"held-out full maps (accuracy / obstacle IoU): {summary}")
    return 0
