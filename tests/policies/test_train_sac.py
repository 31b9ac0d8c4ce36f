"""SAC training: determinism, a tiny trained policy beats a random one, weights loading errors."""

import json
import warnings

import numpy as np
import pytest
import torch

from policies.sac.args import SacArgs, buffer_size_for, net_arch_for
from policies.sac.evaluation import evaluate_navigation
from policies.sac.factories import encoder_of, make_env, make_model
from policies.sac.imitation import collect_demonstrations, warm_up_critic
from policies.sac.training import train
from sim.config import get_preset
from tests.policies.tiny import TINY

torch.set_num_threads(1)
warnings.filterwarnings("ignore", message=".*render_mode.*")
PRESET = TINY


def _args(out, **kw):
    base = dict(preset=PRESET, out=str(out), steps=240, n_agents=2, autoencoder="random", net_arch=[32, 32],
                batch_size=32, learning_starts=40, eval_every=10**9, eval_ticks=40, eval_seeds=(11,),
                world_ticks=60, target_max_px=30, progress=False, seed=3)
    base.update(kw)
    return SacArgs(**base)


def test_networks_and_buffer_sizes():
    assert net_arch_for("navigation", "paper") == [1024, 512, 512, 128]
    assert net_arch_for("exploration", "paper") == [1024, 256, 64]
    assert net_arch_for("navigation", "small") == [256, 256]
    n = buffer_size_for(2066, 24.0)
    assert 1.5e6 < n < 1.6e6  # 24 GiB of obs + next obs float32


def test_same_seed_runs_give_identical_actions(tmp_path):
    from stable_baselines3 import SAC

    m1 = train(_args(tmp_path / "a" / "nav.zip"), log=lambda s: None)
    m2 = train(_args(tmp_path / "b" / "nav.zip"), log=lambda s: None)
    assert m1["timesteps"] == m2["timesteps"] == 240
    p1 = SAC.load(tmp_path / "a" / "nav.ckpt" / "last.zip", device="cpu")
    p2 = SAC.load(tmp_path / "b" / "nav.ckpt" / "last.zip", device="cpu")
    obs = np.random.default_rng(0).uniform(0, 1, (16, 2066)).astype(np.float32)
    np.testing.assert_array_equal(p1.predict(obs, deterministic=True)[0], p2.predict(obs, deterministic=True)[0])
    meta = json.loads((tmp_path / "a" / "nav.json").read_text())
    assert meta["format"] == "swarm-sac/1" and meta["obs_dim"] == 2066 and meta["net_arch"] == [32, 32]
    assert (tmp_path / "a" / "nav.curve.png").exists()


def test_same_seed_fine_tune_from_a_clone_gives_identical_weights(tmp_path):
    """Behaviour cloning then SAC updates from it, twice with one seed: every weight equal."""
    from stable_baselines3 import SAC

    metas = [train(_args(tmp_path / k / "nav.zip", bc_steps=40, bc_rounds=1, bc_epochs=2, steps=120), log=lambda s: None)
             for k in ("a", "b")]
    assert [m["timesteps"] for m in metas] == [120, 120]
    p1 = SAC.load(tmp_path / "a" / "nav.ckpt" / "last.zip", device="cpu").policy.state_dict()
    p2 = SAC.load(tmp_path / "b" / "nav.ckpt" / "last.zip", device="cpu").policy.state_dict()
    assert p1.keys() == p2.keys()
    for k in p1:
        assert torch.equal(p1[k], p2[k]), k
    clone = train(_args(tmp_path / "c" / "nav.zip", bc_steps=40, bc_rounds=1, bc_epochs=2, steps=0), log=lambda s: None)
    p0 = SAC.load(tmp_path / "c" / "nav.zip", device="cpu").policy.state_dict()
    assert clone["timesteps"] == 0
    assert any(not torch.equal(p0[k], p1[k]) for k in p1 if "actor" in k)  # the SAC steps moved the actor


