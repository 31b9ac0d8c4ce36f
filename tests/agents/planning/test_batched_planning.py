"""The batched planning code gives bit for bit what it gave robot by robot.

Two promises are held here: (1) a robot planned alone (the distributed runtime, a batch of
one) gets exactly the accelerations and targets it gets in a batch of many (the embedded
runtime); (2) the batched navigator, the planner's lazy search and the packed grids give
exactly what the code before them gave (kept in :mod:`.reference`), piece by piece on
random inputs and end to end on the views of a real embedded team.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents import bitmaps
from agents.codec import LosslessCodec
from agents.planning import avoidance, costfield, grid, local, path
from agents.planning.controller import make_controller
from agents.planning.navigation import NavParams, PathNavigator
from agents.planning.utility import unexplored_fraction, unexplored_fraction_packed
from agents.team import EmbeddedTeam
from agents.types import MindView
from sim.config import EpisodeConfig, WorldConfig, get_preset
from sim.mapgen import generate_map
from sim.spawn import SpawnConfig

from .reference import avoidance as ref_avoidance
from .reference import controller as ref_controller
from .reference import grid as ref_grid
from .reference import local as ref_local
from .reference import navigation as ref_navigation
from .reference import path as ref_path
from .sim_loop import drive, generated_spots, run_loop

CFG = WorldConfig(size=128)


def _fresh(view: MindView) -> MindView:
    """The same view with an empty derived-data cache (so two controllers share nothing)."""
    return dataclasses.replace(view, _cache={})


PRESET = get_preset("small").with_overrides(world={"size": 192, "clearing_radius": 20})


def _team_views(n: int, ticks: int, seed: int = 5) -> list[MindView]:
    """The views an embedded team's controller saw, tick by tick (real fusion and radio)."""
    preset = PRESET
    world = generate_map(preset.world.size, 0.3, np.random.default_rng(seed), clearing_radius=20)
    ctl = make_controller("utility", preset.world, preset.episode)
    team = EmbeddedTeam(world, preset, n, ctl, LosslessCodec(), seed=seed, spawn=SpawnConfig("anywhere"))
    views: list[MindView] = []
    act = ctl.act

    def record(view: MindView):
        views.append(_fresh(view))
        return act(view)

    ctl.act = record
    for _ in range(ticks):
        team.step()
    return views


@pytest.fixture(scope="module")
def team_views() -> list[MindView]:
    return _team_views(16, 90)


# ---------------------------------------------------------------------- end to end


def test_a_batch_of_robots_equals_each_robot_alone(team_views) -> None:
    batch = make_controller("utility", PRESET.world, PRESET.episode)
    n = team_views[0].n
    batch.reset(np.arange(n), 5)
    out = [batch.act(_fresh(v)) for v in team_views]
    assert batch.choices > 2 * n and batch.navigator.plans > n  # targets and paths were renewed
    plans = 0
    for i in range(n):
        alone = make_controller("utility", PRESET.world, PRESET.episode)
        alone.reset(np.array([i]), 5)
        for view, (acc, tgt) in zip(team_views, out):
            a, t = alone.act(view.subset(np.array([i])))
            assert np.array_equal(a[0], acc[i]) and np.array_equal(t[0], tgt[i]), (view.tick, i)
        plans += alone.navigator.plans
    assert plans == batch.navigator.plans


def test_controller_equals_the_reference_on_an_embedded_team(team_views) -> None:
    new = make_controller("utility", PRESET.world, PRESET.episode)
    old = ref_controller.make_controller("utility", PRESET.world, PRESET.episode)
    n = team_views[0].n
    new.reset(np.arange(n), 5)
    old.reset(np.arange(n), 5)
    for view in team_views:
        a, t = new.act(_fresh(view))
        b, u = old.act(_fresh(view))
        assert np.array_equal(a, b) and np.array_equal(t, u), view.tick
    assert new.choices == old.choices and new.navigator.plans == old.navigator.plans


@pytest.mark.parametrize("name,shared", [("utility", True), ("utility", False), ("frontier", True)])
def test_controller_equals_the_reference_in_closed_loop(name: str, shared: bool) -> None:
    g, starts, _ = generated_spots(11, 8)
    old = ref_controller.make_controller(name, CFG, EpisodeConfig())
    old.reset(np.arange(8), 0)
    seen = []

    def check(view, accel, targets) -> None:
        b, u = old.act(_fresh(view))
        assert np.array_equal(accel, b) and np.array_equal(targets, u), view.tick
        seen.append(view.tick)

    # The view handed to the controller under test is checked against the reference on a copy.
    run_loop(g, starts, make_controller(name, CFG, EpisodeConfig()), 150, CFG, shared=shared, on_tick=check)
    assert len(seen) == 150


