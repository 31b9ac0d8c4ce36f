"""The sim's per-robot sensor message and its validating codec.

``t = "sensor"`` (key ``robot/<id>/sensor``, sim -> agent), one robot, one tick::

    tick: int, id: int, pos: bin(16) <f8 (x, y), vel: bin(16) <f8, origin: bin(16) <i8 (row0, col0),
    p: int (window side P), sensed: bin(ceil(P*P/8)), obst: bin(ceil(P*P/8))

``sensed``/``obst`` are the (P, P) windows flattened row-major and bit-packed with
``np.packbits(..., bitorder="little")``; padding bits are zero; ``obst`` is a subset of ``sensed``.

With robot sensing on (the default; absent with ``--no-robot-sensing``, the paper's model),
the other robots the range sensor sees, k of them (0 <= k <= 255)::

    rid: bin(k) uint8 ids (strictly ascending, never the receiver's own),
    rpos: bin(16 k) <f8 (x, y) per robot, rvel: bin(16 k) <f8

The three come together or not at all; positions and velocities are finite and within
``Limits.max_abs_coord``.  A receiver that knows whether its run senses robots says so with
``expect_robots``: a frame that disagrees is rejected.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from agents.types import SensedRobots, SensorPatches

from ..keys import MAX_ROBOT_ID
from .fields import (
    DEFAULT_LIMITS,
    F8,
    SCHEMA_VERSION,
    Limits,
    bin_field,
    check_expected,
    check_fields,
    check_header,
    pack,
    robot_field,
    tick_field,
    unpack,
    vec2_bytes,
    vec2_field,
)
from .rejects import WireError

__all__ = ["SensorFrame", "encode_sensor", "encode_sensors", "decode_sensor"]

_I8 = np.dtype("<i8")
_I8x2 = struct.Struct("<2q")


@dataclass
class SensorFrame:
    """One robot's inputs from the sim for one tick: true state and its sensor window.

    ``pos``/``vel``: (2,) float64 ``(x, y)``; ``patch``: :class:`SensorPatches` with n = 1.
    """

    tick: int
    robot: int
    pos: np.ndarray
    vel: np.ndarray
    patch: SensorPatches


def _bits_len(p: int) -> int:
    return (p * p + 7) // 8


_ROBOT_FIELDS = ("rid", "rpos", "rvel")


def encode_sensor(tick: int, robot: int, pos: Any, vel: Any, origin: Any, sensed: np.ndarray, obstacles: np.ndarray,
                  robots: tuple[Any, Any, Any] | None = None) -> bytes:
    """One robot's sensor message; ``origin`` = ``(row0, col0)``, ``sensed``/``obstacles``: (P, P) bool.
    ``robots``: ``(ids (K,), position (K, 2), velocity (K, 2))`` of the robots it senses, ids
    ascending, -1 entries (padding) left out; None: robot sensing off."""
    sensed = np.asarray(sensed, dtype=bool)
    obstacles = np.asarray(obstacles, dtype=bool)
    if sensed.ndim != 2 or sensed.shape[0] != sensed.shape[1] or obstacles.shape != sensed.shape:
        raise ValueError(f"sensor windows must be square and equal: {sensed.shape}, {obstacles.shape}")
    org = np.asarray(origin, dtype=np.int64)
    if org.shape != (2,):
        raise ValueError(f"origin must have shape (2,), got {org.shape}")
    extra: dict[str, bytes] = {}
    if robots is not None:
        ids = np.asarray(robots[0], dtype=np.int64).reshape(-1)
        keep = ids >= 0
        rpos = np.asarray(robots[1], dtype=np.float64).reshape(-1, 2)[keep]
        rvel = np.asarray(robots[2], dtype=np.float64).reshape(-1, 2)[keep]
        ids = ids[keep]
        if (ids > MAX_ROBOT_ID).any() or (np.diff(ids) <= 0).any() or rpos.shape != rvel.shape or len(rpos) != len(ids):
            raise ValueError(f"sensed robots must be ascending ids 0..{MAX_ROBOT_ID} with one position and velocity each")
        extra = {"rid": ids.astype(np.uint8).tobytes(), "rpos": rpos.astype(F8).tobytes(), "rvel": rvel.astype(F8).tobytes()}
    return pack({
        **extra,
        "v": SCHEMA_VERSION,
        "t": "sensor",
        "tick": int(tick),
        "id": int(robot),
        "pos": vec2_bytes(pos, "pos"),
        "vel": vec2_bytes(vel, "vel"),
        "origin": org.astype(_I8, copy=False).tobytes(),
        "p": int(sensed.shape[0]),
        "sensed": np.packbits(sensed.reshape(-1), bitorder="little").tobytes(),
        "obst": np.packbits(obstacles.reshape(-1), bitorder="little").tobytes(),
    })


def _str(name: str) -> bytes:
    return msgpack.packb(name)


@functools.lru_cache(maxsize=1024)
def _bin_head(size: int) -> bytes:
    """msgpack's header of a ``size``-byte bin (what it writes before the bytes)."""
    return msgpack.packb(bytes(size), use_bin_type=True)[:-size or None]


