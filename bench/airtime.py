"""The map codecs under radio airtime budgets: what a per-transmitter bandwidth limit does to
each codec's traffic, drops, final map accuracy and T80.

    .venv/bin/python bench/airtime.py [--agents 5] [--seeds 1,2] [--budgets off,40000,20000,10000]
                                      [--codecs lossless,float32,float16,int8] [--max-steps 1500]
                                      [--out docs/airtime]

Embedded episodes on the ``small`` preset (utility planner, difficulty 0.3), one per codec,
budget and seed, every other setting the paper's.  A budget is ``RadioConfig.bandwidth``
(bytes/s per transmitter, a token bucket 1 s deep, :mod:`sim.radio`); a message that does not
fit is dropped (``dropped_bandwidth``).  Per codec and budget (mean over seeds): the bytes each
robot offers to the radio per second, the share of in-range message copies dropped for
bandwidth, the final map accuracy (paper Sec. 7.3) and T80 (s; episodes that do not reach 80 %
within ``--max-steps`` count as not reached and are listed).  Writes ``OUT/results.json`` and
``OUT/airtime.png``; prints the table (markdown) at the end.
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
from tqdm import tqdm  # noqa: E402

CODECS = ("lossless", "float32", "float16", "int8")


def _budgets(text: str) -> list[float | None]:
    out: list[float | None] = []
    for t in text.split(","):
        t = t.strip()
        if t == "off":
            out.append(None)
        elif t:
            v = float(t)
            if not v > 0:
                raise argparse.ArgumentTypeError(f"a budget is bytes/s > 0 or 'off', got {t!r}")
            out.append(v)
    if not out:
        raise argparse.ArgumentTypeError(f"no budgets in {text!r}")
    return out


def _codec(name: str, model):
    from agents.codec import LosslessCodec
    from policies.latent_codec import LatentCodec

    return LosslessCodec() if name == "lossless" else LatentCodec(model, dtype=name)


def episode(codec_name: str, budget: float | None, seed: int, n: int, max_steps: int, model) -> dict:
    from agents.team import EmbeddedTeam
    from swarm.scenario import build_grid, make_controller, small_scenario

    sc = small_scenario(n=n, steps=max_steps, planner="utility", seed=seed, bandwidth=budget)
    team = EmbeddedTeam(build_grid(sc), sc.preset, n, make_controller(sc), _codec(codec_name, model), seed=seed)
    t0 = time.perf_counter()
    m = team.run()
    r = m["radio"]
    in_range = r["sent"] - r["dropped_range"] - r["dropped_fault"]
    return {"codec": codec_name, "budget": budget, "seed": seed, "t80_s": m["t80_s"], "coverage": m["coverage"],
            "accuracy": m["accuracy"], "steps": m["steps"], "bytes_per_robot_s": m["bytes_sent_per_robot_s"],
            "delivered": r["delivered"], "dropped_bandwidth": r["dropped_bandwidth"], "in_range": in_range,
            "drop_share": r["dropped_bandwidth"] / in_range if in_range else 0.0, "wall_s": time.perf_counter() - t0}


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    keys = sorted({(r["codec"], r["budget"]) for r in rows},
                  key=lambda k: (CODECS.index(k[0]), -(k[1] if k[1] is not None else np.inf)))
    for codec, budget in keys:
        rs = [r for r in rows if r["codec"] == codec and r["budget"] == budget]
        t80 = [r["t80_s"] for r in rs if r["t80_s"] is not None]
        out.append({"codec": codec, "budget": budget, "episodes": len(rs),
                    "bytes_per_robot_s": float(np.mean([r["bytes_per_robot_s"] for r in rs])),
                    "delivered": float(np.mean([r["delivered"] for r in rs])),
                    "drop_share": float(np.mean([r["drop_share"] for r in rs])),
                    "accuracy": float(np.mean([r["accuracy"] for r in rs])),
                    "t80_s": float(np.mean(t80)) if t80 else None, "t80_reached": len(t80)})
    return out


def table(summary: list[dict]) -> str:
    lines = ["| codec | budget (B/s per robot) | offered (KiB/s per robot) | copies delivered | dropped for bandwidth "
             "| accuracy | T80 (s) |", "|---|---:|---:|---:|---:|---:|---:|"]
    for s in summary:
        budget = "off" if s["budget"] is None else f"{s['budget']:.0f}"
        t80 = "not reached" if s["t80_s"] is None else f"{s['t80_s']:.1f}"
        if s["t80_s"] is not None and s["t80_reached"] < s["episodes"]:
            t80 += f" ({s['t80_reached']}/{s['episodes']} reached)"
        lines.append(f"| {s['codec']} | {budget} | {s['bytes_per_robot_s'] / 1024:.1f} | {s['delivered']:.0f} | "
                     f"{s['drop_share']:.1%} | {s['accuracy']:.4f} | {t80} |")
    return "\n".join(lines)


def plot(summary: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets = sorted({s["budget"] for s in summary if s["budget"] is not None})
    xs = {b: i for i, b in enumerate([None] + budgets[::-1])}  # off first, then tighter budgets
    labels = ["off"] + [f"{b / 1000:g} k" for b in budgets[::-1]]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for codec in CODECS:
        rs = [s for s in summary if s["codec"] == codec]
        if not rs:
            continue
        x = [xs[s["budget"]] for s in rs]
        axes[0].plot(x, [100 * s["drop_share"] for s in rs], "o-", label=codec)
        axes[1].plot(x, [s["accuracy"] for s in rs], "o-", label=codec)
        axes[2].plot(x, [s["t80_s"] if s["t80_s"] is not None else np.nan for s in rs], "o-", label=codec)
    for ax, title in zip(axes, ("copies dropped for bandwidth (%)", "final map accuracy", "T80 (s)")):
        ax.set_xticks(range(len(labels)), labels)
        ax.set_xlabel("bandwidth budget per transmitter (B/s)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--seeds", default="1,2", help="comma-separated seeds")
    p.add_argument("--budgets", type=_budgets, default=_budgets("off,40000,20000,10000"))
    p.add_argument("--codecs", default=",".join(CODECS))
    p.add_argument("--max-steps", type=int, default=1500)
    p.add_argument("--out", default=str(ROOT / "docs" / "airtime"))
    args = p.parse_args(argv)
    codecs = [c.strip() for c in args.codecs.split(",") if c.strip()]
    bad = [c for c in codecs if c not in CODECS]
    if bad:
        p.error(f"unknown codec(s) {', '.join(bad)} (known: {', '.join(CODECS)})")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]

    import torch

    torch.set_num_threads(1)  # one core per episode: the numbers are for a loaded machine anyway
    from policies.latent_codec import load_autoencoder

    model = load_autoencoder("small") if any(c != "lossless" for c in codecs) else None
    jobs = [(c, b, s) for c in codecs for b in args.budgets for s in seeds]
    rows = []
    t0 = time.perf_counter()
    for c, b, s in tqdm(jobs, desc="airtime episodes", unit="ep"):
        rows.append(episode(c, b, s, args.agents, args.max_steps, model))
    summary = summarise(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"argv": sys.argv[1:], "agents": args.agents, "seeds": seeds,
                                                  "max_steps": args.max_steps, "episodes": rows, "summary": summary},
                                                 indent=2) + "\n")
    plot(summary, out / "airtime.png")
    print(f"\n{len(rows)} episodes in {time.perf_counter() - t0:.0f} s (N={args.agents}, small preset, utility, "
          f"seeds {','.join(map(str, seeds))}, at most {args.max_steps} ticks) -> {out}\n")
    print(table(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
