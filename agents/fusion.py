"""Trust-weighted consensus map fusion (paper Sec. 5), in two implementations that agree
bit for bit.

- :func:`fuse_reference` works on boolean ``(n, H, W)`` maps and writes the paper's float
  arithmetic out literally (intermediate maps, four cases, threshold, temporal fusion).
- :func:`fuse_packed` works on bit-packed ``(n, H, Wq)`` uint64 maps (:mod:`agents.bitmaps`).
  With ``beta`` and ``M`` fixed, the thresholded intermediate obstacle value of a cell is a
  boolean function of four small inputs: the robot's own explored bit ``e``, its own obstacle
  bit ``o``, ``n`` = how many real neighbours explored the cell and ``c`` = how many of those
  saw an obstacle there.  The function's truth table is built by evaluating the *same* float
  formula as the reference (:func:`intermediate_obstacle` followed by :func:`binarize`), then
  compiled once per ``(beta, M)`` into a short straight-line program of bitwise word
  operations; ``n`` and ``c`` are bit-sliced counters built from full adders over words.  One
  pass of that program fuses 64 cells per word.

Decisions on top of the paper (both implementations share them):

(a) In the sums over neighbours the obstacle belief of neighbour ``k`` is ``O_k & E_k``:
    a neighbour speaks about obstacles only where it explored.  For lossless maps
    ``O_k`` is inside ``E_k`` and nothing changes; for decoded latents it stops a blurry
    obstacle map from voting in cells its sender never saw (and keeps ``c <= n``).
(b) The 0.5 threshold is ``>= 0.5`` (:data:`THRESHOLD`, :func:`binarize`): a tie becomes an
    obstacle, the conservative choice for navigation.  Consequence for the paper's remark on
    ``beta = 1`` (``W = n``, "A_i's belief can be overridden only when all the other
    communicating neighbours agree"): with ``O_s = 0`` the cell turns into an obstacle exactly
    when all ``n`` exploring neighbours report one (``O_hat = n / 2n = 0.5``, a tie); with
    ``O_s = 1`` it can never be cleared, because even ``c = 0`` gives ``O_hat = 0.5``.  So at
    ``beta = 1`` "free" is overridden by unanimity and "obstacle" is never overridden.  At
    ``beta = 0`` (``W = 1``) the robot is one vote among ``n + 1`` and ties are obstacles.
    Ties are judged on the float value as computed (the truth table inherits every rounding).

(c) Soft neighbour obstacle maps (:func:`fuse_soft`).  The paper's ``O_k`` are *decoded*
    maps and its intermediate maps are floating point; with the latent codec the decoder's
    obstacle probabilities go into the sums as they are, so ``c`` is a real number and
    ``beta`` weighs a confident self observation against uncertain neighbours (binary
    neighbour maps make ``O_hat`` a function of counts only, and then ``beta`` can change the
    outcome only at its extremes 0 and 1).  Exploration stays binary (``E_k`` thresholded at
    0.5): "explored" is dependable information (ideal localisation) and ``n`` is a count of
    neighbours, as the four cases need.  With 0/1 probabilities :func:`fuse_soft` equals
    :func:`fuse_packed` bit for bit.

Virtual neighbours (``nbr_real`` False, Algorithm 2) contribute nothing: they count neither
in ``n``, ``c`` nor in the OR of ``E_hat``.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np

__all__ = [
    "THRESHOLD",
    "binarize",
    "intermediate_obstacle",
    "fuse_reference",
    "fuse_packed",
    "fuse_soft",
    "obstacle_truth_table",
]

THRESHOLD = 0.5
"""Intermediate maps are binarised as ``value >= THRESHOLD`` (ties -> obstacle / explored)."""


def binarize(values: np.ndarray) -> np.ndarray:
    """The paper's 0.5 threshold with the project's tie rule: ``values >= 0.5`` (bool)."""
    return np.asarray(values) >= THRESHOLD


def intermediate_obstacle(
    self_explored: np.ndarray,
    self_obstacle: np.ndarray,
    n: np.ndarray,
    c: np.ndarray,
    beta: float,
) -> np.ndarray:
    """The float intermediate obstacle map ``O_hat`` of the paper's four cases.

    All arrays broadcast together (any shape).  ``self_explored``/``self_obstacle``: bool,
    ``E_s`` and ``O_s`` of the fusing robot.  ``n``: float64, number of real neighbours with
    ``E_k = 1``.  ``c``: float64, ``sum_k O_k & E_k`` over the same neighbours.  ``beta``:
    trust in [0, 1].  Returns float64 in [0, 1]:

    1. ``E_s = 0, n = 0``: 0
    2. ``E_s = 1, n = 0``: ``O_s``
    3. ``E_s = 0, n > 0``: ``c / n``
    4. ``E_s = 1, n > 0``: ``W / (W + n) * O_s + c / (W + n)`` with ``W = (n - 1) beta + 1``
    """
    heard = n > 0
    n_safe = np.where(heard, n, 1.0)  # n only divides where n > 0
    w = (n_safe - 1.0) * beta + 1.0
    o_s = np.asarray(self_obstacle, dtype=np.float64)
    case3 = c / n_safe
    case4 = w / (w + n_safe) * o_s + c / (w + n_safe)
    return np.where(self_explored, np.where(heard, case4, o_s), np.where(heard, case3, 0.0))


# --------------------------------------------------------------------------- validation


def _check_beta(beta: float) -> float:
    try:
        value = float(beta)
    except (TypeError, ValueError):
        raise ValueError(f"beta must be a real number in [0, 1], got {beta!r}") from None
    if not (0.0 <= value <= 1.0):  # also rejects NaN
        raise ValueError(f"beta must lie in [0, 1], got {value}")
    return value


def _check_inputs(
    dtype: type,
    self_obs: np.ndarray,
    self_exp: np.ndarray,
    fused_obs: np.ndarray,
    fused_exp: np.ndarray,
    nbr_obs: np.ndarray,
    nbr_exp: np.ndarray,
    nbr_real: np.ndarray,
) -> tuple[int, int]:
    """Shapes and dtypes of a fusion call; returns ``(n, M)``."""
    named = {
        "self_obs": self_obs,
        "self_exp": self_exp,
        "fused_obs": fused_obs,
        "fused_exp": fused_exp,
        "nbr_obs": nbr_obs,
        "nbr_exp": nbr_exp,
    }
    for name, arr in named.items():
        if not isinstance(arr, np.ndarray) or arr.dtype != dtype:
            got: object = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
            raise ValueError(f"{name} must be a numpy array of dtype {np.dtype(dtype)}, got {got}")
    if self_obs.ndim != 3:
        raise ValueError(f"self_obs must have shape (n, H, W), got {self_obs.shape}")
    base = self_obs.shape
    for name in ("self_exp", "fused_obs", "fused_exp"):
        if named[name].shape != base:
            raise ValueError(f"{name} has shape {named[name].shape}, expected {base} like self_obs")
    if nbr_obs.ndim != 4 or nbr_obs.shape[0] != base[0] or nbr_obs.shape[2:] != base[1:]:
        want = f"({base[0]}, M, {base[1]}, {base[2]})"
        raise ValueError(f"nbr_obs must have shape {want}, got {nbr_obs.shape}")
    if nbr_exp.shape != nbr_obs.shape:
        raise ValueError(f"nbr_exp has shape {nbr_exp.shape}, expected {nbr_obs.shape} like nbr_obs")
    n, m = nbr_obs.shape[:2]
    if m < 1:
        raise ValueError("fusion needs M >= 1 neighbour slots (virtual ones included)")
    if not isinstance(nbr_real, np.ndarray) or nbr_real.dtype != np.bool_ or nbr_real.shape != (n, m):
        got = (nbr_real.dtype, nbr_real.shape) if isinstance(nbr_real, np.ndarray) else type(nbr_real).__name__
        raise ValueError(f"nbr_real must be a bool array of shape ({n}, {m}), got {got}")
    return n, m


def _check_probabilities(p: np.ndarray) -> None:
    if p.size and not (np.isfinite(p).all() and p.min() >= 0.0 and p.max() <= 1.0):
        raise ValueError("soft neighbour obstacle maps must be finite probabilities in [0, 1]")


# --------------------------------------------------------------------------- reference


def fuse_reference(
    self_obs: np.ndarray,
    self_exp: np.ndarray,
    fused_obs: np.ndarray,
    fused_exp: np.ndarray,
    nbr_obs: np.ndarray,
    nbr_exp: np.ndarray,
    nbr_real: np.ndarray,
    beta: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One fusion step per robot, the paper's float arithmetic written out (Sec. 5).

    ``self_obs``/``self_exp``/``fused_obs``/``fused_exp``: (n, H, W) bool, the robot's
    ``O_s, E_s, O_f, E_f``.  ``nbr_obs``/``nbr_exp``: (n, M, H, W) bool, the decoded self maps
    ``O_k, E_k`` of its M communicating neighbours; ``nbr_obs`` may instead be float
    obstacle probabilities in [0, 1] (decision (c)).  ``nbr_real``: (n, M) bool, False for a
    virtual neighbour (ignored).  ``beta``: trust in [0, 1].  Returns new ``(O_f, E_f)``,
    (n, H, W) bool; inputs are not modified.  See the module docstring for decisions (a)-(c).
    """
    soft = isinstance(nbr_obs, np.ndarray) and nbr_obs.dtype.kind == "f"
    if soft:
        _check_probabilities(nbr_obs)
    _check_inputs(np.bool_, self_obs, self_exp, fused_obs, fused_exp, nbr_obs.astype(bool) if soft else nbr_obs,
                  nbr_exp, nbr_real)
    beta = _check_beta(beta)
    real = nbr_real[:, :, None, None]
    e_k = nbr_exp & real
    e_hat = binarize((self_exp | e_k.any(axis=1)).astype(np.float64))
    n = e_k.sum(axis=1, dtype=np.float64)
    if soft:
        c = np.where(e_k, nbr_obs, 0.0).sum(axis=1, dtype=np.float64)  # decision (a)
    else:
        c = (nbr_obs & e_k).sum(axis=1, dtype=np.float64)  # decision (a)
    o_hat = binarize(intermediate_obstacle(self_exp, self_obs, n, c, beta))
    new_exp = fused_exp | e_hat
    new_obs = (o_hat & e_hat) | (fused_obs & ~e_hat)
    return new_obs, new_exp


