"""Fusion cost per tick: the paper's float formula vs a lean numpy version vs bit-packed.

Usage: ``.venv/bin/python bench/fusion.py [--n 20] [--m 3] [--size 512] [--beta 0.8]``

Every robot has M real neighbours (the worst case for fusion).  All three results are checked
to agree before timing.  Times are wall clock on this machine, median over repeats.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents import bitmaps, fusion  # noqa: E402


def fuse_lean(so, se, fo, fe, no, ne, real, beta):
    """Bool maps, uint8 counts and one lookup in the (e, o, n, c) truth table."""
    m = no.shape[1]
    table = fusion.obstacle_truth_table(beta, m).ravel()
    e_k = ne & real[:, :, None, None]
    n = e_k.sum(axis=1, dtype=np.uint8)
    c = (no & e_k).sum(axis=1, dtype=np.uint8)
    idx = se.view(np.uint8) * np.uint8(2)
    idx += so.view(np.uint8)
    idx *= np.uint8(m + 1)
    idx += n
    idx = idx.astype(np.intp) * (m + 1)
    idx += c
    o_hat = table[idx]
    e_hat = se | (n > 0)
    return o_hat | (fo & ~e_hat), fe | e_hat


def timed(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` in ms."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="robots")
    ap.add_argument("--m", type=int, default=3, help="neighbours per robot (all real)")
    ap.add_argument("--size", type=int, default=512, help="map side (px)")
    ap.add_argument("--beta", type=float, default=0.8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    n, m, s = args.n, args.m, args.size
    se = rng.random((n, s, s)) < 0.3
    so = se & (rng.random((n, s, s)) < 0.2)
    fe = se | (rng.random((n, s, s)) < 0.3)
    fo = fe & (rng.random((n, s, s)) < 0.2)
    ne = rng.random((n, m, s, s)) < 0.3
    no = ne & (rng.random((n, m, s, s)) < 0.2)
    real = np.ones((n, m), dtype=bool)
    bool_args = (so, se, fo, fe, no, ne, real, args.beta)
    packed = [bitmaps.pack(a) for a in (so, se, fo, fe, no, ne)]
    packed_args = (*packed, real, args.beta)
    out = (packed[2].copy(), packed[3].copy())

    ref = fusion.fuse_reference(*bool_args)
    lean = fuse_lean(*bool_args)
    fast = fusion.fuse_packed(*packed_args)
    for a, b, c in zip(ref, lean, fast):
        assert np.array_equal(a, b) and np.array_equal(bitmaps.pack(a), c), "implementations disagree"

    rows = [
        ("fuse_reference (float, paper formula)", timed(lambda: fusion.fuse_reference(*bool_args), 3)),
        ("lean numpy bool (uint8 counts + table)", timed(lambda: fuse_lean(*bool_args), 5)),
        ("fuse_packed (new arrays)", timed(lambda: fusion.fuse_packed(*packed_args), 50)),
        ("fuse_packed (out=, preallocated)", timed(lambda: fusion.fuse_packed(*packed_args, out=out), 50)),
    ]
    fastest = min(ms for _, ms in rows)
    program = fusion._compile(float(args.beta), m)
    print(f"fusion, N={n} robots, M={m} real neighbours each, {s}x{s}, beta={args.beta}")
    print(f"packed program: {program.n_ops} word ops, {program.n_slots} scratch buffers")
    for name, ms in rows:
        print(f"  {name:42s} {ms:9.2f} ms/tick   x{ms / fastest:7.1f}")


if __name__ == "__main__":
    main()
