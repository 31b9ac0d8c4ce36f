"""The braking-safety term: distance field, per-robot context, and the penalty's promise that
an action it does not charge for leaves the robot a way to stop clear of the paper's rule."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from policies import rewards
from policies.sac.safety import ContextRecorder, SafetyLossConfig, braking_penalty, distance_field, safety_context
from sim import kinematics
from sim.config import get_preset

WORLD = get_preset("small").world


def _ctx(pos, vel, field, cfg):
    return {k: torch.as_tensor(v) for k, v in safety_context(np.asarray(pos, float), np.asarray(vel, float), field, cfg).items()}


def _wall_world(size=64, wall_col=40):
    grid = np.zeros((size, size), bool)
    grid[:, wall_col:] = True
    return grid, kinematics.forbidden_grid(grid, WORLD.collision_radius)


def test_distance_field_counts_cells_to_the_nearest_forbidden_one_and_off_map_as_forbidden():
    forb = np.zeros((5, 7), bool)
    forb[2, 5] = True
    f = distance_field(forb, cap=10.0)
    assert f[2, 5] == 0.0 and f[2, 4] == 1.0
    assert f[2, 2] == 3.0 and f[3, 4] == pytest.approx(np.sqrt(2))  # the forbidden cell, or the outside, 3 away
    assert f[0, 0] == 1.0                               # next to the (forbidden) outside
    assert distance_field(np.zeros((40, 40), bool), cap=4.0).max() == 4.0


def test_context_patch_is_centred_on_the_robot_and_neighbours_are_nearest_first():
    cfg = SafetyLossConfig(half=3, neighbours=2)
    field = np.arange(100, dtype=np.float32).reshape(10, 10)
    pos = np.array([[5.2, 4.7], [6.5, 4.5], [1.5, 1.5], [9.5, 9.5]])
    vel = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 3.0], [0.0, 0.0]])
    c = safety_context(pos, vel, field, cfg)
    assert c["patch"].shape == (4, 7, 7) and c["patch"][0, 3, 3] == field[4, 5]
    np.testing.assert_allclose(c["offset"][0], [3.2, 3.7], atol=1e-6)    # robot 0 in its patch's px
    assert c["patch"][3, 3, 6] == 0.0                                       # off the map reads forbidden
    np.testing.assert_allclose(c["nbr_rel"][0, 0], pos[1] - pos[0], atol=1e-6)
    np.testing.assert_allclose(c["nbr_vel"][0, 0], vel[1])
    assert c["nbr_mask"][0].tolist() == [True, True] and c["nbr_mask"][3].tolist() == [True, False]  # > 2 half px away


def test_no_charge_in_open_space_and_a_charge_when_the_wall_is_too_close_to_stop():
    _, forb = _wall_world()
    cfg = SafetyLossConfig(weight=1.0, margin_px=0.0)
    field = distance_field(forb, cfg.half)
    # forbidden from column 37; stopping from vmax takes about 10 px
    far = braking_penalty(torch.tensor([[1.0, 0.0]]), _ctx([[20.5, 30.5]], [[10.0, 0.0]], field, cfg), WORLD, cfg)
    near = _ctx([[30.5, 30.5]], [[10.0, 0.0]], field, cfg)
    go, stop = (braking_penalty(torch.tensor([[a, 0.0]]), near, WORLD, cfg) for a in (1.0, -1.0))
    assert far.item() == 0.0 and go.item() > stop.item() > 0.0


def test_gradient_points_to_braking_when_heading_for_a_wall():
    _, forb = _wall_world()
    cfg = SafetyLossConfig(weight=1.0, margin_px=0.5)
    ctx = _ctx([[26.5, 30.5]], [[10.0, 0.0]], distance_field(forb, cfg.half), cfg)
    a = torch.tensor([[-0.5, 0.3]], requires_grad=True)
    braking_penalty(a, ctx, WORLD, cfg).sum().backward()
    assert a.grad[0, 0] > 0.0  # descending the penalty lowers the x acceleration: brake harder


def test_an_uncharged_action_leaves_a_stop_clear_of_the_papers_rule():
    """Random states near obstacles: whenever the penalty (margin 0) is zero, the world,
    stepping the action and then braking, never meets the paper's collision test."""
    rng = np.random.default_rng(0)
    grid = np.zeros((64, 64), bool)
    grid[20:44, 38:46] = True
    grid[10:14, 10:30] = True
    forb = kinematics.forbidden_grid(grid, WORLD.collision_radius)
    cfg = SafetyLossConfig(weight=1.0, margin_px=0.0)
    field = distance_field(forb, cfg.half)
    free = np.argwhere(~forb)
    pick = free[rng.choice(len(free), 400)]
    pos = pick[:, ::-1] + rng.uniform(0.05, 0.95, (400, 2))
    vel = kinematics.clip_norm(rng.normal(0, 7, (400, 2)), WORLD.max_velocity)
    act = rng.uniform(-1, 1, (400, 2))
    pen = np.concatenate([braking_penalty(torch.as_tensor(act[i:i + 1], dtype=torch.float32),
                                          _ctx(pos[i:i + 1], vel[i:i + 1], field, cfg), WORLD, cfg).numpy()
                          for i in range(400)])
    clear = pen == 0.0
    assert 50 < clear.sum() < 400  # both kinds of state occur
    for i in np.flatnonzero(clear):
        p, v = pos[i:i + 1].copy(), vel[i:i + 1].copy()
        accel = act[i:i + 1] * WORLD.max_acceleration
        for t in range(cfg.horizon + 1):
            v = kinematics.clip_norm(v + kinematics.clip_norm(accel, WORLD.max_acceleration) * WORLD.dt, WORLD.max_velocity)
            p = p + v * WORLD.dt
            assert not rewards.collision_now(p, v, forb, WORLD.dt, WORLD.collision_radius)[0], (i, t)
            speed = float(np.hypot(*v[0]))
            accel = -v / max(speed, 1e-12) * min(WORLD.max_acceleration, speed / WORLD.dt)


