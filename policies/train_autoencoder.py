"""Train the map autoencoder (paper Sec. 4) on generated and partial self maps.

Run: ``swarm train autoencoder --preset small --out policies/weights/ae_small.pt`` or
``python -m policies.train_autoencoder --preset small --out ...`` (same flags).

- **Loss: binary cross-entropy** on the decoder logits.  Every target cell is 0 or 1 and the
  decoder's sigmoid output is read as the probability of "1", so BCE is exactly the negative
  log-likelihood of the map under the model; unlike MSE its gradient does not vanish on a
  confidently wrong pixel (sigmoid saturation), which is what sharpens thin borders and
  small obstacles.  It also matches the 0.5 threshold the codec applies when decoding.
- **Adam**, lr cosine-annealed per step from ``lr`` to ``lr * lr_final_ratio`` over all
  epochs (a pure function of the step, so resuming needs no scheduler state).
- **Seeds**: ``torch.manual_seed(seed)`` for the weights, numpy Generators from
  ``(data_seed, ...)`` for the maps, the split and each epoch's items (see
  :mod:`policies.ae_data`).
- **Checkpoints**: ``<checkpoint_dir>/last.pt`` (default
  ``~/.cache/swarm-explore/checkpoints/<out name>/``, never the repository) after every epoch (model, optimiser, epoch, torch
  and numpy RNG states, metric history), written atomically; ``--resume`` continues from it.
- **Output**: ``<out>`` = ``{"format", "config", "preset", "state_dict"}`` (fp16 tensors when
  the held-out metrics of the fp16-rounded weights match fp32 within 1e-4, else fp32) and
  ``<out>.json`` = metadata (preset, config, data spec and seeds, epochs, metrics, versions).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.config import AutoencoderConfig, get_preset

from .ae_data import AEDataset, DataSpec, GeneratedMaps, Mix, PackedPairPool, PartialMapSource, default_cache_dir, evaluation_sets

if TYPE_CHECKING:  # torch is imported by the functions that need it: the CLI's flags stay light
    from .autoencoder import MapAutoencoder

__all__ = ["TrainArgs", "train", "evaluate", "evaluate_weights", "save_weights", "WEIGHTS_FORMAT", "main", "add_arguments",
    "args_from_namespace"]

WEIGHTS_FORMAT = "swarm-ae/1"


@dataclass
class TrainArgs:
    """Arguments of an autoencoder training run."""

    out: str = "runs/train/ae_small.pt"
    """Where the final weights go; metadata is written to ``<out>.json`` (never the shipped
    files by default)."""
    preset: str = "small"
    """Preset whose ``autoencoder`` config (input size, blocks, latent) is trained."""
    epochs: int = 40
    """Total epochs (a resumed run continues up to this many)."""
    batch: int = 16
    """Images per optimiser step."""
    lr: float = 2e-3
    """Adam learning rate at the start of the cosine schedule."""
    lr_final_ratio: float = 0.02
    """Final learning rate as a fraction of ``lr``."""
    weight_decay: float = 0.0
    """Adam L2 weight decay."""
    seed: int = 1
    """torch seed (weight init)."""
    data_seed: int = 20240
    """Seed of the generated maps, the split and the per-epoch item stream."""
    maps: int = 2000
    """Number of generated maps (paper: 2000)."""
    test_fraction: float = 0.1
    """Held-out share of the maps (paper: 9:1)."""
    full_share: float = 0.6
    """Share of full generated maps among training images; the rest are partial self
    obstacle / exploration maps of the same ground maps."""
    partial_pool: str = ""
    """Optional ``.npz`` of recorded partial self maps (``obstacles``/``explored`` packed
    (k, S, Wq) uint64, e.g. from classical-planner rollouts) used instead of the built-in
    random-walk partial maps, for training and for the partial-map metrics (hold a separate
    pool out yourself to measure on unseen rollouts: see :func:`evaluate_weights`)."""
    threads: int = 1
    """torch intra-op threads (the machine is shared: 1 leaves a core to others)."""
    resume: bool = False
    """Continue from ``<checkpoint_dir>/last.pt``."""
    checkpoint_dir: str = ""
    """Checkpoint folder; empty means ``<cache dir>/checkpoints/<out file name>``."""
    cache_dir: str | None = None
    """Where the packed generated maps are cached (None: ``$SWARM_CACHE_DIR`` or
    ``~/.cache/swarm-explore``)."""
    eval_every: int = 1
    """Evaluate on the held-out split every this many epochs (and always at the end)."""
    eval_limit: int = 0
    """Evaluate on at most this many held-out maps per kind (0: all)."""
    progress: bool = True
    """Show tqdm progress bars."""
    time_limit_min: float = 0.0
    """Stop cleanly after the epoch during which this many minutes passed (0: no limit)."""
    stop_after: int = 0
    """Stop after this epoch (0: run to ``epochs``), as an interruption would: the lr schedule
    still spans ``epochs``, so ``--resume`` continues the same run."""
    dice: float = 0.0
    """Weight of a soft-Dice term (per image, on the "1" class) added to the BCE: it scores the
    overlap itself, so a thin obstacle edge the BCE averages away still costs."""
    edge_weight: float = 0.0
    """Extra BCE weight on cells within one cell of a 0/1 boundary (0: plain BCE): the
    reconstruction errors sit on obstacle edges."""
    bn_batches: int = 0
    """After the last epoch, re-estimate the batch-norm statistics over this many training
    batches (:func:`recalibrate_batchnorm`; 0: keep the running averages of training)."""
    augment: bool = False
    """Apply a random one of the 8 square symmetries to each batch (maps have no preferred
    orientation), drawn from ``(data_seed, epoch, step)`` so a resumed run draws the same."""
    config: AutoencoderConfig | None = field(default=None, repr=False)
    """Override of the preset's autoencoder config (tests use a tiny one)."""