def test_resume_continues_the_step_count(tmp_path):
    out = tmp_path / "nav.zip"
    train(_args(out, steps=80), log=lambda s: None)
    meta = train(_args(out, steps=160, resume=True), log=lambda s: None)
    assert meta["timesteps"] == 160


def test_tiny_trained_policy_beats_random(tmp_path):
    """Trivial case: one robot on an obstacle-free 64 x 64 map, targets 20-30 px away, short
    worlds; behaviour cloning of the classical navigator with two DAgger rounds plus a few SAC
    updates reaches clearly more targets than uniform random actions."""
    from stable_baselines3 import SAC

    from policies.autoencoder import MapAutoencoder

    args = _args(tmp_path / "nav.zip", difficulty=(0.0, 0.0), bc_steps=150, bc_rounds=3, bc_epochs=30, bc_noise=0.1,
                 steps=20, net_arch=[64, 64], n_agents=1, seed=4)
    meta = train(args, log=lambda s: None)
    model = SAC.load(tmp_path / "nav.zip", device="cpu")
    torch.manual_seed(args.seed)
    enc = MapAutoencoder(PRESET.autoencoder).eval()  # the same random encoder train() used
    ev_args = _args(tmp_path / "x.zip", eval_ticks=60, eval_seeds=tuple(range(21, 29)), difficulty=(0.0, 0.0), n_agents=1)
    learned = evaluate_navigation(lambda o: model.predict(o, deterministic=True)[0], ev_args, PRESET, enc)
    rng = np.random.default_rng(0)
    rand = evaluate_navigation(lambda o: rng.uniform(-1, 1, (len(o), 2)).astype(np.float32), ev_args, PRESET, enc)
    assert meta["tricks"]["behaviour_cloning"]["teacher"].endswith("PathNavigator")
    assert meta["tricks"]["behaviour_cloning"]["dagger"] is True
    assert learned["arrived"] >= rand["arrived"] + 3, (learned, rand)
    assert learned["arrived"] >= 4, learned


def test_missing_and_mismatched_weights_are_clear_errors(tmp_path):
    from policies.controllers import load_learned_controller, load_policy

    with pytest.raises(FileNotFoundError, match="swarm train navigation --preset small"):
        load_learned_controller("small", weights_dir=tmp_path)
    out = tmp_path / "nav_small.zip"
    train(_args(out, steps=40), log=lambda s: None)  # trained for the 64 px test preset, named "small"
    meta = json.loads(out.with_suffix(".json").read_text())
    meta["task"] = "exploration"
    out.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not 'navigation'"):
        load_policy(out, "navigation", get_preset("small"))


def test_learned_controller_runs_in_embedded_team(tmp_path):
    """Both trained files load into the HierarchicalController and drive the embedded runtime."""
    from agents.codec import LosslessCodec
    from agents.team import EmbeddedTeam
    from policies.autoencoder import MapAutoencoder
    from policies.controllers import load_learned_controller
    from sim import mapgen

    train(_args(tmp_path / "nav_small.zip", steps=40), log=lambda s: None)
    train(_args(tmp_path / "expl_small.zip", task="exploration", steps=4, learning_starts=2, batch_size=2,
                expl_max_ticks=100, nav_policy=str(tmp_path / "nav_small.zip")), log=lambda s: None)
    torch.manual_seed(3)
    enc = MapAutoencoder(PRESET.autoencoder).eval()
    ctrl = load_learned_controller(PRESET, weights_dir=tmp_path, encoder=enc)
    grid = mapgen.generate_map(64, 0.2, np.random.default_rng(0), clearing_radius=12)
    team = EmbeddedTeam(grid, PRESET, 2, ctrl, LosslessCodec(), seed=1)
    for _ in range(5):
        team.step()
    assert np.isfinite(team.state.pos).all() and team.tick == 5
    assert ctrl.choices >= 2  # the exploration policy chose a waypoint per robot
    # --nav-shield: the exploration env's frozen learned navigator flies behind the shield
    from agents.planning.shield import SafetyShield
    from policies.controllers import LEARNED_SHIELD

    for shield in (False, True):
        args = _args(tmp_path / "x.zip", task="exploration", expl_max_ticks=100, shield=shield,
                     nav_policy=str(tmp_path / "nav_small.zip"))
        env = make_env(args, PRESET, enc, seed=0)
        guard = env.navigator.shield
        assert (guard is None) != shield
        if shield:
            assert isinstance(guard, SafetyShield) and guard.params.steering() == LEARNED_SHIELD.steering()