_K_RID, _K_RPOS, _K_RVEL = _str("rid"), _str("rpos"), _str("rvel")
_VT = _str("v") + msgpack.packb(SCHEMA_VERSION) + _str("t") + _str("sensor") + _str("tick")
_K_ID = _str("id")
_K_POS, _K_VEL, _K_ORIGIN = (_str(k) + _bin_head(16) for k in ("pos", "vel", "origin"))
_K_P, _K_SENSED, _K_OBST = _str("p"), _str("sensed"), _str("obst")
_MAP_HEAD = {n: msgpack.Packer().pack_map_header(n) for n in (10, 13)}
_IDS = [msgpack.packb(r) for r in range(MAX_ROBOT_ID + 1)]


def encode_sensors(tick: int, robots: Sequence[int], pos: np.ndarray, vel: np.ndarray, origin: np.ndarray,
                   sensed: np.ndarray, obstacles: np.ndarray,
                   seen: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> list[bytes]:
    """The sensor messages of robots ``robots`` at once: ``encode_sensor(tick, r, pos[r], vel[r],
    origin[r], sensed[r], obstacles[r], (seen[0][r], seen[1][r], seen[2][r]))`` for each ``r``,
    byte for byte, built from whole-team arrays with no numpy call per robot.

    ``pos``/``vel``: (N, 2) float (px, px/s); ``origin``: (N, 2) int (row0, col0);
    ``sensed``/``obstacles``: (N, P, P) bool; ``seen``: :func:`sim.sensing.sense_robots`'s
    ``(ids (N, K), position (N, K, 2), velocity (N, K, 2))``, each row's ids ascending then -1
    (None: robot sensing off).  ``ValueError`` where :func:`encode_sensor` raises one.
    """
    sensed = np.asarray(sensed, dtype=bool)
    obstacles = np.asarray(obstacles, dtype=bool)
    n = sensed.shape[0] if sensed.ndim == 3 else -1
    if sensed.ndim != 3 or sensed.shape[1] != sensed.shape[2] or obstacles.shape != sensed.shape:
        raise ValueError(f"sensor windows must be (N, P, P) and equal: {sensed.shape}, {obstacles.shape}")
    pos = np.asarray(pos, dtype=F8)
    vel = np.asarray(vel, dtype=F8)
    org = np.asarray(origin, dtype=_I8)
    for name, arr in (("pos", pos), ("vel", vel), ("origin", org)):
        if arr.shape != (n, 2):
            raise ValueError(f"{name} must have shape ({n}, 2), got {arr.shape}")
    p = sensed.shape[1]
    nb = _bits_len(p)
    sensed_b = np.packbits(sensed.reshape(n, p * p), axis=1, bitorder="little").tobytes()
    obst_b = np.packbits(obstacles.reshape(n, p * p), axis=1, bitorder="little").tobytes()
    pos_b, vel_b, org_b = pos.tobytes(), vel.tobytes(), org.tobytes()
    head = _VT + msgpack.packb(int(tick)) + _K_ID
    tail = _K_P + msgpack.packb(p) + _K_SENSED + _bin_head(nb)
    obst_head = _K_OBST + _bin_head(nb)
    rows = [int(r) for r in robots]
    if rows and not (0 <= min(rows) and max(rows) < n):
        raise ValueError(f"robots must be rows of the (N = {n}) arrays, got {min(rows)}..{max(rows)}")

    def body(r: int) -> list[bytes]:
        """The fields from ``v`` on (every frame has them), as msgpack bytes."""
        i, j = 16 * r, nb * r
        return [head, _IDS[r] if 0 <= r <= MAX_ROBOT_ID else msgpack.packb(r), _K_POS, pos_b[i: i + 16],
                _K_VEL, vel_b[i: i + 16], _K_ORIGIN, org_b[i: i + 16], tail, sensed_b[j: j + nb], obst_head,
                obst_b[j: j + nb]]

    if seen is None:
        return [b"".join([_MAP_HEAD[10], *body(r)]) for r in rows]
    ids = np.asarray(seen[0], dtype=np.int64)
    rpos = np.asarray(seen[1], dtype=F8)
    rvel = np.asarray(seen[2], dtype=F8)
    k = ids.shape[1] if ids.ndim == 2 else -1
    if ids.shape != (n, k) or rpos.shape != (n, k, 2) or rvel.shape != (n, k, 2):
        raise ValueError(f"sensed robots must be (N, K) ids and (N, K, 2) positions and velocities, got "
                         f"{ids.shape}, {rpos.shape}, {rvel.shape}")
    valid = ids >= 0
    if (valid[:, 1:] & ~valid[:, :-1]).any():  # padding between ids: not what sense_robots makes
        return [encode_sensor(tick, r, pos[r], vel[r], org[r], sensed[r], obstacles[r],
                              (seen[0][r], seen[1][r], seen[2][r])) for r in rows]
    if (ids > MAX_ROBOT_ID).any() or ((np.diff(ids, axis=1) <= 0) & valid[:, 1:]).any():
        raise ValueError(f"sensed robots must be ascending ids 0..{MAX_ROBOT_ID} with one position and velocity each")
    counts = valid.sum(axis=1).tolist()
    rid_b = ids.astype(np.uint8).tobytes()
    rpos_b, rvel_b = rpos.tobytes(), rvel.tobytes()
    out = []
    for r in rows:
        c, i, j = counts[r], r * k, 16 * r * k
        vec_head = _bin_head(16 * c)
        out.append(b"".join([_MAP_HEAD[13], _K_RID, _bin_head(c), rid_b[i: i + c], _K_RPOS, vec_head,
                             rpos_b[j: j + 16 * c], _K_RVEL, vec_head, rvel_b[j: j + 16 * c], *body(r)]))
    return out


def _unbits(raw: bytes, p: int, name: str) -> np.ndarray:
    packed = np.frombuffer(raw, dtype=np.uint8)
    pad = len(raw) * 8 - p * p
    if pad and packed[-1] >> (8 - pad):
        raise WireError("bad_value", f"{name}: padding bits set")
    return np.unpackbits(packed, count=p * p, bitorder="little").view(bool).reshape(p, p)


def _robots(obj: dict, robot: int, limits: Limits) -> SensedRobots:
    """The sensed robots of a frame that carries them (module docstring), as a batch of one."""
    present = [name for name in _ROBOT_FIELDS if name in obj]
    if len(present) != len(_ROBOT_FIELDS):
        missing = next(name for name in _ROBOT_FIELDS if name not in obj)
        raise WireError("missing_field", f"{missing} (sensed robots need {', '.join(_ROBOT_FIELDS)})")
    raw_ids = bin_field(obj, "rid", limit=limits.max_bundle)
    k = len(raw_ids)
    ids = np.frombuffer(raw_ids, dtype=np.uint8).astype(np.int64)
    if (ids > MAX_ROBOT_ID).any():
        raise WireError("bad_value", f"rid holds a robot id beyond {MAX_ROBOT_ID}")
    if (np.diff(ids) <= 0).any():
        raise WireError("bad_value", "rid is not strictly ascending")
    if (ids == robot).any():
        raise WireError("bad_value", f"robot {robot} senses itself")
    out = []
    for name in ("rpos", "rvel"):
        a = np.frombuffer(bin_field(obj, name, 16 * k), dtype=F8).reshape(k, 2)
        if not np.isfinite(a).all():
            raise WireError("not_finite", f"{name} holds a non-finite value")
        if (np.abs(a) > limits.max_abs_coord).any():
            raise WireError("bad_value", f"{name} beyond {limits.max_abs_coord}")
        out.append(a.astype(np.float64)[None])
    return SensedRobots(ids[None], out[0], out[1])


def decode_sensor(data: Any, expect_id: int | None = None, window: int | None = None,
                  limits: Limits = DEFAULT_LIMITS, expect_robots: bool | None = None) -> SensorFrame:
    """Validate and decode a sensor message.  ``window``: the P this run uses (checked when given).
    ``expect_robots``: whether this run's frames carry the sensed robots (None: either)."""
    obj = check_header(unpack(data, limits), "sensor")
    check_fields(obj, ("tick", "id", "pos", "vel", "origin", "p", "sensed", "obst"), _ROBOT_FIELDS)
    tick = tick_field(obj)
    robot = robot_field(obj, "id")
    check_expected("robot id", robot, expect_id)
    p = obj["p"]
    if type(p) is not int:
        raise WireError("bad_field", f"p is {type(p).__name__}, not int")
    if p > limits.max_window:
        raise WireError("too_large", f"window side {p} > {limits.max_window}")
    if p < 1:
        raise WireError("bad_value", f"window side {p}")
    if window is not None and p != window:
        raise WireError("bad_shape", f"window side {p}, this run uses {window}")
    nbytes = _bits_len(p)
    sensed = _unbits(bin_field(obj, "sensed", nbytes), p, "sensed")
    obst = _unbits(bin_field(obj, "obst", nbytes), p, "obst")
    if (obst & ~sensed).any():
        raise WireError("bad_value", "obstacle bits outside the sensed cells")
    r0, c0 = _I8x2.unpack(bin_field(obj, "origin", 16))
    if abs(r0) > 2**31 or abs(c0) > 2**31:
        raise WireError("bad_value", f"origin ({r0}, {c0})")
    origin = np.array((r0, c0), dtype=np.int64)
    pos = vec2_field(obj, "pos", limits)
    vel = vec2_field(obj, "vel", limits)
    carries = any(name in obj for name in _ROBOT_FIELDS)
    if expect_robots is True and not carries:
        raise WireError("missing_field", "rid (this run senses robots)")
    if expect_robots is False and carries:
        raise WireError("bad_field", "sensed robots in a run without robot sensing")
    robots = _robots(obj, robot, limits) if carries else None
    patch = SensorPatches(origin=origin.reshape(1, 2), sensed=sensed[None].copy(), obstacles=obst[None].copy(),
                          robots=robots)
    return SensorFrame(tick=tick, robot=robot, pos=pos, vel=vel, patch=patch)
