"""Fusion of paper Sec. 5: hand-computed cases, limits, temporal update, packed == reference."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from agents import bitmaps, fusion
from agents.fusion import fuse_packed, fuse_reference, intermediate_obstacle

P = bitmaps.pack


def one_cell(e_s, o_s, nbrs, real=None, beta=0.8, fo=False, fe=False):
    """Fuse a single cell for one robot; ``nbrs`` is a list of (E_k, O_k).  Returns the new
    (O_f, E_f) from both implementations after checking that they agree."""
    m = len(nbrs)
    so = np.array([[[o_s]]])
    se = np.array([[[e_s]]])
    f_o = np.array([[[fo]]])
    f_e = np.array([[[fe]]])
    ne = np.array([[[[e]] for e, _ in nbrs]])
    no = np.array([[[[o]] for _, o in nbrs]])
    real = np.ones((1, m), bool) if real is None else np.array([real])
    ro, re = fuse_reference(so, se, f_o, f_e, no, ne, real, beta)
    po, pe = fuse_packed(P(so), P(se), P(f_o), P(f_e), P(no), P(ne), real, beta)
    assert np.array_equal(P(ro), po) and np.array_equal(P(re), pe)
    return bool(ro[0, 0, 0]), bool(re[0, 0, 0])


def nbrs_of(n, c, m=3):
    """m neighbour slots: n explored (the first c of them saw an obstacle), the rest not."""
    return [(True, i < c) for i in range(n)] + [(False, False)] * (m - n)


# --------------------------------------------------------------------------- the four cases


def test_case1_nothing_known_keeps_old_fused():
    # E_s = 0, n = 0: O_hat = 0, E_hat = 0 -> the old fused cell is kept as it was
    assert one_cell(False, False, nbrs_of(0, 0), fo=True, fe=True) == (True, True)
    assert one_cell(False, False, nbrs_of(0, 0), fo=False, fe=False) == (False, False)
    # an own obstacle bit outside own exploration says nothing
    assert one_cell(False, True, nbrs_of(0, 0), fo=False, fe=False) == (False, False)


def test_case2_self_only():
    # E_s = 1, n = 0: O_hat = O_s, overriding the old fused value
    assert one_cell(True, True, nbrs_of(0, 0), fo=False) == (True, True)
    assert one_cell(True, False, nbrs_of(0, 0), fo=True) == (False, True)


@pytest.mark.parametrize(
    "n, c, expected",
    [
        (1, 1, True),  # 1/1
        (1, 0, False),  # 0/1
        (2, 1, True),  # 1/2 = 0.5: tie -> obstacle
        (3, 1, False),  # 1/3
        (3, 2, True),  # 2/3
    ],
)
def test_case3_neighbour_average(n, c, expected):
    # E_s = 0, n > 0: O_hat = c / n; own obstacle bit is ignored
    for o_s in (False, True):
        assert one_cell(False, o_s, nbrs_of(n, c), fo=not expected) == (expected, True)


@pytest.mark.parametrize(
    "n, o, c, value, expected",
    [
        # beta = 0.8, n = 1: W = 1, O_hat = (o + c) / 2
        (1, 1, 0, 0.5, True),
        (1, 0, 1, 0.5, True),
        (1, 0, 0, 0.0, False),
        # n = 2: W = 1.8, O_hat = (1.8 o + c) / 3.8
        (2, 1, 0, 1.8 / 3.8, False),  # 0.474: two free reports clear an own obstacle
        (2, 1, 1, 2.8 / 3.8, True),
        (2, 0, 1, 1 / 3.8, False),
        (2, 0, 2, 2 / 3.8, True),  # 0.526
        # n = 3: W = 2.6, O_hat = (2.6 o + c) / 5.6
        (3, 1, 0, 2.6 / 5.6, False),  # 0.464
        (3, 1, 1, 3.6 / 5.6, True),
        (3, 0, 2, 2 / 5.6, False),  # 0.357
        (3, 0, 3, 3 / 5.6, True),  # 0.536
    ],
)
def test_case4_trust_weighted(n, o, c, value, expected):
    got = intermediate_obstacle(np.array(True), np.array(bool(o)), np.array(float(n)), np.array(float(c)), 0.8)
    assert got == pytest.approx(value, abs=1e-12)
    assert one_cell(True, bool(o), nbrs_of(n, c), beta=0.8, fo=not expected) == (expected, True)


def test_beta_zero_is_one_vote_among_n_plus_one():
    # W = 1: O_hat = (o + c) / (1 + n)
    assert one_cell(True, True, nbrs_of(2, 0), beta=0.0) == (False, True)  # 1/3
    assert one_cell(True, False, nbrs_of(2, 1), beta=0.0) == (False, True)  # 1/3
    assert one_cell(True, True, nbrs_of(2, 1), beta=0.0) == (True, True)  # 2/3
    assert one_cell(True, False, nbrs_of(3, 2), beta=0.0) == (True, True)  # 2/4: tie
    assert one_cell(True, True, nbrs_of(3, 1), beta=0.0) == (True, True)  # 2/4: tie


@pytest.mark.parametrize("n", [1, 2, 3])
def test_beta_one_unanimity_and_ties(n):
    # W = n: O_hat = (n o + c) / 2n.  Free is overridden only by unanimity (a tie, which
    # the >= rule makes an obstacle); an own obstacle is never cleared (c = 0 is a tie too).
    assert one_cell(True, False, nbrs_of(n, n), beta=1.0) == (True, True)
    assert one_cell(True, False, nbrs_of(n, n - 1), beta=1.0) == (False, True)
    assert one_cell(True, True, nbrs_of(n, 0), beta=1.0) == (True, True)
    assert intermediate_obstacle(np.array(True), np.array(True), np.array(float(n)), np.array(0.0), 1.0) == 0.5


def test_threshold_tie_rule_is_shared():
    assert fusion.THRESHOLD == 0.5
    assert fusion.binarize(np.array([0.4999, 0.5, 0.5001])).tolist() == [False, True, True]
    table = fusion.obstacle_truth_table(1.0, 2)
    assert table[1, 1, 2, 0]  # 0.5 -> obstacle
    assert not table[1, 0, 2, 1]  # 0.25


def test_neighbour_obstacle_only_counts_where_it_explored():
    # decision (a): neighbour B reports an obstacle in a cell it did not explore
    nbrs = [(True, False), (False, True)]
    assert one_cell(True, False, nbrs, beta=0.8) == (False, True)  # n = 1, c = 0
    # case 3: B's stray obstacle bit does not vote either
    assert one_cell(False, False, [(True, False), (False, True), (False, True)]) == (False, True)


def test_virtual_neighbours_contribute_nothing():
    # a virtual neighbour with "explored obstacle" everywhere changes nothing
    assert one_cell(True, False, [(True, True), (True, False)], real=[False, True]) == (False, True)
    assert one_cell(False, False, [(True, True)] * 3, real=[False] * 3, fo=False, fe=False) == (False, False)
    rng = np.random.default_rng(3)
    so, se, fo, fe = (rng.random((2, 5, 70)) < 0.5 for _ in range(4))
    no, ne = (rng.random((2, 3, 5, 70)) < 0.5 for _ in range(2))
    real = np.array([[True, False, True], [False, False, False]])
    zeroed_o, zeroed_e = no.copy(), ne.copy()
    zeroed_o[~real] = False
    zeroed_e[~real] = False
    a = fuse_reference(so, se, fo, fe, no, ne, real, 0.8)
    b = fuse_reference(so, se, fo, fe, zeroed_o, zeroed_e, np.ones_like(real), 0.8)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


# --------------------------------------------------------------------------- temporal fusion


def test_temporal_update_properties():
    rng = np.random.default_rng(4)
    n, m, h, w = 3, 3, 6, 77
    so, se, fo, fe = (rng.random((n, h, w)) < 0.4 for _ in range(4))
    no, ne = (rng.random((n, m, h, w)) < 0.3 for _ in range(2))
    real = rng.random((n, m)) < 0.6
    new_o, new_e = fuse_reference(so, se, fo, fe, no, ne, real, 0.8)
    e_hat = se | (ne & real[:, :, None, None]).any(axis=1)
    assert np.array_equal(new_e, fe | e_hat)
    assert (new_e >= se).all() and (new_e >= fe).all()  # contains self, never shrinks
    assert np.array_equal(new_o[~e_hat], fo[~e_hat])  # old fused obstacles kept outside E_hat
    # inside E_hat where only the robot itself explored, its own obstacle bit wins
    only_self = se & ~(ne & real[:, :, None, None]).any(axis=1)
    assert np.array_equal(new_o[only_self], so[only_self])


def test_no_real_neighbour_fast_path():
    rng = np.random.default_rng(5)
    so, se, fo, fe = (rng.random((4, 3, 100)) < 0.5 for _ in range(4))
    no, ne = (rng.random((4, 3, 3, 100)) < 0.5 for _ in range(2))
    real = np.zeros((4, 3), bool)
    po, pe = fuse_packed(P(so), P(se), P(fo), P(fe), P(no), P(ne), real, 0.8)
    assert np.array_equal(po, P((so & se) | (fo & ~se)))
    assert np.array_equal(pe, P(fe | se))


# --------------------------------------------------------------------------- packed == reference


def _random_case(rng, n, m, h, w):
    p_obs = rng.random()
    so = rng.random((n, h, w)) < p_obs
    se = rng.random((n, h, w)) < rng.random()
    fo = rng.random((n, h, w)) < 0.5
    fe = rng.random((n, h, w)) < 0.5
    no = rng.random((n, m, h, w)) < p_obs
    ne = rng.random((n, m, h, w)) < rng.random()
    real = rng.random((n, m)) < 0.7
    real[0] = True
    if n > 1:
        real[-1] = False
    return so, se, fo, fe, no, ne, real


def _agree(case, beta, **kw):
    so, se, fo, fe, no, ne, real = case
    ro, re = fuse_reference(so, se, fo, fe, no, ne, real, beta)
    po, pe = fuse_packed(P(so), P(se), P(fo), P(fe), P(no), P(ne), real, beta, **kw)
    assert np.array_equal(po, P(ro)), "obstacle maps differ"
    assert np.array_equal(pe, P(re)), "exploration maps differ"


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("beta", [0.0, 0.25, 1 / 3, 0.5, 0.8, 1.0, 0.6180339887])
def test_packed_matches_reference_exhaustively(m, beta):
    """Every combination of own bits, old fused bits and neighbour (E_k, O_k) bits, one per
    cell, under every pattern of real/virtual neighbours (one pattern per robot)."""
    states = np.array(list(itertools.product([False, True], repeat=4 + 2 * m)), dtype=bool).T
    cells = states.shape[1]
    reals = np.array(list(itertools.product([False, True], repeat=m)), dtype=bool)
    n = reals.shape[0]
    grid = lambda row: np.broadcast_to(row, (n, 1, cells)).copy()  # noqa: E731
    so, se, fo, fe = (grid(states[i]) for i in range(4))
    ne = np.stack([grid(states[4 + k]) for k in range(m)], axis=1)
    no = np.stack([grid(states[4 + m + k]) for k in range(m)], axis=1)
    _agree((so, se, fo, fe, no, ne, reals), beta)


@pytest.mark.parametrize("seed", range(12))
def test_packed_matches_reference_random(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 6))
    w = int(rng.choice([1, 5, 63, 64, 65, 127, 130, 200]))
    h = int(rng.integers(1, 6))
    n = int(rng.integers(1, 5))
    beta = float(rng.choice([0.0, 1.0, 0.8, rng.random()]))
    _agree(_random_case(rng, n, m, h, w), beta)


def test_packed_blocks_and_in_place(monkeypatch):
    rng = np.random.default_rng(7)
    case = _random_case(rng, 7, 3, 9, 150)
    so, se, fo, fe, no, ne, real = case
    real[2:4] = False  # a whole block of lonely robots takes the fast path
    ref = fuse_reference(*case, 0.8)
    for block in (1, 3, 8, 27, 1 << 14):  # row chunks, several robots per block, one block
        monkeypatch.setattr(fusion, "_BLOCK_WORDS", block)
        fo_p, fe_p = P(fo), P(fe)
        res = fuse_packed(P(so), P(se), fo_p, fe_p, P(no), P(ne), real, 0.8, out=(fo_p, fe_p))
        assert res[0] is fo_p and res[1] is fe_p
        assert np.array_equal(fo_p, P(ref[0])) and np.array_equal(fe_p, P(ref[1]))


@pytest.mark.parametrize("m", [3, 4])
def test_packed_groups_by_real_count_in_place(monkeypatch, m):
    """Robots are fused with the program for their number of real neighbours: runs of lonely
    and of fully connected robots next to scattered partial ones (real slots anywhere), in
    place, with blocks of every size."""
    rng = np.random.default_rng(11 + m)
    n = 23
    case = _random_case(rng, n, m, 7, 130)
    so, se, fo, fe, no, ne, real = case
    real[:] = rng.random((n, m)) < 0.5
    real[0:3] = False
    real[3:7] = True
    real[12:14] = False
    real[20] = True
    ref = fuse_reference(*case, 0.5)
    for block in (1, 3, 8, 27, 100, 1 << 14):
        monkeypatch.setattr(fusion, "_BLOCK_WORDS", block)
        fo_p, fe_p = P(fo), P(fe)
        fuse_packed(P(so), P(se), fo_p, fe_p, P(no), P(ne), real, 0.5, out=(fo_p, fe_p))
        assert np.array_equal(fo_p, P(ref[0])) and np.array_equal(fe_p, P(ref[1]))
        fresh = fuse_packed(P(so), P(se), P(fo), P(fe), P(no), P(ne), real, 0.5)
        assert np.array_equal(fresh[0], P(ref[0])) and np.array_equal(fresh[1], P(ref[1]))


def test_packed_leaves_inputs_alone():
    rng = np.random.default_rng(8)
    packed = [P(a) for a in _random_case(rng, 3, 3, 4, 90)[:6]]
    copies = [a.copy() for a in packed]
    fuse_packed(*packed, np.ones((3, 3), bool), 0.5)
    assert all(np.array_equal(a, b) for a, b in zip(packed, copies))


# --------------------------------------------------------------------------- bad input


def _packed_args():
    rng = np.random.default_rng(9)
    so, se, fo, fe, no, ne, real = _random_case(rng, 2, 3, 3, 70)
    return [P(so), P(se), P(fo), P(fe), P(no), P(ne), real]


@pytest.mark.parametrize("beta", [-0.1, 1.0001, float("nan"), "high", None])
def test_bad_beta_rejected(beta):
    with pytest.raises(ValueError, match="beta"):
        fuse_packed(*_packed_args(), beta)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="beta"):
        fuse_reference(*_random_case(rng, 1, 1, 1, 3), beta)


def test_bad_shapes_and_dtypes_rejected():
    args = _packed_args()
    bad = list(args)
    bad[0] = args[0].astype(np.int64)
    with pytest.raises(ValueError, match="self_obs.*uint64"):
        fuse_packed(*bad, 0.8)
    bad = list(args)
    bad[3] = args[3][:, :2]
    with pytest.raises(ValueError, match="fused_exp"):
        fuse_packed(*bad, 0.8)
    bad = list(args)
    bad[4] = args[4][:, :, :2]
    with pytest.raises(ValueError, match="nbr_obs"):
        fuse_packed(*bad, 0.8)
    bad = list(args)
    bad[5] = args[5][:, :2]
    with pytest.raises(ValueError, match="nbr_exp"):
        fuse_packed(*bad, 0.8)
    bad = list(args)
    bad[6] = args[6].astype(np.int8)
    with pytest.raises(ValueError, match="nbr_real"):
        fuse_packed(*bad, 0.8)
    bad = list(args)
    bad[6] = args[6][:, :2]
    with pytest.raises(ValueError, match="nbr_real"):
        fuse_packed(*bad, 0.8)
    bad = list(args)
    bad[4], bad[5], bad[6] = args[4][:, :0], args[5][:, :0], args[6][:, :0]
    with pytest.raises(ValueError, match="M >= 1"):
        fuse_packed(*bad, 0.8)
    with pytest.raises(ValueError, match="bool"):
        fuse_reference(*args, 0.8)  # packed words are not bool maps


def test_bad_out_rejected():
    args = _packed_args()
    with pytest.raises(ValueError, match="out"):
        fuse_packed(*args, 0.8, out=(args[2], args[2]))
    with pytest.raises(ValueError, match="out"):
        fuse_packed(*args, 0.8, out=(args[0], args[3]))  # would overwrite self_obs
    with pytest.raises(ValueError, match="out"):
        fuse_packed(*args, 0.8, out=(args[2].astype(np.int64), args[3]))


# --------------------------------------------------------------------------- soft neighbours (decision (c))


def _soft_case(self_o: bool, probs: list[float], beta: float) -> bool:
    """Fused obstacle bit of one explored cell with neighbours' obstacle probabilities."""
    one = np.ones((1, 1, 1), bool)
    zero = np.zeros((1, 1, 1), bool)
    m = len(probs)
    p = np.asarray(probs, np.float32).reshape(1, m, 1, 1)
    o, e = fuse_reference(one if self_o else zero, one, zero, zero, p, np.ones((1, m, 1, 1), bool), np.ones((1, m), bool), beta)
    assert e.all()
    return bool(o.ravel()[0])