def test_robots_closing_in_are_charged_and_robots_apart_are_not():
    cfg = SafetyLossConfig(weight=1.0, margin_px=0.0, robot_margin_px=0.0)
    field = distance_field(np.zeros((64, 64), bool), cfg.half)
    head_on = _ctx([[20.5, 30.5], [26.5, 30.5]], [[5.0, 0.0], [-5.0, 0.0]], field, cfg)
    apart = _ctx([[20.5, 30.5], [26.5, 30.5]], [[-5.0, 0.0], [5.0, 0.0]], field, cfg)
    zero = torch.zeros(2, 2)
    assert (braking_penalty(zero, head_on, WORLD, cfg) > 0).all()
    assert (braking_penalty(zero, apart, WORLD, cfg) == 0).all()


def test_recorder_concatenates_rows_and_refreshes_the_field_per_world():
    class Team:
        def __init__(self, forb):
            self.forbidden = forb
            self.state = SimpleNamespace(pos=np.array([[5.5, 5.5]]), vel=np.zeros((1, 2)))

    class Env:
        episode = 0
        team = Team(np.zeros((20, 20), bool))

    rec = ContextRecorder(SafetyLossConfig(half=4))
    env = Env()
    rec.record(env)
    env.team = Team(np.ones((20, 20), bool))  # a new world: everything forbidden
    env.episode = 1
    rec.record(env)
    out = rec.arrays()
    assert out["patch"].shape == (2, 9, 9) and out["patch"][0].max() > 0 and out["patch"][1].max() == 0


@pytest.mark.parametrize("extra, needle", [
    (["--safety-weight", "-1"], "--safety-weight must be"),
    (["--safety-weight", "nan"], "--safety-weight must be"),
    (["--safety-margin", "9"], "--safety-margin must be"),
    (["--safety-weight", "0.2", "--bc-steps", "0"], "needs --bc-steps"),
])
def test_training_flags_are_checked(extra, needle):
    from policies.sac.cli import args_from_namespace
    from swarm.cli import build_parser

    ns = build_parser().parse_args(["train", "navigation", "--out", "runs/x.zip", "--bc-steps", "10", *extra])
    with pytest.raises(ValueError, match=needle):
        args_from_namespace(ns, "navigation")


def test_the_plain_clone_records_no_safety_term_and_the_shaped_one_does(tmp_path):
    from policies.sac.cli import args_from_namespace
    from swarm.cli import build_parser

    ns = build_parser().parse_args(["train", "navigation", "--out", "runs/x.zip", "--bc-steps", "10", "--safety-weight", "0.2"])
    a = args_from_namespace(ns, "navigation")
    assert a.safety_weight == 0.2 and a.safety_margin == 0.5
    plain = build_parser().parse_args(["train", "navigation", "--out", "runs/x.zip", "--bc-steps", "10"])
    assert args_from_namespace(plain, "navigation").safety_weight == 0.0
