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
   always drops; the draw happens whatever the loss or the airtime, so changing either does
   not shift the stream);
4. the sender's transmitter had no airtime for it (below): counted ``dropped_bandwidth``;
5. the receiver's channel had no room for it (below): counted ``dropped_channel``;
6. lost by the draw of step 3: counted ``dropped_loss``;
7. delivered: if ``sigma > 0``, for each payload in order that is a float ndarray,
   ``noise = rng.normal(0.0, sigma, size=payload.shape)`` and the copy is
   ``(payload.astype(float64) + noise).astype(payload.dtype)``; with ``sigma == 0`` nothing is
   drawn and a float payload is copied once per message, read-only, the same copy for every
   receiver of that message.  Due at ``tick + 1 + latency``.

A link's draws are what counts: a draw whose value decides nothing (loss 0 or 1, or dropped
at step 4 or 5) may be taken from its stream later, just before the link's next draw that
matters, which leaves every value the link ever uses where the order above puts it.

Airtime (both limits off by default: then steps 4 and 5 never drop, nothing else changes and
nothing more is drawn).  Each limit is a token bucket in bytes, ``rate * airtime_burst_s``
deep, full when the limit is switched on, refilled by ``rate * dt`` per tick elapsed since
the previous :meth:`RadioModel.schedule` call; what does not fit is dropped, never queued (the
next tick's message carries fresher maps).  Before the links of a tick are walked:

- ``bandwidth`` (bytes/s per transmitter): a sender whose message (``sizes``, bytes) fits in
  its bucket transmits it (the bucket pays once, however many robots hear it); otherwise every
  link of that message is dropped at step 4.  A transmitter pays whether anyone hears it or not;
- ``channel`` (bytes/s per receiver, shared by all transmitters within its range): for each
  listening receiver, the C transmitted messages of senders in range whose link is not down,
  in ascending sender id rotated to start at the ``(tick mod C)``-th (so that no sender always
  comes last), take their size from its bucket if it fits; the others are dropped at step 5.
  A message lost at step 3 still occupied the channel.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from .config import RadioConfig

__all__ = ["LinkParams", "LinkFaults", "Delivery", "RadioModel", "COUNTERS"]

COUNTERS = ("sent", "delivered", "dropped_loss", "dropped_range", "dropped_fault", "dropped_bandwidth",
            "dropped_channel")
"""Every message offered to a link counts once in ``sent`` and once in one of the others."""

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
    ``bandwidth``/``channel``: team-wide airtime limits in bytes/s (None: config value; ``inf``:
    unlimited, whatever the config says).
    ``down``: directed links ``(a, b)`` that carry nothing (add ``(b, a)`` for a full cut).
    ``partition``: groups of robot ids; links between different groups are down.  Robots named
    in no group form one more group together.  ``per_link``: overrides for single directed
    links, which win over the team-wide ones.
    """

    loss: float | None = None
    latency_ticks: int | None = None
    noise_sigma: float | None = None
    bandwidth: float | None = None
    channel: float | None = None
    down: frozenset[Link] = frozenset()
    partition: tuple[frozenset[int], ...] = ()
    per_link: dict[Link, LinkParams] = field(default_factory=dict)


@dataclass(frozen=True)
class Delivery:
    """One message copy on its way: from ``sender`` to ``receiver``, sent at ``sent_tick``,
    handed over at ``due_tick``; ``payloads`` in the sender's order (float ndarrays noisy, or
    without noise the read-only copy every receiver of the message shares)."""

    receiver: int
    sender: int
    sent_tick: int
    due_tick: int
    payloads: tuple[Any, ...]


def _is_float_array(p: Any) -> bool:
    return isinstance(p, np.ndarray) and p.dtype.kind == "f"


_new_object = object.__new__


def _delivery(receiver: int, sender: int, sent_tick: int, due_tick: int, payloads: tuple[Any, ...]) -> Delivery:
    """``Delivery(...)`` without the frozen dataclass's per-field ``object.__setattr__`` (a
    third of the cost of a delivery at N = 20); the instance is the same."""
    d = _new_object(Delivery)
    d.__dict__.update(receiver=receiver, sender=sender, sent_tick=sent_tick, due_tick=due_tick, payloads=payloads)
    return d


def _shared_copy(p: Any) -> Any:
    """What every noiseless link delivers of payload ``p``: a float ndarray as one read-only
    copy (the sender may reuse its buffer; receivers share the copy, so none may write it),
    anything else as is."""
    if not _is_float_array(p):
        return p
    c = p.copy()
    c.flags.writeable = False
    return c


class RadioModel:
    """Radio medium for ``n_robots`` robots (ids ``0 .. n_robots - 1``).

    ``cfg``: default loss / latency / noise / airtime; ``comm_range``: link range (px);
    ``seed_seq``: the run's radio seed sequence (see the module docstring for the streams);
    ``dt``: tick length (s), what the airtime buckets refill per tick is ``rate * dt`` bytes.
    Counters (``counts[name]``, (N, N) int64 indexed ``[sender, receiver]``): every message
    offered to a link counts once in ``sent`` and once in one of the outcomes of :data:`COUNTERS`.
    """

    def __init__(
        self, n_robots: int, cfg: RadioConfig, comm_range: float, seed_seq: np.random.SeedSequence, dt: float = 0.1
    ) -> None:
        if n_robots < 0:
            raise ValueError(f"n_robots must be >= 0, got {n_robots}")
        self.n = int(n_robots)
        self.cfg = cfg
        self.comm_range = float(comm_range)
        self.dt = float(dt)
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        if not (np.isfinite(cfg.airtime_burst_s) and cfg.airtime_burst_s > 0):
            raise ValueError(f"airtime_burst_s must be > 0, got {cfg.airtime_burst_s}")
        # token buckets (bytes) of the airtime limits; None while a limit is off
        self.bandwidth: float | None = None
        self.channel: float | None = None
        self._tx_tokens: np.ndarray | None = None
        self._rx_tokens: np.ndarray | None = None
        self._last_tick: int | None = None
        # Each link's generator is made the first time the link draws: N^2 generators up front
        # cost a minute at N = 500, and most links of a large team never come within range.
        # The streams are independent, so when a generator is made does not change its draws.
        self._seed = (seed_seq.entropy, tuple(seed_seq.spawn_key), seed_seq.pool_size)
        self._rngs: dict[Link, np.random.Generator] = {}
        # (N, N) int64: step-3 draws a link took whose value decided nothing, not yet taken
        # from its generator (see schedule)
        self._skipped = np.zeros((self.n, self.n), dtype=np.int64)
        self.counts = {name: np.zeros((self.n, self.n), dtype=np.int64) for name in COUNTERS}
        self._queue: dict[int, list[Delivery]] = {}  # due tick -> its deliveries, in the order they were scheduled
        self._mixed: set[int] = set()  # due ticks whose deliveries more than one schedule() call queued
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
        bandwidth = self._rate("bandwidth", self._pick(faults.bandwidth, self.cfg.bandwidth))
        channel = self._rate("channel", self._pick(faults.channel, self.cfg.channel))
        self.faults = faults
        self.loss, self.latency, self.sigma, self.down = loss, latency, sigma, down
        # (N, N) bool: links whose step-3 draw decides (0 < loss < 1), links that always lose
        # (``random() < 1`` always holds); every other link never loses by the draw
        self._coin = (loss > 0) & (loss < 1)
        self._sure_loss = loss >= 1
        self._any_coin, self._any_sure_loss, self._any_down = bool(self._coin.any()), bool(self._sure_loss.any()), \
            bool(down.any())
        self._tx_tokens = self._bucket(self._tx_tokens, self.bandwidth, bandwidth)
        self._rx_tokens = self._bucket(self._rx_tokens, self.channel, channel)
        self.bandwidth, self.channel = bandwidth, channel

    @staticmethod
    def _rate(name: str, value: float | None) -> float | None:
        """An airtime limit (bytes/s) checked; None or ``inf`` mean unlimited (None)."""
        if value is None:
            return None
        v = float(value)
        if np.isnan(v) or v <= 0:
            raise ValueError(f"{name} must be > 0 bytes/s (or unlimited), got {value}")
        return None if np.isinf(v) else v

    def _bucket(self, tokens: np.ndarray | None, old: float | None, new: float | None) -> np.ndarray | None:
        """The bucket after a limit changes from ``old`` to ``new`` bytes/s: full when it is
        switched on, what it held (capped to the new depth) when only the rate changes."""
        if new is None:
            return None
        depth = new * self.cfg.airtime_burst_s
        if tokens is None or old is None:
            return np.full(self.n, depth, dtype=np.float64)
        return np.minimum(tokens, depth)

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
        sizes: Sequence[int] | np.ndarray | None = None,
    ) -> list[Delivery]:
        """Put the messages ``senders`` (S,) broadcast at ``tick`` on the air.

        ``positions``: (N, 2) true positions (px) of all robots.  ``payloads``: per sender (in
        the order of ``senders``) the list of its payload objects, or a callback
        ``payloads(sender_id) -> list`` called at most once per sender and only if at least one
        copy of its message is delivered.  ``receivers``: ids that listen (default: all).
        ``sizes``: (S,) bytes of each sender's message on the air, in the order of ``senders``
        (needed while an airtime limit is on; both runtimes pass
        :meth:`agents.types.ShareMessage.payload_bytes`).  Returns the new deliveries in (sender, receiver) order; they are also queued for
        :meth:`pop_due`.
        """
        senders = np.asarray(senders, dtype=np.int64).reshape(-1)
        ids = senders.tolist()
        positions = np.asarray(positions, dtype=np.float64).reshape(self.n, 2)
        listen = np.zeros(self.n, dtype=bool)
        if receivers is None:
            listen[:] = True
        else:
            listen[np.asarray(receivers, dtype=np.int64)] = True
        if ids and (min(ids) < 0 or max(ids) >= self.n):
            raise ValueError(f"sender ids {ids} outside 0..{self.n - 1}")
        if len(set(ids)) != len(ids):
            raise ValueError("a robot sends at most one message per tick")
        fetch: Callable[[int], Sequence[Any]]
        if callable(payloads):
            fetch = payloads
        else:
            by_sender = dict(zip(ids, payloads))
            if len(by_sender) != len(senders):
                raise ValueError(f"{len(senders)} senders but {len(payloads)} payload lists")
            fetch = by_sender.__getitem__

        x, y = positions[:, 0], positions[:, 1]
        in_range = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2 <= self.comm_range * self.comm_range
        tx_ok, rx_ok = self._airtime(int(tick), senders, sizes, in_range, listen)
        # The outcome of every link is a whole-matrix decision; only the links whose step-3 draw
        # decides between loss and delivery (0 < loss < 1) draw now, one by one.  Every other
        # link that reaches step 3 draws too, but its value decides nothing, so the draw is only
        # counted (``_skipped``) and the generator advanced past it when the link next needs a
        # value: the streams are per link, so the order across links does not matter.
        offered = np.zeros((self.n, self.n), dtype=bool)
        offered[senders] = listen[None, :]
        np.fill_diagonal(offered, False)
        counts = self.counts
        counts["sent"] += offered
        if self._any_down:
            counts["dropped_fault"] += offered & self.down
            offered &= ~self.down
        counts["dropped_range"] += offered & ~in_range
        drawn = offered & in_range  # (N, N): the links that reach step 3
        ok = drawn
        if tx_ok is not None:
            ok = ok & tx_ok[:, None]
            counts["dropped_bandwidth"] += drawn & ~ok
        if rx_ok is not None:
            heard = ok & rx_ok
            counts["dropped_channel"] += ok & ~heard
            ok = heard
        if self._any_coin:
            coin = ok & self._coin
            self._skipped += drawn & ~coin
        else:
            coin = None
            self._skipped += drawn
        delivered = ok
        if self._any_sure_loss or coin is not None:
            lost = ok & self._sure_loss
            if coin is not None and coin.any():
                ra, rb = np.nonzero(coin)
                draws = np.array([self._link_rng(a, b).random() for a, b in zip(ra.tolist(), rb.tolist())])
                lost[ra, rb] = draws < self.loss[ra, rb]
            counts["dropped_loss"] += lost
            delivered = ok & ~lost
        counts["delivered"] += delivered
        out: list[Delivery] = []
        per_sender = np.count_nonzero(delivered, axis=1)
        hit = np.flatnonzero(per_sender)
        if not hit.size:
            return out
        rows, cols = np.nonzero(delivered)
        t = int(tick)
        receivers_of = cols.tolist()
        dues = (self.latency[rows, cols] + (t + 1)).tolist()
        sigmas = self.sigma[rows, cols].tolist()
        fresh: set[int] = set()  # due ticks whose queue this call opened
        lo = 0
        # rows of ``delivered`` in order: sender ascending, then receiver ascending
        for a, hi in zip(hit.tolist(), np.cumsum(per_sender[hit]).tolist()):
            items = tuple(fetch(a))
            floats = any(_is_float_array(p) for p in items)
            clean = tuple(_shared_copy(p) for p in items) if floats else items
            bs, due_a = receivers_of[lo:hi], dues[lo:hi]
            if floats and any(sg > 0.0 for sg in sigmas[lo:hi]):
                made = [_delivery(b, a, t, due, self._noisy(a, b, sg, items) if sg > 0.0 else clean)
                        for b, due, sg in zip(bs, due_a, sigmas[lo:hi])]
            else:
                made = [_delivery(b, a, t, due, clean) for b, due in zip(bs, due_a)]
            if min(due_a) == max(due_a):
                self._due_queue(due_a[0], fresh).extend(made)
            else:
                for dlv in made:
                    self._due_queue(dlv.due_tick, fresh).append(dlv)
            out.extend(made)
            lo = hi
        return out

    def _due_queue(self, due: int, fresh: set[int]) -> list[Delivery]:
        """The queue of deliveries due at ``due``, opened if need be; ``fresh``: the due ticks
        whose queue the current :meth:`schedule` call opened (a queue that another call opened
        is marked ``_mixed``: its order is no longer (sender, receiver))."""
        bucket = self._queue.get(due)
        if bucket is None:
            bucket = self._queue[due] = []
            fresh.add(due)
        elif due not in fresh:
            self._mixed.add(due)
        return bucket

    def _link_rng(self, a: int, b: int) -> np.random.Generator:
        """The generator of directed link ``a -> b`` (module docstring: its stream), made on first
        use, advanced past the draws counted in ``_skipped``."""
        rng = self._rngs.get((a, b))
        if rng is None:
            entropy, key, pool = self._seed
            # what default_rng(seed sequence) makes, spelt out: the advance below needs PCG64
            rng = self._rngs[(a, b)] = np.random.Generator(np.random.PCG64(
                np.random.SeedSequence(entropy, spawn_key=key + (a, b), pool_size=pool)))
        skipped = self._skipped.item(a, b)
        if skipped:
            # each step-3 draw (random()) takes one 64-bit PCG64 step, and no draw of a link
            # leaves a buffered 32-bit half behind, so advancing equals drawing and discarding
            cast(np.random.PCG64, rng.bit_generator).advance(skipped)
            self._skipped[a, b] = 0
        return rng

    @property
    def airtime_on(self) -> bool:
        """Whether a bandwidth or channel limit is in force."""
        return self.bandwidth is not None or self.channel is not None

    def _airtime(self, tick: int, senders: np.ndarray, sizes: Sequence[int] | np.ndarray | None, in_range: np.ndarray,
                 listen: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The airtime decisions of one tick (module docstring): ``tx_ok`` (N,) bool per sender
        id (None: no bandwidth limit) and ``rx_ok`` (N, N) bool ``[sender, receiver]`` (None: no
        channel limit).  Refills and spends the buckets."""
        elapsed = 0 if self._last_tick is None else max(0, tick - self._last_tick)
        self._last_tick = tick if self._last_tick is None else max(self._last_tick, tick)
        if not self.airtime_on:
            return None, None
        if sizes is None:
            raise ValueError("an airtime limit is on: schedule() needs the message sizes")
        size = np.zeros(self.n, dtype=np.float64)
        given = np.asarray(sizes, dtype=np.float64).reshape(-1)
        if given.shape != senders.shape or not (np.isfinite(given) & (given >= 0)).all():
            raise ValueError(f"sizes must be {len(senders)} byte counts >= 0, got {given.tolist()}")
        size[senders] = given
        sending = np.zeros(self.n, dtype=bool)
        sending[senders] = True
        tx_ok: np.ndarray | None = None
        if self.bandwidth is not None and self._tx_tokens is not None:
            depth = self.bandwidth * self.cfg.airtime_burst_s
            self._tx_tokens = np.minimum(depth, self._tx_tokens + self.bandwidth * self.dt * elapsed)
            tx_ok = sending & (size <= self._tx_tokens)
            self._tx_tokens = self._tx_tokens - np.where(tx_ok, size, 0.0)
        rx_ok: np.ndarray | None = None
        if self.channel is not None and self._rx_tokens is not None:
            depth = self.channel * self.cfg.airtime_burst_s
            tokens = np.minimum(depth, self._rx_tokens + self.channel * self.dt * elapsed)
            on_air = sending if tx_ok is None else tx_ok
            heard = on_air[:, None] & in_range & ~self.down & listen[None, :]
            np.fill_diagonal(heard, False)
            rx_ok = np.zeros((self.n, self.n), dtype=bool)
            # sequential by nature: a message that does not fit leaves room for a smaller one
            for b in np.flatnonzero(heard.any(axis=0)).tolist():
                cands = np.flatnonzero(heard[:, b]).tolist()
                first = tick % len(cands)
                for a in cands[first:] + cands[:first]:
                    if size[a] <= tokens[b]:
                        tokens[b] -= size[a]
                        rx_ok[a, b] = True
            self._rx_tokens = tokens
        return tx_ok, rx_ok

    def _noisy(self, a: int, b: int, sigma: float, items: tuple[Any, ...]) -> tuple[Any, ...]:
        """The payloads ``items`` through link ``a -> b`` with noise ``sigma > 0`` (module
        docstring, step 7): float ndarrays noised in order from the link's stream, the rest as is."""
        rng = self._link_rng(a, b)
        return tuple((p.astype(np.float64) + rng.normal(0.0, sigma, size=p.shape)).astype(p.dtype)
                     if _is_float_array(p) else p for p in items)

    def pop_due(self, tick: int) -> dict[int, list[Delivery]]:
        """Remove and return every queued delivery with ``due_tick <= tick``, grouped per
        receiver (ascending), each list ordered by (due_tick, sender, sent_tick)."""
        due = sorted(t for t in self._queue if t <= tick)
        grouped: dict[int, list[Delivery]] = {}
        mixed = False
        for t in due:
            if t in self._mixed:
                self._mixed.discard(t)
                mixed = True
            for dlv in self._queue.pop(t):
                grouped.setdefault(dlv.receiver, []).append(dlv)
        if not mixed:
            # each queue came from one schedule() call, in sender order, and they are taken
            # in due order: every list is in order already
            return {r: grouped[r] for r in sorted(grouped)}
        return {
            r: sorted(grouped[r], key=lambda x: (x.due_tick, x.sender, x.sent_tick)) for r in sorted(grouped)
        }

    def pending(self) -> int:
        """Number of deliveries queued and not yet popped."""
        return sum(len(v) for v in self._queue.values())

    def totals(self) -> dict[str, int]:
        """Every counter summed over all links (python ints)."""
        return {name: int(c.sum()) for name, c in self.counts.items()}
