"""Benchmark of the map codecs: bytes on the radio, decoded accuracy, encode/decode speed.

    .venv/bin/python bench/codec.py [--threads T] [--batch 20] [--maps 20] [--repeat 3]

1. Bytes per share message (header + obstacle + exploration payload, as
   :meth:`agents.types.ShareMessage.payload_bytes` counts them) and decoded accuracy (pixel
   accuracy, IoU of the "1" cells) for the lossless codec (``agents.codec``, skipped with a
   message when absent) and the latent codec in float32 / float16 / int8, on the small
   preset's generated maps (full obstacle maps) and partial self maps (random-walk robot).
   Latent accuracy uses the shipped ``policies/weights/ae_small.pt`` when present; without
   it the figures are for random weights and say so.
2. Batched encode / decode milliseconds per map at 256 (small) and 512 (paper), random
   weights, batch ``--batch`` (a 20-robot team), best of ``--repeat``.
3. In the same run: ``torch.mm`` of 2048x2048 float32 (GFLOP/s) as the yardstick, and the
   encoder's achieved GFLOP/s (conv multiply-adds x 2 / time) as a ratio of it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents import bitmaps  # noqa: E402
from agents.types import ShareMessage  # noqa: E402
from policies.ae_data import DataSpec, GeneratedMaps, RandomWalkPartials  # noqa: E402
from policies.autoencoder import MapAutoencoder  # noqa: E402
from policies.latent_codec import LatentCodec, load_autoencoder, weights_path  # noqa: E402
from sim.config import get_preset  # noqa: E402


def best_time(fn, repeat: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def matmul_gflops(repeat: int) -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    t = best_time(lambda: torch.mm(a, b), repeat)
    return 2 * 2048**3 / t / 1e9


def accuracy(got: np.ndarray, want: np.ndarray) -> tuple[float, float]:
    inter, union = (got & want).sum(), (got | want).sum()
    return float((got == want).mean()), float(inter / union) if union else 1.0


def message_bytes(obs_payload, exp_payload, codec_name: str) -> int:
    z = np.zeros(2)
    return ShareMessage(0, 0, z, z, z, obs_payload, exp_payload, codec_name).payload_bytes()


def bench_codecs(n_maps: int) -> list[dict]:
    size = get_preset("small").world.size
    spec = DataSpec(size=size, count=n_maps, seed=99_991)  # not the training seed: unseen maps
    maps = GeneratedMaps.generate(spec)
    full = np.stack([maps.map(i) for i in range(n_maps)])
    src = RandomWalkPartials()
    pairs = [src.sample(full[i], np.random.default_rng([spec.seed, 7, i])) for i in range(n_maps)]
    obs = np.stack([p[0] for p in pairs])
    exp = np.stack([p[1] for p in pairs])
    shape = (size, size)
    codecs = []
    try:
        from agents.codec import LosslessCodec

        codecs.append(("lossless", LosslessCodec(), None))
    except ImportError as exc:
        print(f"lossless codec: skipped ({exc})")
    trained = weights_path("small").exists()
    model = load_autoencoder("small") if trained else MapAutoencoder(get_preset("small").autoencoder).eval()
    if not trained:
        print(f"latent codec: {weights_path('small')} missing -> RANDOM weights, accuracy meaningless")
    for dt in ("float32", "float16", "int8"):
        codecs.append((f"latent-{dt}", LatentCodec(model, dt), "trained" if trained else "random"))
    rows = []
    for name, codec, weights in codecs:
        row: dict = {"codec": name, "weights": weights}
        sizes = []
        for label, m in (("full_obstacles", full), ("self_obstacles", obs), ("self_explored", exp)):
            packed = bitmaps.pack(m)
            payloads = codec.encode(packed, shape)
            got = bitmaps.unpack(codec.decode(payloads, shape), size)
            row[label] = dict(zip(("pixel_accuracy", "iou"), accuracy(got, m)))
            if label != "full_obstacles":
                sizes.append(payloads)
        row["bytes_per_message"] = float(np.mean([message_bytes(o, e, codec.name) for o, e in zip(*sizes)]))
        rows.append(row)
    return rows


def bench_speed(batch: int, repeat: int, gflops_mm: float) -> list[dict]:
    rows = []
    rng = np.random.default_rng(0)
    for preset in ("small", "paper"):
        torch.manual_seed(0)
        model = MapAutoencoder(get_preset(preset).autoencoder).eval()
        s = model.input_size
        maps = rng.random((batch, s, s)) > 0.85
        codec = LatentCodec(model, batch_size=batch)
        packed = bitmaps.pack(maps)
        x = maps.astype(np.float32)
        t_enc_net = best_time(lambda model=model, x=x: model.encode(x, batch), repeat)
        z = model.encode(x, batch)
        t_dec_net = best_time(lambda model=model, z=z: model.decode(z, batch), repeat)
        t_enc = best_time(lambda codec=codec, packed=packed, s=s: codec.encode(packed, (s, s)), repeat)
        payloads = codec.encode(packed, (s, s))

        def dec(codec=codec, payloads=payloads, s=s):
            codec.clear_cache()
            codec.decode(payloads, (s, s))

        t_dec = best_time(dec, repeat)
        enc_gflops = model.encoder_flops() * batch / t_enc_net / 1e9
        rows.append(
            {
                "preset": preset,
                "size": s,
                "batch": batch,
                "encode_ms_per_map": 1e3 * t_enc / batch,
                "decode_ms_per_map": 1e3 * t_dec / batch,
                "encoder_net_ms_per_map": 1e3 * t_enc_net / batch,
                "decoder_net_ms_per_map": 1e3 * t_dec_net / batch,
                "encoder_gflop_per_map": model.encoder_flops() / 1e9,
                "encoder_gflops": enc_gflops,
                "encoder_vs_matmul": enc_gflops / gflops_mm,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch threads (default: torch's)")
    p.add_argument("--batch", type=int, default=20, help="maps per batched encode/decode (default 20)")
    p.add_argument("--maps", type=int, default=20, help="maps for the bytes/accuracy table (default 20)")
    p.add_argument("--repeat", type=int, default=3, help="timing repeats, best taken (default 3)")
    p.add_argument("--json", default="", help="also write the results to this JSON file")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} thread(s)")
    mm = matmul_gflops(a.repeat)
    print(f"matmul 2048x2048 float32: {mm:.1f} GFLOP/s")
    codec_rows = bench_codecs(a.maps)
    print(f"\n{'codec':16} {'weights':8} {'B/msg':>8} | {'full obs acc':>12} {'IoU':>6} | {'self obs acc':>12} {'IoU':>6} | "
          f"{'self exp acc':>12} {'IoU':>6}")
    for r in codec_rows:
        f, o, e = r["full_obstacles"], r["self_obstacles"], r["self_explored"]
        print(
            f"{r['codec']:16} {str(r['weights'] or '-'):8} {r['bytes_per_message']:8.0f} | {f['pixel_accuracy']:12.4f} {f['iou']:6.3f} | "
            f"{o['pixel_accuracy']:12.4f} {o['iou']:6.3f} | {e['pixel_accuracy']:12.4f} {e['iou']:6.3f}"
        )
    speed_rows = bench_speed(a.batch, a.repeat, mm)
    print(f"\n{'preset':6} {'size':>4} {'batch':>5} | {'encode ms/map':>13} {'decode ms/map':>13} | {'enc net':>8} "
          f"{'dec net':>8} | {'enc GFLOP/s':>11} {'vs mm':>6}")
    for r in speed_rows:
        print(
            f"{r['preset']:6} {r['size']:4d} {r['batch']:5d} | {r['encode_ms_per_map']:13.2f} {r['decode_ms_per_map']:13.2f} | "
            f"{r['encoder_net_ms_per_map']:8.2f} {r['decoder_net_ms_per_map']:8.2f} | {r['encoder_gflops']:11.1f} "
            f"{r['encoder_vs_matmul']:6.2f}"
        )
    if a.json:
        Path(a.json).write_text(json.dumps({"threads": a.threads, "matmul_gflops": mm, "codecs": codec_rows, "speed": speed_rows},
            indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