# --------------------------------------------------------------------------- truth table


def obstacle_truth_table(beta: float, max_neighbours: int) -> np.ndarray:
    """Thresholded ``O_hat`` for every ``(e, o, n, c)``: bool (2, 2, M+1, M+1).

    Entry ``[e, o, n, c]`` is :func:`binarize` of :func:`intermediate_obstacle` (the very code
    the reference runs).  Entries with ``c > n`` cannot occur (decision (a)) and are False.
    """
    beta = _check_beta(beta)
    m = int(max_neighbours)
    if m < 1:
        raise ValueError(f"max_neighbours must be >= 1, got {max_neighbours}")
    e, o, n, c = np.meshgrid([False, True], [False, True], np.arange(m + 1), np.arange(m + 1), indexing="ij")
    table = binarize(intermediate_obstacle(e, o, n.astype(np.float64), c.astype(np.float64), beta))
    return table & (c <= n)


# --------------------------------------------------------------------------- circuit compiler

_ZERO = -1
_ONE = -2


class _Circuit:
    """Straight-line bitwise program with constant folding and common subexpressions.

    Operands are register numbers (inputs first) or the constants ``_ZERO``/``_ONE``.
    """

    def __init__(self, n_inputs: int) -> None:
        self.n_inputs = n_inputs
        self.ops: list[tuple[str, int, int]] = []
        self._memo: dict[tuple[str, int, int], int] = {}
        self._negation: dict[int, int] = {}

    def _emit(self, name: str, a: int, b: int = _ZERO) -> int:
        if name != "not" and a > b:
            a, b = b, a
        key = (name, a, b)
        if key not in self._memo:
            self.ops.append(key)
            self._memo[key] = self.n_inputs + len(self.ops) - 1
        return self._memo[key]

    def not_(self, a: int) -> int:
        if a == _ZERO:
            return _ONE
        if a == _ONE:
            return _ZERO
        if a in self._negation:
            return self._negation[a]
        r = self._emit("not", a)
        self._negation[r] = a
        self._negation[a] = r
        return r

    def and_(self, a: int, b: int) -> int:
        if _ZERO in (a, b):
            return _ZERO
        if a == _ONE or a == b:
            return b
        if b == _ONE:
            return a
        if self._negation.get(a) == b:
            return _ZERO
        return self._emit("and", a, b)

    def or_(self, a: int, b: int) -> int:
        if _ONE in (a, b):
            return _ONE
        if a == _ZERO or a == b:
            return b
        if b == _ZERO:
            return a
        if self._negation.get(a) == b:
            return _ONE
        return self._emit("or", a, b)

    def xor(self, a: int, b: int) -> int:
        if a == b:
            return _ZERO
        if a == _ZERO:
            return b
        if b == _ZERO:
            return a
        if a == _ONE:
            return self.not_(b)
        if b == _ONE:
            return self.not_(a)
        return self._emit("xor", a, b)

    def mux(self, s: int, lo: int, hi: int) -> int:
        """``hi`` where ``s`` else ``lo``."""
        if lo == hi:
            return lo
        if lo == _ZERO:
            return self.and_(s, hi) if hi != _ONE else s
        if hi == _ZERO:
            return self.and_(self.not_(s), lo) if lo != _ONE else self.not_(s)
        if lo == _ONE:
            return self.or_(self.not_(s), hi)
        if hi == _ONE:
            return self.or_(s, lo)
        return self.xor(lo, self.and_(s, self.xor(lo, hi)))

    def count(self, bits: list[int], width: int) -> list[int]:
        """Bit-sliced popcount of ``bits`` (weight 1 each): ``width`` sum bits, LSB first.

        Column compression with full adders (3 -> 2) and half adders (2 -> 2); columns at or
        above ``width`` are dropped, which is exact because the sum is known to be < 2**width.
        """
        columns: list[list[int]] = [list(bits)] + [[] for _ in range(width)]
        for w in range(width):
            col = columns[w]
            while len(col) > 1:
                if len(col) >= 3:
                    a, b, c = col.pop(0), col.pop(0), col.pop(0)
                    t = self.xor(a, b)
                    col.append(self.xor(t, c))
                    columns[w + 1].append(self.or_(self.and_(a, b), self.and_(t, c)))
                else:
                    a, b = col.pop(0), col.pop(0)
                    col.append(self.xor(a, b))
                    columns[w + 1].append(self.and_(a, b))
        return [columns[w][0] if columns[w] else _ZERO for w in range(width)]

    def decide(self, table: tuple[int, ...], variables: tuple[int, ...]) -> int:
        """Shannon expansion of ``table`` (values 0, 1 or -1 = don't care; the first variable
        is the most significant index bit).  A variable whose two cofactors agree wherever
        both are defined is skipped, so don't-cares shrink the program."""
        memo: dict[tuple[int, tuple[int, ...]], int] = {}

        def build(depth: int, f: tuple[int, ...]) -> int:
            if 1 not in f:
                return _ZERO
            if 0 not in f:
                return _ONE
            key = (depth, f)
            if key not in memo:
                half = len(f) // 2
                lo, hi = f[:half], f[half:]
                if all(a == b or a < 0 or b < 0 for a, b in zip(lo, hi)):
                    merged = tuple(a if a >= 0 else b for a, b in zip(lo, hi))
                    memo[key] = build(depth + 1, merged)
                else:
                    memo[key] = self.mux(variables[depth], build(depth + 1, lo), build(depth + 1, hi))
            return memo[key]

        return build(0, table)


