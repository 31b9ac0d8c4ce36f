"""RadioModel.schedule against a reference copy of the link-by-link algorithm of the module
docstring (one draw per link at step 3, in sender-then-receiver order, noise per delivered copy):
on randomized teams, faults, airtime limits, payloads and ticks, the deliveries (payload values
and dtypes), the counters, the queue and every link's generator state must be identical."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest

from sim.config import RadioConfig
from sim.radio import Delivery, LinkFaults, LinkParams, RadioModel


class ReferenceRadio(RadioModel):
    """The straightforward algorithm: every in-range link draws from its own generator at once."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.ref_rngs: dict[tuple[int, int], np.random.Generator] = {}

    def ref_rng(self, a: int, b: int) -> np.random.Generator:
        rng = self.ref_rngs.get((a, b))
        if rng is None:
            entropy, key, pool = self._seed
            rng = self.ref_rngs[(a, b)] = np.random.default_rng(
                np.random.SeedSequence(entropy, spawn_key=key + (a, b), pool_size=pool))
        return rng

    @staticmethod
    def ref_transmit(p: Any, sigma: float, rng: np.random.Generator) -> Any:
        if not (isinstance(p, np.ndarray) and p.dtype.kind == "f"):
            return p
        if sigma > 0.0:
            noise = rng.normal(0.0, sigma, size=p.shape)
            return (p.astype(np.float64) + noise).astype(p.dtype)
        return p.copy()

    def schedule(self, tick: int, senders: Sequence[int] | np.ndarray, positions: np.ndarray,
                 payloads: Sequence[Sequence[Any]] | Callable[[int], Sequence[Any]],
                 receivers: Sequence[int] | np.ndarray | None = None,
                 sizes: Sequence[int] | np.ndarray | None = None) -> list[Delivery]:
        senders = np.asarray(senders, dtype=np.int64).reshape(-1)
        positions = np.asarray(positions, dtype=np.float64).reshape(self.n, 2)
        listen = np.zeros(self.n, dtype=bool)
        listen[np.arange(self.n) if receivers is None else np.asarray(receivers, dtype=np.int64)] = True
        fetch: Callable[[int], Sequence[Any]]
        if callable(payloads):
            fetch = payloads
        else:
            fetch = dict(zip(senders.tolist(), payloads)).__getitem__
        d = positions[:, None, :] - positions[None, :, :]
        in_range = d[..., 0] ** 2 + d[..., 1] ** 2 <= self.comm_range * self.comm_range
        tx_ok, rx_ok = self._airtime(int(tick), senders, sizes, in_range, listen)
        out: list[Delivery] = []
        fetched: dict[int, tuple[Any, ...]] = {}
        for a in sorted(senders.tolist()):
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
                rng = self.ref_rng(a, b)
                lost = rng.random() < self.loss[a, b]
                if tx_ok is not None and not tx_ok[a]:
                    self.counts["dropped_bandwidth"][a, b] += 1
                    continue
                if rx_ok is not None and not rx_ok[a, b]:
                    self.counts["dropped_channel"][a, b] += 1
                    continue
                if lost:
                    self.counts["dropped_loss"][a, b] += 1
                    continue
                items = fetched.get(a)
                if items is None:
                    items = fetched[a] = tuple(fetch(a))
                sigma = float(self.sigma[a, b])
                copies = tuple(self.ref_transmit(p, sigma, rng) for p in items)
                due = int(tick) + 1 + int(self.latency[a, b])
                delivery = Delivery(receiver=b, sender=a, sent_tick=int(tick), due_tick=due, payloads=copies)
                self._queue.setdefault(due, []).append(delivery)
                out.append(delivery)
                self.counts["delivered"][a, b] += 1
        return out


    def pop_due(self, tick: int) -> dict[int, list[Delivery]]:
        due = sorted(t for t in self._queue if t <= tick)
        grouped: dict[int, list[Delivery]] = {}
        for t in due:
            for dlv in self._queue.pop(t):
                grouped.setdefault(dlv.receiver, []).append(dlv)
        return {r: sorted(grouped[r], key=lambda x: (x.due_tick, x.sender, x.sent_tick)) for r in sorted(grouped)}


def _same_payload(x: Any, y: Any) -> bool:
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype
                and x.shape == y.shape and x.tobytes() == y.tobytes())
    return x is y


