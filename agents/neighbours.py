"""Choice of the M communicating neighbours with virtual agents (paper Algorithm 2).

The candidates of robot ``i`` at a tick are the peers whose share messages the radio
delivered to it (the radio already applied its range); ``m`` is how many of them are valid.

- ``m = 0``: M virtual agents;
- ``0 < m < M``: the ``m`` nearest, then ``M - m`` virtual agents;
- ``m >= M``: the ``M`` nearest.

A virtual agent stands at the map corner opposite the robot's quadrant (:func:`opposite_corner`)
with zero velocity, its target that same corner and id -1.  Distances are Euclidean between
reported positions (px); equal distances are ordered by the lower robot id, so the choice is
deterministic and independent of the order in which messages arrived.

:func:`with_sensed` is the robots' *nearby* view for steering (not for fusion, which needs the
radio's maps): Algorithm 2's real neighbours merged with the robots the range sensor sees this
tick, the sensed position and velocity replacing the older radio report of the same robot.
"""

from __future__ import annotations

import numpy as np

from .types import NeighbourSet, SensedRobots

__all__ = ["opposite_corner", "choose_neighbours", "virtual_neighbours", "with_sensed"]


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (H, W), got {shape!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"shape must be positive, got {(h, w)}")
    return h, w


def opposite_corner(pos: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The map corner opposite the quadrant of each position: (..., 2) -> (..., 2) float64.

    ``pos`` is ``(x, y)`` in px on an ``(H, W)`` map.  A robot in the left half
    (``x < W / 2``) gets corner column ``W - 1``, otherwise column 0; in the top half
    (``y < H / 2``) corner row ``H - 1``, otherwise row 0.  So a robot exactly on the middle
    line (``x == W / 2`` or ``y == H / 2``) counts as being in the right / bottom half.
    """
    h, w = _check_shape(shape)
    pos = np.asarray(pos, dtype=np.float64)
    if pos.shape[-1:] != (2,):
        raise ValueError(f"positions must have shape (..., 2), got {pos.shape}")
    x = np.where(pos[..., 0] < w / 2, w - 1.0, 0.0)
    y = np.where(pos[..., 1] < h / 2, h - 1.0, 0.0)
    return np.stack([x, y], axis=-1)


def _as_int(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.integer) or arr.shape != shape:
        raise ValueError(f"{name} must be an integer array of shape {shape}, got {arr.dtype} {arr.shape}")
    return arr.astype(np.int64, copy=False)


def _as_float(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value)
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)) or arr.shape != shape:
        raise ValueError(f"{name} must be a real array of shape {shape}, got {arr.dtype} {arr.shape}")
    return arr.astype(np.float64, copy=False)


def virtual_neighbours(own_pos: np.ndarray, M: int, shape: tuple[int, int]) -> NeighbourSet:
    """Algorithm 2 when no robot heard anyone (m = 0 for all): M virtual agents each.

    Equal to :func:`choose_neighbours` with no valid candidate, without its validation and
    sorting: most robots hear nobody at most ticks, and an agent process pays numpy's call
    overhead for every array operation.
    """
    own_pos = np.asarray(own_pos, dtype=np.float64)
    n = own_pos.shape[0]
    corner = np.repeat(opposite_corner(own_pos, shape)[:, None, :], int(M), axis=1)
    return NeighbourSet(ids=np.full((n, int(M)), -1, dtype=np.int64), position=corner,
                        velocity=np.zeros((n, int(M), 2)), target=corner.copy())


def choose_neighbours(
    own_pos: np.ndarray,
    own_ids: np.ndarray,
    cand_ids: np.ndarray,
    cand_pos: np.ndarray,
    cand_vel: np.ndarray,
    cand_target: np.ndarray,
    M: int,
    shape: tuple[int, int],
    comm_range: float | None = None,
) -> NeighbourSet:
    """Algorithm 2 for a batch of n robots with K candidate slots each.

    ``own_pos``: (n, 2) px; ``own_ids``: (n,) int.  ``cand_ids``: (n, K) int, -1 for an empty
    slot; ``cand_pos``/``cand_vel``/``cand_target``: (n, K, 2) px, px/s, px as reported by
    each candidate (ignored in empty slots).  A valid candidate has an id >= 0 different from
    the robot's own and, when ``comm_range`` (px) is given, lies within it (``d <= range``).
    ``M``: neighbours to return (>= 1); ``shape``: (H, W) of the map, for virtual agents.

    Returns a :class:`NeighbourSet` of exactly M entries per robot: real ones first, nearest
    first (ties: lower id), then virtual ones.  Raises ValueError on malformed input,
    including a peer id that appears twice in a row.
    """
    if isinstance(M, (bool, np.bool_)) or not isinstance(M, (int, np.integer)) or M < 1:
        raise ValueError(f"M must be an integer >= 1, got {M!r}")
    m_out = int(M)
    shape = _check_shape(shape)
    own_pos = _as_float("own_pos", own_pos, np.shape(own_pos))
    if own_pos.ndim != 2 or own_pos.shape[1] != 2:
        raise ValueError(f"own_pos must have shape (n, 2), got {own_pos.shape}")
    n = own_pos.shape[0]
    own_ids = _as_int("own_ids", own_ids, (n,))
    cand_ids = np.asarray(cand_ids)
    if cand_ids.ndim != 2 or cand_ids.shape[0] != n:
        raise ValueError(f"cand_ids must have shape ({n}, K), got {cand_ids.shape}")
    k = cand_ids.shape[1]
    cand_ids = _as_int("cand_ids", cand_ids, (n, k))
    cand_pos = _as_float("cand_pos", cand_pos, (n, k, 2))
    cand_vel = _as_float("cand_vel", cand_vel, (n, k, 2))
    cand_target = _as_float("cand_target", cand_target, (n, k, 2))
    if comm_range is not None:
        comm_range = float(comm_range)
        if not (comm_range >= 0.0 and np.isfinite(comm_range)):
            raise ValueError(f"comm_range must be a finite distance >= 0 or None, got {comm_range}")
    if not np.isfinite(own_pos).all():
        raise ValueError("own_pos must be finite")

    valid = (cand_ids >= 0) & (cand_ids != own_ids[:, None])
    ranked_ids = np.sort(np.where(valid, cand_ids, -1), axis=1)
    if ((ranked_ids[:, 1:] == ranked_ids[:, :-1]) & (ranked_ids[:, 1:] >= 0)).any():
        raise ValueError("a peer id appears twice among one robot's candidates")
    if not np.isfinite(cand_pos[valid]).all():
        raise ValueError("candidate positions must be finite")

    offset = cand_pos - own_pos[:, None, :]
    dist = np.hypot(offset[..., 0], offset[..., 1])
    if comm_range is not None:
        valid &= dist <= comm_range
    # primary key: valid first; then distance; then id (lexsort's last key is the primary)
    order = np.lexsort((cand_ids, np.where(valid, dist, np.inf), ~valid), axis=-1)[:, :m_out]
    kept = order.shape[1]  # fewer slots than M: the rest are virtual
    rows = np.arange(n)[:, None]
    real = valid[rows, order]
    corner = opposite_corner(own_pos, shape)
    ids = np.full((n, m_out), -1, dtype=np.int64)
    ids[:, :kept] = np.where(real, cand_ids[rows, order], -1)
    position = np.repeat(corner[:, None, :], m_out, axis=1)
    velocity = np.zeros((n, m_out, 2))
    target = position.copy()
    real3 = real[..., None]
    position[:, :kept] = np.where(real3, cand_pos[rows, order], position[:, :kept])
    velocity[:, :kept] = np.where(real3, cand_vel[rows, order], 0.0)
    target[:, :kept] = np.where(real3, cand_target[rows, order], target[:, :kept])
    return NeighbourSet(ids=ids, position=position, velocity=velocity, target=target)


def with_sensed(neighbours: NeighbourSet, sensed: SensedRobots | None, own_pos: np.ndarray, own_ids: np.ndarray,
                shape: tuple[int, int], replace_heard: bool = True) -> NeighbourSet:
    """The M nearest robots each of n robots knows of now (module docstring): the real
    entries of ``neighbours`` (n, M) and the ``sensed`` robots (n, K), a robot both heard and
    sensed counted once, ordered as Algorithm 2 orders them (nearest first, ties by lower id,
    virtual agents after).  ``replace_heard``: such a robot takes its sensed (true, current)
    position and velocity; False keeps its radio report, so only robots the radio did not
    deliver are added (with a working radio the result is then ``neighbours`` as it was).  A
    sensed robot's target is its radio report's when it was heard, else its own position (a
    sensor does not see intent).  ``sensed`` None: ``neighbours`` itself, unchanged."""
    if sensed is None:
        return neighbours
    own_pos = np.asarray(own_pos, dtype=np.float64)
    n, m = neighbours.ids.shape
    nb_ids, s_ids = neighbours.ids, sensed.ids
    s_valid = (s_ids >= 0) & (s_ids != np.asarray(own_ids)[:, None])
    # (n, M, K): radio neighbour j is sensed robot k
    same = (nb_ids[:, :, None] == s_ids[:, None, :]) & (nb_ids[:, :, None] >= 0) & s_valid[:, None, :]
    heard_target = np.where(same[..., None], neighbours.target[:, :, None, :], 0.0).sum(axis=1)
    heard = same.any(axis=1)
    s_target = np.where(heard[..., None], heard_target, sensed.position)
    if not replace_heard:
        s_valid = s_valid & ~heard
    keep_nb = (nb_ids >= 0) & ~(same.any(axis=2) & replace_heard)
    cand_ids = np.concatenate([np.where(keep_nb, nb_ids, -1), np.where(s_valid, s_ids, -1)], axis=1)
    cand_pos = np.concatenate([neighbours.position, sensed.position], axis=1)
    cand_vel = np.concatenate([neighbours.velocity, sensed.velocity], axis=1)
    cand_tgt = np.concatenate([neighbours.target, s_target], axis=1)
    return choose_neighbours(own_pos, np.asarray(own_ids, dtype=np.int64), cand_ids, cand_pos, cand_vel, cand_tgt,
                             m, shape)
