"""Pictures of a team's state: the animation frame of a run (the paper's Fig. 8 layout), also
what the Gymnasium and PettingZoo envs return as their ``rgb_array`` render.

A ``matplotlib.figure.Figure`` drawn on its own Agg canvas: no screen needed, and importing or
rendering never switches the pyplot backend of the program that uses the envs (a notebook's
inline backend stays as it is).
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle

__all__ = ["ground_rgb", "render_frame"]


def ground_rgb(grid: np.ndarray, explored: np.ndarray) -> np.ndarray:
    """Ground map picture: obstacles black, explored free cells grey, unexplored white."""
    rgb = np.full(grid.shape + (3,), 255, dtype=np.uint8)
    rgb[explored & ~grid] = (170, 170, 170)
    rgb[grid] = (0, 0, 0)
    rgb[grid & explored] = (60, 60, 60)
    return rgb


def render_frame(grid: np.ndarray, frame, sensing_radius: float, watch: int = 0, dpi: int = 80,
                 dt: float = 0.1) -> np.ndarray:
    """One animation frame as an (h, w, 3) uint8 image (Fig. 8 layout).

    Left: the ground map with explored cells and robots (the watched one circled with its
    sensing radius, targets as crosses).  Right: the watched robot's fused obstacle, fused
    exploration, self obstacle and self exploration maps.  ``dt``: seconds per tick.
    """
    fig = Figure(figsize=(10, 5), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 4)
    ax = fig.add_subplot(gs[:, :2])
    ax.imshow(ground_rgb(grid, frame.explored), interpolation="nearest")
    pos, tgt = frame.pos, frame.targets
    ax.scatter(pos[:, 0], pos[:, 1], s=14, c="tab:red", zorder=3)
    ax.scatter(tgt[:, 0], tgt[:, 1], s=14, c="tab:blue", marker="x", zorder=3, lw=1)
    if 0 <= watch < len(pos):
        ax.add_patch(Circle((pos[watch, 0], pos[watch, 1]), sensing_radius, fill=False, color="tab:orange", lw=1.2))
    ax.set_title(f"t = {frame.tick * dt:.1f} s   explored {frame.explored.mean():.0%}")
    ax.set_axis_off()
    names = ("fused obstacles", "fused explored", "self obstacles", "self explored")
    for j, (name, m) in enumerate(zip(names, frame.robot_maps)):
        a = fig.add_subplot(gs[j // 2, 2 + j % 2])
        a.imshow(m, cmap="gray_r", interpolation="nearest", vmin=0, vmax=1)
        a.set_title(f"robot {watch}: {name}", fontsize=8)
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
