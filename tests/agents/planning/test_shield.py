"""SafetyShield: a reckless navigator behind it keeps the world's and the paper's collision
rules; safe proposals pass bit for bit; one robot alone equals the same robot in a batch."""

from __future__ import annotations

import numpy as np
import pytest

from agents.planning.shield import SafetyShield, ShieldParams
from agents.types import PeerMemory
from sim.config import WorldConfig

from .sim_loop import drive, generated_spots, make_view, row_view
from .test_navigation import _paper_rule_hits, box

CFG = WorldConfig(size=96)


class Reckless:
    """Full acceleration straight at the target, walls and robots ignored; or, with a
    generator, random accelerations up to ``amax``."""

    def __init__(self, amax: float, rng: np.random.Generator | None = None) -> None:
        self.amax, self.rng = amax, rng

    def reset(self, ids, seed=0) -> None:
        pass

    def accelerate(self, view, targets, new_target):
        if self.rng is not None:
            return self.rng.uniform(-self.amax, self.amax, (view.n, 2)), np.zeros(view.n, bool)
        d = np.asarray(targets, float) - view.pos
        return self.amax * d / np.maximum(np.hypot(*d.T), 1e-9)[:, None], np.zeros(view.n, bool)


class Shielded:
    """A navigator whose accelerations pass a shield (what LearnedNavigator does)."""

    def __init__(self, nav, shield: SafetyShield) -> None:
        self.nav, self.shield = nav, shield

    def reset(self, ids, seed=0) -> None:
        self.nav.reset(ids, seed)
        self.shield.reset()

    def accelerate(self, view, targets, new_target):
        accel, stuck = self.nav.accelerate(view, targets, new_target)
        return self.shield.filter(view, accel)[0], stuck


class Pusher:
    """Full acceleration down and to the right, whatever the target (a policy that keeps
    pushing into the floor below it)."""

    def __init__(self, amax: float) -> None:
        self.amax = amax

    def reset(self, ids, seed=0) -> None:
        pass

    def accelerate(self, view, targets, new_target):
        return np.tile([self.amax / np.sqrt(2.0)] * 2, (view.n, 1)), np.zeros(view.n, bool)


class Dawdler:
    """Brakes to rest and stays there, whatever the target (a policy that dithers beside a
    wall: every command it gives is safe, so no veto ever moves it)."""

    def __init__(self, amax: float) -> None:
        self.amax = amax

    def reset(self, ids, seed=0) -> None:
        pass

    def accelerate(self, view, targets, new_target):
        brake = -view.vel / CFG.dt
        norm = np.maximum(np.hypot(*brake.T) / self.amax, 1.0)
        return brake / norm[:, None], np.zeros(view.n, bool)


class GoalShielded(Shielded):
    """A shielded navigator that also tells the shield where each robot is heading."""

    def accelerate(self, view, targets, new_target):
        accel, stuck = self.nav.accelerate(view, targets, new_target)
        return self.shield.filter(view, accel, goals=targets)[0], stuck


def _shield(cfg: WorldConfig = CFG) -> SafetyShield:
    return SafetyShield(ShieldParams.from_world(cfg))


def test_a_robot_driven_at_a_wall_is_stopped_before_either_collision_rule() -> None:
    g = box()
    g[:, 60:64] = True
    starts, goal = np.array([[20.5, 48.0]]), np.array([[85.5, 48.0]])
    raw = drive(g, starts, goal, Reckless(CFG.max_acceleration), 150, CFG)
    assert raw.obstacle_collisions > 0  # the test has teeth
    res = drive(g, starts, goal, Shielded(Reckless(CFG.max_acceleration), _shield()), 150, CFG)
    assert res.obstacle_collisions == 0 and _paper_rule_hits(res, g, CFG) == 0
    # It got as close as the rules allow, not stopped far away: within one tick + a brake.
    assert res.positions[-1, 0, 0] > 60 - CFG.collision_radius - 12.0


def test_two_robots_driven_head_on_do_not_collide() -> None:
    starts = np.array([[15.5, 48.0], [80.5, 48.0]])
    goals = starts[::-1].copy()
    raw = drive(box(), starts, goals, Reckless(CFG.max_acceleration), 200, CFG)
    assert raw.robot_collisions > 0
    res = drive(box(), starts, goals, Shielded(Reckless(CFG.max_acceleration), _shield()), 200, CFG)
    assert res.robot_collisions == 0 and res.obstacle_collisions == 0
    gap = np.hypot(*(res.positions[:, 0] - res.positions[:, 1]).T)
    assert gap.min() >= 2 * CFG.collision_radius


