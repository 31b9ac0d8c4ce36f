"""Minds.load_state_dict as a checkpoint restore: exact round trip, and a state that does not
fit is refused in one line with the minds left exactly as they were."""

import numpy as np
import pytest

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


def _minds(ids=(0, 1), team=3):
    return Minds(list(ids), team, SHAPE, MindConfig(), LosslessCodec())


def _explored(ids=(0, 1), team=3):
    m = _minds(ids, team)
    pos = np.array([[10.0, 10.0], [50.0, 30.0]])[: len(ids)]
    m.sense(SensorPatches(*sense(_grid(), pos, 6.0)))
    m.integrate(0, pos, [[] for _ in ids])
    m.peers.last_tick[:, 2] = 7
    m.peers.position[:, 2] = (3.0, 4.0)
    return m


def _same(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


def test_round_trip_is_exact_and_a_copy():
    st = _explored().state_dict()
    m = _minds()
    m.load_state_dict(st)
    assert _same(m.state_dict(), st)
    st["self_exp"][:] = 0  # the minds hold copies, not the caller's arrays
    assert m.self_exp.any()


@pytest.mark.parametrize("change,match", [
    (lambda st: st.pop("fused_exp"), "lacks fused_exp"),
    (lambda st: st.__setitem__("self_obs", st["self_obs"][:, :-1]), "self_obs has shape"),
    (lambda st: st.__setitem__("fused_obs", st["fused_obs"].astype(np.int64)), "fused_obs has dtype"),
    (lambda st: st.__setitem__("peer_position", st["peer_position"][:, :2]), "peer_position has shape"),
    (lambda st: st["peer_target"].__setitem__((0, 1, 0), np.nan), "non-finite"),
    (lambda st: st.__setitem__("ids", np.array([1, 2])), "robots"),
])
def test_a_state_that_does_not_fit_is_refused_and_nothing_changes(change, match):
    m = _explored()
    before = m.state_dict()
    bad = _explored().state_dict()
    bad["self_exp"][:] = 0  # would be visible if anything were loaded
    change(bad)
    with pytest.raises(ValueError, match=match):
        m.load_state_dict(bad)
    assert _same(m.state_dict(), before)


def test_a_state_of_another_team_size_is_refused():
    st = _explored(team=3).state_dict()
    with pytest.raises(ValueError, match="peer_last_tick has shape"):
        _minds(team=4).load_state_dict(st)