def _bit_table(table: np.ndarray, width: int) -> np.ndarray:
    """Truth table over the bit variables ``(e, o, n_0..n_{w-1}, c_0..c_{w-1})``: int8 with
    -1 where the counts are impossible (``n > M`` or ``c > n``)."""
    m = table.shape[2] - 1
    counts = np.arange(1 << width)
    n = counts[:, None]
    c = counts[None, :]
    possible = (n <= m) & (c <= n)
    out = np.full((2, 2, 1 << width, 1 << width), -1, dtype=np.int8)
    nn, cc = np.nonzero(possible)
    out[:, :, nn, cc] = table[:, :, nn, cc]
    # axis order (e, o, n bits LSB first, c bits LSB first); an integer count's bit j is
    # its index bit j, i.e. axis (width - 1 - j) of a C-order split
    out = out.reshape((2, 2) + (2,) * (2 * width))
    perm = [0, 1] + [2 + width - 1 - j for j in range(width)] + [2 + 2 * width - 1 - j for j in range(width)]
    return np.transpose(out, perm)


def _decision_cost(bits: np.ndarray, order: tuple[int, ...]) -> int:
    circuit = _Circuit(len(order))
    flat = tuple(int(v) for v in np.transpose(bits, order).ravel())
    circuit.decide(flat, tuple(range(len(order))))
    return len(circuit.ops)


