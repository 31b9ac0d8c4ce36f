"""Handcrafted "unfamiliar" maps (paper Sec. 7.2): regular geometric shapes absent from
the Perlin training maps.

A map is a bool (size, size) grid indexed ``[row, col]``, True = obstacle.  Kinds:

- ``circles``: discs and rings (annuli with one or two openings) of varied wall thickness;
- ``triangles``: filled triangles of random shape and rotation, sharp angles included;
- ``rectangles``: rotated filled rectangles and rectangular rooms with a door;
- ``corners``: sharp corners: L-shapes, V-shapes and zigzag walls;
- ``mixed``: shapes of all the above families.

Every map has an outer border of random thickness (1 .. size / 32 px), the centre disk of
``clearing_radius`` px is kept free (and no shape is placed over it), and obstacles are
added until a random target density in :data:`DENSITY` of the map (shapes only, border
excluded; the last shape may overshoot it) is reached.  Rasterisation
is per shape over its bounding window with coordinate grids (no per-pixel loops).

Connectivity: a robot of radius ``passage_radius`` must be able to reach most free space
from the clearing.  A map where robot bodies reach less than ``min_connected`` of the free
cells is redrawn (up to ``max_tries``); on the accepted map, free pockets that no robot
can reach at all are filled, so coverage targets stay attainable.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy import ndimage

from .mapgen import clearing_mask

__all__ = ["UNFAMILIAR_KINDS", "MIN_SIZE", "DENSITY", "unfamiliar_map", "random_unfamiliar_map", "reachable_free"]

UNFAMILIAR_KINDS: tuple[str, ...] = ("circles", "triangles", "rectangles", "corners", "mixed")
MIN_SIZE: int = 32
"""Smallest accepted side (px)."""
DENSITY: tuple[float, float] = (0.08, 0.18)
"""Range of the target obstacle fraction drawn per map.  Ours: the paper only says these
maps behave like Algorithm 1 maps of d = 0.3..0.4, whose density here is ~0.07..0.15."""

Predicate = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(x, y) offsets from a piece's centre, broadcastable float64 (px) -> bool mask."""
Piece = tuple[float, float, float, Predicate]
"""(dx, dy) of the piece's centre from the shape centre (px), its reach (px), predicate."""


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _rect(half_u: float, half_v: float, theta: float) -> Predicate:
    c, s = math.cos(theta), math.sin(theta)

    def pred(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = x * c + y * s
        v = y * c - x * s
        return (np.abs(u) <= half_u) & (np.abs(v) <= half_v)

    return pred


def _segment(p0: np.ndarray, p1: np.ndarray, half_width: float) -> Piece:
    """Thick straight wall from p0 to p1 (x, y px); square ends, extended by the half
    width so consecutive segments of a polyline meet with a filled corner."""
    mid = (p0 + p1) / 2.0
    delta = p1 - p0
    half_len = float(np.hypot(*delta)) / 2.0 + half_width
    theta = math.atan2(delta[1], delta[0])
    return float(mid[0]), float(mid[1]), math.hypot(half_len, half_width), _rect(half_len, half_width, theta)


def _disc(r: float) -> Predicate:
    return lambda x, y: x * x + y * y <= r * r


def _ring(r: float, t: float, gaps: np.ndarray, gap_half: np.ndarray) -> Predicate:
    def pred(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        rho2 = x * x + y * y
        out = (rho2 <= r * r) & (rho2 >= (r - t) ** 2)
        ang = np.arctan2(y, x)
        for a, h in zip(gaps, gap_half):
            out &= np.abs(_wrap(ang - a)) > h
        return out

    return pred


def _triangle(v: np.ndarray) -> Predicate:
    """Filled triangle with vertices v (3, 2) (x, y px): all edge functions of one sign."""

    def pred(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        e = [
            (v[(k + 1) % 3, 0] - v[k, 0]) * (y - v[k, 1]) - (v[(k + 1) % 3, 1] - v[k, 1]) * (x - v[k, 0])
            for k in range(3)
        ]
        return ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))

    return pred


def _room(half_u: float, half_v: float, t: float, theta: float, door: float, side: int) -> Predicate:
    c, s = math.cos(theta), math.sin(theta)

    def pred(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = x * c + y * s
        v = y * c - x * s
        au, av = np.abs(u), np.abs(v)
        wall = (au <= half_u) & (av <= half_v) & ((au > half_u - t) | (av > half_v - t))
        # The door cuts through the wall on one side (0..3: +u, -u, +v, -v).
        along, across = (v, u) if side < 2 else (u, v)
        sign = 1.0 if side % 2 == 0 else -1.0
        return wall & ~((np.abs(along) <= door / 2.0) & (across * sign > 0))

    return pred


def _polyline(points: np.ndarray, half_width: float) -> list[Piece]:
    return [_segment(points[k], points[k + 1], half_width) for k in range(len(points) - 1)]


def _shape(family: str, s: float, door: float, rng: np.random.Generator) -> list[Piece]:
    """One shape of ``family`` as pieces around its centre; ``s`` = size / 512 scale."""
    if family == "circles":
        r = rng.uniform(8.0, 45.0) * s
        if rng.random() < 0.5:
            return [(0.0, 0.0, r, _disc(r))]
        r = max(r, door)
        t = rng.uniform(2.0, max(3.0, 0.35 * r))
        ngaps = int(rng.integers(1, 3))
        centres = rng.uniform(-np.pi, np.pi) + np.arange(ngaps) * np.pi
        half = np.full(ngaps, door / r / 2.0 + 0.15)
        return [(0.0, 0.0, r, _ring(r, t, centres, half))]
    if family == "triangles":
        big = rng.uniform(12.0, 55.0) * s
        # Bounded arcs between vertices keep every angle >= ~25 deg: no 1-px slivers.
        arcs = rng.uniform(0.35, 1.0, size=3)
        ang = rng.uniform(0.0, 2.0 * np.pi) + np.cumsum(2.0 * np.pi * arcs / arcs.sum())
        rad = big * rng.uniform(0.5, 1.0, size=3)
        v = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        return [(0.0, 0.0, big, _triangle(v))]
    if family == "rectangles":
        theta = 0.0 if rng.random() < 0.5 else rng.uniform(0.0, np.pi)
        hu, hv = rng.uniform(5.0, 50.0, size=2) * s
        if rng.random() < 0.6 or min(hu, hv) < door:
            return [(0.0, 0.0, math.hypot(hu, hv), _rect(hu, hv, theta))]
        t = rng.uniform(2.0, max(3.0, 0.3 * min(hu, hv)))
        return [(0.0, 0.0, math.hypot(hu, hv), _room(hu, hv, t, theta, door, int(rng.integers(0, 4))))]
    if family == "corners":
        hw = rng.uniform(1.5, 6.0) * max(s, 0.5)
        arm = rng.uniform(20.0, 60.0) * s
        theta = rng.uniform(0.0, 2.0 * np.pi)
        style = rng.random()
        if style < 0.6:
            # L- or V-shape: two arms from a corner, opening 25..100 degrees.
            opening = rng.uniform(np.radians(25.0), np.radians(100.0))
            dirs = np.array([theta, theta + opening])
            corner = np.zeros(2)
            ends = corner + arm * np.stack([np.cos(dirs), np.sin(dirs)], axis=1)
            pieces = _polyline(np.stack([ends[0], corner, ends[1]]), hw)
        else:
            # Zigzag wall: alternating sharp turns.
            n = int(rng.integers(3, 6))
            turn = rng.uniform(np.radians(50.0), np.radians(80.0))
            heads = theta + turn * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
            steps = arm * 0.6 * np.stack([np.cos(heads), np.sin(heads)], axis=1)
            pts = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
            pieces = _polyline(pts - pts.mean(axis=0), hw)
        return pieces
    raise ValueError(f"unknown shape family {family!r}")


def _stamp(grid: np.ndarray, cx: float, cy: float, reach: float, pred: Predicate) -> None:
    """OR the piece centred at (cx, cy) (x, y px) into ``grid`` within its window."""
    h, w = grid.shape
    r0, r1 = max(0, math.floor(cy - reach)), min(h, math.ceil(cy + reach) + 1)
    c0, c1 = max(0, math.floor(cx - reach)), min(w, math.ceil(cx + reach) + 1)
    if r0 >= r1 or c0 >= c1:
        return
    y = (np.arange(r0, r1) + 0.5 - cy)[:, None]
    x = (np.arange(c0, c1) + 0.5 - cx)[None, :]
    grid[r0:r1, c0:c1] |= pred(x, y)


def reachable_free(grid: np.ndarray, passage_radius: int) -> np.ndarray:
    """Bool (H, W): free cells a disk robot of ``passage_radius`` px, starting at the map
    centre, can cover with its body (free space of the centre's component, with passages
    narrower than the robot closed)."""
    h, w = grid.shape
    free = ~grid
    centres_ok = ndimage.distance_transform_edt(free) > passage_radius if passage_radius > 0 else free
    labels, _ = ndimage.label(centres_ok)
    lab = labels[h // 2, w // 2]
    if lab == 0:
        return np.zeros_like(free)
    reach = labels == lab
    if passage_radius > 0:
        reach = ndimage.distance_transform_edt(~reach) <= passage_radius
    return reach & free


def _draw(kind: str, size: int, rng: np.random.Generator, clearing_radius: int, passage_radius: int) -> np.ndarray:
    s = size / 512.0
    grid = np.zeros((size, size), dtype=bool)
    border = int(rng.integers(1, max(1, size // 32) + 1))
    grid[:border, :] = grid[-border:, :] = True
    grid[:, :border] = grid[:, -border:] = True
    target = rng.uniform(DENSITY[0], DENSITY[1]) * size * size + grid.sum()
    door = max(14.0 * s, 2.0 * passage_radius + 4.0)
    families = UNFAMILIAR_KINDS[:-1] if kind == "mixed" else (kind,)
    centre = size / 2.0
    filled = int(grid.sum())
    for _ in range(600):
        if filled >= target:
            break
        pieces = _shape(families[int(rng.integers(0, len(families)))], s, door, rng)
        reach = max(math.hypot(dx, dy) + r for dx, dy, r, _ in pieces)
        cx, cy = rng.uniform(border, size - border, size=2)
        if math.hypot(cx - centre, cy - centre) < clearing_radius + reach + 2.0 * passage_radius:
            continue
        for dx, dy, r, pred in pieces:
            _stamp(grid, cx + dx, cy + dy, r, pred)
        filled = int(grid.sum())
    grid &= ~clearing_mask(grid.shape, clearing_radius)
    return grid


def unfamiliar_map(
    kind: str,
    size: int,
    rng: np.random.Generator,
    clearing_radius: int = 32,
    *,
    passage_radius: int = 3,
    min_connected: float = 0.9,
    max_tries: int = 8,
) -> np.ndarray:
    """One handcrafted map of ``kind`` (see :data:`UNFAMILIAR_KINDS`): bool (size, size).

    ``clearing_radius`` (px): free centre disk for spawning; ``passage_radius`` (px): the
    robot radius used for the connectivity check (paper: collision radius 3);
    ``min_connected``: fraction of free cells robots must reach for a draw to be accepted.
    After ``max_tries`` rejected draws the best one is kept.  Unreachable pockets of the
    kept map are filled.  Raises ValueError on an unknown kind or bad sizes.
    """
    if kind not in UNFAMILIAR_KINDS:
        raise ValueError(f"unknown unfamiliar map kind {kind!r} (known: {', '.join(UNFAMILIAR_KINDS)})")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < MIN_SIZE:
        raise ValueError(f"size must be an int >= {MIN_SIZE}, got {size!r}")
    size = int(size)
    if not isinstance(clearing_radius, (int, np.integer)) or clearing_radius < 0:
        raise ValueError(f"clearing_radius must be an int >= 0, got {clearing_radius!r}")
    if not isinstance(passage_radius, (int, np.integer)) or passage_radius < 0:
        raise ValueError(f"passage_radius must be an int >= 0, got {passage_radius!r}")
    if 2 * (clearing_radius + passage_radius) > size - 2 * max(1, size // 32) - 2:
        raise ValueError(f"clearing_radius {clearing_radius} does not fit in a {size}x{size} map")
    if not 0.0 <= min_connected <= 1.0 or max_tries < 1:
        raise ValueError("min_connected must be in [0, 1] and max_tries >= 1")
    best, best_frac, best_reach = None, -1.0, None
    for _ in range(max_tries):
        grid = _draw(kind, size, rng, int(clearing_radius), int(passage_radius))
        reach = reachable_free(grid, int(passage_radius))
        frac = reach.sum() / max(1, (~grid).sum())
        if frac > best_frac:
            best, best_frac, best_reach = grid, frac, reach
        if frac >= min_connected:
            break
    assert best is not None and best_reach is not None
    # Fill free regions (plain 4-connectivity) holding no robot-reachable cell; narrow
    # corners touching reachable space stay free: the sensor still sees them.
    labels, n = ndimage.label(~best)
    keep = np.zeros(n + 1, dtype=bool)
    keep[np.unique(labels[best_reach])] = True
    keep[0] = False
    best |= ~keep[labels] & (labels > 0)
    return best


def random_unfamiliar_map(size: int, rng: np.random.Generator, clearing_radius: int = 32, **kwargs: object) -> np.ndarray:
    """An unfamiliar map of a kind drawn uniformly from :data:`UNFAMILIAR_KINDS`."""
    kind = UNFAMILIAR_KINDS[int(rng.integers(0, len(UNFAMILIAR_KINDS)))]
    return unfamiliar_map(kind, size, rng, clearing_radius, **kwargs)  # type: ignore[arg-type]