def test_navigator_equals_the_reference_while_the_map_is_revealed() -> None:
    g, spots, _ = generated_spots(4, 12)
    starts, targets = spots[:6], spots[6:]
    res = drive(g, starts, targets, PathNavigator(NavParams.from_world(CFG)), 160, CFG, known=False, record=True)
    old = ref_navigation.PathNavigator(ref_navigation.NavParams.from_world(CFG))
    old.reset(np.arange(6), 0)
    for tick, view in enumerate(res.views):
        acc, stuck = old.accelerate(_fresh(view), targets, np.full(6, tick == 0))
        assert np.array_equal(acc, res.accel[tick]) and np.array_equal(stuck, res.stuck[tick]), tick


def test_points_ahead_equal_the_reference() -> None:
    g, spots, rng = generated_spots(8, 10)
    starts, targets = spots[:5], spots[5:]
    res = drive(g, starts, targets, PathNavigator(NavParams.from_world(CFG)), 60, CFG, known=False, record=True)
    new = PathNavigator(NavParams.from_world(CFG, paper_rule=True))
    old = ref_navigation.PathNavigator(ref_navigation.NavParams.from_world(CFG, paper_rule=True))
    new.reset(np.arange(5), 0)
    old.reset(np.arange(5), 0)
    for view in res.views:
        ahead = float(rng.uniform(0.0, 40.0))
        assert np.array_equal(new.points_ahead(_fresh(view), targets, ahead), old.points_ahead(_fresh(view), targets, ahead))
        for i in range(5):
            a, b = new.path_of(i), old.path_of(i)
            assert (a is None and b is None) or np.array_equal(a, b)


# ---------------------------------------------------------------------- pieces


def _random_polyline(rng: np.random.Generator) -> path.Polyline:
    k = int(rng.integers(1, 9))
    if rng.random() < 0.3:  # axis-aligned steps: exact zeros everywhere
        steps = rng.integers(-4, 5, (k, 2)) * np.array([[1, 0]] if rng.random() < 0.5 else [[0, 1]])
        vert = np.cumsum(steps.astype(np.float64), axis=0) + 20.0
        vert = vert[np.r_[True, np.any(np.diff(vert, axis=0) != 0, axis=1)]]
    else:
        vert = rng.uniform(0.0, 60.0, (k, 2))
    return path.Polyline(vert, 10.0, 2.5, 1.0)


def test_polyline_table_equals_each_polyline() -> None:
    rng = np.random.default_rng(0)
    table = path.PolylineTable()
    lines = [_random_polyline(rng) for _ in range(40)]
    for r, line in enumerate(lines):
        table.set(r, line)
    rows = np.arange(len(lines))
    for _ in range(25):
        pos = rng.uniform(-5.0, 65.0, (len(lines), 2))
        pos[::5] = [line.vertices[-1] for line in lines[::5]]  # exactly on a vertex
        dist = table.advance(rows, pos)
        s = np.concatenate([rng.uniform(-5.0, 80.0, (len(lines), 5)), np.array([[ln.s, ln.length, *ln.arc[:1]] for ln in lines])], axis=1)
        pts = table.points_at(rows, s)
        lim = table.speed_limit(rows, 3.0, 22.0, 3.0, 1.5)
        for r, line in enumerate(lines):
            assert dist[r] == line.advance(pos[r]), r
            assert table.seg[r] == line.seg and table.s[r] == line.s
            assert np.array_equal(pts[r], line.points_at(s[r]))
            assert lim[r] == line.speed_limit(3.0, 22.0, 3.0, 1.5)
    sub = rows[::3]
    assert np.array_equal(table.points_at(sub, s[sub]), pts[sub])  # a row does not depend on the others
    table.set(3, None)
    assert table.path(3) is None and np.array_equal(table.path(4), lines[4].vertices)