def test_soft_case4_by_hand_beta_decides():
    # own obstacle, two unsure neighbours at 0.1: O_hat = (W + 0.2) / (W + 2), W = beta + 1
    assert not _soft_case(True, [0.1, 0.1], 0.1)  # 1.3 / 3.1 = 0.419
    assert _soft_case(True, [0.1, 0.1], 0.9)  # 2.1 / 3.9 = 0.538
    # own free cell, two neighbours at 0.8: (0 + 1.6) / (W + 2)
    assert _soft_case(False, [0.8, 0.8], 0.1)  # 1.6 / 3.1 = 0.516
    assert not _soft_case(False, [0.8, 0.8], 0.9)  # 1.6 / 3.9 = 0.410
    # one neighbour: W = 1 whatever beta, the mean of the two beliefs decides
    for beta in (0.0, 0.5, 1.0):
        assert _soft_case(True, [0.2], beta) and not _soft_case(False, [0.9], beta) and _soft_case(False, [1.0], beta)


def test_soft_case3_mean_probability():
    zero = np.zeros((1, 1, 1), bool)
    p = np.array([0.3, 0.6, 0.65], np.float32).reshape(1, 3, 1, 1)
    ne = np.ones((1, 3, 1, 1), bool)
    o, e = fuse_reference(zero, zero, zero, zero, p, ne, np.ones((1, 3), bool), 0.8)
    assert e.all() and o.all()  # mean 0.5167 >= 0.5
    ne[0, 2] = False  # the 0.65 neighbour did not explore the cell: decision (a)
    o, _ = fuse_reference(zero, zero, zero, zero, p, ne, np.ones((1, 3), bool), 0.8)
    assert not o.any()  # mean of 0.3, 0.6 = 0.45