def _key(d: Delivery) -> tuple:
    return (d.sender, d.receiver, d.sent_tick, d.due_tick, len(d.payloads))


def _same_deliveries(got: list[Delivery], want: list[Delivery]) -> None:
    assert [_key(d) for d in got] == [_key(d) for d in want]
    for g, w in zip(got, want):
        assert all(_same_payload(x, y) for x, y in zip(g.payloads, w.payloads)), (_key(g), g.payloads, w.payloads)


def _random_faults(r: np.random.Generator, n: int) -> LinkFaults:
    def maybe(values: list) -> Any:
        return values[int(r.integers(len(values)))]

    links = [(a, b) for a in range(n) for b in range(n) if a != b]
    per = {}
    for i in r.permutation(len(links))[: int(r.integers(0, len(links) + 1))] if links else []:
        per[links[int(i)]] = LinkParams(loss=maybe([None, 0.0, 1.0, 0.5, float(r.random())]),
                                        latency_ticks=maybe([None, 0, 2]), noise_sigma=maybe([None, 0.0, 0.3]))
    down = frozenset(links[int(i)] for i in r.permutation(len(links))[: int(r.integers(0, 3))]) if links else frozenset()
    partition: tuple[frozenset[int], ...] = ()
    if n > 1 and r.random() < 0.25:
        cut = int(r.integers(1, n))
        partition = (frozenset(range(cut)),)
    return LinkFaults(loss=maybe([None, 0.0, 1.0, 0.2, float(r.random())]), latency_ticks=maybe([None, 0, 1, 3]),
                      noise_sigma=maybe([None, 0.0, 0.05]), bandwidth=maybe([None, None, float("inf"), 3000.0, 600.0]),
                      channel=maybe([None, None, float("inf"), 4000.0, 900.0]), down=down, partition=partition,
                      per_link=per)


def _payloads(r: np.random.Generator, sender: int) -> list[Any]:
    kinds = [
        lambda: np.full(int(r.integers(1, 6)), float(sender), dtype=np.float32),
        lambda: r.random(int(r.integers(1, 4))),
        lambda: np.arange(3, dtype=np.float16),
        lambda: np.arange(4, dtype=np.uint64),
        lambda: np.array([sender, -1], dtype=np.int8),
        lambda: bytes([sender]),
        lambda: f"m{sender}",
    ]
    return [kinds[int(i)]() for i in r.integers(0, len(kinds), size=int(r.integers(0, 4)))]


def _check_streams(fast: RadioModel, ref: ReferenceRadio) -> None:
    """Every link's generator where the reference's is (the fast one made and advanced on demand)."""
    for (a, b), rng in ref.ref_rngs.items():
        assert fast._link_rng(a, b).bit_generator.state == rng.bit_generator.state, (a, b)


def _schedule_both(fast: RadioModel, ref: ReferenceRadio, r: np.random.Generator, tick: int, pos: np.ndarray) -> None:
    """One random tick of traffic on both radios: the same deliveries, counters and callbacks."""
    n = fast.n
    senders = [int(s) for s in r.permutation(n)[: int(r.integers(0, n + 1))]]
    receivers = None if r.random() < 0.5 else [int(x) for x in r.permutation(n)[: int(r.integers(0, n + 1))]]
    msgs = {s: _payloads(r, s) for s in senders}
    sizes = [int(r.integers(0, 700)) for _ in senders]
    if r.random() < 0.5:
        calls: dict[str, list[int]] = {"fast": [], "ref": []}

        def cb(name: str) -> Callable[[int], list[Any]]:
            def fetch(s: int) -> list[Any]:
                calls[name].append(s)
                return msgs[s]
            return fetch

        got = fast.schedule(tick, senders, pos, cb("fast"), receivers=receivers, sizes=sizes)
        want = ref.schedule(tick, senders, pos, cb("ref"), receivers=receivers, sizes=sizes)
        assert calls["fast"] == sorted(set(calls["fast"]))  # at most once per sender
        assert sorted(calls["fast"]) == sorted(calls["ref"])
    else:
        got = fast.schedule(tick, senders, pos, [msgs[s] for s in senders], receivers=receivers, sizes=sizes)
        want = ref.schedule(tick, senders, pos, [msgs[s] for s in senders], receivers=receivers, sizes=sizes)
    _same_deliveries(got, want)
    for name in fast.counts:
        np.testing.assert_array_equal(fast.counts[name], ref.counts[name], err_msg=name)
    for d in got:  # the sender's float arrays are never handed out
        assert all(p is not q for p, q in zip(d.payloads, msgs[d.sender]) if isinstance(q, np.ndarray) and q.dtype.kind == "f")


