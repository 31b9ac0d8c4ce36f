"""Reading ``--spawn`` choices: ``centre``, ``anywhere`` or a file of start positions.

The only place where start positions touch files (``sim`` stays free of I/O).  A file holds one
``(x, y)`` position in px per robot, robot 0 first (``x`` is the column, as everywhere; the
centre of cell (row, col) is ``(col + 0.5, row + 0.5)``):

- ``.csv`` / ``.txt`` (any other suffix too): one ``x,y`` per line (a comma and/or blanks
  between the two numbers); blank lines, lines starting with ``#`` and a first line ``x,y``
  (a header) are skipped.  Messages name the line (counted from 1);
- ``.json``: a list of ``[x, y]`` pairs (the form ``scenario.json`` stores them in).  Messages
  name the entry (counted from 0, as robot ids);
- ``.npy``: a float or integer array of shape (N, 2).  Messages name the row (from 0).

The positions are checked against the map later (:func:`sim.spawn.check_given`: inside the map,
off obstacles and forbidden cells, far enough apart, one per robot); here only the file itself.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from sim.spawn import SpawnConfig, json_point

__all__ = ["SpawnFileError", "parse_spawn", "load_spawn_file", "MAX_POSITIONS"]

MAX_POSITIONS = 100_000
"""Most positions a file may hold (far more robots than any run can carry)."""

_SPLIT = re.compile(r"[,\s]+")


class SpawnFileError(ValueError):
    """A start-position file that cannot be used; the message names the file, and the line or
    entry, and why."""


def parse_spawn(text: str) -> SpawnConfig:
    """``--spawn`` ``centre`` | ``anywhere`` | ``FILE`` -> the spawn choice (a file is read now)."""
    if text in ("centre", "anywhere"):
        return SpawnConfig(text)
    return load_spawn_file(text)


def _text_positions(path: Path, text: str) -> tuple[list[tuple[float, float]], list[str]]:
    pos: list[tuple[float, float]] = []
    labels: list[str] = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if not pos and _SPLIT.sub(",", line.lower()) == "x,y":
            continue
        parts = [p for p in _SPLIT.split(line) if p]
        try:
            x, y = (float(p) for p in parts)
        except ValueError:
            raise SpawnFileError(f"{path} line {number}: expected 'x,y' (two numbers, px), got {line[:60]!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise SpawnFileError(f"{path} line {number}: coordinates must be finite, got {line[:60]!r}")
        pos.append((x, y))
        labels.append(f"line {number}")
    return pos, labels


def _json_positions(path: Path, text: str) -> tuple[list[tuple[float, float]], list[str]]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SpawnFileError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(data, list):
        raise SpawnFileError(f"{path}: expected a JSON list of [x, y] pairs, got {type(data).__name__}")
    pos: list[tuple[float, float]] = []
    for i, p in enumerate(data):
        point = json_point(p)
        if point is None:
            raise SpawnFileError(f"{path} entry {i}: expected [x, y] (two finite numbers, px), got {json.dumps(p)[:60]}")
        pos.append(point)
    return pos, [f"entry {i}" for i in range(len(pos))]


def _npy_positions(path: Path) -> tuple[list[tuple[float, float]], list[str]]:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises several types for bad files
        raise SpawnFileError(f"{path}: not a readable .npy file ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(arr, np.ndarray):  # np.load reads an .npz archive whatever the file is named
        arr.close()
        raise SpawnFileError(f"{path}: an .npz archive, not an .npy array (save one (N, 2) array with np.save)")
    if arr.ndim != 2 or arr.shape[1] != 2 or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise SpawnFileError(f"{path}: expected an (N, 2) array of numbers, got shape {arr.shape} of dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if len(bad):
        raise SpawnFileError(f"{path} row {int(bad[0])}: coordinates must be finite, got {arr[bad[0]].tolist()}")
    return [(float(x), float(y)) for x, y in arr], [f"row {i}" for i in range(len(arr))]


def load_spawn_file(path: str | Path) -> SpawnConfig:
    """The start positions of a file (formats: the module docstring) as a ``given`` spawn whose
    labels name the lines or entries; :class:`SpawnFileError` (one line) for anything unusable."""
    path = Path(path)
    if not path.is_file():
        raise SpawnFileError(f"{path}: no such start-position file (--spawn takes centre, anywhere or a FILE)")
    if path.suffix.lower() == ".npy":
        pos, labels = _npy_positions(path)
    else:
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise SpawnFileError(f"{path}: not a readable text file ({exc})") from None
        pos, labels = _json_positions(path, text) if path.suffix.lower() == ".json" else _text_positions(path, text)
    if not pos:
        raise SpawnFileError(f"{path}: holds no start position")
    if len(pos) > MAX_POSITIONS:
        raise SpawnFileError(f"{path}: holds {len(pos)} start positions, more than the {MAX_POSITIONS} accepted")
    return SpawnConfig("given", tuple(pos), tuple(f"{path.name} {label}" for label in labels))