def _best_order(bits: np.ndarray) -> tuple[int, ...]:
    """The variable order giving the shortest decision program: exhaustive up to six
    variables (M <= 3), else a move-one-variable hill climb from structured seeds."""
    n_vars = bits.ndim
    if n_vars <= 6:
        return min(itertools.permutations(range(n_vars)), key=lambda o: (_decision_cost(bits, o), o))
    width = (n_vars - 2) // 2
    nb = list(range(2, 2 + width))
    cb = list(range(2 + width, 2 + 2 * width))
    seeds = [
        tuple([0, 1] + nb[::-1] + cb[::-1]),
        tuple([0, 1] + [v for pair in zip(nb[::-1], cb[::-1]) for v in pair]),
        tuple(nb[::-1] + cb[::-1] + [0, 1]),
    ]
    best = min(seeds, key=lambda o: (_decision_cost(bits, o), o))
    best_cost = _decision_cost(bits, best)
    improved = True
    while improved:
        improved = False
        for i, j in itertools.permutations(range(n_vars), 2):
            trial = list(best)
            trial.insert(j, trial.pop(i))
            cost = _decision_cost(bits, tuple(trial))
            if cost < best_cost:
                best, best_cost, improved = tuple(trial), cost, True
    return best


_UFUNCS = {"and": np.bitwise_and, "or": np.bitwise_or, "xor": np.bitwise_xor}


