import numpy as np
import pytest

from sim.config import RadioConfig
from sim.radio import COUNTERS, Delivery, LinkFaults, LinkParams, RadioModel

LINE = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [100.0, 0.0]])  # robot 3 out of range


def model(cfg=None, n=4, seed=0, rng_range=25.0):
    return RadioModel(n, cfg or RadioConfig(), rng_range, np.random.SeedSequence(seed))


def payload(i):
    return [np.full(3, float(i), dtype=np.float32), bytes([i])]


def test_range_and_ordering():
    radio = model()
    out = radio.schedule(5, [2, 0, 1, 3], LINE, lambda s: payload(s))
    pairs = [(d.sender, d.receiver) for d in out]
    assert pairs == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
    assert all(d.due_tick == 6 and d.sent_tick == 5 for d in out)
    t = radio.totals()
    assert t["sent"] == 12 and t["delivered"] == 6 and t["dropped_range"] == 6
    assert t["sent"] == sum(t[k] for k in COUNTERS[1:])
    assert radio.counts["dropped_range"][3].tolist() == [1, 1, 1, 0]
    # range is inclusive (distance exactly 20 px with range 20)
    r20 = model(rng_range=20.0)
    assert any(d.sender == 0 and d.receiver == 2 for d in r20.schedule(0, [0], LINE, [payload(0)]))


def test_pop_due_groups_per_receiver():
    radio = model(RadioConfig(latency_ticks=2))
    radio.schedule(0, [0, 1, 2], LINE, [payload(0), payload(1), payload(2)])
    assert radio.pop_due(2) == {} and radio.pending() == 6  # due at 0 + 1 + 2
    due = radio.pop_due(3)
    assert sorted(due) == [0, 1, 2]
    assert [d.sender for d in due[0]] == [1, 2] and [d.sender for d in due[2]] == [0, 1]
    assert all(d.due_tick == 3 for ds in due.values() for d in ds)
    assert radio.pending() == 0 and radio.pop_due(10) == {}


def test_latency_override_per_link():
    radio = model()
    radio.set_faults(LinkFaults(latency_ticks=1, per_link={(0, 1): LinkParams(latency_ticks=4)}))
    out = {(d.sender, d.receiver): d.due_tick for d in radio.schedule(10, [0], LINE, [payload(0)])}
    assert out == {(0, 1): 15, (0, 2): 12}


def test_loss_exact_and_statistical():
    one = model(RadioConfig(loss=1.0))
    for k in range(50):
        assert one.schedule(k, [0, 1], LINE, [payload(0), payload(1)]) == []
    assert one.totals()["dropped_loss"] == 200
    zero = model(RadioConfig(loss=0.0))
    for k in range(50):
        assert len(zero.schedule(k, [0, 1], LINE, [payload(0), payload(1)])) == 4
    half = model(RadioConfig(loss=0.3), n=2, seed=3)
    for k in range(4000):
        half.schedule(k, [0], LINE[:2], [payload(0)])
    rate = half.totals()["dropped_loss"] / 4000
    assert abs(rate - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 4000)


def test_noise_only_on_float_payloads_and_only_when_asked():
    p = [np.zeros(1000, dtype=np.float32), np.zeros(4, dtype=np.uint64), b"\x00\x01", "label"]
    clean = model().schedule(0, [0], LINE, [p])
    for d in clean:
        np.testing.assert_array_equal(d.payloads[0], p[0])
        assert d.payloads[0] is not p[0]  # float payloads are copied
        assert d.payloads[1] is p[1] and d.payloads[2] is p[2] and d.payloads[3] == "label"
    noisy = model(RadioConfig(noise_sigma=0.5)).schedule(0, [0], LINE, [p])
    a, b = noisy[0].payloads[0], noisy[1].payloads[0]
    assert a.dtype == np.float32 and a.shape == (1000,)
    assert abs(a.std() - 0.5) < 0.05 and abs(a.mean()) < 0.06
    assert not np.array_equal(a, b)  # independent noise per link
    assert noisy[0].payloads[1] is p[1] and noisy[0].payloads[2] == b"\x00\x01"
    np.testing.assert_array_equal(p[0], 0.0)  # the sender's buffer is untouched


def test_noise_draws_do_not_happen_without_noise():
    # sigma = 0 on link (0, 1): its loss draws must be the same whether or not the payload
    # holds float vectors (no hidden draws).
    def drops(p):
        r = model(RadioConfig(loss=0.5), n=2, seed=9)
        return [len(r.schedule(k, [0], LINE[:2], [p])) for k in range(200)]

    assert drops([np.zeros(50)]) == drops([b"x"])


