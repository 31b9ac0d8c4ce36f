"""The robots' minds: self maps from sensing, Algorithm 2 over deliveries, fusion, no ground truth."""

import numpy as np
import pytest

from agents import bitmaps
from agents.codec import LosslessCodec
from agents.mind import Minds
from agents.types import SensorPatches
from sim.config import MindConfig
from sim.sensing import sense

SHAPE = (40, 70)


def _grid():
    g = np.zeros(SHAPE, dtype=bool)
    g[10:14, 20:50] = True
    return g


def _minds(n=2, team=3, trust=0.8):
    return Minds(list(range(n)), team, SHAPE, MindConfig(trust=trust), LosslessCodec())


def _patches(pos, radius=6.0):
    return SensorPatches(*sense(_grid(), np.asarray(pos, float), radius))


def _message(minds, i, tick, pos, target=(0.0, 0.0)):
    return minds.share(tick, np.asarray([pos] * minds.n, float), np.zeros((minds.n, 2)), np.asarray([target] * minds.n, float))[i]


def test_sense_writes_exactly_the_sensed_cells():
    m = _minds(1, 1)
    pos = np.array([[30.5, 12.5]])
    p = _patches(pos)
    m.sense(p)
    from sim.sensing import sensed_mask

    seen = sensed_mask(_grid(), pos, 6.0)[0]
    assert np.array_equal(bitmaps.unpack(m.self_exp[0], SHAPE[1]), seen)
    assert np.array_equal(bitmaps.unpack(m.self_obs[0], SHAPE[1]), seen & _grid())


def test_explored_never_decreases_and_fused_contains_self():
    m = _minds(1, 1)
    prev = np.zeros(SHAPE, dtype=bool)
    for k, x in enumerate(np.linspace(8, 60, 12)):
        pos = np.array([[x, 25.0]])
        m.sense(_patches(pos))
        m.integrate(k, pos, [[]])
        se = bitmaps.unpack(m.self_exp[0], SHAPE[1])
        fe = bitmaps.unpack(m.fused_exp[0], SHAPE[1])
        assert (se | prev == se).all(), "self exploration shrank"
        assert (fe | se == fe).all(), "fused exploration misses self exploration"
        prev = se


def test_deliveries_are_fused_and_remembered():
    # Robot 1 explored the left; robot 0 hears it and its fused map gains that region.
    other = _minds(3, 3)
    other.sense(_patches([[10.0, 30.0], [60.0, 30.0], [35.0, 5.0]]))
    msg = _message(other, 1, tick=4, pos=(60.0, 30.0), target=(65.0, 35.0))
    me = Minds([0], 3, SHAPE, MindConfig(), LosslessCodec())
    pos = np.array([[10.0, 30.0]])
    me.sense(_patches(pos))
    nb = me.integrate(5, pos, [[msg]])
    assert nb.ids[0].tolist() == [1, -1, -1]  # one real neighbour, two virtual
    fused = bitmaps.unpack(me.fused_exp[0], SHAPE[1])
    theirs = bitmaps.unpack(other.self_exp[1], SHAPE[1])
    assert (fused & theirs == theirs).all()
    assert me.peers.last_tick[0].tolist() == [-1, 4, -1]
    assert me.peers.target[0, 1].tolist() == [65.0, 35.0]


def test_bad_messages_are_dropped_counted_and_never_reach_the_maps():
    me = _minds(1, 3)
    pos = np.array([[10.0, 30.0]])
    me.sense(_patches(pos))
    before = me.fused_exp.copy()
    other = _minds(3, 3)
    other.sense(_patches([[60.0, 30.0]] * 3))
    good = _message(other, 2, 0, (60.0, 30.0))
    from dataclasses import replace

    bad = [
        replace(good, sender=7),
        replace(good, sender=0),
        replace(good, sender=1, obstacles=b"garbage"),
        replace(good, sender=1, position=np.array([np.nan, 1.0])),
        replace(good, sender=1, velocity=np.array([1.0, -np.inf])),
        replace(good, sender=1, target=[1.0, float("nan")]),  # not an array: the general check
        replace(good, sender=1, target=np.array([1.0, 2.0, 3.0])),
        replace(good, sender=1, codec="latent"),
    ]
    nb = me.integrate(1, pos, [bad])
    assert not nb.real.any()
    assert sum(me.rejected.values()) == len(bad)
    assert set(me.rejected) == {"bad_sender", "own_message", "bad_payload", "bad_state", "wrong_codec"}
    # Only the robot's own sensing is in the fused maps.
    assert np.array_equal(me.fused_exp, np.bitwise_or(before, me.self_exp))