def test_clearance_windows_equal_the_reference_cache() -> None:
    rng = np.random.default_rng(1)
    n, size = 7, 150
    maps = np.zeros((n, size, size), dtype=bool)
    pos = rng.uniform(0.0, size, (n, 2))
    pos[0] = [1.5, 148.5]  # at the map's corner: windows reach outside
    new = local.ClearanceCache(26, 10)
    old = ref_local.ClearanceCache(26, 10)
    for tick in range(120):
        # Obstacles appear near and far; robots drift, sometimes jump past the reuse distance.
        for i in range(n):
            r, c = rng.integers(0, size, 2) if rng.random() < 0.5 else np.floor(pos[i, ::-1] + rng.normal(0, 15, 2)).astype(int)
            maps[i, np.clip(r, 0, size - 1), np.clip(c, 0, size - 1)] = True
        pos = np.clip(pos + rng.normal(0.0, 1.5, (n, 2)) + (rng.random((n, 1)) < 0.05) * 30.0, 0.0, size - 1e-9)
        packed = bitmaps.pack(maps)
        ids = np.arange(n) if tick % 7 else rng.permutation(n)  # any batch order
        batch = new.batch(ids, packed[ids], (size, size), pos[ids])
        want = ref_local.BatchClearance([old.get(int(i), packed[i], (size, size), pos[i]) for i in ids])
        assert np.array_equal(batch.dist[batch.rows], want.dist), tick
        assert np.array_equal(batch.origin, want.origin) and np.array_equal(batch.empty, want.empty)
        q = pos[ids][:, None, :] + rng.uniform(-40.0, 40.0, (n, 30, 2))
        assert np.array_equal(batch.at(q), want.at(q))
        assert np.array_equal(batch.away(pos[ids]), want.away(pos[ids]))
        sub = np.array([n - 1, 0, 2])
        assert np.array_equal(batch.select(sub).at(q[sub]), want.select(sub).at(q[sub]))