# --------------------------------------------------------------------------- metrics
def boundary_cells(maps: np.ndarray) -> np.ndarray:
    """(k, S, S) bool: cells whose 3 x 3 neighbourhood (clipped at the map edge) holds both
    values of the bool maps ``maps`` (k, S, S)."""
    m = np.asarray(maps, dtype=bool)
    pad = np.pad(m, ((0, 0), (1, 1), (1, 1)), mode="edge")
    s = m.shape[1]
    hi, lo = m.copy(), m.copy()
    for dr in range(3):
        for dc in range(3):
            win = pad[:, dr:dr + s, dc:dc + s]
            hi |= win
            lo &= win
    return hi & ~lo


def metrics_of(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Pixel accuracy and IoU of the "1" class between bool maps ``(k, S, S)``, and the share
    of the wrong cells that lie on a 0/1 boundary of the target (:func:`boundary_cells`)."""
    pred, target = pred.astype(bool), target.astype(bool)
    inter = np.logical_and(pred, target).sum()
    union = np.logical_or(pred, target).sum()
    wrong = pred != target
    n_wrong = int(wrong.sum())
    return {
        "pixel_accuracy": float(1.0 - wrong.mean()),
        "iou": float(inter / union) if union else 1.0,
        "ones_fraction": float(target.mean()),
        "edge_error_share": float((wrong & boundary_cells(target)).sum() / n_wrong) if n_wrong else 0.0,
        "count": int(target.shape[0]),
    }


def evaluate(model: MapAutoencoder, sets: dict[str, np.ndarray], batch: int = 32) -> dict[str, dict[str, float]]:
    """Metrics of ``model`` (threshold 0.5) on each named set of bool maps."""
    out = {}
    for name, maps in sets.items():
        pred = model.reconstruct(maps, batch) >= 0.5
        out[name] = metrics_of(pred, maps)
    return out


def evaluate_weights(
    weights: str | Path,
    partials: PartialMapSource | None = None,
    data_seed: int | None = None,
    maps: int | None = None,
) -> dict[str, dict[str, float]]:
    """Held-out metrics of a weights file (or preset name) on the split recorded in its
    ``.json`` (or ``data_seed``/``maps``), with partial maps from ``partials`` (default: the
    random-walk source; pass a :class:`PackedPairPool` of held-out rollout maps to measure
    on the maps the codec really carries)."""
    from sim.config import PRESETS

    from .latent_codec import load_autoencoder, weights_path

    model = load_autoencoder(weights)
    path = weights_path(str(weights)) if str(weights) in PRESETS else Path(weights)
    meta_path = path.with_name(path.name + ".json")
    d = json.loads(meta_path.read_text())["data"] if meta_path.exists() else {}
    spec = DataSpec(
        size=model.input_size,
        count=int(maps if maps is not None else d.get("count", 2000)),
        seed=int(data_seed if data_seed is not None else d.get("seed", DataSpec.seed)),
        test_fraction=float(d.get("test_fraction", 0.1)),
        clearing_radius=int(d.get("clearing_radius", 32)),
    )
    gm = GeneratedMaps.load_or_generate(spec)
    return evaluate(model, evaluation_sets(gm, gm.test_idx, partials, seed=spec.seed))


# --------------------------------------------------------------------------- loss
def dihedral(x: Any, k: int) -> Any:
    """Symmetry ``k`` in 0..7 of square images ``(n, 1, S, S)``: ``k % 4`` quarter turns, then a
    left-right flip when ``k >= 4``."""
    import torch

    y = torch.rot90(x, k % 4, dims=(2, 3))
    return torch.flip(y, dims=(3,)) if k >= 4 else y


def edge_mask(x: Any) -> Any:
    """``(n, 1, S, S)`` float: 1 on cells whose 3x3 neighbourhood holds both 0 and 1."""
    import torch.nn.functional as F

    hi = F.max_pool2d(x, 3, stride=1, padding=1)
    lo = -F.max_pool2d(-x, 3, stride=1, padding=1)
    return (hi - lo).clamp_(0.0, 1.0)


def reconstruction_loss(logits: Any, target: Any, dice: float = 0.0, edge_weight: float = 0.0) -> Any:
    """BCE on the logits ``(n, 1, S, S)`` (cells on a 0/1 boundary weighted ``1 + edge_weight``),
    plus ``dice`` x the mean per-image soft-Dice loss ``1 - (2 sum(p t) + 1) / (sum p + sum t + 1)``."""
    import torch
    import torch.nn.functional as F

    weight = 1.0 + edge_weight * edge_mask(target) if edge_weight > 0 else None
    loss = F.binary_cross_entropy_with_logits(logits, target, weight=weight)
    if dice > 0:
        p = torch.sigmoid(logits).flatten(1)
        t = target.flatten(1)
        d = 1.0 - (2.0 * (p * t).sum(1) + 1.0) / (p.sum(1) + t.sum(1) + 1.0)
        loss = loss + dice * d.mean()
    return loss


def loss_name(args: TrainArgs) -> str:
    parts = ["binary cross-entropy (logits)" + (f", edge cells x{1 + args.edge_weight:g}" if args.edge_weight > 0 else "")]
    if args.dice > 0:
        parts.append(f"{args.dice:g} x soft Dice")
    return " + ".join(parts) + (", dihedral augmentation" if args.augment else "")


def recalibrate_batchnorm(model: MapAutoencoder, data: AEDataset, batches: int, batch: int) -> None:
    """Re-estimate every BatchNorm's running mean and variance as the plain average over
    ``batches`` training batches of the final weights (no gradient step).  The running
    statistics kept during training are an exponential average over weights that kept moving,
    on batches that mix full and nearly empty partial maps; at inference they are all the net
    has.  The batches are the first epoch's item stream, so the result is reproducible."""
    import torch

    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    try:
        with torch.no_grad():
            for s, xb in enumerate(data.batches(0, batch)):
                if s >= batches:
                    break
                model(torch.from_numpy(xb).contiguous(memory_format=torch.channels_last))
    finally:
        for m in norms:
            m.momentum = 0.1
        model.eval()


# --------------------------------------------------------------------------- helpers
def _atomic_save(obj: Any, path: Path) -> None:
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def default_checkpoint_dir(out: Path) -> Path:
    """``<cache dir>/checkpoints/<out file name>``: outside the repository."""
    return default_cache_dir() / "checkpoints" / Path(out).name


def _lr_at(args: TrainArgs, step: int, total: int) -> float:
    lo = args.lr * args.lr_final_ratio
    t = min(step / max(total, 1), 1.0)
    return lo + 0.5 * (args.lr - lo) * (1.0 + math.cos(math.pi * t))


def _config(args: TrainArgs) -> AutoencoderConfig:
    return args.config if args.config is not None else get_preset(args.preset).autoencoder


def _spec(args: TrainArgs, cfg: AutoencoderConfig) -> DataSpec:
    clearing = min(32, max(0, (cfg.input_size - 2) // 2 - 1))
    return DataSpec(size=cfg.input_size, count=args.maps, seed=args.data_seed, test_fraction=args.test_fraction, clearing_radius=clearing)


def save_weights(model: MapAutoencoder, path: Path, preset: str, half: bool) -> str:
    """Write the shipped weights file; returns its sha256."""
    from .autoencoder import config_to_dict

    sd = {k: (v.half() if half and v.is_floating_point() else v).contiguous() for k, v in model.state_dict().items()}
    obj = {"format": WEIGHTS_FORMAT, "config": config_to_dict(model.cfg), "preset": preset,
        "dtype": "float16" if half else "float32", "state_dict": sd}
    _atomic_save(obj, path)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fp16_copy(model: MapAutoencoder) -> MapAutoencoder:
    from .autoencoder import MapAutoencoder

    m = MapAutoencoder(model.cfg)
    m.load_state_dict({k: v.half().float() if v.is_floating_point() else v for k, v in model.state_dict().items()})
    return m.eval()


# --------------------------------------------------------------------------- training
def train(
    args: TrainArgs,
    partials: PartialMapSource | None = None,
    maps: GeneratedMaps | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train per ``args``; returns the metadata dict also written to ``<out>.json``."""
    import torch

    from .autoencoder import MapAutoencoder, config_from_dict, config_to_dict

    torch.set_num_threads(max(1, int(args.threads)))
    cfg = _config(args)
    out = Path(args.out)
    ckpt_dir = Path(args.checkpoint_dir) if args.checkpoint_dir else default_checkpoint_dir(out)
    ckpt = ckpt_dir / "last.pt"
    spec = _spec(args, cfg)
    t0 = time.time()
    if maps is None:
        maps = GeneratedMaps.load_or_generate(spec, args.cache_dir, progress=args.progress)
    elif maps.spec.size != cfg.input_size:
        raise ValueError(f"maps are {maps.spec.size}px but the model takes {cfg.input_size}px")
    spec = maps.spec
    log(f"data: {len(maps)} maps {spec.size}px seed {spec.seed} (train {maps.train_idx.size}, test {maps.test_idx.size}) in "
        f"{time.time() - t0:.1f}s")

    torch.manual_seed(args.seed)
    model = MapAutoencoder(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    np_rng = np.random.default_rng([args.seed, spec.seed])  # spare stream (recorded, resumable)
    start_epoch, history, train_seconds = 0, [], 0.0
    if args.resume:
        if not ckpt.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt}")
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        # normalised: checkpoints written before the width fields existed have Table 2's widths
        if config_to_dict(config_from_dict(state["config"])) != config_to_dict(cfg):
            raise ValueError(f"checkpoint {ckpt} is for config {state['config']}, not {config_to_dict(cfg)}")
        if state["data_spec"] != dataclasses.asdict(spec):
            raise ValueError(f"checkpoint {ckpt} was trained on data {state['data_spec']}, not {dataclasses.asdict(spec)}")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        np_rng.bit_generator.state = state["numpy_rng"]
        start_epoch, history, train_seconds = int(state["epoch"]), list(state["history"]), float(state.get("train_seconds", 0.0))
        log(f"resumed from {ckpt} at epoch {start_epoch}")

    if partials is None and args.partial_pool:
        partials = PackedPairPool.load(args.partial_pool, cfg.input_size)
    data = AEDataset(maps, maps.train_idx, seed=spec.seed, mix=Mix(args.full_share), partials=partials)
    test_idx = maps.test_idx[: args.eval_limit] if args.eval_limit else maps.test_idx
    sets = evaluation_sets(maps, test_idx, data.partials, seed=spec.seed)
    steps = data.steps_per_epoch(args.batch)
    if steps == 0:
        raise ValueError(f"{len(data)} training maps make no batch of {args.batch}")
    total = steps * args.epochs
    metrics: dict[str, Any] = history[-1]["test"] if history and "test" in history[-1] else {}
    run_t0 = time.time()

    from tqdm import tqdm

    epoch = start_epoch
    for epoch in range(start_epoch, args.epochs):
        model.train()
        e_t0 = time.time()
        losses = []
        bar = tqdm(data.batches(epoch, args.batch), total=steps, desc=f"epoch {epoch + 1}/{args.epochs}", unit="step",
            disable=not args.progress, file=sys.stderr, mininterval=5.0)
        for s, xb in enumerate(bar):
            for g in opt.param_groups:
                g["lr"] = _lr_at(args, epoch * steps + s, total)
            x = torch.from_numpy(xb)
            if args.augment:
                x = dihedral(x, int(np.random.default_rng([spec.seed, epoch, s, 8]).integers(8)))
            x = x.contiguous(memory_format=torch.channels_last)
            loss = reconstruction_loss(model(x), x, args.dice, args.edge_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if s % 10 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-10:]):.4f}")
        train_seconds += time.time() - e_t0
        rec: dict[str, Any] = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "lr": _lr_at(args, (epoch + 1) * steps,
            total), "seconds": time.time() - e_t0}
        last = epoch + 1 == args.epochs
        out_of_time = args.time_limit_min > 0 and (time.time() - run_t0) / 60 >= args.time_limit_min
        out_of_time = out_of_time or (args.stop_after > 0 and epoch + 1 >= args.stop_after)
        if last or out_of_time or (args.eval_every > 0 and (epoch + 1) % args.eval_every == 0):
            metrics = evaluate(model, sets)
            rec["test"] = metrics
        history.append(rec)
        summary = " ".join(f"{k}: acc {v['pixel_accuracy']:.4f} iou {v['iou']:.3f}" for k, v in rec.get("test", {}).items())
        log(f"epoch {epoch + 1}/{args.epochs} loss {rec['train_loss']:.5f} ({rec['seconds']:.0f}s) {summary}")
        _atomic_save(
            {
                "epoch": epoch + 1,
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "numpy_rng": np_rng.bit_generator.state,
                "history": history,
                "config": config_to_dict(cfg),
                "data_spec": dataclasses.asdict(spec),
                "args": {k: v for k, v in dataclasses.asdict(args).items() if k != "config"},
                "train_seconds": train_seconds,
            },
            ckpt,
        )
        if out_of_time and not last:
            log(f"stopping after epoch {epoch + 1} of {args.epochs} (time limit / stop_after); --resume continues")
            epoch += 1
            break
    else:
        epoch = args.epochs if args.epochs > start_epoch else start_epoch

    bn_before = None
    if args.bn_batches > 0 and epoch >= args.epochs:
        bn_before = metrics or evaluate(model, sets)
        recalibrate_batchnorm(model, data, args.bn_batches, args.batch)
        metrics = evaluate(model, sets)
        full0, full1 = bn_before.get("full", {}), metrics.get("full", {})
        if full0 and full1:
            log(f"batch-norm statistics re-estimated over {args.bn_batches} batches: full maps IoU "
                f"{full0['iou']:.4f} -> {full1['iou']:.4f}, accuracy {full0['pixel_accuracy']:.4f} -> {full1['pixel_accuracy']:.4f}")
    if not metrics:
        metrics = evaluate(model, sets)
    model.eval()
    m16 = evaluate(_fp16_copy(model), sets)
    half = all(abs(m16[k]["pixel_accuracy"] - metrics[k]["pixel_accuracy"]) <= 1e-4 for k in metrics)
    # A config given explicitly that equals the preset's is that preset's autoencoder.
    label = args.preset if config_to_dict(cfg) == config_to_dict(get_preset(args.preset).autoencoder) else "custom"
    sha = save_weights(model, out, label, half)
    meta = {
        "format": WEIGHTS_FORMAT,
        "preset": label,
        "config": config_to_dict(cfg),
        "channels": model.channels,
        "parameters": model.num_parameters(),
        "weights_dtype": "float16" if half else "float32",
        "weights_sha256": sha,
        "data": {
            **dataclasses.asdict(spec),
            "train_maps": int(maps.train_idx.size),
            "test_maps": int(maps.test_idx.size),
            "map_seed_rule": "map i: numpy default_rng([seed, i]) -> difficulty uniform [min, max], then sim.mapgen.generate_map",
            "split_rule": "test = sorted(default_rng([seed, 1000003]).permutation(count)[:round(count * test_fraction)])",
            "partial_maps": getattr(data.partials, "name", type(data.partials).__name__),
            "full_share": args.full_share,
        },
        "epochs": int(epoch),
        "epochs_requested": int(args.epochs),
        "train_seconds": round(train_seconds, 1),
        "batch": args.batch,
        "lr": args.lr,
        "seed": args.seed,
        "threads": args.threads,
        "loss": loss_name(args),
        "bn_batches": args.bn_batches,
        "metrics_before_bn_recalibration": bn_before,
        "dice": args.dice,
        "edge_weight": args.edge_weight,
        "augment": args.augment,
        "optimizer": "Adam, cosine lr",
        "metrics_threshold": 0.5,
        "metrics": m16 if half else metrics,
        "metrics_fp32": metrics,
        "history": [{k: v for k, v in h.items() if k != "test"} for h in history],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }
    jpath = out.with_name(out.name + ".json")
    tmp = jpath.with_name(jpath.name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp, jpath)
    log(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {meta['weights_dtype']}) and {jpath}")
    return meta


# --------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``train autoencoder`` flags (shared by ``swarm train autoencoder`` and ``-m``)."""
    d = TrainArgs()
    p.add_argument("--preset", default=d.preset, help="preset whose autoencoder config to train (small|paper)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"total epochs (default {d.epochs})")
    p.add_argument("--batch", type=int, default=d.batch, help=f"images per step (default {d.batch})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default {d.lr})")
    p.add_argument("--seed", type=int, default=d.seed, help="torch seed")
    p.add_argument("--data-seed", type=int, default=d.data_seed, help="seed of the generated maps and split")
    p.add_argument("--maps", type=int, default=d.maps, help="number of generated maps (default 2000)")
    p.add_argument("--base-channels", type=int, default=0, help="first-block channels (default: the preset's)")
    p.add_argument("--max-channels", type=int, default=0, help="cap on inner block channels (default: the preset's)")
    p.add_argument("--blocks", type=int, default=0, help="stride-2 conv blocks (default: the preset's; fewer keeps a wider bottleneck)")
    p.add_argument("--dice", type=float, default=d.dice, help="weight of the soft-Dice term added to BCE (default 0)")
    p.add_argument("--edge-weight", type=float, default=d.edge_weight, help="extra BCE weight on 0/1 boundary cells (default 0)")
    p.add_argument("--augment", action="store_true", help="random square symmetry per batch")
    p.add_argument("--bn-batches", type=int, default=d.bn_batches,
                   help="after the last epoch, re-estimate batch-norm statistics over this many batches (default 0: off)")
    p.add_argument("--full-share", type=float, default=d.full_share, help="share of full maps among training images")
    p.add_argument("--partial-pool", default="", help="npz of recorded partial self maps (obstacles/explored, packed) to train on")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads (default 1)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint folder's last.pt")
    p.add_argument("--checkpoint-dir", default="", help="checkpoint folder (default ~/.cache/swarm-explore/checkpoints/<out name>)")
    p.add_argument("--cache-dir", default=None, help="map cache folder (default ~/.cache/swarm-explore)")
    p.add_argument("--eval-every", type=int, default=d.eval_every, help="epochs between held-out evaluations")
    p.add_argument("--time-limit-min", type=float, default=0.0, help="stop after the epoch that passes this many minutes")
    p.add_argument("--stop-after", type=int, default=0, help="stop after this epoch (resumable; 0: run all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--out", required=True, help="weights file to write (metadata: <out>.json)")


def args_from_namespace(ns: argparse.Namespace) -> TrainArgs:
    """Validated :class:`TrainArgs`; ValueError with a one-line message on a bad value."""
    get_preset(ns.preset)  # ValueError naming the known presets
    for name in ("epochs", "batch", "maps", "threads"):
        if getattr(ns, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(ns, name)}")
    if not 0.0 <= ns.full_share <= 1.0:
        raise ValueError(f"--full-share must be in [0, 1], got {ns.full_share}")
    if ns.lr <= 0:
        raise ValueError(f"--lr must be > 0, got {ns.lr}")
    if ns.partial_pool and not Path(ns.partial_pool).is_file():
        raise ValueError(f"--partial-pool: no file {ns.partial_pool}")
    if not str(ns.out).endswith(".pt"):
        raise ValueError(f"--out must name a .pt file, got {ns.out!r}")
    if ns.dice < 0 or ns.edge_weight < 0:
        raise ValueError(f"--dice and --edge-weight must be >= 0, got {ns.dice}, {ns.edge_weight}")
    if ns.bn_batches < 0:
        raise ValueError(f"--bn-batches must be >= 0, got {ns.bn_batches}")
    if ns.blocks < 0:
        raise ValueError(f"--blocks must be >= 1, got {ns.blocks}")
    config = None
    if ns.base_channels or ns.max_channels or ns.blocks:
        base = get_preset(ns.preset).autoencoder
        config = dataclasses.replace(base, base_channels=ns.base_channels or base.base_channels,
                                     max_channels=ns.max_channels or base.max_channels, blocks=ns.blocks or base.blocks)
        from .autoencoder import channel_plan

        channel_plan(config)  # ValueError naming the bad widths
    return TrainArgs(config=config, dice=ns.dice, edge_weight=ns.edge_weight, augment=ns.augment, bn_batches=ns.bn_batches,
        out=ns.out, preset=ns.preset, epochs=ns.epochs, batch=ns.batch, lr=ns.lr, seed=ns.seed,
        data_seed=ns.data_seed, maps=ns.maps, full_share=ns.full_share, threads=ns.threads, partial_pool=ns.partial_pool,
        resume=ns.resume, checkpoint_dir=ns.checkpoint_dir, cache_dir=ns.cache_dir,
        eval_every=ns.eval_every, time_limit_min=ns.time_limit_min, stop_after=ns.stop_after, progress=not ns.no_progress,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policies.train_autoencoder", description=__doc__.splitlines()[0])
    add_arguments(p)
    ns = p.parse_args(argv)
    try:
        args = args_from_namespace(ns)
    except ValueError as exc:
        p.error(str(exc))
    train(args, log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
