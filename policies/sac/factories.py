"""What a SAC training run is built from: the preset, the frozen encoder, the pooled VecEnv of
robots, the SB3 model with the features extractor of its preset."""

from __future__ import annotations

from typing import Any

from .args import SacArgs, buffer_size_for, features_for, net_arch_for


def preset_of(args: SacArgs):
    from sim.config import Preset, get_preset

    return args.preset if isinstance(args.preset, Preset) else get_preset(args.preset)


def encoder_of(args: SacArgs, preset):
    from ..autoencoder import MapAutoencoder
    from ..latent_codec import load_autoencoder

    if args.autoencoder == "random":
        import torch

        torch.manual_seed(args.seed)
        return MapAutoencoder(preset.autoencoder).eval(), "random (untrained) - development only"
    if args.autoencoder == "preset":
        return load_autoencoder(preset.name), f"policies/weights/ae_{preset.name}.pt"
    return load_autoencoder(args.autoencoder), args.autoencoder


def make_env(args: SacArgs, preset, encoder, seed: int, n_agents: int | None = None, teacher: bool = False,
             world_ticks: int | None = None):
    from ..envs import ExplEnvConfig, ExplorationVecEnv, NavEnvConfig, NavigationVecEnv

    n = int(n_agents or args.n_agents)
    d_lo, d_hi = args.difficulty
    if args.task == "navigation":
        cfg = NavEnvConfig(n_agents=n, world_ticks=int(world_ticks or args.world_ticks), target_timeout=args.target_timeout,
                           target_max_px=args.target_max_px, teacher=teacher, teacher_margin=float(args.teacher_margin),
                           difficulty=(d_lo, d_hi), shield=bool(args.shield),
                           teacher_sight=int(args.teacher_sight), shield_goal_pull=float(args.shield_goal_pull),
                           shield_slide_ticks=int(args.shield_slide_ticks), shield_stall_ticks=int(args.shield_stall_ticks),
                           guide_ahead=float(args.guide_ahead))
        return NavigationVecEnv(preset, encoder, cfg, seed=seed)
    if args.task == "exploration":
        nav = None
        if args.nav_policy:
            from ..controllers import LearnedNavigator

            nav = LearnedNavigator.from_file(args.nav_policy, preset, encoder, shield=bool(args.shield))
        expl_cfg = ExplEnvConfig(n_agents=n, max_ticks=args.expl_max_ticks, difficulty=(d_lo, d_hi), teacher=teacher,
                                 teacher_planner=args.expl_teacher, label_every=args.label_every if teacher else 0)
        return ExplorationVecEnv(preset, encoder, expl_cfg, seed=seed, navigator=nav)
    raise ValueError(f"unknown task {args.task!r} (navigation or exploration)")


def make_model(args: SacArgs, env, preset, encoder=None):
    import torch
    from stable_baselines3 import SAC

    arch = list(args.net_arch or net_arch_for(args.task, preset.name))
    obs_dim = int(env.observation_space.shape[0])
    policy_kwargs: dict[str, Any] = dict(net_arch=dict(pi=arch, qf=arch), activation_fn=torch.nn.LeakyReLU)
    if features_for(args, preset) != "relative" and (args.crop_decoder or args.map_decoder):
        raise ValueError("the crop / map decoder read-outs are part of the relative features: drop --features flat")
    if features_for(args, preset) == "relative":
        from ..features import RelativeFeatures

        policy_kwargs.update(features_extractor_class=RelativeFeatures, features_extractor_kwargs=dict(
            task=args.task, latent_dim=obs_dim - (6 if args.task == "navigation" else 4) - 4 * preset.mind.max_neighbours,
            max_neighbours=preset.mind.max_neighbours, map_side=float(preset.world.size),
            neighbour_scale=float(preset.world.sensing_radius),
            probe_side=int(args.probe_side) if args.task == "navigation" else 0))
        if args.crop_decoder and args.task == "navigation":
            from ..autoencoder import config_to_dict

            if encoder is None:
                raise ValueError("the crop decoder needs the autoencoder the observations are encoded with")
            policy_kwargs["features_extractor_kwargs"].update(
                decoder_config=config_to_dict(encoder.cfg), crop_side=2 * round(0.6 * preset.world.sensing_radius) + 1)
        if args.map_decoder and args.task == "exploration":
            from ..autoencoder import config_to_dict

            if encoder is None:
                raise ValueError("the map decoder needs the autoencoder the observations are encoded with")
            policy_kwargs["features_extractor_kwargs"].update(decoder_config=config_to_dict(encoder.cfg),
                                                              map_grid=int(args.map_grid))
            if args.neighbour_knots:
                policy_kwargs["features_extractor_kwargs"].update(neighbour_knots=int(args.neighbour_knots))
    demos = args.bc_steps * env.num_envs
    buf = max(1000, min(buffer_size_for(obs_dim, args.buffer_gib), args.steps + demos + 1000))
    policy: Any = "MlpPolicy"
    if args.map_decoder and args.task == "exploration":
        from ..waypoint_policy import ProposalSACPolicy

        policy = ProposalSACPolicy
    model = SAC(
        policy, env, learning_rate=args.learning_rate, buffer_size=buf, batch_size=args.batch_size,
        gamma=args.gamma, tau=args.tau, train_freq=1, gradient_steps=args.gradient_steps,
        learning_starts=0 if demos else args.learning_starts, ent_coef=args.ent_coef, seed=args.seed,
        device="cpu", verbose=0,
        policy_kwargs=policy_kwargs,
    )
    if (args.crop_decoder and args.task == "navigation") or (args.map_decoder and args.task == "exploration"):
        from ..features import RelativeFeatures

        for net in (model.actor, model.critic, model.critic_target):
            fe = net.features_extractor
            assert isinstance(fe, RelativeFeatures) and fe.crop is not None  # the decoder read-outs are relative features
            fe.crop.load_from(encoder)
        share_frozen_decoder(model)
    return model, arch, buf


def share_frozen_decoder(model) -> None:
    """Let the critic use the actor's frozen decoder module (same tensors), so a saved policy
    file holds that decoder twice rather than three times (torch stores shared storage once).
    Safe because nothing trains it.  The target critic keeps its own copy: SB3's Polyak update
    works in place and would average a shared tensor with itself."""
    actor_crop = getattr(model.actor.features_extractor, "crop", None)
    if actor_crop is not None and getattr(model.critic.features_extractor, "crop", None) is not None:
        model.critic.features_extractor.crop = actor_crop