def test_random_accelerations_on_a_generated_map_never_collide() -> None:
    g, starts, _ = generated_spots(3, 6)
    cfg = WorldConfig(size=128)
    raw = drive(g, starts, starts, Reckless(cfg.max_acceleration, np.random.default_rng(0)), 300, cfg)
    assert raw.obstacle_collisions > 0
    nav = Shielded(Reckless(cfg.max_acceleration, np.random.default_rng(0)), _shield(cfg))
    res = drive(g, starts, starts, nav, 300, cfg)
    assert res.obstacle_collisions == 0 and res.robot_collisions == 0
    assert _paper_rule_hits(res, g, cfg) == 0
    assert nav.shield.checked == 300 * 6 and 0 < nav.shield.changed < nav.shield.checked


def test_a_safe_proposal_passes_bit_for_bit() -> None:
    g = box()
    obs = g[None].copy()
    view = make_view(0, np.array([[48.3, 47.9]]), np.array([[1.3, -0.7]]), obs, np.ones_like(obs), obs,
                     np.ones_like(obs), PeerMemory.empty(1, 1))
    accel = np.array([[0.123456789, -2.5]])
    out, replaced = _shield().filter(view, accel)
    assert not replaced[0] and np.array_equal(out, accel)


@pytest.mark.parametrize("tuning,make", [({}, Reckless), ({"goal_pull": 0.5, "slide_ticks": 50}, Reckless),
                                         ({"goal_pull": 0.5, "slide_ticks": 50, "stall_ticks": 20}, Dawdler)])
def test_one_robot_alone_equals_the_same_robot_in_a_batch(tuning, make) -> None:
    g = box()
    g[40:56, 40:56] = True
    starts = np.array([[15.5, 15.5], [80.5, 20.5], [20.5, 80.5]])
    goals = np.array([[80.5, 80.5], [15.5, 75.5], [78.5, 18.5]])
    params = ShieldParams.from_world(CFG, **tuning)
    res = drive(g, starts, goals, GoalShielded(make(CFG.max_acceleration), SafetyShield(params)), 120, CFG, record=True)
    for i in range(3):
        alone, nav = SafetyShield(params), make(CFG.max_acceleration)
        for tick, view in enumerate(res.views):
            one = row_view(view, i)
            raw, _ = nav.accelerate(one, goals[i:i + 1], np.array([False]))
            assert np.array_equal(alone.filter(one, raw, goals=goals[i:i + 1])[0][0], res.accel[tick, i])


def test_a_proposal_batch_of_the_wrong_size_is_refused() -> None:
    obs = box()[None]
    view = make_view(0, np.array([[48.0, 48.0]]), np.zeros((1, 2)), obs, obs, obs, obs, PeerMemory.empty(1, 1))
    with pytest.raises(ValueError, match="accel has 2 rows, the view 1"):
        _shield().filter(view, np.zeros((2, 2)))


@pytest.mark.parametrize("pull", [0.25, 0.5, 1.0])
def test_goal_pull_frees_a_robot_the_shield_holds_against_a_floor(pull) -> None:
    g = box()
    g[60:64, :] = True
    starts, goal = np.array([[15.5, 45.5]]), np.array([[80.5, 52.5]])
    held = drive(g, starts, goal, GoalShielded(Pusher(CFG.max_acceleration), _shield()), 300, CFG)
    stay = np.hypot(*(held.positions[-1, 0] - goal[0]))
    assert stay > 40.0 and np.hypot(*(held.positions[-1, 0] - held.positions[-50, 0])) < 1e-6  # the stall
    guard = SafetyShield(ShieldParams.from_world(CFG, goal_pull=pull))
    res = drive(g, starts, goal, GoalShielded(Pusher(CFG.max_acceleration), guard), 300, CFG)
    # The floor stops it 3 px + a tick of travel above the line y = 60, so 5 px from the goal.
    assert np.hypot(*(res.positions[:, 0] - goal[0]).T).min() < 6.0
    assert res.obstacle_collisions == 0 and _paper_rule_hits(res, g, CFG) == 0


