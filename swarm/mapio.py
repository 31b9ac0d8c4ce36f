"""Reading and writing occupancy grids: PNG (dark = obstacle) and .npy of booleans.

The only place where maps touch files; ``sim`` stays free of I/O.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["MapFileError", "load_grid", "save_grid_png", "MIN_SIDE", "MAX_SIDE"]

MIN_SIDE = 16
"""Smallest usable map side (px): a robot, its collision radius and a sensor disk fit."""
MAX_SIDE = 4096
"""Largest map side accepted (px): beyond it a run would not fit in memory for 20 robots."""


class MapFileError(ValueError):
    """A map file that is not a usable occupancy grid; the message names the file and why."""


def _check_grid(grid: np.ndarray, path: Path) -> np.ndarray:
    if grid.ndim != 2:
        raise MapFileError(f"{path}: expected a 2-D grid, got an array of shape {grid.shape}")
    h, w = grid.shape
    if min(h, w) < MIN_SIDE or max(h, w) > MAX_SIDE:
        raise MapFileError(f"{path}: grid is {h}x{w}; each side must be {MIN_SIDE}..{MAX_SIDE} px")
    free = (~grid).sum()
    if free == 0:
        raise MapFileError(f"{path}: grid has no free cell (all obstacle)")
    # Robots must not leave the map: the border is always closed, as in Algorithm 1.
    grid = grid.copy()
    grid[0, :] = grid[-1, :] = True
    grid[:, 0] = grid[:, -1] = True
    return grid


def load_grid(path: str | Path) -> np.ndarray:
    """Load a user's occupancy grid as (H, W) bool, True = obstacle, border closed.

    PNG/JPEG/BMP/...: converted to grey; a pixel darker than mid-grey (< 128) is an obstacle;
    transparent pixels count as free.  ``.npy``: a 2-D array of booleans (or of 0/1 integers).
    Raises :class:`MapFileError` with a one-line reason for anything else.
    """
    path = Path(path)
    if not path.is_file():
        raise MapFileError(f"{path}: no such map file")
    if path.suffix.lower() == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:  # numpy raises several types for bad files
            raise MapFileError(f"{path}: not a readable .npy file ({exc.__class__.__name__}: {exc})") from None
        if arr.dtype == bool:
            grid = arr
        elif np.issubdtype(arr.dtype, np.integer) and arr.size and set(np.unique(arr).tolist()) <= {0, 1}:
            grid = arr.astype(bool)
        else:
            raise MapFileError(f"{path}: .npy map must hold booleans (or 0/1 integers), got dtype {arr.dtype}")
        return _check_grid(np.asarray(grid, dtype=bool), path)
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError as exc:  # pragma: no cover - pillow is a dependency
        raise MapFileError(f"{path}: reading images needs pillow ({exc})") from None
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info:
                rgba = np.asarray(img.convert("RGBA"), dtype=np.float32)
                grey = rgba[..., :3].mean(-1)
                grey = np.where(rgba[..., 3] < 128, 255.0, grey)
            else:
                grey = np.asarray(img.convert("L"), dtype=np.float32)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise MapFileError(f"{path}: not a readable image ({exc})") from None
    return _check_grid(grey < 128, path)


def save_grid_png(grid: np.ndarray, path: str | Path) -> None:
    """Write (H, W) bool as a PNG: obstacles black, free white (what :func:`load_grid` reads)."""
    from PIL import Image

    img = np.where(np.asarray(grid, dtype=bool), 0, 255).astype(np.uint8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img, mode="L").save(path)
