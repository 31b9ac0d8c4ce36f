"""ProposalActor: the exploration actor's mean waypoint is the map read-out's proposal."""

import numpy as np
import torch

from policies.sac.args import SacArgs
from policies.sac.factories import encoder_of, make_env, make_model
from policies.sac.training import train
from policies.waypoint_policy import RESIDUAL, ProposalActor, ProposalSACPolicy
from tests.policies.tiny import TINY

torch.set_num_threads(1)
PRESET = TINY


def _model():
    args = SacArgs(task="exploration", preset=PRESET, out="unused.zip", steps=0, n_agents=3, autoencoder="random",
                     net_arch=[32, 32], map_decoder=True, map_grid=16, expl_max_ticks=100, progress=False, seed=3)
    enc, _ = encoder_of(args, PRESET)
    env = make_env(args, PRESET, enc, seed=7)
    model, _, _ = make_model(args, env, PRESET, enc)
    return model, env


def test_deterministic_action_is_the_proposal_moved_by_a_bounded_residual():
    model, env = _model()
    assert isinstance(model.policy, ProposalSACPolicy) and isinstance(model.actor, ProposalActor)
    obs = torch.as_tensor(env.reset())
    with torch.no_grad():
        torch.nn.init.zeros_(model.actor.mu.weight)
        torch.nn.init.zeros_(model.actor.mu.bias)
        act = model.actor(obs, deterministic=True)
        prop = model.actor.features_extractor.last_proposal
        np.testing.assert_allclose(act.numpy(), prop.clamp(-0.99, 0.99).numpy(), atol=1e-6)
        torch.nn.init.normal_(model.actor.mu.weight, std=10.0)
        act = model.actor(obs, deterministic=True)
    base = torch.atanh(prop.clamp(-0.99, 0.99))
    lo, hi = torch.tanh(base - RESIDUAL), torch.tanh(base + RESIDUAL)
    assert bool(((act >= lo - 1e-6) & (act <= hi + 1e-6)).all())
    assert not torch.allclose(act, prop)  # the residual does act


def test_stochastic_actions_spread_around_the_proposal():
    model, env = _model()
    obs = torch.as_tensor(env.reset())
    with torch.no_grad():
        samples = torch.stack([model.actor(obs, deterministic=False) for _ in range(200)])
        det = model.actor(obs, deterministic=True)
    assert float(samples.std(dim=0).min()) > 0.0
    assert bool((samples.abs() <= 1.0).all())
    assert float((samples.median(dim=0).values - det).abs().max()) < 0.5


def test_same_seed_map_decoder_clones_give_identical_waypoints(tmp_path):
    from stable_baselines3 import SAC

    def run(sub):
        args = SacArgs(task="exploration", preset=PRESET, out=str(tmp_path / sub / "expl.zip"), steps=0, n_agents=2,
                         autoencoder="random", net_arch=[32, 32], batch_size=8, map_decoder=True, map_grid=16,
                         bc_steps=3, bc_rounds=2, bc_epochs=2, label_every=10, expl_max_ticks=100, eval_seeds=(5,),
                         progress=False, seed=3)
        train(args, log=lambda s: None)
        return SAC.load(tmp_path / sub / "expl.zip", device="cpu")

    a, b = run("a"), run("b")
    obs = np.random.default_rng(0).uniform(0, 1, (16, a.observation_space.shape[0])).astype(np.float32)
    obs[:, :-4 - 4 * PRESET.mind.max_neighbours] = obs[:, :-4 - 4 * PRESET.mind.max_neighbours] * 2 - 1  # latents in (-1, 1)
    np.testing.assert_array_equal(a.predict(obs, deterministic=True)[0], b.predict(obs, deterministic=True)[0])


def test_the_critic_shares_the_actors_frozen_decoder_and_the_target_critic_does_not():
    """One decoder fewer in the policy file; the target critic keeps its own copy because
    SB3's in-place Polyak update would average a shared tensor with itself."""
    model, _ = _model()
    actor, critic, target = (n.features_extractor.crop for n in (model.actor, model.critic, model.critic_target))
    assert critic is actor and target is not actor
    for k, v in actor.state_dict().items():
        assert torch.equal(target.state_dict()[k], v), k