@pytest.mark.parametrize("case", range(40))
def test_schedule_matches_the_link_by_link_reference(case: int) -> None:
    r = np.random.default_rng(1000 + case)
    n = int(r.integers(1, 8))
    cfg = RadioConfig(loss=[0.0, 0.0, 0.3, 1.0][case % 4], noise_sigma=[0.0, 0.0, 0.1][case % 3],
                      latency_ticks=int(r.integers(0, 3)), bandwidth=[None, 2000.0][case % 2 if case % 5 else 0],
                      channel=[None, 2500.0][(case // 2) % 2 if case % 7 else 0], airtime_burst_s=0.5)
    seed = np.random.SeedSequence(case) if case % 2 else np.random.SeedSequence(case).spawn(3)[2]
    dt = float(r.choice([0.1, 0.25]))
    args = (n, cfg, 30.0, seed)
    fast, ref = RadioModel(*args, dt=dt), ReferenceRadio(*args, dt=dt)
    box = float(r.choice([20.0, 40.0, 80.0]))
    pos = r.uniform(0.0, box, size=(n, 2))
    tick = int(r.integers(0, 5))
    for _ in range(60):
        if r.random() < 0.15:
            faults = _random_faults(r, n) if r.random() < 0.8 else LinkFaults()
            fast.set_faults(faults)
            ref.set_faults(faults)
        pos = pos + r.normal(0.0, 4.0, size=(n, 2))
        _schedule_both(fast, ref, r, tick, pos)
        if r.random() < 0.3:
            due_at = tick + int(r.integers(0, 4))
            got, want = fast.pop_due(due_at), ref.pop_due(due_at)
            assert list(got) == list(want)
            for receiver in got:
                _same_deliveries(got[receiver], want[receiver])
        if r.random() < 0.1:
            _check_streams(fast, ref)
        tick += int(r.choice([1, 1, 1, 2, 0, 5]))  # 0: the same tick again (late messages)
    assert fast.pending() == ref.pending()
    _check_streams(fast, ref)
    for (a, b) in ref.ref_rngs:  # and the very next values too
        assert fast._link_rng(a, b).random() == ref.ref_rng(a, b).random()


def test_noiseless_receivers_share_one_read_only_copy() -> None:
    pos = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    sent: list[Any] = [np.zeros(4, dtype=np.float32), b"x", np.arange(2, dtype=np.uint8)]
    radio = RadioModel(3, RadioConfig(), 25.0, np.random.SeedSequence(0))
    out = radio.schedule(0, [0, 1], pos, [sent, sent])
    by_sender: dict[int, list[Delivery]] = {}
    for d in out:
        by_sender.setdefault(d.sender, []).append(d)
    for ds in by_sender.values():
        first = ds[0].payloads
        assert first[0] is not sent[0] and not first[0].flags.writeable
        assert first[1] is sent[1] and first[2] is sent[2]
        assert all(d.payloads[0] is first[0] for d in ds)
        with pytest.raises(ValueError):
            first[0][...] = 1.0
    sent[0][0] = 5.0  # the sender reusing its buffer changes nothing on the air
    assert all(float(d.payloads[0][0]) == 0.0 for d in out)
    noisy = RadioModel(3, RadioConfig(noise_sigma=0.1), 25.0, np.random.SeedSequence(0))
    a, b = noisy.schedule(0, [0], pos, [sent])
    assert a.payloads[0] is not b.payloads[0] and a.payloads[0].flags.writeable


def test_deferred_draws_land_where_the_stream_puts_them() -> None:
    # loss 0 for 50 ticks (draws deferred), then 0.5: the drops equal those of a radio at 0.5
    # from the start that ignored its first 50 draws
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    lazy = RadioModel(2, RadioConfig(), 25.0, np.random.SeedSequence(7))
    for k in range(50):
        assert len(lazy.schedule(k, [0], line, [[b"x"]])) == 1
    lazy.set_faults(LinkFaults(loss=0.5))
    got = [len(lazy.schedule(k, [0], line, [[b"x"]])) for k in range(50, 150)]
    rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(0, 1)))
    rng.random(50)
    assert got == [int(not rng.random() < 0.5) for _ in range(100)]