def test_critic_warmup_leaves_the_actor_alone(tmp_path):

    args = _args(tmp_path / "nav.zip", bc_steps=30)
    enc, _ = encoder_of(args, PRESET)
    env = make_env(args, PRESET, enc, seed=0, teacher=True)
    model, _, _ = make_model(args, env, PRESET)
    collect_demonstrations(model, env, 30, 0.1, np.random.default_rng(0), lambda s: None)
    actor0 = {k: v.clone() for k, v in model.actor.state_dict().items()}
    critic0 = {k: v.clone() for k, v in model.critic.state_dict().items()}
    warm_up_critic(model, 5, 16)
    assert all(torch.equal(actor0[k], v) for k, v in model.actor.state_dict().items())
    assert any(not torch.equal(critic0[k], v) for k, v in model.critic.state_dict().items())


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_dagger_round_executes_teacher_share_beta(tmp_path, beta):
    """A DAgger round labels every state with the teacher and executes the teacher on a share
    beta of robot-steps (noise 0 here): beta 0 -> the actor's actions, beta 1 -> the labels."""

    args = _args(tmp_path / "nav.zip", bc_steps=12)
    enc, _ = encoder_of(args, PRESET)
    env = make_env(args, PRESET, enc, seed=0, teacher=True)
    model, _, _ = make_model(args, env, PRESET)
    fixed = np.array([0.25, -0.5], np.float32)
    x, y, st = collect_demonstrations(model, env, 12, 0.0, np.random.default_rng(0), lambda s: None,
                                        actor=lambda o: np.tile(fixed, (len(o), 1)), beta=beta)
    executed = model.replay_buffer.actions[:12].reshape(-1, 2)
    assert x.shape == (24, 2066) and y.shape == (24, 2) and st["beta"] == beta
    if beta == 0.0:
        np.testing.assert_allclose(executed, np.tile(fixed, (24, 1)))
    else:
        np.testing.assert_allclose(executed, y, atol=1e-6)
    assert not np.allclose(y, fixed)  # the labels are the teacher's, not what was executed


def test_exploration_dagger_records_the_frontier_teacher(tmp_path):
    args = _args(tmp_path / "expl.zip", task="exploration", steps=2, learning_starts=1, batch_size=2, bc_steps=3,
                 bc_rounds=2, bc_epochs=1, expl_max_ticks=100, eval_seeds=(5,))
    meta = train(args, log=lambda s: None)
    bc = meta["tricks"]["behaviour_cloning"]
    assert bc["teacher"].endswith("NearestFrontierPlanner") and bc["rounds"] == 2 and bc["labelled_states"] == 2 * 3 * 2
    assert len(bc["round_scores"]) == 2 and 1 <= bc["kept_round"] <= 2


@pytest.mark.parametrize("flag,value,words", [("--probe-side", "4", "--probe-side must be 0 or an odd number"),
                                              ("--bc-beta", "1.5", "--bc-beta must be in [0, 1]"),
                                              ("--reward-scale", "0", "--reward-scale must be a finite number > 0"),
                                              ("--teacher-sight", "-1", "--teacher-sight must be >= 0 cells"),
                                              ("--shield-goal-pull", "-0.5", "--shield-goal-pull must be in [0, 2]"),
                                              ("--shield-slide-ticks", "-3", "--shield-slide-ticks must be >= 0 ticks"),
                                              ("--shield-stall-ticks", "-1", "--shield-stall-ticks must be >= 0 ticks"),
                                              ("--guide-ahead", "10", "--guide-ahead must be 0 (off) or in [16, 200] px"),
                                              ("--guide-ahead", "nan", "--guide-ahead must be 0 (off) or in [16, 200] px")])