def test_goal_pull_leaves_safe_proposals_and_a_pull_of_zero_alone() -> None:
    g = box()
    g[40:56, 40:56] = True
    starts = np.array([[15.5, 15.5], [80.5, 20.5], [20.5, 80.5]])
    goals = np.array([[80.5, 80.5], [15.5, 75.5], [78.5, 18.5]])
    plain = drive(g, starts, goals, Shielded(Reckless(CFG.max_acceleration), _shield()), 120, CFG, record=True)
    zero = drive(g, starts, goals, GoalShielded(Reckless(CFG.max_acceleration), _shield()), 120, CFG)
    assert np.array_equal(plain.accel, zero.accel)
    pulled = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5))
    raw = Reckless(CFG.max_acceleration)
    for view in plain.views:
        proposal, _ = raw.accelerate(view, goals, np.zeros(3, bool))
        out, replaced = pulled.filter(view, proposal, goals=goals)
        assert np.array_equal(out[~replaced], proposal[~replaced])


def test_goals_of_the_wrong_size_are_refused() -> None:
    obs = box()[None]
    view = make_view(0, np.array([[48.0, 48.0]]), np.zeros((1, 2)), obs, obs, obs, obs, PeerMemory.empty(1, 1))
    guard = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5))
    with pytest.raises(ValueError, match="goals has 2 rows, the view 1"):
        guard.filter(view, np.zeros((1, 2)), goals=np.zeros((2, 2)))  # even when nothing is replaced


def test_a_robot_held_at_a_wall_square_across_its_way_slides_around_it() -> None:
    """The goal straight behind a wall: the pull points into the wall too, so only a slide
    along it frees the robot; it then goes round the wall's end, colliding by neither rule."""
    g = box()
    g[20:76, 46:50] = True
    starts, goal = np.array([[20.5, 50.0]]), np.array([[75.5, 46.0]])
    pulled = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5))
    held = drive(g, starts, goal, GoalShielded(Reckless(CFG.max_acceleration), pulled), 600, CFG)
    assert held.positions[-1, 0, 0] < 46.0 and np.hypot(*(held.positions[-1, 0] - held.positions[-100, 0])) < 1e-6
    sliding = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5, slide_ticks=100))
    res = drive(g, starts, goal, GoalShielded(Reckless(CFG.max_acceleration), sliding), 600, CFG)
    assert np.hypot(*(res.positions[:, 0] - goal[0]).T).min() < 6.0  # round the wall, at the goal
    assert res.obstacle_collisions == 0 and _paper_rule_hits(res, g, CFG) == 0


def test_a_slide_that_runs_into_a_corner_turns_back() -> None:
    """The slide goes left of the goal first (+y here) into a closed pocket; held again at
    its corner, the robot slides back the other way and round the wall's far end."""
    g = box()
    g[10:76, 46:50] = True  # the wall across the way
    g[72:76, 20:50] = True  # closes the pocket below
    starts, goal = np.array([[30.5, 50.0]]), np.array([[75.5, 46.0]])
    sliding = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5, slide_ticks=100))
    res = drive(g, starts, goal, GoalShielded(Reckless(CFG.max_acceleration), sliding), 900, CFG)
    ys = res.positions[:, 0, 1]
    assert ys.max() > 60.0 and ys.min() < 10.0  # first down into the pocket, then up round the end
    assert np.hypot(*(res.positions[:, 0] - goal[0]).T).min() < 6.0
    assert res.obstacle_collisions == 0 and _paper_rule_hits(res, g, CFG) == 0


_SEEN = """\
.........................
........................#
.......................##
..................######.
.................######..
...............#######...
..............#######....
...............#####.....
................###......
####.....................
###......................
#........................"""
"""Fused obstacles around a robot (the centre of row 12 of the 25 x 25 window, here row 9)
that a held-out navigation world left at rest for good: its goal lies beyond the obstacle to
the upper right, its policy pushes down and to the right."""


