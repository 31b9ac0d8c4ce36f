"""Algorithm 2: communicating neighbours with virtual agents at the opposite corner."""

from __future__ import annotations

import numpy as np
import pytest

from agents.neighbours import choose_neighbours, opposite_corner

SHAPE = (512, 512)


def choose(own_pos, own_id, cands, M=3, shape=SHAPE, comm_range=None):
    """One robot; ``cands`` is a list of (id, (x, y)); velocity = id, target = pos + 1."""
    k = len(cands)
    ids = np.array([[c[0] for c in cands]], dtype=np.int64).reshape(1, k)
    pos = np.array([[c[1] for c in cands]], dtype=np.float64).reshape(1, k, 2)
    vel = np.repeat(ids[..., None].astype(float), 2, axis=-1)
    return choose_neighbours(
        np.array([own_pos], float), np.array([own_id]), ids, pos, vel, pos + 1.0, M, shape, comm_range
    )


def test_m_zero_gives_m_virtual_agents():
    for cands in ([], [(-1, (0, 0)), (-1, (5, 5))]):
        ns = choose((10.0, 20.0), 0, cands, M=3)
        assert ns.ids.tolist() == [[-1, -1, -1]]
        assert not ns.real.any()
        assert np.array_equal(ns.position[0], np.full((3, 2), 511.0))
        assert np.array_equal(ns.target[0], np.full((3, 2), 511.0))
        assert np.array_equal(ns.velocity[0], np.zeros((3, 2)))


def test_m_below_M_nearest_then_virtual():
    ns = choose((400.0, 100.0), 7, [(2, (420.0, 100.0)), (-1, (0, 0)), (5, (401.0, 101.0))], M=4)
    assert ns.ids.tolist() == [[5, 2, -1, -1]]
    assert ns.real.tolist() == [[True, True, False, False]]
    assert ns.position[0, 0].tolist() == [401.0, 101.0]
    assert ns.velocity[0, 1].tolist() == [2.0, 2.0]
    assert ns.target[0, 1].tolist() == [421.0, 101.0]
    # x >= W/2, y < H/2 -> corner (0, H - 1)
    assert ns.position[0, 2:].tolist() == [[0.0, 511.0]] * 2
    assert ns.target[0, 3].tolist() == [0.0, 511.0]
    assert ns.velocity[0, 2:].tolist() == [[0.0, 0.0]] * 2


def test_m_at_least_M_takes_M_nearest():
    cands = [(i, (100.0 + d, 100.0)) for i, d in zip([4, 1, 9, 3, 6, 8], [9.0, 2.0, 7.0, 1.0, 30.0, 3.0])]
    ns = choose((100.0, 100.0), 0, cands, M=3)
    assert ns.ids.tolist() == [[3, 1, 8]]
    assert ns.real.all()
    ns = choose((100.0, 100.0), 0, cands[:3], M=3)  # m == M
    assert ns.ids.tolist() == [[1, 9, 4]]


def test_ties_broken_by_lower_id_whatever_the_slot_order():
    pts = [(8, (13.0, 14.0)), (3, (10.0, 15.0)), (5, (15.0, 10.0)), (1, (5.0, 10.0))]  # all at 5 px
    for perm in ([0, 1, 2, 3], [3, 2, 1, 0], [2, 0, 3, 1]):
        ns = choose((10.0, 10.0), 0, [pts[i] for i in perm], M=3)
        assert ns.ids.tolist() == [[1, 3, 5]]


def test_self_excluded():
    ns = choose((50.0, 50.0), 4, [(4, (50.0, 50.0)), (2, (60.0, 50.0))], M=2)
    assert ns.ids.tolist() == [[2, -1]]


def test_comm_range_filters_inclusively():
    cands = [(1, (10.0, 0.0)), (2, (10.0, 10.0)), (3, (0.0, 30.0))]
    ns = choose((0.0, 0.0), 0, cands, M=3, comm_range=np.hypot(10.0, 10.0))
    assert ns.ids.tolist() == [[1, 2, -1]]
    ns = choose((0.0, 0.0), 0, cands, M=3, comm_range=0.0)
    assert ns.ids.tolist() == [[-1, -1, -1]]


@pytest.mark.parametrize(
    "pos, corner",
    [
        ((10.0, 10.0), (199.0, 99.0)),  # top left -> bottom right
        ((150.0, 10.0), (0.0, 99.0)),  # top right -> bottom left
        ((10.0, 80.0), (199.0, 0.0)),  # bottom left -> top right
        ((150.0, 80.0), (0.0, 0.0)),  # bottom right -> top left
        ((100.0, 10.0), (0.0, 99.0)),  # x == W/2 counts as the right half
        ((10.0, 50.0), (199.0, 0.0)),  # y == H/2 counts as the bottom half
        ((99.999, 49.999), (199.0, 99.0)),
    ],
)
def test_quadrant_corners(pos, corner):
    shape = (100, 200)  # H, W
    assert opposite_corner(np.array([pos]), shape).tolist() == [list(corner)]
    ns = choose(pos, 0, [], M=2, shape=shape)
    assert ns.position[0].tolist() == [list(corner)] * 2
    assert ns.target[0].tolist() == [list(corner)] * 2