def test_bad_training_flags_are_one_line_errors(tmp_path, capsys, flag, value, words):
    from swarm.cli import main

    out = tmp_path / "nav.zip"
    rc = main(["train", "navigation", "--preset", "small", flag, value, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and words in err and len(err.splitlines()) == 1
    assert not out.exists() and not (tmp_path / "nav.ckpt").exists()


def test_final_fit_on_the_aggregate_is_scored_and_kept_only_if_best(tmp_path):
    lines = []
    args = _args(tmp_path / "nav.zip", steps=0, bc_steps=10, bc_rounds=2, bc_epochs=1, bc_final_epochs=2)
    meta = train(args, log=lines.append)
    bc = meta["tricks"]["behaviour_cloning"]
    assert bc["final_epochs"] == 2 and bc["final_eval"]["seeds"] == [11]
    assert len(bc["mse"]) == 2 * 1 + 2  # one epoch per round, then the two final epochs
    from policies.sac.evaluation import score_of as _score

    final = _score("navigation", bc["final_eval"])
    assert (bc["kept"] == "final fit") == (final > max(bc["round_scores"]))
    assert any(line.startswith("final fit on all 40 states, 2 epochs") for line in lines)


def test_crop_decoder_policy_saves_its_decoder_and_loads_back(tmp_path):
    """--crop-decoder: the autoencoder's decoder goes into the policy file with the weights, so
    the loaded policy acts exactly as the trained one did."""
    from stable_baselines3 import SAC


    args = _args(tmp_path / "nav.zip", steps=0, bc_steps=6, bc_rounds=1, bc_epochs=1, crop_decoder=True)
    train(args, log=lambda s: None)
    enc, _ = encoder_of(args, PRESET)
    loaded = SAC.load(tmp_path / "nav.zip", device="cpu")
    fe = loaded.actor.features_extractor
    for k, v in enc.decoder.state_dict().items():
        assert torch.equal(fe.crop.decoder.state_dict()[k], v), k
    z = np.random.default_rng(0).uniform(-1, 1, (3, enc.latent_dim)).astype(np.float32)
    img = enc.decode(z)                                          # (3, 64, 64)
    owner = (np.arange(64) * 37) // 64
    want = np.array([[[img[b][owner == r][:, owner == q].mean() for q in (0, 18, 36)] for r in (0, 18, 36)] for b in range(3)])
    got = fe.crop(torch.as_tensor(z)).numpy()[:, [0, 18, 36]][:, :, [0, 18, 36]]
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_map_decoder_exploration_policy_saves_its_decoder_and_acts_the_same_after_loading(tmp_path):
    """--map-decoder: the exploration actor reads the decoded map centred on the robot; the
    decoder travels in the policy file, and the robots' planner loads it."""
    from stable_baselines3 import SAC


    args = _args(tmp_path / "expl.zip", task="exploration", steps=0, bc_steps=3, bc_rounds=1, bc_epochs=1,
                 expl_max_ticks=100, eval_seeds=(5,), map_decoder=True, map_grid=16)
    meta = train(args, log=lambda s: None)
    assert meta["args"]["map_decoder"] is True and meta["args"]["map_grid"] == 16
    enc, _ = encoder_of(args, PRESET)
    loaded = SAC.load(tmp_path / "expl.zip", device="cpu")
    fe = loaded.actor.features_extractor
    assert fe.crop is not None and fe.features_dim == 128 + 4 + 5 * PRESET.mind.max_neighbours + 256 + 2
    for k, v in enc.decoder.state_dict().items():
        assert torch.equal(fe.crop.decoder.state_dict()[k], v), k
    env = make_env(args, PRESET, enc, seed=5)
    env.reset()
    from policies.controllers import LearnedPlanner

    planner = LearnedPlanner.from_file(tmp_path / "expl.zip", PRESET, enc)
    wp = planner.choose(env.view, np.ones(env.num_envs, dtype=bool))
    assert wp.shape == (env.num_envs, 2) and np.all((wp >= 0) & (wp <= PRESET.world.size - 1))
    np.testing.assert_array_equal(wp, planner.choose(env.view, np.ones(env.num_envs, dtype=bool)))
    with pytest.raises(ValueError, match="drop --features flat"):
        make_model(SacArgs(**{**vars(args), "features": "flat"}), env, PRESET, enc)


@pytest.mark.parametrize("flags,words", [
    (["--map-decoder", "--map-grid", "2"], "--map-grid must be in [4, 256] cells"),
    (["--map-decoder", "--neighbour-knots", "65"], "--neighbour-knots must be in [0, 64] map cells"),
    (["--neighbour-knots", "8"], "--neighbour-knots is part of the waypoint proposal: it needs --map-decoder"),
    (["--nav-shield"], "--nav-shield shields the learned navigator: it needs --nav-policy"),
])
def test_bad_exploration_flags_are_one_line_errors(tmp_path, capsys, flags, words):
    from swarm.cli import main

    out = tmp_path / "expl.zip"
    rc = main(["train", "exploration", "--preset", "small", *flags, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and words in err and len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("shield", [False, True])
def test_navigation_evaluations_merged_over_worlds_equal_one_evaluation_of_them_all(shield):
    """``merge_navigation_evals`` of per-world records = the record of one evaluation over the
    same worlds: counts exactly, the means up to rounding (what ``swarm eval results`` relies on
    when it spreads the worlds over processes)."""
    from policies.autoencoder import MapAutoencoder
    from policies.sac.evaluation import merge_navigation_evals

    torch.manual_seed(0)
    enc = MapAutoencoder(PRESET.autoencoder).eval()
    args = _args("unused.zip", n_agents=3, eval_ticks=120, world_ticks=120, difficulty=(0.3, 0.3), shield=shield,
                 shield_goal_pull=0.5 if shield else 0.0, shield_slide_ticks=50 if shield else 0,
                 shield_stall_ticks=30 if shield else 0)
    w = np.random.default_rng(1).normal(size=(4096, 2)) * 0.05

    def predict(o):  # a fixed, deterministic reckless policy
        return np.tanh(o @ w[: o.shape[1]]).astype(np.float32)

    seeds = (31, 32, 33)
    whole = evaluate_navigation(predict, args, PRESET, enc, seeds)
    merged = merge_navigation_evals([evaluate_navigation(predict, args, PRESET, enc, (s,)) for s in seeds])
    assert whole["finished"] > 0 and (whole["collided"] > 0) != shield
    for k in ("seeds", "finished", "arrived", "collided", "world_collided", "timeout", "unfinished", "collision_kinds"):
        assert merged[k] == whole[k], k
    for k in ("success_rate", "collision_rate", "mean_return", "shielded_share"):
        assert merged[k] == pytest.approx(whole[k], rel=1e-9, abs=1e-12), k
    if whole["mean_ticks_to_arrive"] is None:
        assert merged["mean_ticks_to_arrive"] is None
    else:
        assert merged["mean_ticks_to_arrive"] == pytest.approx(whole["mean_ticks_to_arrive"], rel=1e-9)
    with pytest.raises(ValueError, match="different world lengths"):
        merge_navigation_evals([whole, {**whole, "ticks": 7}])


def test_exploration_score_ranks_reaching_80_percent_above_any_coverage_short_of_it():
    from policies.sac.evaluation import score_of as _score

    def ev(cov, t80):
        return {"coverage": cov, "t80_s": t80}

    slow = _score("exploration", ev([0.80], [290.0]))
    fast = _score("exploration", ev([0.80], [40.0]))
    close = _score("exploration", ev([0.79], [None]))
    assert fast > slow > close
    assert _score("exploration", ev([0.80, 0.5], [40.0, None])) == pytest.approx((0.80 + 0.5) / 2 + 0.5 / (1 + 0.4))


def test_drained_navigation_evaluation_follows_every_counted_target_to_its_end():
    """``drain=True`` counts the same targets as a plain evaluation of the same worlds (those
    set in the first ``ticks`` ticks), but follows the ones the world's end would cut short to
    their outcome: nothing is left unfinished, and a robot that stalls shows up as a timeout."""
    from policies.autoencoder import MapAutoencoder
    from policies.sac.evaluation import merge_navigation_evals

    torch.manual_seed(0)
    enc = MapAutoencoder(PRESET.autoencoder).eval()
    args = _args("unused.zip", n_agents=3, eval_ticks=90, world_ticks=90, difficulty=(0.3, 0.3), target_timeout=60)

    def stall(o):  # never moves: every target it gets ends at the time limit
        return np.zeros((o.shape[0], 2), dtype=np.float32)

    plain = evaluate_navigation(stall, args, PRESET, enc, (41,))
    drained = evaluate_navigation(stall, args, PRESET, enc, (41,), drain=True)
    assert plain["unfinished"] == 3 and plain["timeout"] == 3  # one cut target per robot
    assert drained["unfinished"] == 0 and drained["drain"] and not plain["drain"]
    assert drained["finished"] == plain["finished"] + plain["unfinished"] == drained["timeout"] == 6
    assert drained["success_rate"] == 0.0 and drained["ticks"] == plain["ticks"] == 90

    def drift(o):  # a moving policy: arrivals, collisions and timeouts; only the cut targets differ
        return np.full((o.shape[0], 2), 0.3, dtype=np.float32)

    p2 = evaluate_navigation(drift, args, PRESET, enc, (41, 42))
    d2 = evaluate_navigation(drift, args, PRESET, enc, (41, 42), drain=True)
    assert d2["unfinished"] == 0 and d2["finished"] == p2["finished"] + p2["unfinished"]
    assert d2["arrived"] >= p2["arrived"] and d2["collided"] >= p2["collided"] and d2["timeout"] >= p2["timeout"]
    with pytest.raises(ValueError, match="drain"):
        merge_navigation_evals([p2, d2])


def _actor_params(path):
    from stable_baselines3 import SAC

    return {k: v.clone() for k, v in SAC.load(path, device="cpu").actor.state_dict().items()}


def test_fine_tune_starts_from_the_file_and_the_delay_holds_the_actor(tmp_path):
    clone = tmp_path / "clone" / "nav.zip"
    train(_args(clone, bc_steps=40, bc_rounds=1, bc_epochs=2, steps=0), log=lambda s: None)
    start = _actor_params(clone)
    # a delay longer than the run: critics learn, the actor is the clone's, bit for bit
    held = train(_args(tmp_path / "held" / "nav.zip", init_from=str(clone), actor_delay=10**6, steps=120), log=lambda s: None)
    assert held["timesteps"] == 120
    after = _actor_params(tmp_path / "held" / "nav.ckpt" / "last.zip")
    assert all(torch.equal(start[k], after[k]) for k in start)
    ft = held["tricks"]["fine_tune"]
    assert ft["init_from"]["path"] == str(clone) and ft["actor_updates"] == 0 and ft["actor_delay"] == 10**6
    assert held["evaluations"][0]["timesteps"] == 0  # the clone itself is the first candidate kept
    # no delay: the actor moves
    free = train(_args(tmp_path / "free" / "nav.zip", init_from=str(clone), steps=120), log=lambda s: None)
    moved = _actor_params(tmp_path / "free" / "nav.ckpt" / "last.zip")
    assert any(not torch.equal(start[k], moved[k]) for k in start)
    assert free["tricks"]["fine_tune"]["actor_updates"] > 0


def test_anchor_keeps_the_fine_tune_near_its_start(tmp_path):
    from stable_baselines3 import SAC

    clone = tmp_path / "clone" / "nav.zip"
    train(_args(clone, bc_steps=40, bc_rounds=1, bc_epochs=2, steps=0), log=lambda s: None)
    args = _args(clone)
    enc, _ = encoder_of(args, PRESET)
    env = make_env(args, PRESET, enc, seed=7)
    obs = [env.reset()]                       # states of the task, where the anchor acts
    for _ in range(30):
        obs.append(env.step(np.random.default_rng(len(obs)).uniform(-1, 1, (env.num_envs, 2)).astype(np.float32))[0])
    obs = np.concatenate(obs).astype(np.float32)
    base = SAC.load(clone, device="cpu").predict(obs, deterministic=True)[0]
    drift = {}
    for w in (0.0, 50.0):
        out = tmp_path / f"w{w}" / "nav.zip"
        train(_args(out, init_from=str(clone), anchor=w, steps=200, learning_rate=3e-3), log=lambda s: None)
        acts = SAC.load(out.parent / "nav.ckpt" / "last.zip", device="cpu").predict(obs, deterministic=True)[0]
        drift[w] = float(np.abs(acts - base).mean())
    assert drift[50.0] < 0.5 * drift[0.0]


def test_init_from_another_network_is_a_clear_error(tmp_path):
    clone = tmp_path / "clone" / "nav.zip"
    train(_args(clone, steps=40), log=lambda s: None)
    with pytest.raises(ValueError, match="another network"):
        train(_args(tmp_path / "x" / "nav.zip", init_from=str(clone), net_arch=[16, 16], steps=40), log=lambda s: None)


def test_init_from_a_policy_of_other_latents_is_a_clear_error(tmp_path):
    import json

    from stable_baselines3 import SAC

    from policies.sac.finetune import load_start

    clone = tmp_path / "clone" / "nav.zip"
    train(_args(clone, steps=40), log=lambda s: None)
    meta = json.loads(clone.with_suffix(".json").read_text())
    meta.update(autoencoder="runs/other_ae.pt", autoencoder_sha256="0" * 64)
    clone.with_suffix(".json").write_text(json.dumps(meta))
    model = SAC.load(clone, device="cpu")
    with pytest.raises(ValueError, match="latents of runs/other_ae.pt"):
        load_start(model, clone, encoder_sha256="f" * 64)
    assert load_start(model, clone, encoder_sha256="0" * 64)["path"] == str(clone)


def test_shipped_file_drops_optimiser_moments_but_acts_and_loads_the_same(tmp_path):
    import zipfile

    import gymnasium as gym
    from stable_baselines3 import SAC

    from policies.sac.outputs import save_policy

    model = SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=50, batch_size=32, seed=0, device="cpu")
    model.learn(120)
    before = {k: v.clone() for k, v in model.actor.optimizer.state[next(iter(model.actor.optimizer.state))].items()}
    model.save(tmp_path / "full.zip")
    save_policy(model, tmp_path / "ship.zip")
    with zipfile.ZipFile(tmp_path / "full.zip") as a, zipfile.ZipFile(tmp_path / "ship.zip") as b:
        full, ship = a.getinfo("actor.optimizer.pth").file_size, b.getinfo("actor.optimizer.pth").file_size
        assert a.read("policy.pth") == b.read("policy.pth")
    assert ship < full / 3
    after = model.actor.optimizer.state[next(iter(model.actor.optimizer.state))]
    assert all(bool((before[k] == after[k]).all()) for k in before)  # the run itself keeps its moments
    obs = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    np.testing.assert_array_equal(SAC.load(tmp_path / "ship.zip", device="cpu").predict(obs, deterministic=True)[0],
                                  model.predict(obs, deterministic=True)[0])
