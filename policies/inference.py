"""Batch-invariant neural inference for the learned controllers: fixed-shape chunks and an exact
latent cache.

Why fixed shapes.  A matrix product of ``n`` rows does not round like ``n`` products of one
row: the BLAS and oneDNN kernels are picked by shape, so the last bit of a robot's action
would depend on how many robots share its process.  The embedded runtime runs every robot in
one batch, the distributed one a robot per process, and the two must agree bit for bit.  So
every actor call here runs on chunks of exactly :data:`FIXED_ROWS` rows (the last one padded
with zero rows) on one torch thread: each row then meets the same kernels whatever the batch,
and rows never mix (matrix products, convolutions and element-wise operations are all
row-separable), so a robot alone equals the same robot at any place in a batch of 20
(``tests/policies/test_inference.py``).

The map autoencoder and its decoder are batch- and thread-invariant as they are (tested), so
they run on the real rows only; a chunk's padding rows get zero occupancy without a decoder
pass.

Why a cache.  The navigation observation encodes each robot's 37 x 37 crop of its fused
obstacle map every tick, ~250 MFLOP a crop on the small preset, the dearest part of a learned
tick.  The encoder is a pure function of the crop, and crops repeat: all free in open ground,
unchanged while a robot waits, shared by robots in the same situation.  :class:`LatentCache`
keys each crop by its packed bits and returns the stored latent, which is bit for bit what
encoding it again would give.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np

__all__ = ["FIXED_ROWS", "LatentCache", "batched_actions", "one_thread"]

FIXED_ROWS = 8
"""Rows of every actor call: small enough that a robot alone pays little for the padding,
large enough that a team of 20 needs three calls."""


class one_thread:
    """Context manager: torch on one intra-op thread inside, the caller's count restored after
    (the embedded process uses every core, a robot process one thread; one thread inside the
    actor keeps both on the same reduction order)."""

    def __enter__(self) -> one_thread:
        import torch

        self._threads = torch.get_num_threads()
        if self._threads != 1:
            torch.set_num_threads(1)
        return self

    def __exit__(self, *exc: object) -> None:
        import torch

        if self._threads != 1:
            torch.set_num_threads(self._threads)


def _pad_rows(x: Any, rows: int) -> Any:
    """``x`` (k, ...) with zero rows appended up to ``rows``."""
    import torch

    if x.shape[0] == rows:
        return x
    pad = torch.zeros((rows - x.shape[0],) + tuple(x.shape[1:]), dtype=x.dtype)
    return torch.cat([x, pad])


def batched_actions(model: Any, obs: np.ndarray, *, blocked: np.ndarray | None = None,
                    occupancy: Any = None, rows: int = FIXED_ROWS) -> tuple[np.ndarray, np.ndarray | None]:
    """Deterministic actions ``(n, 2)`` in [-1, 1] of an SB3 SAC ``model`` on ``obs`` (n, D).

    ``blocked`` (n, g, g) bool: proposal cells each row may not pick (the learned planner's
    blacklist); ``occupancy``: decoded maps (n, ...) to give the features extractor instead of
    decoding the latents itself (:attr:`policies.features.RelativeFeatures.occupancy_override`).
    Returns the actions and, for an extractor with a waypoint proposal, the proposals
    ``(n, 2)`` in [-1, 1] (else None).  Row ``i`` of the result depends on row ``i`` of the
    inputs only (see the module docstring)."""
    import torch

    obs = np.asarray(obs, dtype=np.float32)
    n = len(obs)
    actor = model.actor
    fe = getattr(actor, "features_extractor", None)
    if (blocked is not None or occupancy is not None) and fe is None:
        raise ValueError("blocked cells and occupancy need an actor with a features extractor")
    proposes = bool(getattr(fe, "has_proposal", False))
    out = np.empty((n, 2), dtype=np.float32)
    props = np.empty((n, 2), dtype=np.float32) if proposes else None
    x = torch.as_tensor(obs)
    occ = None if occupancy is None else torch.as_tensor(occupancy, dtype=torch.float32)
    blk = None if blocked is None else torch.as_tensor(np.asarray(blocked, dtype=bool))
    try:
        with one_thread(), torch.no_grad():
            for lo in range(0, n, rows):
                hi = min(lo + rows, n)
                if blk is not None:
                    assert fe is not None
                    fe.blocked = _pad_rows(blk[lo:hi], rows)
                if occ is not None:
                    assert fe is not None
                    fe.occupancy_override = _pad_rows(occ[lo:hi], rows)
                a = actor(_pad_rows(x[lo:hi], rows), deterministic=True)
                out[lo:hi] = a[: hi - lo].numpy()
                if props is not None:
                    assert fe is not None  # only an extractor proposes
                    props[lo:hi] = fe.last_proposal[: hi - lo].numpy()
    finally:
        if blk is not None:
            assert fe is not None
            fe.blocked = None
        if occ is not None:
            assert fe is not None
            fe.occupancy_override = None
    return np.clip(out, -1.0, 1.0), props


class LatentCache:
    """An LRU map from small bool images to their latents, exact by construction.

    ``encode(images, encode_fn)``: images (n, a, b) bool -> latents (n, D) float32, calling
    ``encode_fn`` (bool images (k, a, b) -> (k, D)) once, on the images not yet stored (each
    distinct image once).  ``capacity`` latents are kept (8 KiB each at D = 2048);
    ``hits`` / ``misses`` count lookups since construction."""

    def __init__(self, capacity: int = 2048) -> None:
        if capacity < 0:
            raise ValueError(f"cache capacity must be >= 0, got {capacity}")
        self.capacity = int(capacity)
        self._store: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._store)

    def clear(self) -> None:
        self._store.clear()

    def encode(self, images: np.ndarray, encode_fn: Any) -> np.ndarray:
        images = np.asarray(images, dtype=bool)
        n = len(images)
        if n == 0:
            return np.asarray(encode_fn(images), dtype=np.float32)
        packed = np.packbits(images.reshape(n, -1), axis=1)
        keys = [row.tobytes() for row in packed]
        found: list[np.ndarray | None] = [self._store.get(k) for k in keys]
        todo: dict[bytes, list[int]] = {}
        for i, (k, z) in enumerate(zip(keys, found)):
            if z is None:
                todo.setdefault(k, []).append(i)
            else:
                self._store.move_to_end(k)
        self.hits += n - sum(len(v) for v in todo.values())
        self.misses += sum(len(v) for v in todo.values())
        if todo:
            first = [v[0] for v in todo.values()]
            fresh = np.asarray(encode_fn(images[first]), dtype=np.float32)
            for (k, idx), z in zip(todo.items(), fresh):
                for i in idx:
                    found[i] = z
                if self.capacity:
                    self._store[k] = z
            while len(self._store) > self.capacity:
                self._store.popitem(last=False)
        return np.stack(found).astype(np.float32, copy=False)  # type: ignore[arg-type]