def test_documented_draw_order_reproduces_exactly():
    # loss draw first, noise only for delivered copies, float payloads in order, bytes skipped
    cfg = RadioConfig(loss=0.5, noise_sigma=0.1)
    radio = model(cfg, n=2, seed=9)
    p = [np.ones(5, dtype=np.float32), b"xy", np.zeros(3)]
    ss = np.random.SeedSequence(9)
    rng = np.random.default_rng(np.random.SeedSequence(ss.entropy, spawn_key=(0, 1)))
    for k in range(100):
        out = radio.schedule(k, [0], LINE[:2], [p])
        if rng.random() < 0.5:
            assert out == []
            continue
        n1 = rng.normal(0.0, 0.1, size=5)
        n2 = rng.normal(0.0, 0.1, size=3)
        (d,) = out
        np.testing.assert_array_equal(d.payloads[0], (np.ones(5) + n1).astype(np.float32))
        assert d.payloads[1] == b"xy"
        np.testing.assert_array_equal(d.payloads[2], n2)


def test_partitions_and_down_links():
    radio = model()
    radio.set_faults(LinkFaults(partition=(frozenset({0}), frozenset({1, 2}))))
    pairs = {(d.sender, d.receiver) for d in radio.schedule(0, [0, 1, 2], LINE, lambda s: payload(s))}
    assert pairs == {(1, 2), (2, 1)}
    assert radio.totals()["dropped_fault"] == 4 + 3  # 4 across groups, 3 links to robot 3 ({3} rest group)
    radio.set_faults(LinkFaults(down=frozenset({(0, 1)})))
    pairs = {(d.sender, d.receiver) for d in radio.schedule(1, [0, 1], LINE, lambda s: payload(s))}
    assert pairs == {(0, 2), (1, 0), (1, 2)}
    radio.clear_faults()
    assert len(radio.schedule(2, [0, 1], LINE, lambda s: payload(s))) == 4
    with pytest.raises(ValueError):
        radio.set_faults(LinkFaults(down=frozenset({(0, 0)})))
    with pytest.raises(ValueError):
        radio.set_faults(LinkFaults(loss=1.5))
    with pytest.raises(ValueError):
        radio.set_faults(LinkFaults(partition=(frozenset({0, 1}), frozenset({1}))))


def test_callback_called_once_and_only_if_delivered():
    calls = []

    def cb(s):
        calls.append(s)
        return payload(s)

    radio = model()
    radio.schedule(0, [0, 3], LINE, cb)
    assert calls == [0]  # robot 3 reaches nobody


def _link_pattern(radio, sender, receiver, ticks, traffic):
    got = []
    for k in range(ticks):
        out = radio.schedule(k, traffic(k), LINE, lambda s: payload(s))
        got.append(any(d.sender == sender and d.receiver == receiver for d in out))
    return got


def test_per_link_determinism():
    cfg = RadioConfig(loss=0.5, noise_sigma=0.01)
    a = _link_pattern(model(cfg, seed=4), 0, 1, 100, lambda k: [0, 1, 2])
    b = _link_pattern(model(cfg, seed=4), 0, 1, 100, lambda k: [0, 1, 2])
    c = _link_pattern(model(cfg, seed=5), 0, 1, 100, lambda k: [0, 1, 2])
    assert a == b and a != c
    # Cut link (0, 2) (and silence robot 2) half the time: (0, 1)'s draws do not change.
    r = model(cfg, seed=4)
    got = []
    for k in range(100):
        r.set_faults(LinkFaults(down=frozenset({(0, 2)})) if k % 2 else LinkFaults())
        out = r.schedule(k, [0, 1] if k % 3 else [0, 1, 2], LINE, lambda s: payload(s))
        got.append(any(d.sender == 0 and d.receiver == 1 for d in out))
    assert got == a


def test_same_seed_same_noise_and_streams_match_spawn():
    cfg = RadioConfig(noise_sigma=0.2)
    x = model(cfg, seed=11).schedule(0, [0], LINE, [payload(0)])
    y = model(cfg, seed=11).schedule(0, [0], LINE, [payload(0)])
    for dx, dy in zip(x, y):
        np.testing.assert_array_equal(dx.payloads[0], dy.payloads[0])
    # The documented equivalence with SeedSequence.spawn on fresh sequences.
    ss = np.random.SeedSequence(11)
    expect = np.random.default_rng(ss.spawn(1)[0].spawn(2)[1]).random()
    radio = model(RadioConfig(), seed=11)
    assert radio._rngs[0][1].random() == expect


def test_validation():
    radio = model()
    with pytest.raises(ValueError):
        radio.schedule(0, [4], LINE, [payload(0)])
    with pytest.raises(ValueError):
        radio.schedule(0, [0, 0], LINE, [payload(0), payload(0)])
    with pytest.raises(ValueError):
        radio.schedule(0, [0, 1], LINE, [payload(0)])
    assert isinstance(model().schedule(0, [0], LINE, [payload(0)])[0], Delivery)
