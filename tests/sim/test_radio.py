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
    assert radio._link_rng(0, 1).random() == expect


def test_validation():
    radio = model()
    with pytest.raises(ValueError):
        radio.schedule(0, [4], LINE, [payload(0)])
    with pytest.raises(ValueError):
        radio.schedule(0, [0, 0], LINE, [payload(0), payload(0)])
    with pytest.raises(ValueError):
        radio.schedule(0, [0, 1], LINE, [payload(0)])
    assert isinstance(model().schedule(0, [0], LINE, [payload(0)])[0], Delivery)


# -- airtime ------------------------------------------------------------------------------------

CLOSE = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [5.0, 5.0]])  # everyone hears everyone (range 25)


def test_airtime_off_draws_nothing_more_and_changes_nothing():
    """Limits so large that everything fits must give the very deliveries (and noise) of no
    limit: the airtime path adds no draw; and with limits off, sizes are not needed."""
    def run(cfg, sizes):
        r = model(cfg, seed=4)
        out = []
        for k in range(60):
            ds = r.schedule(k, [0, 1, 2, 3], CLOSE, lambda s: payload(s), sizes=sizes)
            out.append([(d.sender, d.receiver, d.due_tick, d.payloads[0].tobytes()) for d in ds])
        return out, r.totals()

    base = RadioConfig(loss=0.3, noise_sigma=0.2, latency_ticks=1)
    ref, ref_totals = run(base, None)
    huge, huge_totals = run(RadioConfig(loss=0.3, noise_sigma=0.2, latency_ticks=1, bandwidth=1e12, channel=1e12),
                            [100, 100, 100, 100])
    assert huge == ref and huge_totals == ref_totals
    assert ref_totals["dropped_bandwidth"] == ref_totals["dropped_channel"] == 0
    assert ref_totals["sent"] == sum(ref_totals[k] for k in COUNTERS[1:])


def test_bandwidth_is_a_token_bucket_per_transmitter():
    # 1000 B/s, dt 0.1 s: 100 B per tick, bucket 1000 B deep (1 s), full at the start
    r = RadioModel(4, RadioConfig(bandwidth=1000.0), 25.0, np.random.SeedSequence(0), dt=0.1)
    sent_by_0 = []
    for k in range(30):
        out = r.schedule(k, [0, 1], CLOSE, lambda s: payload(s), sizes=[400, 50])
        sent_by_0.append(any(d.sender == 0 for d in out))
        assert sum(d.sender == 1 for d in out) == 3  # 50 B/tick fits a 100 B/tick budget: always
    # robot 0: 1000 -> 600 -> (+100) 300 -> (+100) 0, then +100 per tick: one 400 B message every 4 ticks
    assert [k for k, sent in enumerate(sent_by_0) if sent] == [0, 1, 2, 6, 10, 14, 18, 22, 26]
    c = r.counts
    assert c["dropped_bandwidth"][0].sum() == 3 * (30 - sum(sent_by_0))  # each of its links counts
    assert c["dropped_bandwidth"][1].sum() == 0
    t = r.totals()
    assert t["sent"] == sum(t[k] for k in COUNTERS[1:])


def test_message_larger_than_the_bucket_never_fits():
    r = RadioModel(4, RadioConfig(bandwidth=1000.0, airtime_burst_s=0.5), 25.0, np.random.SeedSequence(0))
    for k in range(20):
        assert r.schedule(k, [2], CLOSE, [payload(2)], sizes=[501]) == []
    assert r.totals()["dropped_bandwidth"] == 20 * 3


def test_channel_is_shared_by_the_transmitters_in_range_of_a_receiver():
    # receiver capacity 1000 B/s = 100 B per tick, 100 B deep (burst 0.1 s): one 60 B message per tick
    r = RadioModel(4, RadioConfig(channel=1000.0, airtime_burst_s=0.1), 25.0, np.random.SeedSequence(0), dt=0.1)
    pos = np.array([[0.0, 0.0], [10.0, 0.0], [-10.0, 0.0], [200.0, 0.0]])  # 3 hears nobody, nobody hears 3
    heard = {a: 0 for a in range(3)}
    for k in range(30):
        out = r.schedule(k, [0, 1, 2, 3], pos, lambda s: payload(s), sizes=[60, 60, 60, 60])
        at0 = [d.sender for d in out if d.receiver == 0]
        assert len(at0) == 1  # 100 B per tick: one of the two 60 B messages
        for d in out:
            heard[d.sender] += d.receiver == 0
    assert heard[1] == heard[2] == 15  # the rotation shares the channel fairly
    assert r.totals()["dropped_channel"] == 30 * 3  # one drop at each of robots 0, 1 and 2 per tick
    # robot 3 sends too but is out of range: it takes nobody's channel (range is counted first)
    assert r.counts["dropped_channel"][3].sum() == 0 and r.counts["dropped_range"][3].sum() == 30 * 3


def test_airtime_needs_sizes_and_checks_limits():
    r = RadioModel(2, RadioConfig(bandwidth=1000.0), 25.0, np.random.SeedSequence(0))
    with pytest.raises(ValueError, match="sizes"):
        r.schedule(0, [0], LINE[:2], [payload(0)])
    with pytest.raises(ValueError, match="sizes"):
        r.schedule(0, [0], LINE[:2], [payload(0)], sizes=[1, 2])
    with pytest.raises(ValueError, match="bandwidth"):
        r.set_faults(LinkFaults(bandwidth=0.0))
    with pytest.raises(ValueError, match="channel"):
        model(RadioConfig(channel=-5.0))


def test_airtime_set_by_faults_switches_on_full_and_off():
    r = model(n=4)
    assert not r.airtime_on
    r.set_faults(LinkFaults(bandwidth=1000.0))  # full: 1000 -> 550 -> (+100) 200 -> (+100) 300 < 450
    got = [len(r.schedule(k, [0], CLOSE, [payload(0)], sizes=[450])) for k in range(3)]
    assert got == [3, 3, 0]
    r.set_faults(LinkFaults(bandwidth=float("inf")))  # unlimited, whatever the config says
    assert not r.airtime_on and len(r.schedule(3, [0], CLOSE, [payload(0)])) == 3
    cfg_on = model(RadioConfig(bandwidth=10.0), n=4)
    cfg_on.set_faults(LinkFaults(bandwidth=float("inf")))
    assert not cfg_on.airtime_on
    cfg_on.clear_faults()
    assert cfg_on.bandwidth == 10.0