def test_state_dict_round_trip_and_mismatch():
    m = _minds(2, 3)
    m.sense(_patches([[10.0, 10.0], [50.0, 30.0]]))
    m.integrate(0, np.array([[10.0, 10.0], [50.0, 30.0]]), [[], []])
    st = m.state_dict()
    n2 = _minds(2, 3)
    n2.load_state_dict(st)
    assert all(np.array_equal(st[k], n2.state_dict()[k]) for k in st)
    with pytest.raises(ValueError, match="robots"):
        Minds([1, 2], 3, SHAPE, MindConfig(), LosslessCodec()).load_state_dict(st)


def test_bad_ids_rejected():
    with pytest.raises(ValueError, match="outside"):
        Minds([3], 3, SHAPE, MindConfig(), LosslessCodec())
    with pytest.raises(ValueError, match="at least one"):
        Minds([], 3, SHAPE, MindConfig(), LosslessCodec())


def test_duplicates_keep_the_newest_and_peer_memory_never_goes_back():
    from dataclasses import replace

    team = 5
    others = _minds(team, team)
    spots = [(12.0, 30.0), (20.0, 30.0), (30.0, 30.0), (40.0, 30.0), (50.0, 30.0)]
    others.sense(_patches(spots))
    msgs = {s: _message(others, s, 6, spots[s], target=(s, 2.0 * s)) for s in range(1, team)}
    newer = replace(msgs[2], tick=7, position=np.array([19.0, 30.5]))
    twin = replace(msgs[3], target=np.array([9.0, 9.0]))      # same sender and tick: the later delivery wins
    stale = replace(msgs[4], tick=2, position=np.array([1.0, 1.0]))
    rows = [[msgs[3], newer, msgs[2], twin, msgs[1]], [stale]]
    me = _minds(2, team)
    pos = np.array([[18.0, 30.0], [48.0, 30.0]])
    me.sense(_patches(pos))
    me.peers.last_tick[1, 4] = 5                              # row 1 heard robot 4 at tick 5 already
    me.peers.position[1, 4] = (47.0, 29.0)
    nb = me.integrate(8, pos, rows)
    assert nb.ids[0].tolist() == [2, 1, 3]                    # nearest first, from the kept copies
    assert nb.position[0, 0].tolist() == [19.0, 30.5]
    assert me.peers.last_tick[0].tolist() == [-1, 6, 7, 6, -1]
    assert me.peers.target[0, 3].tolist() == [9.0, 9.0]
    assert me.peers.last_tick[1, 4] == 5 and me.peers.position[1, 4].tolist() == [47.0, 29.0]
    # each row alone gives the same choice and memory as the batch
    for i in range(2):
        alone = _minds(1, team)
        alone.ids[0] = i
        alone.sense(_patches(pos[i:i + 1]))
        if i == 1:
            alone.peers.last_tick[0, 4], alone.peers.position[0, 4] = 5, (47.0, 29.0)
        got = alone.integrate(8, pos[i:i + 1], [rows[i]])
        assert np.array_equal(got.ids[0], nb.ids[i]) and np.array_equal(got.position[0], nb.position[i])
        assert np.array_equal(alone.peers.last_tick[0], me.peers.last_tick[i])
        assert np.array_equal(alone.fused_exp[0], me.fused_exp[i]) and np.array_equal(alone.fused_obs[0], me.fused_obs[i])
