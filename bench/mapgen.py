"""Benchmark of the map generators: Algorithm 1 maps per second, against pyfastnoiselite.

Run:  .venv/bin/python bench/mapgen.py --size 512 --maps 200

Prints, in one run:
- Algorithm 1 (``sim.mapgen.generate_map``): maps/s and ms/map (mean and median);
- the same five raw Perlin layers from ``sim.perlin.perlin_raw``;
- the same five layers (same sizes and octave counts) from pyfastnoiselite's numpy grid
  API ``gen_from_coords`` (Perlin, no fractal), and the ratios;
- the measured obstacle fraction (interior, border excluded) per difficulty d;
- ms per handcrafted unfamiliar map per kind.
pyfastnoiselite is imported lazily; when it is missing that part is skipped and said so.
Wall-clock timings, single process; the machine may be shared, so medians are given too.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sim.mapgen import OCTAVES_L, OCTAVES_M, OCTAVES_S, generate_map  # noqa: E402
from sim.perlin import perlin_raw  # noqa: E402
from sim.unfamiliar import UNFAMILIAR_KINDS, unfamiliar_map  # noqa: E402


def _octave_sets(count: int, rng: np.random.Generator) -> list[list[int]]:
    """Octave counts of the five layers of ``count`` maps, drawn like Algorithm 1."""
    out = []
    for _ in range(count):
        octs = [int(rng.integers(lo, hi + 1)) for lo, hi in (OCTAVES_L, OCTAVES_L, OCTAVES_S, OCTAVES_S)]
        octs.append(int(rng.integers(OCTAVES_M[0], OCTAVES_M[1] + 1)))
        out.append(octs)
    return out


def _report(name: str, times: list[float]) -> float:
    t = np.asarray(times)
    total = float(t.sum())
    print(
        f"{name:<44s} {len(t) / total:8.1f} maps/s   mean {1e3 * t.mean():6.2f} ms   "
        f"median {1e3 * np.median(t):6.2f} ms"
    )
    return float(np.median(t))


def bench_alg1(size: int, maps: int, difficulty: float, seed: int) -> float:
    rng = np.random.default_rng(seed)
    for _ in range(3):
        generate_map(size, difficulty, rng)
    times = []
    for _ in range(maps):
        t0 = time.perf_counter()
        generate_map(size, difficulty, rng)
        times.append(time.perf_counter() - t0)
    return _report(f"Algorithm 1 map {size}x{size} (d={difficulty})", times)


def bench_raw_layers(size: int, octave_sets: list[list[int]], seed: int) -> float:
    rng = np.random.default_rng(seed)
    perlin_raw((size, size), 10, rng)
    times = []
    for octs in octave_sets:
        t0 = time.perf_counter()
        for o in octs:
            perlin_raw((size, size), o, rng)
        times.append(time.perf_counter() - t0)
    return _report("sim.perlin: five raw layers", times)


def bench_fastnoise(size: int, octave_sets: list[list[int]], seed: int) -> float | None:
    try:
        from pyfastnoiselite.pyfastnoiselite import FastNoiseLite, FractalType, NoiseType
    except ImportError:
        print("pyfastnoiselite: NOT INSTALLED, comparison skipped (pip install pyfastnoiselite)")
        return None
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    coords = np.ascontiguousarray(np.stack([xx.ravel(), yy.ravel()]))
    gen = FastNoiseLite(seed)
    gen.noise_type = NoiseType.NoiseType_Perlin
    gen.fractal_type = FractalType.FractalType_None
    gen.gen_from_coords(coords)
    times = []
    for k, octs in enumerate(octave_sets):
        t0 = time.perf_counter()
        for i, o in enumerate(octs):
            gen.seed = seed + 5 * k + i
            gen.frequency = o / size
            gen.gen_from_coords(coords).reshape(size, size)
        times.append(time.perf_counter() - t0)
    return _report("pyfastnoiselite gen_from_coords: five layers", times)


def bench_density(size: int, per_level: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    print(f"obstacle fraction (interior), {per_level} maps per d:")
    for d in (0.1, 0.2, 0.3, 0.4):
        f = np.array([generate_map(size, d, rng)[1:-1, 1:-1].mean() for _ in range(per_level)])
        print(f"  d={d:.1f}: mean {f.mean():.4f}  std {f.std():.4f}  min {f.min():.4f}  max {f.max():.4f}")


def bench_unfamiliar(size: int, per_kind: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    print(f"unfamiliar maps {size}x{size}, {per_kind} per kind:")
    for kind in UNFAMILIAR_KINDS:
        times, dens = [], []
        for _ in range(per_kind):
            t0 = time.perf_counter()
            m = unfamiliar_map(kind, size, rng)
            times.append(time.perf_counter() - t0)
            dens.append(m.mean())
        print(f"  {kind:<11s} median {1e3 * np.median(times):6.1f} ms/map   obstacle fraction {np.mean(dens):.3f}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--maps", type=int, default=200)
    ap.add_argument("--difficulty", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--density-maps", type=int, default=50, help="maps per d for the density table (0: skip)")
    ap.add_argument("--unfamiliar-maps", type=int, default=5, help="maps per unfamiliar kind (0: skip)")
    args = ap.parse_args(argv)

    print(f"numpy {np.__version__}, size {args.size}, {args.maps} maps, seed {args.seed}")
    octave_sets = _octave_sets(args.maps, np.random.default_rng(args.seed + 1))
    alg1 = bench_alg1(args.size, args.maps, args.difficulty, args.seed)
    raw = bench_raw_layers(args.size, octave_sets, args.seed)
    fnl = bench_fastnoise(args.size, octave_sets, args.seed)
    if fnl is not None:
        print(f"ratio (median) pyfastnoiselite five layers / full Algorithm 1 map: {fnl / alg1:5.2f}x")
        print(f"ratio (median) pyfastnoiselite five layers / sim.perlin five raw layers: {fnl / raw:5.2f}x")
    target = "met" if alg1 <= 0.010 else "NOT met"
    print(f"target <= 10 ms per {args.size} px map: {target} ({1e3 * alg1:.2f} ms median)")
    if args.density_maps > 0:
        bench_density(args.size, args.density_maps, args.seed + 2)
    if args.unfamiliar_maps > 0:
        bench_unfamiliar(args.size, args.unfamiliar_maps, args.seed + 3)


if __name__ == "__main__":
    main()
