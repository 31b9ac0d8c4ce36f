"""The radio medium: range-limited, lossy, delayed, noisy directed links between robots.

Pure and seeded per link, so the embedded team loop and a distributed radio process that
holds the same model produce the same deliveries.  Payloads are opaque objects, except that
float ndarrays (latent vectors) get Gaussian noise; ``bytes`` and everything else pass
untouched ("noise reaches only latents").

Streams: directed link ``a -> b`` draws from ``default_rng(SeedSequence(entropy,
spawn_key=(*seed_seq.spawn_key, a, b), pool_size=seed_seq.pool_size))``, which equals
``seed_seq.spawn(a + 1)[a].spawn(b + 1)[b]`` on fresh sequences but does not consume the
caller's spawn counter, and does not depend on the team size.

Draw order of :meth:`RadioModel.schedule` (a reimplementation must follow it exactly): senders
in ascending id, for each its receivers in ascending id (never itself), the link ``a -> b``:

1. down (``down`` set or partition): counted ``dropped_fault``, no draw;
2. ``(xa - xb)**2 + (ya - yb)**2 > range**2`` (float64): counted ``dropped_range``, no draw;
3. one ``rng.random()``; the message is lost if it is ``< loss`` (so loss 0 never and loss 1
   always drops; the draw happens whatever the loss, so changing it does not shift the stream);
4. delivered: if ``sigma > 0``, for each payload in order that is a float ndarray,
   ``noise = rng.normal(0.0, sigma, size=payload.shape)`` and the copy is
   ``(payload.astype(float64) + noise).astype(payload.dtype)``; with ``sigma == 0`` float
   payloads are plain copies and nothing is drawn.  Due at ``tick + 1 + latency``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .config import RadioConfig

__all__ = ["LinkParams", "LinkFaults", "Delivery", "RadioModel", "COUNTERS"]

COUNTERS = ("sent", "delivered", "dropped_loss", "dropped_range", "dropped_fault")

Link = tuple[int, int]


@dataclass(frozen=True)
class LinkParams:
    """Overrides of the radio parameters; None keeps the value from the level below."""

    loss: float | None = None
    latency_ticks: int | None = None
    noise_sigma: float | None = None


@dataclass(frozen=True)
class LinkFaults:
    """Faults injected at run time, on top of the :class:`RadioConfig`.

    ``loss``/``latency_ticks``/``noise_sigma``: team-wide overrides (None: config value).
    ``down``: directed links ``(a, b)`` that carry nothing (add ``(b, a)`` for a full cut).
    ``partition``: groups of robot ids; links between different groups are down.  Robots named
    in no group form one more group together.  ``per_link``: overrides for single directed
    links, which win over the team-wide ones.
    """

    loss: float | None = None
    latency_ticks: int | None = None
    noise_sigma: float | None = None
    down: frozenset[Link] = frozenset()
    partition: tuple[frozenset[int], ...] = ()
    per_link: dict[Link, LinkParams] = field(default_factory=dict)


@dataclass(frozen=True)
class Delivery:
    """One message copy on its way: from ``sender`` to ``receiver``, sent at ``sent_tick``,
    handed over at ``due_tick``; ``payloads`` in the sender's order (float ndarrays noisy)."""

    receiver: int
    sender: int
    sent_tick: int
    due_tick: int
    payloads: tuple[Any, ...]


def _is_float_array(p: Any) -> bool:
    return isinstance(p, np.ndarray) and p.dtype.kind == "f"


