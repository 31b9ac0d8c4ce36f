"""Pictures of a run: coverage curve, an animation like the paper's Fig. 8, eval plots.

matplotlib with the Agg backend (no screen needed); animations through imageio (GIF).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import ArrayLike  # noqa: E402

from policies.render import render_frame  # noqa: E402

__all__ = ["plot_coverage", "write_animation", "plot_curves", "plot_grid_tables"]


def plot_coverage(curve: ArrayLike, dt: float, path: str | Path, stop: float = 0.8, title: str = "") -> None:
    """Collective explored fraction against simulated time (s), with the stop line."""
    c = np.asarray(curve, dtype=float)
    t = np.arange(1, c.size + 1) * dt
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.plot(t, 100 * c, lw=1.8)
    ax.axhline(100 * stop, color="grey", ls="--", lw=1, label=f"stop at {stop:.0%}")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("explored (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title or "Collective coverage")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_curves(curves: Mapping[str, ArrayLike], dt: float, path: str | Path, title: str = "") -> None:
    """Several coverage curves (e.g. one per planner, averaged over seeds) on one axis."""
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    for label, curve in curves.items():
        c = np.asarray(curve, dtype=float)
        ax.plot(np.arange(1, c.size + 1) * dt, 100 * c, lw=1.6, label=label)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("explored (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_animation(grid: np.ndarray, frames: Sequence, path: str | Path, sensing_radius: float, watch: int = 0,
                    fps: int = 8, dt: float = 0.1) -> None:
    """GIF of the run's frames (see :func:`policies.render.render_frame`; ``dt``: s per tick)."""
    import imageio.v2 as imageio

    images: list[ArrayLike] = [render_frame(grid, f, sensing_radius, watch, dt=dt) for f in frames]
    if images:
        imageio.mimsave(path, images, duration=1.0 / fps, loop=0)


def plot_grid_tables(table: dict[tuple[int, float], dict[str, float]], agents: Sequence[int], difficulties: Sequence[float],
    out_dir: str | Path, label: str) -> None:
    """Fig. 10-12 style plots: time and distance vs number of agents (one line per d), and
    contour plots over (N, d).  ``table[(N, d)]`` holds ``time_mean``, ``distance_mean``."""
    out_dir = Path(out_dir)
    for key, ylabel, fname in (("time_mean", "time to 80 % (s)", "time_vs_agents.png"), ("distance_mean", "summed distance (px)",
        "distance_vs_agents.png")):
        fig, ax = plt.subplots(figsize=(5.5, 3.5), dpi=110)
        for d in difficulties:
            ax.plot(agents, [table[(n, d)][key] for n in agents], marker="o", label=f"d = {d:g}")
        ax.set_xlabel("number of robots N")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
        ax.set_title(label)
        fig.tight_layout()
        fig.savefig(out_dir / fname)
        plt.close(fig)
    if len(agents) >= 2 and len(difficulties) >= 2:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
        nn, dd = np.meshgrid(np.asarray(agents, float), np.asarray(difficulties, float), indexing="ij")
        for ax, key, title in zip(axes, ("time_mean", "distance_mean"), ("completion time (s)", "summed distance (px)")):
            z = np.array([[table[(n, d)][key] for d in difficulties] for n in agents])
            cs = ax.contourf(nn, dd, z, levels=12, cmap="viridis")
            fig.colorbar(cs, ax=ax)
            ax.set_xlabel("N")
            ax.set_ylabel("d")
            ax.set_title(title)
        fig.tight_layout()
        fig.savefig(out_dir / "contours.png")
        plt.close(fig)