@pytest.mark.parametrize("beta", [0.0, 0.3, 0.8, 1.0])
def test_soft_with_binary_probabilities_equals_packed(beta):
    rng = np.random.default_rng(7)
    n, m, h, w = 5, 3, 11, 70
    se = rng.random((n, h, w)) < 0.6
    so = (rng.random((n, h, w)) < 0.3) & se
    fo, fe = rng.random((n, h, w)) < 0.3, rng.random((n, h, w)) < 0.5
    no, ne = rng.random((n, m, h, w)) < 0.3, rng.random((n, m, h, w)) < 0.5
    real = rng.random((n, m)) < 0.7
    real[0] = False
    P = bitmaps.pack
    a = fuse_packed(P(so), P(se), P(fo), P(fe), P(no), P(ne), real, beta)
    b = fusion.fuse_soft(P(so), P(se), P(fo), P(fe), no.astype(np.float32), P(ne), real, beta)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_soft_matches_reference_on_random_probabilities():
    rng = np.random.default_rng(8)
    n, m, h, w = 3, 3, 8, 40
    se = rng.random((n, h, w)) < 0.6
    so = (rng.random((n, h, w)) < 0.3) & se
    fo, fe = rng.random((n, h, w)) < 0.3, rng.random((n, h, w)) < 0.5
    prob, ne = rng.random((n, m, h, w)).astype(np.float32), rng.random((n, m, h, w)) < 0.5
    real = np.ones((n, m), bool)
    ref = fuse_reference(so, se, fo, fe, prob, ne, real, 0.7)
    P = bitmaps.pack
    got = fusion.fuse_soft(P(so), P(se), P(fo), P(fe), prob, P(ne), real, 0.7)
    assert np.array_equal(bitmaps.unpack(got[0], w), ref[0]) and np.array_equal(bitmaps.unpack(got[1], w), ref[1])
    # and the soft result is not simply the thresholded one somewhere (beta has room to act)
    hard = fuse_reference(so, se, fo, fe, prob >= 0.5, ne, real, 0.7)
    assert not np.array_equal(hard[0], ref[0])


def test_soft_rejects_bad_probabilities():
    one = np.ones((1, 1, 1), bool)
    for bad in (np.nan, -0.1, 1.5):
        p = np.full((1, 1, 1, 1), bad, np.float32)
        with pytest.raises(ValueError, match="probabilities"):
            fuse_reference(one, one, one, one, p, np.ones((1, 1, 1, 1), bool), np.ones((1, 1), bool), 0.5)
    P = bitmaps.pack
    with pytest.raises(ValueError, match="nbr_prob"):
        fusion.fuse_soft(P(one), P(one), P(one), P(one), np.ones((1, 2, 1, 1), np.float32),
                         P(np.ones((1, 1, 1, 1), bool)), np.ones((1, 1), bool), 0.5)