def test_opposite_corner_any_leading_shape():
    pos = np.zeros((2, 3, 2))
    assert opposite_corner(pos, SHAPE).shape == (2, 3, 2)


def _oracle(own_pos, own_id, ids, pos, vel, tgt, M, shape, comm_range):
    """Per-robot Python version of Algorithm 2 for cross-checking."""
    found = []
    for k in range(len(ids)):
        if ids[k] < 0 or ids[k] == own_id:
            continue
        d = float(np.hypot(*(pos[k] - own_pos)))
        if comm_range is not None and d > comm_range:
            continue
        found.append((d, int(ids[k]), k))
    found.sort()
    corner = opposite_corner(own_pos, shape)
    rows = [(i, pos[k], vel[k], tgt[k]) for _, i, k in found[:M]]
    rows += [(-1, corner, np.zeros(2), corner)] * (M - len(rows))
    return rows


@pytest.mark.parametrize("seed", range(6))
def test_batch_matches_per_robot_oracle(seed):
    rng = np.random.default_rng(seed)
    n, k, M = 6, int(rng.integers(0, 8)), int(rng.integers(1, 6))
    shape = (int(rng.integers(20, 60)), int(rng.integers(20, 60)))
    own_pos = rng.integers(0, 20, (n, 2)).astype(float)  # integer grid: plenty of ties
    own_ids = np.arange(n) * 2
    cand_ids = np.stack([rng.permutation(20)[:k] for _ in range(n)]).reshape(n, k)
    cand_ids[rng.random((n, k)) < 0.3] = -1
    cand_pos = rng.integers(0, 20, (n, k, 2)).astype(float)
    cand_vel = rng.normal(size=(n, k, 2))
    cand_tgt = rng.random((n, k, 2)) * 20
    comm_range = None if seed % 2 else 8.0
    ns = choose_neighbours(own_pos, own_ids, cand_ids, cand_pos, cand_vel, cand_tgt, M, shape, comm_range)
    assert ns.ids.shape == (n, M) and ns.ids.dtype == np.int64
    assert ns.position.shape == ns.velocity.shape == ns.target.shape == (n, M, 2)
    for i in range(n):
        cand = (cand_ids[i], cand_pos[i], cand_vel[i], cand_tgt[i])
        rows = _oracle(own_pos[i], own_ids[i], *cand, M, shape, comm_range)
        assert ns.ids[i].tolist() == [r[0] for r in rows]
        assert np.array_equal(ns.position[i], np.array([r[1] for r in rows]))
        assert np.array_equal(ns.velocity[i], np.array([r[2] for r in rows]))
        assert np.array_equal(ns.target[i], np.array([r[3] for r in rows]))
        real = ns.real[i]
        assert not (real[1:] & ~real[:-1]).any()  # real ones first


def test_bad_input_rejected():
    z = np.zeros((1, 2, 2))
    ids = np.array([[1, 2]])
    with pytest.raises(ValueError, match="M"):
        choose_neighbours(np.zeros((1, 2)), np.array([0]), ids, z, z, z, 0, SHAPE)
    with pytest.raises(ValueError, match="twice"):
        choose_neighbours(np.zeros((1, 2)), np.array([0]), np.array([[1, 1]]), z, z, z, 3, SHAPE)
    with pytest.raises(ValueError, match="cand_pos"):
        choose_neighbours(np.zeros((1, 2)), np.array([0]), ids, z[:, :1], z, z, 3, SHAPE)
    with pytest.raises(ValueError, match="cand_ids"):
        choose_neighbours(np.zeros((1, 2)), np.array([0]), ids.astype(float), z, z, z, 3, SHAPE)
    with pytest.raises(ValueError, match="own_ids"):
        choose_neighbours(np.zeros((1, 2)), np.array([0, 1]), ids, z, z, z, 3, SHAPE)
    with pytest.raises(ValueError, match="shape"):
        choose_neighbours(np.zeros((1, 2)), np.array([0]), ids, z, z, z, 3, (0, 5))
    with pytest.raises(ValueError, match="comm_range"):
        choose_neighbours(np.zeros((1, 2)), np.array([0]), ids, z, z, z, 3, SHAPE, comm_range=-1.0)
    with pytest.raises(ValueError, match="finite"):
        choose_neighbours(np.full((1, 2), np.nan), np.array([0]), ids, z, z, z, 3, SHAPE)


def test_virtual_neighbours_equals_choose_with_no_candidates():
    from agents.neighbours import choose_neighbours, virtual_neighbours

    rng = np.random.default_rng(7)
    pos = rng.uniform(0, 90, size=(6, 2))
    empty = np.full((6, 2), -1)
    ref = choose_neighbours(pos, np.arange(6), empty, np.zeros((6, 2, 2)), np.zeros((6, 2, 2)), np.zeros((6, 2, 2)), 3, (80, 90))
    fast = virtual_neighbours(pos, 3, (80, 90))
    for name in ("ids", "position", "velocity", "target"):
        a, b = getattr(ref, name), getattr(fast, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