@dataclass(frozen=True)
class _Program:
    """A compiled fusion step: inputs ``e_s, o_s, O_f, E_f, x_0..x_{M-1}, y_0..y_{M-1}``
    (``x_k = E_k`` of a real neighbour, ``y_k = O_k & x_k``), outputs new ``(O_f, E_f)``.

    ``steps``: ``(op, dst, a, b)``; operands ``("in", i)`` or ``("tmp", slot)``; ``dst`` is
    ``("tmp", slot)`` or ``("out", j)``.  Scratch slots are reused once dead, in place when
    an operand dies at the step that writes.
    """

    steps: tuple[tuple[str, tuple[str, int], tuple[str, int], tuple[str, int]], ...]
    n_slots: int
    n_ops: int


@functools.lru_cache(maxsize=64)
def _compile(beta: float, m: int) -> _Program:
    table = obstacle_truth_table(beta, m)
    # E_hat = 0 means e = 0 and n = 0 (case 1), where O_hat = 0: so O_hat & E_hat = O_hat
    assert not table[0, :, 0, 0].any()
    width = max(1, m.bit_length())
    bits = _bit_table(table, width)
    order = _best_order(bits)

    e, o, of, ef = 0, 1, 2, 3
    xs = list(range(4, 4 + m))
    ys = list(range(4 + m, 4 + 2 * m))
    circuit = _Circuit(4 + 2 * m)
    n_bits = circuit.count(xs, width)
    c_bits = circuit.count(ys, width)
    variables = (e, o, *n_bits, *c_bits)
    flat = tuple(int(v) for v in np.transpose(bits, order).ravel())
    o_hat = circuit.decide(flat, tuple(variables[k] for k in order))
    e_hat = e
    for b in n_bits:
        e_hat = circuit.or_(e_hat, b)
    keep = circuit.and_(of, circuit.not_(e_hat))
    outputs = (circuit.or_(o_hat, keep), circuit.or_(ef, e_hat))
    return _schedule(circuit, outputs)


def _schedule(circuit: _Circuit, outputs: tuple[int, int]) -> _Program:
    """Dead-code elimination and scratch-slot allocation for ``circuit``."""
    n_in = circuit.n_inputs
    if any(r < n_in for r in outputs):
        raise AssertionError("fusion outputs must be computed registers")
    live: set[int] = set(outputs)
    for idx in range(len(circuit.ops) - 1, -1, -1):
        reg = n_in + idx
        if reg in live:
            name, a, b = circuit.ops[idx]
            live.update(r for r in (a, b) if r >= 0)
    kept = [n_in + i for i in range(len(circuit.ops)) if n_in + i in live]
    # outputs go last so that in-place calls read O_f and E_f before overwriting them
    kept = [r for r in kept if r not in outputs] + list(outputs)
    last_use: dict[int, int] = {}
    for pos, reg in enumerate(kept):
        name, a, b = circuit.ops[reg - n_in]
        for r in (a,) if name == "not" else (a, b):
            last_use[r] = pos
    slot_of: dict[int, int] = {}
    free: list[int] = []
    n_slots = 0
    steps = []

    def ref(r: int) -> tuple[str, int]:
        return ("in", r) if r < n_in else ("tmp", slot_of[r])

    for pos, reg in enumerate(kept):
        name, a, b = circuit.ops[reg - n_in]
        operands = (a,) if name == "not" else (a, b)
        srcs = [ref(r) for r in operands]
        for r in operands:
            if r >= n_in and last_use[r] == pos and slot_of[r] not in free:
                free.append(slot_of[r])
        if reg in outputs:
            dst: tuple[str, int] = ("out", outputs.index(reg))
        else:
            if not free:
                free.append(n_slots)
                n_slots += 1
            slot_of[reg] = free.pop()
            dst = ("tmp", slot_of[reg])
        steps.append((name, dst, srcs[0], srcs[-1]))
    return _Program(steps=tuple(steps), n_slots=n_slots, n_ops=len(steps))