@pytest.mark.parametrize("seed", range(4))
def test_plan_grids_equal_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    params = [grid.GridParams(), grid.GridParams(scale=1), grid.GridParams(scale=2, near_band=0.0),
              grid.GridParams(collision_radius=1.0, safety_margin=0.5, scale=2), grid.GridParams(scale=3)]
    for t in range(30):
        h, w = (512, 512) if t == 0 else (int(rng.integers(1, 200)), int(rng.choice([63, 64, 65, 129, int(rng.integers(1, 200))])))
        obs = rng.random((h, w)) < rng.random() * 0.08
        packed = bitmaps.pack(obs)
        for p in params:
            want = ref_grid.build_plan_grid(obs, ref_grid.GridParams(**dataclasses.asdict(p)))
            for got in (grid.build_plan_grid(obs, p), grid.build_plan_grid_packed(packed, (h, w), p)):
                assert got.scale == want.scale and got.shape == want.shape
                assert np.array_equal(got.blocked, want.blocked) and np.array_equal(got.cost, want.cost)
                box = (0, h // (2 * got.scale) + 1, 1, w // got.scale)
                assert np.array_equal(got.cost_in(box), want.cost[box[0] : box[1], box[2] : box[3]])
        offsets = grid.block_offsets(float(rng.uniform(0.5, 6.0)), int(rng.integers(1, 4)))
        for fill in (False, True):
            assert np.array_equal(grid.dilate(obs, offsets, fill), ref_grid.dilate(obs, offsets, fill))


def test_a_search_that_stops_at_its_ends_keeps_the_full_search_costs_and_paths() -> None:
    rng = np.random.default_rng(2)
    early = 0
    for _ in range(20):
        obs = rng.random((120, 120)) < 0.03
        g = grid.build_plan_grid(obs, grid.GridParams(scale=1))
        start = rng.uniform(20.0, 100.0, 2)
        window = (5, 115, 3, 110)
        full = ref_grid.CostField(ref_grid.build_plan_grid(obs, ref_grid.GridParams(scale=1)), start, window=window)
        if not full.ok:
            continue
        reach = np.argwhere(np.isfinite(full.cum))
        assert np.array_equal(costfield.reachable_blocks(g, full.start_block, window), np.isfinite(full.cum))
        ends = np.unique(reach[rng.choice(len(reach), 6)], axis=0)
        part = costfield.CostField(g, start, ends, find_all_ends=True, window=window, max_nodes=100000)
        done = np.isfinite(part.cum)
        assert np.array_equal(part.cum[done], full.cum[done])
        early += int(done.sum() < np.isfinite(full.cum).sum())
        for e in ends:
            assert np.array_equal(part.path_to(e), full.path_to(e))
    assert early >= 10


def test_a_bounded_search_that_ran_dry_is_not_bounded() -> None:
    obs = np.zeros((60, 60), dtype=bool)
    obs[:, 30] = True
    g = grid.build_plan_grid(obs, grid.GridParams(scale=1))
    left = costfield.CostField(g, np.array([10.5, 10.5]), max_nodes=2000)  # ~25 x 60 blocks reachable
    assert left.bounded is False and np.isfinite(left.cum).sum() < 2000
    cut = costfield.CostField(g, np.array([10.5, 10.5]), max_nodes=500)
    assert cut.bounded is True and np.isfinite(cut.cum).sum() <= 500


def test_packed_unexplored_fraction_and_extent_equal_the_boolean_ones() -> None:
    rng = np.random.default_rng(3)
    for t in range(200):
        h, w = int(rng.integers(1, 160)), int(rng.integers(1, 160))
        exp = rng.random((h, w)) < rng.random()
        targets = np.stack([rng.uniform(-8, w + 8, 25), rng.uniform(-8, h + 8, 25)], axis=1)
        radius = float(rng.choice([0.0, 2.0, 17.3, 30.0, 90.0]))
        got = unexplored_fraction_packed(bitmaps.pack(exp), (h, w), targets, radius)
        assert np.array_equal(got, unexplored_fraction(exp, targets, radius)), t
        exp[:, : int(rng.integers(0, w + 1))] = False
        rows, cols = grid.explored_extent_packed(bitmaps.pack(exp), w)
        assert np.array_equal(rows, np.flatnonzero(exp.any(axis=1))) and np.array_equal(cols, np.flatnonzero(exp.any(axis=0)))


def test_velocity_selection_equals_the_reference() -> None:
    rng = np.random.default_rng(4)
    p = avoidance.AvoidParams()
    for t in range(30):
        n, m = int(rng.integers(1, 12)), int(rng.integers(1, 8))
        maps = rng.random((n, 90, 90)) < 0.04
        pos = rng.uniform(20.0, 70.0, (n, 2))
        vel = rng.uniform(-7.0, 7.0, (n, 2))
        v_des = rng.uniform(-10.0, 10.0, (n, 2))
        v_des[::4] = 0.0
        wins = [local.LocalClearance(bitmaps.pack(maps[i]), (90, 90), pos[i], 36) for i in range(n)]
        valid = rng.random((n, m)) < 0.6
        near = np.where(valid[..., None], pos[:, None, :] + rng.normal(0, 12, (n, m, 2)), 1e9)
        moving = np.where(valid[..., None], rng.uniform(-10, 10, (n, m, 2)), 0.0)
        others = avoidance.Others(near, moving, valid, valid & (rng.random((n, m)) < 0.5))
        q = dataclasses.replace(p, paper_rule=bool(t % 2))
        got = avoidance.select_velocities(pos, vel, v_des, local.BatchClearance(wins), others, q)
        want = ref_avoidance.select_velocities(pos, vel, v_des, ref_local.BatchClearance(wins),
                                               ref_avoidance.Others(others.pos, others.vel, others.valid, others.gives_way),
                                               ref_avoidance.AvoidParams(**dataclasses.asdict(q)))
        assert np.array_equal(got, want), t


def test_shortcut_paths_equal_the_reference() -> None:
    rng = np.random.default_rng(5)
    checked = 0
    for t in range(120):
        scale = int(rng.choice([1, 2, 3, 4]))
        obs = rng.random((120, 120)) < 0.02
        g = grid.build_plan_grid(obs, grid.GridParams(scale=scale))
        field = costfield.CostField(g, rng.uniform(10.0, 110.0, 2))
        reached = np.argwhere(np.isfinite(field.cum))
        if not field.ok or reached.size == 0:
            continue
        route = field.path_to(reached[rng.integers(len(reached))])
        if t % 3 == 0:
            route = route + rng.normal(0.0, 0.3, route.shape)
        want = ref_path.shortcut_path(route, ref_grid.build_plan_grid(obs, ref_grid.GridParams(scale=scale)))
        assert np.array_equal(path.shortcut_path(route, g), want), t
        checked += int(len(route) > 2)
    assert checked > 50