class RadioModel:
    """Radio medium for ``n_robots`` robots (ids ``0 .. n_robots - 1``).

    ``cfg``: default loss / latency / noise; ``comm_range``: link range (px);
    ``seed_seq``: the run's radio seed sequence (see the module docstring for the streams).
    Counters (``counts[name]``, (N, N) int64 indexed ``[sender, receiver]``): every message
    offered to a link counts once in ``sent`` and once in one of the four outcomes.
    """

    def __init__(
        self, n_robots: int, cfg: RadioConfig, comm_range: float, seed_seq: np.random.SeedSequence
    ) -> None:
        if n_robots < 0:
            raise ValueError(f"n_robots must be >= 0, got {n_robots}")
        self.n = int(n_robots)
        self.cfg = cfg
        self.comm_range = float(comm_range)
        key = tuple(seed_seq.spawn_key)
        self._rngs = [
            [
                np.random.default_rng(
                    np.random.SeedSequence(seed_seq.entropy, spawn_key=key + (a, b), pool_size=seed_seq.pool_size)
                )
                for b in range(self.n)
            ]
            for a in range(self.n)
        ]
        self.counts = {name: np.zeros((self.n, self.n), dtype=np.int64) for name in COUNTERS}
        self._queue: dict[int, list[Delivery]] = {}
        self.clear_faults()

    # -- faults --------------------------------------------------------------------------
    def set_faults(self, faults: LinkFaults) -> None:
        """Replace the active faults (takes effect from the next :meth:`schedule`)."""
        n = self.n
        loss = np.full((n, n), self._pick(faults.loss, self.cfg.loss), dtype=np.float64)
        latency = np.full((n, n), self._pick(faults.latency_ticks, self.cfg.latency_ticks), dtype=np.int64)
        sigma = np.full((n, n), self._pick(faults.noise_sigma, self.cfg.noise_sigma), dtype=np.float64)
        down = np.zeros((n, n), dtype=bool)
        for a, b in faults.down:
            self._check_link((a, b))
            down[a, b] = True
        if faults.partition:
            group = np.full(n, -1, dtype=np.int64)
            for g, members in enumerate(faults.partition):
                for r in members:
                    if not 0 <= r < n:
                        raise ValueError(f"partition names robot {r}, team has {n}")
                    if group[r] >= 0:
                        raise ValueError(f"robot {r} is in two partition groups")
                    group[r] = g
            down |= group[:, None] != group[None, :]
        for link, p in faults.per_link.items():
            a, b = self._check_link(link)
            loss[a, b] = self._pick(p.loss, loss[a, b])
            latency[a, b] = self._pick(p.latency_ticks, latency[a, b])
            sigma[a, b] = self._pick(p.noise_sigma, sigma[a, b])
        if ((loss < 0) | (loss > 1)).any() or (latency < 0).any() or (sigma < 0).any():
            raise ValueError("need 0 <= loss <= 1, latency_ticks >= 0 and noise_sigma >= 0")
        self.faults = faults
        self.loss, self.latency, self.sigma, self.down = loss, latency, sigma, down

    def clear_faults(self) -> None:
        """Back to the plain :class:`RadioConfig` on every link."""
        self.set_faults(LinkFaults())

    @staticmethod
    def _pick(override: Any, default: Any) -> Any:
        return default if override is None else override

    def _check_link(self, link: Link) -> Link:
        a, b = int(link[0]), int(link[1])
        if not (0 <= a < self.n and 0 <= b < self.n) or a == b:
            raise ValueError(f"no link {link} in a team of {self.n}")
        return a, b

    # -- traffic -------------------------------------------------------------------------
    def schedule(
        self,
        tick: int,
        senders: Sequence[int] | np.ndarray,
        positions: np.ndarray,
        payloads: Sequence[Sequence[Any]] | Callable[[int], Sequence[Any]],
        receivers: Sequence[int] | np.ndarray | None = None,
    ) -> list[Delivery]:
        """Put the messages ``senders`` (S,) broadcast at ``tick`` on the air.

        ``positions``: (N, 2) true positions (px) of all robots.  ``payloads``: per sender (in
        the order of ``senders``) the list of its payload objects, or a callback
        ``payloads(sender_id) -> list`` called at most once per sender and only if at least one
        copy of its message is delivered.  ``receivers``: ids that listen (default: all).
        Returns the new deliveries in (sender, receiver) order; they are also queued for
        :meth:`pop_due`.
        """
        senders = np.asarray(senders, dtype=np.int64).reshape(-1)
        positions = np.asarray(positions, dtype=np.float64).reshape(self.n, 2)
        listen = np.zeros(self.n, dtype=bool)
        listen[np.arange(self.n) if receivers is None else np.asarray(receivers, dtype=np.int64)] = True
        if ((senders < 0) | (senders >= self.n)).any():
            raise ValueError(f"sender ids {senders.tolist()} outside 0..{self.n - 1}")
        if len(np.unique(senders)) != len(senders):
            raise ValueError("a robot sends at most one message per tick")
        fetch: Callable[[int], Sequence[Any]]
        if callable(payloads):
            fetch = payloads
        else:
            by_sender = dict(zip(senders.tolist(), payloads))
            if len(by_sender) != len(senders):
                raise ValueError(f"{len(senders)} senders but {len(payloads)} payload lists")
            fetch = by_sender.__getitem__

        d = positions[:, None, :] - positions[None, :, :]
        in_range = d[..., 0] ** 2 + d[..., 1] ** 2 <= self.comm_range * self.comm_range
        out: list[Delivery] = []
        for a in sorted(senders.tolist()):
            items: Sequence[Any] | None = None
            for b in range(self.n):
                if b == a or not listen[b]:
                    continue
                self.counts["sent"][a, b] += 1
                if self.down[a, b]:
                    self.counts["dropped_fault"][a, b] += 1
                    continue
                if not in_range[a, b]:
                    self.counts["dropped_range"][a, b] += 1
                    continue
                rng = self._rngs[a][b]
                if rng.random() < self.loss[a, b]:
                    self.counts["dropped_loss"][a, b] += 1
                    continue
                if items is None:
                    items = tuple(fetch(a))
                sigma = float(self.sigma[a, b])
                copies = tuple(self._transmit(p, sigma, rng) for p in items)
                due = int(tick) + 1 + int(self.latency[a, b])
                delivery = Delivery(receiver=b, sender=a, sent_tick=int(tick), due_tick=due, payloads=copies)
                self._queue.setdefault(due, []).append(delivery)
                out.append(delivery)
                self.counts["delivered"][a, b] += 1
        return out

    @staticmethod
    def _transmit(p: Any, sigma: float, rng: np.random.Generator) -> Any:
        if not _is_float_array(p):
            return p
        if sigma > 0.0:
            noise = rng.normal(0.0, sigma, size=p.shape)
            return (p.astype(np.float64) + noise).astype(p.dtype)
        return p.copy()

    def pop_due(self, tick: int) -> dict[int, list[Delivery]]:
        """Remove and return every queued delivery with ``due_tick <= tick``, grouped per
        receiver (ascending), each list ordered by (due_tick, sender, sent_tick)."""
        due = sorted(t for t in self._queue if t <= tick)
        grouped: dict[int, list[Delivery]] = {}
        for t in due:
            for dlv in self._queue.pop(t):
                grouped.setdefault(dlv.receiver, []).append(dlv)
        return {
            r: sorted(grouped[r], key=lambda x: (x.due_tick, x.sender, x.sent_tick)) for r in sorted(grouped)
        }

    def pending(self) -> int:
        """Number of deliveries queued and not yet popped."""
        return sum(len(v) for v in self._queue.values())

    def totals(self) -> dict[str, int]:
        """Every counter summed over all links (python ints)."""
        return {name: int(c.sum()) for name, c in self.counts.items()}