def _run(
    program: _Program,
    inputs: list[np.ndarray],
    outs: tuple[np.ndarray, np.ndarray],
    slots: list[np.ndarray],
) -> None:
    """Execute ``program`` on same-shaped word arrays (``slots``: its scratch buffers)."""
    banks = {"in": inputs, "tmp": slots, "out": outs}
    for name, (dk, di), (ak, ai), (bk, bi) in program.steps:
        dst = banks[dk][di]
        if name == "not":
            np.invert(banks[ak][ai], out=dst)
        else:
            _UFUNCS[name](banks[ak][ai], banks[bk][bi], out=dst)


_BLOCK_WORDS = 1 << 14
"""Words per operand per pass of a program: about a dozen live operands of 128 KiB stay in
L2, which halves the time of whole-batch passes that stream through memory."""


def _blocks(n: int, h: int, wq: int) -> list[tuple[slice, slice]]:
    """``(robots, rows)`` slices covering ``(n, h, wq)`` in pieces of ~``_BLOCK_WORDS`` words."""
    per_robot = max(1, h * wq)
    if per_robot >= _BLOCK_WORDS:
        rows = max(1, _BLOCK_WORDS // max(1, wq))
        return [(slice(i, i + 1), slice(r, r + rows)) for i in range(n) for r in range(0, h, rows)]
    robots = _BLOCK_WORDS // per_robot
    return [(slice(i, i + robots), slice(None)) for i in range(0, n, robots)]


# --------------------------------------------------------------------------- packed


def _check_out(
    out: tuple[np.ndarray, np.ndarray],
    shape: tuple[int, ...],
    others: list[np.ndarray],
    fused_obs: np.ndarray,
    fused_exp: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    if not (isinstance(out, tuple) and len(out) == 2):
        raise ValueError("out must be a tuple (fused_obs_out, fused_exp_out)")
    for k, arr in enumerate(out):
        if not isinstance(arr, np.ndarray) or arr.dtype != np.uint64 or arr.shape != shape:
            raise ValueError(f"out[{k}] must be a uint64 array of shape {shape}")
    if np.may_share_memory(out[0], out[1]):
        raise ValueError("out arrays must not overlap")
    for k, (arr, own) in enumerate(zip(out, (fused_obs, fused_exp))):
        for other in others + [(fused_exp, fused_obs)[k]]:
            if np.may_share_memory(arr, other):
                raise ValueError(f"out[{k}] may only alias {('fused_obs', 'fused_exp')[k]} among the inputs")
        if np.may_share_memory(arr, own) and arr is not own:
            raise ValueError(f"out[{k}] must be {('fused_obs', 'fused_exp')[k]} itself or not overlap it")
    return out


def fuse_packed(
    self_obs: np.ndarray,
    self_exp: np.ndarray,
    fused_obs: np.ndarray,
    fused_exp: np.ndarray,
    nbr_obs: np.ndarray,
    nbr_exp: np.ndarray,
    nbr_real: np.ndarray,
    beta: float,
    out: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fuse_reference` on bit-packed maps, bit for bit the same result.

    ``self_obs``/``self_exp``/``fused_obs``/``fused_exp``: (n, H, Wq) uint64;
    ``nbr_obs``/``nbr_exp``: (n, M, H, Wq) uint64 (layout of :mod:`agents.bitmaps`, padding
    bits zero: they stay zero).  ``nbr_real``: (n, M) bool.  ``beta``: trust in [0, 1].
    ``out``: optional ``(obs, exp)`` (n, H, Wq) uint64 arrays to write into; passing
    ``(fused_obs, fused_exp)`` updates the fused maps in place.  Returns ``out`` or new arrays.

    Robots with no real neighbour take a shortcut: ``E_hat = E_s``, ``O_hat = O_s & E_s``;
    the others run the program compiled for their number of real neighbours
    (:func:`_fuse_blocks`).
    """
    _check_inputs(np.uint64, self_obs, self_exp, fused_obs, fused_exp, nbr_obs, nbr_exp, nbr_real)
    beta = _check_beta(beta)
    if out is None:
        out = (np.empty_like(fused_obs), np.empty_like(fused_exp))
    else:
        out = _check_out(out, fused_obs.shape, [self_obs, self_exp, nbr_obs, nbr_exp], fused_obs, fused_exp)
    _fuse_blocks(self_obs, self_exp, fused_obs, fused_exp, nbr_obs, nbr_exp, nbr_real, beta, out)
    return out


def _fuse_alone(
    self_obs: np.ndarray,
    self_exp: np.ndarray,
    fused_obs: np.ndarray,
    fused_exp: np.ndarray,
    out: tuple[np.ndarray, np.ndarray],
) -> None:
    """No real neighbour: cases 1 and 2 only, ``O_f = (O_s & E_s) | (O_f & ~E_s)``."""
    keep = np.invert(self_exp)
    keep &= fused_obs
    np.bitwise_and(self_obs, self_exp, out=out[0])
    np.bitwise_or(out[0], keep, out=out[0])
    np.bitwise_or(fused_exp, self_exp, out=out[1])


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each maximal run of True in the (n,) bool ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[False], mask, [False]]).astype(np.int8)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def _fuse_blocks(
    self_obs: np.ndarray,
    self_exp: np.ndarray,
    fused_obs: np.ndarray,
    fused_exp: np.ndarray,
    nbr_obs: np.ndarray,
    nbr_exp: np.ndarray,
    nbr_real: np.ndarray,
    beta: float,
    out: tuple[np.ndarray, np.ndarray],
) -> None:
    """Fuse every robot with the program for its number ``r`` of real neighbours.

    The thresholded ``O_hat`` depends on the neighbours only through the counts ``n`` and
    ``c`` over the real ones (virtual slots add zero to both), and a truth-table entry
    depends on ``(e, o, n, c)`` alone, not on M: so a robot with ``r`` real neighbours gets
    the same bits from the program compiled for ``r`` slots fed only those, which is much
    shorter (M = 3, beta = 0.5: 7 operations for ``r = 1``, 19 for 2, 33 for 3).  Robots with
    no real neighbour (cases 1 and 2: :func:`_fuse_alone`) and robots whose M slots are all
    real run on views of contiguous runs of robots; the others are gathered per ``r``, a few
    robots at a time (each robot's outputs depend on its own inputs only, so writing them
    back block by block is safe even when ``out`` is the fused maps themselves).
    """
    n, m = nbr_obs.shape[:2]
    h, wq = self_obs.shape[1:]
    real_count = nbr_real.sum(axis=1)
    own_maps = (self_exp, self_obs, fused_obs, fused_exp)
    for start, stop in _runs(real_count == 0):
        for robots, rows in _blocks(stop - start, h, wq):
            sel = slice(start + robots.start, min(stop, start + robots.stop))
            own = [a[sel, rows] for a in own_maps]
            _fuse_alone(own[1], own[0], own[2], own[3], (out[0][sel, rows], out[1][sel, rows]))
    for r in range(1, m + 1):
        program = _compile(beta, r)
        slots: list[np.ndarray] = []
        if r == m:
            for start, stop in _runs(real_count == m):
                for robots, rows in _blocks(stop - start, h, wq):
                    sel = slice(start + robots.start, min(stop, start + robots.stop))
                    x = nbr_exp[sel, :, rows]
                    y = nbr_obs[sel, :, rows] & x  # decision (a)
                    own = [a[sel, rows] for a in own_maps]
                    slots = _run_block(program, own, x, y, (out[0][sel, rows], out[1][sel, rows]), slots)
            continue
        group = np.flatnonzero(real_count == r)
        if group.size == 0:
            continue
        # the real slots of each robot in the group, in slot order: (g, r)
        real_slots = np.argsort(~nbr_real[group], axis=1, kind="stable")[:, :r]
        for robots, rows in _blocks(group.size, h, wq):
            idx = group[robots]
            pick = idx[:, None], real_slots[robots], rows
            x = nbr_exp[pick]
            y = nbr_obs[pick]
            y &= x  # decision (a)
            own = [a[idx, rows] for a in own_maps]
            dst = (np.empty_like(own[0]), np.empty_like(own[0]))
            slots = _run_block(program, own, x, y, dst, slots)
            out[0][idx, rows] = dst[0]
            out[1][idx, rows] = dst[1]


def _run_block(
    program: _Program,
    own: list[np.ndarray],
    x: np.ndarray,
    y: np.ndarray,
    dst: tuple[np.ndarray, np.ndarray],
    slots: list[np.ndarray],
) -> list[np.ndarray]:
    """One block through ``program``: ``own`` = [E_s, O_s, O_f, E_f] (b, rows, Wq), ``x``/``y``
    (b, r, rows, Wq) the real neighbours' E_k and O_k & E_k.  ``slots``: scratch buffers of an
    earlier block of the same program, reused if large enough; returns the ones used."""
    shape = own[0].shape
    if not slots or slots[0].shape[0] < shape[0] or slots[0].shape[1] < shape[1]:
        slots = [np.empty(shape, dtype=np.uint64) for _ in range(program.n_slots)]
    inputs = own + [x[:, k] for k in range(x.shape[1])] + [y[:, k] for k in range(y.shape[1])]
    _run(program, inputs, dst, [s[: shape[0], : shape[1]] for s in slots])
    return slots


# --------------------------------------------------------------------------- soft neighbours


def fuse_soft(
    self_obs: np.ndarray,
    self_exp: np.ndarray,
    fused_obs: np.ndarray,
    fused_exp: np.ndarray,
    nbr_prob: np.ndarray,
    nbr_exp: np.ndarray,
    nbr_real: np.ndarray,
    beta: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fuse_packed` with soft neighbour obstacle maps (decision (c)).

    ``self_obs``/``self_exp``/``fused_obs``/``fused_exp``: (n, H, Wq) uint64 packed;
    ``nbr_prob``: (n, M, H, W) float32/float64 obstacle probabilities in [0, 1] (the decoder's
    output); ``nbr_exp``: (n, M, H, Wq) uint64 packed exploration maps; ``nbr_real``: (n, M)
    bool; ``beta``: trust in [0, 1].  Returns new packed ``(O_f, E_f)``.  Robots without a
    real neighbour go through :func:`fuse_packed` (their result cannot depend on ``c``); the
    others through the float formula of :func:`fuse_reference`, on unpacked maps.
    """
    from . import bitmaps

    n_nbr = nbr_exp.shape[1] if nbr_exp.ndim == 4 else 0
    h = self_obs.shape[1] if self_obs.ndim == 3 else 0
    if (not isinstance(nbr_prob, np.ndarray) or nbr_prob.dtype.kind != "f" or nbr_prob.ndim != 4
            or nbr_prob.shape[:3] != (self_obs.shape[0], n_nbr, h)):
        got = (nbr_prob.dtype, nbr_prob.shape) if isinstance(nbr_prob, np.ndarray) else type(nbr_prob).__name__
        raise ValueError(f"nbr_prob must be float (n, M, H, W) matching the packed maps, got {got}")
    w = nbr_prob.shape[-1]
    if bitmaps.words_per_row(w) != self_obs.shape[-1]:
        raise ValueError(f"nbr_prob is {w} cells wide, but the packed maps hold {self_obs.shape[-1]} words per row")
    zeros = np.zeros_like(nbr_exp)
    obs, exp = fuse_packed(self_obs, self_exp, fused_obs, fused_exp, zeros, zeros, np.zeros_like(nbr_real), beta)
    rows = np.flatnonzero(np.asarray(nbr_real, dtype=bool).any(axis=1))
    if rows.size == 0:
        return obs, exp

    def unpack(a: np.ndarray) -> np.ndarray:
        return bitmaps.unpack(a, w)

    new_obs, new_exp = fuse_reference(
        unpack(self_obs[rows]), unpack(self_exp[rows]), unpack(fused_obs[rows]), unpack(fused_exp[rows]),
        nbr_prob[rows], unpack(nbr_exp[rows]), np.ascontiguousarray(nbr_real[rows]), beta,
    )
    obs[rows], exp[rows] = bitmaps.pack(new_obs), bitmaps.pack(new_exp)
    return obs, exp