def test_the_goal_pull_never_turns_a_moving_command_into_a_standstill() -> None:
    g = box()
    for k, line in enumerate(_SEEN.splitlines()):
        g[39 + k, 36:61] = np.array([ch == "#" for ch in line])
    pos = np.array([[48.96, 48.04]])
    obs = g[None]
    view = make_view(0, pos, np.zeros((1, 2)), obs, obs, obs, obs, PeerMemory.empty(1, 1))
    proposal = CFG.max_acceleration * np.array([[0.514, 0.459]])
    plain, replaced = _shield().filter(view, proposal)
    assert replaced[0] and np.hypot(*plain[0]) > 1.0  # slowed, but it moves
    pulled = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5, slide_ticks=100))
    out, _ = pulled.filter(view, proposal, goals=pos + [21.5, -37.5])
    assert np.array_equal(out, plain)  # the pulled search found only "stay": the plain command stands


def test_a_robot_too_close_to_slide_either_way_takes_a_free_heading() -> None:
    """A state from a held-out world: a robot 2 px from an obstacle corner on its way may only
    move away from it, so neither slide is free; it takes the first free heading of the fan
    instead of waiting there for good, and that command passes the check unchanged."""
    g = box()
    g[46:48, 44:46] = True
    pos, goal = np.array([[48.017, 48.013]]), np.array([[37.46, 42.51]])
    obs = g[None]
    view = make_view(0, pos, np.zeros((1, 2)), obs, obs, obs, obs, PeerMemory.empty(1, 1))
    proposal = CFG.max_acceleration * np.array([[-0.405, -0.287]])
    sliding = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5, slide_ticks=100))
    out, replaced = sliding.filter(view, proposal, goals=goal)
    v = out[0] * CFG.dt
    assert replaced[0] and np.hypot(*v) > 0.1
    again, changed = _shield().filter(view, out)
    assert not changed[0] and np.array_equal(again, out)
    res = drive(g, pos, goal, GoalShielded(Reckless(CFG.max_acceleration), sliding), 300, CFG)
    assert np.hypot(*(res.positions[:, 0] - goal[0]).T).min() < 6.0
    assert res.obstacle_collisions == 0 and _paper_rule_hits(res, g, CFG) == 0


def test_a_robot_dithering_at_rest_is_steered_to_its_goal_after_stall_ticks() -> None:
    """A policy that keeps a robot at rest beside a wall gives only safe commands, so the veto
    never moves it; the stall rule pulls it toward its goal, round the wall's end, colliding by
    neither rule, and leaves it to the policy once at the goal."""
    g = box()
    g[30:70, 50:54] = True
    starts, goal = np.array([[46.0, 50.0]]), np.array([[70.5, 20.5]])
    veto = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5, slide_ticks=100))
    held = drive(g, starts, goal, GoalShielded(Dawdler(CFG.max_acceleration), veto), 400, CFG)
    assert np.abs(held.positions - starts).max() < 1e-9
    guard = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5, slide_ticks=100, stall_ticks=30))
    res = drive(g, starts, goal, GoalShielded(Dawdler(CFG.max_acceleration), guard), 1200, CFG)
    dist = np.hypot(*(res.positions[:, 0] - goal[0]).T)
    assert dist.min() < 6.0 and dist[:29].max() - dist[:29].min() < 1e-9  # the first 30 ticks are the policy's
    assert res.obstacle_collisions == 0 and _paper_rule_hits(res, g, CFG) == 0
    assert 0 < guard.rescued < guard.checked
    assert np.hypot(*(res.positions[-1, 0] - res.positions[-100, 0])) < 1e-6  # at the goal, no more pulls


def test_the_stall_rule_needs_goals_and_a_pull() -> None:
    """Without goals (or with no pull) there is nothing to steer toward: no rescue."""
    g = box()
    starts, goal = np.array([[46.0, 50.0]]), np.array([[70.5, 20.5]])
    guard = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.0, stall_ticks=10))
    res = drive(g, starts, goal, GoalShielded(Dawdler(CFG.max_acceleration), guard), 100, CFG)
    assert np.abs(res.positions - starts).max() < 1e-9 and guard.rescued == 0
    guard = SafetyShield(ShieldParams.from_world(CFG, goal_pull=0.5, stall_ticks=10))
    res = drive(g, starts, goal, Shielded(Dawdler(CFG.max_acceleration), guard), 100, CFG)
    assert np.abs(res.positions - starts).max() < 1e-9 and guard.rescued == 0
