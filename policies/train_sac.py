"""SAC training of the navigation and exploration policies (paper Sec. 6.2-6.4).

``swarm train navigation|exploration --preset P [--steps K] --out PATH`` (registered by
:func:`register_sac_commands`).  Writes, beside ``PATH`` (an SB3 ``.zip``):

- ``PATH`` - the weights the robots load (the best evaluation so far, by success rate /
  coverage; the last model is ``<stem>.ckpt/last.zip``);
- ``<stem>.json`` - metadata: preset, task, observation layout, networks, steps, tricks used,
  every evaluation, wall time, versions;
- ``<stem>.curve.png`` - the learning curve (evaluations on held-out seeds + training outcomes);
- ``<stem>.ckpt/`` - resumable checkpoint (``last.zip``, ``state.json``, optional replay buffer).

Networks: the paper's ([1024, 512, 512, 128] navigation, [1024, 256, 64] exploration, LeakyReLU,
actor and critics alike) for the paper preset.  Small preset: [256, 256] LeakyReLU for both:
one SB3 update of the paper's navigation net costs ~150 ms on 2 cores, [256, 256] ~46 ms
(DESIGN.md), so in a two-hour CPU budget the small net gets ~3x the updates, and the input
(2066 floats) is dominated by the 2048-d latent, whose first layer sets most of the cost
anyway.  The replay buffer is sized for 24 GiB (obs + next obs float32) and capped at the
number of transitions the run can produce.

CPU tricks (DESIGN.md "Learning on CPUs", all optional, all recorded in the metadata):
``--bc-steps`` runs the classical :class:`agents.planning.navigation.PathNavigator` as a
teacher (DART-style: its action plus Gaussian noise is executed, the clean action is the
label), pre-fills the replay buffer with those transitions and warm-starts the actor by
behaviour cloning (MSE of the deterministic action); N robots per world (N transitions per
tick); encoder calls batched once per tick.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from agents.planning.controller import CONTROLLERS

__all__ = ["SacArgs", "train", "evaluate_navigation", "evaluate_exploration", "register_sac_commands",
           "net_arch_for", "buffer_size_for", "make_model", "make_env", "PAPER_NETS", "SMALL_NETS"]

PAPER_NETS = {"navigation": [1024, 512, 512, 128], "exploration": [1024, 256, 64]}
SMALL_NETS = {"navigation": [256, 256], "exploration": [256, 256]}
NAV_EVAL_SEEDS = (90001, 90002, 90003)
EXPL_EVAL_SEEDS = (91001,)


@dataclass
class SacArgs:
    """Arguments of one SAC training run (CleanRL style: one flat dataclass)."""

    task: str = "navigation"
    """``navigation`` or ``exploration``."""
    preset: str = "small"
    """Config preset (``small`` / ``paper``) or a :class:`sim.config.Preset` passed to :func:`train`."""
    out: str = "runs/train/nav_small.zip"
    """Weights file; metadata, curve and checkpoint directory go beside it (never the shipped
    files by default: ship a run by copying it into ``policies/weights/``)."""
    steps: int = 200_000
    """Total transitions (robot-steps: one tick of N robots counts N), demonstrations excluded."""
    seed: int = 0
    """One seed for worlds, SAC and torch."""
    n_agents: int = 8
    """Robots per world (sub-environments of the VecEnv; paper trains with 10)."""
    net_arch: list[int] | None = None
    """Hidden layers of actor and critics (None: paper nets for ``paper``, [256, 256] otherwise)."""
    buffer_gib: float = 24.0
    """Replay memory budget (GiB); the buffer holds min(budget / transition size, steps + demos)."""
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    gradient_steps: int = 1
    """SAC updates per VecEnv step (= per N transitions)."""
    learning_starts: int = 2000
    """Transitions before the first update (ignored when demonstrations fill the buffer)."""
    ent_coef: str = "auto_0.1"
    probe_side: int = 0
    """Navigation with relative features: side (cells, odd) of the crop probe fitted on round 1
    of the warm start (see :mod:`policies.features`); 0: no probe."""
    crop_decoder: bool = False
    """Navigation with relative features: read the latent through the autoencoder's frozen
    decoder into the full-resolution crop and a small CNN (:class:`policies.features.CropDecoder`)
    instead of the ridge probe."""
    map_decoder: bool = False
    """Exploration with relative features: read the latent through the autoencoder's frozen
    decoder into the exploration map, centred on the robot, and a small CNN
    (:func:`policies.features.centre_on_robot`)."""
    map_grid: int = 32
    """With ``map_decoder``: cells per side of the decoded map the CNN reads (block averages)."""
    neighbour_knots: int = 0
    """With ``map_decoder``: knots (one per map cell of distance) of the proposal's learned
    neighbour score (:meth:`policies.features.RelativeFeatures.neighbour_term`); 0: off."""
    expl_teacher: str = "frontier"
    """Exploration warm start: the classical planner cloned, ``frontier`` or ``utility``
    (:func:`agents.planning.controller.make_planner`)."""
    teacher_margin: float = 0.0
    """Navigation teacher: extra obstacle clearance, px (:class:`policies.envs.NavEnvConfig`)."""
    teacher_sight: int = 0
    """Navigation teacher: plan on the crop's window only (cells of half side; 0: whole map;
    :class:`policies.envs.NavEnvConfig`)."""
    shield: bool = False
    """Navigation: the policy's actions pass the classical safety shield in training and in the
    evaluations (:class:`agents.planning.shield.SafetyShield`; a change of design on top of the paper).
    Exploration: the frozen ``nav_policy`` flies behind that shield, tuned as ``learned-shield``."""
    shield_goal_pull: float = 0.0
    """With ``shield``: how strongly a replaced action is steered toward the target
    (:attr:`agents.planning.shield.ShieldParams.goal_pull`)."""
    shield_slide_ticks: int = 0
    """With ``shield_goal_pull``: ticks a robot held at rest slides along the wall
    (:attr:`agents.planning.shield.ShieldParams.slide_ticks`)."""
    shield_stall_ticks: int = 0
    """With ``shield_goal_pull``: ticks a robot may barely move, its target still away, before
    the shield steers it toward the target for as long
    (:attr:`agents.planning.shield.ShieldParams.stall_ticks`)."""
    guide_ahead: float = 0.0
    """Navigation: route guidance, the observation's target is the point this far (px) ahead on
    the robot's grid path to its target (:class:`policies.envs.NavEnvConfig`; a change of design
    on top of the paper).  Stored with the weights: the robots' navigator observes the same way.
    0: the target itself, as in the paper."""
    reward_scale: float = 1.0
    """Factor on the rewards the learner sees (replay buffer); evaluations report the paper's
    unscaled returns.  The +1500 arrival term puts Q-values in the thousands otherwise."""
    features: str | None = None
    """Network input layer: "relative" (:class:`policies.features.RelativeFeatures`) or "flat"
    (the paper's plain MLP on the observation); None: flat for paper, relative for small."""
    bc_steps: int = 0
    """Teacher VecEnv steps for the warm start (0: from scratch, the paper's path)."""
    bc_epochs: int = 8
    bc_noise: float = 0.3
    """Std of the Gaussian noise added to the executed action during demonstrations."""
    bc_rounds: int = 1
    """Rounds of demonstrations (``bc_steps`` VecEnv steps each): round 1 executes the teacher,
    later rounds execute the cloned actor and label its states with the teacher (DAgger),
    retraining on everything collected so far."""
    bc_beta: float = 0.5
    """DAgger: round r executes the teacher in a share ``bc_beta ** (r - 1)`` of robot-steps."""
    bc_final_epochs: int = 0
    """After the DAgger rounds, fit the last round's actor on the whole aggregate for this many
    more epochs at a lower learning rate (kept only if its held-out score is the best)."""
    bc_std: float = 0.2
    """Std (before the tanh) the cloned Gaussian policy is pulled toward (see behaviour_clone)."""
    difficulty: tuple[float, float] = (0.1, 0.4)
    """Map difficulty range of the training / evaluation worlds (paper Table 1)."""
    critic_warmup: int = 0
    """SAC updates of the critics alone (actor frozen) after behaviour cloning, so that the first
    actor updates follow a critic of the cloned policy instead of a random one."""
    target_max_px: float | None = 100.0
    """Navigation targets at most this far (None: anywhere reachable). Ours, for the small budget."""
    target_timeout: int = 600
    world_ticks: int = 1500
    eval_every: int = 20_000
    """Transitions between evaluations / checkpoints."""
    eval_ticks: int = 800
    """Ticks per held-out navigation evaluation world."""
    eval_seeds: tuple[int, ...] = NAV_EVAL_SEEDS
    expl_max_ticks: int | None = None
    """Tick limit of an exploration episode (None: the preset's 9000)."""
    label_every: int = 0
    """Exploration DAgger: extra teacher labels every this many ticks inside a macro step (0: off)."""
    nav_policy: str | None = None
    """Exploration only: frozen navigation weights (.zip); None -> classical PathNavigator."""
    autoencoder: str = "preset"
    """``preset`` (policies/weights/ae_<preset>.pt, required) or ``random`` (tests/dev only)."""
    max_minutes: float | None = None
    """Stop (with a checkpoint) after this much wall time."""
    resume: bool = False
    save_buffer: bool = False
    """Also checkpoint the replay buffer (large: ~16.5 kB per navigation transition)."""
    progress: bool = True
    threads: int = 1


# ------------------------------------------------------------------------------ helpers
def net_arch_for(task: str, preset_name: str) -> list[int]:
    return list((PAPER_NETS if preset_name == "paper" else SMALL_NETS)[task])


def features_for(args: "SacArgs", preset) -> str:
    """The network input layer of a run: ``args.features`` or the preset's default."""
    f = args.features or ("flat" if preset.name == "paper" else "relative")
    if f not in ("flat", "relative"):
        raise ValueError(f"features must be 'flat' or 'relative', got {f!r}")
    return f


def buffer_size_for(obs_dim: int, gib: float = 24.0) -> int:
    """Transitions that fit ``gib`` GiB: obs + next obs float32, action, reward, done, timeout."""
    per = 2 * 4 * obs_dim + 4 * 2 + 4 + 4 + 4
    return int(gib * 2**30 // per)


def _preset(args: SacArgs):
    from sim.config import Preset, get_preset

    return args.preset if isinstance(args.preset, Preset) else get_preset(args.preset)


def _encoder(args: SacArgs, preset):
    from .autoencoder import MapAutoencoder
    from .latent_codec import load_autoencoder

    if args.autoencoder == "random":
        import torch

        torch.manual_seed(args.seed)
        return MapAutoencoder(preset.autoencoder).eval(), "random (untrained) - development only"
    if args.autoencoder == "preset":
        return load_autoencoder(preset.name), f"policies/weights/ae_{preset.name}.pt"
    return load_autoencoder(args.autoencoder), args.autoencoder


def make_env(args: SacArgs, preset, encoder, seed: int, n_agents: int | None = None, teacher: bool = False,
             world_ticks: int | None = None):
    from .envs import ExplEnvConfig, ExplorationVecEnv, NavEnvConfig, NavigationVecEnv

    n = int(n_agents or args.n_agents)
    if args.task == "navigation":
        cfg = NavEnvConfig(n_agents=n, world_ticks=int(world_ticks or args.world_ticks), target_timeout=args.target_timeout,
                           target_max_px=args.target_max_px, teacher=teacher, teacher_margin=float(args.teacher_margin),
                           difficulty=tuple(args.difficulty), shield=bool(args.shield),
                           teacher_sight=int(args.teacher_sight), shield_goal_pull=float(args.shield_goal_pull),
                           shield_slide_ticks=int(args.shield_slide_ticks), shield_stall_ticks=int(args.shield_stall_ticks),
                           guide_ahead=float(args.guide_ahead))
        return NavigationVecEnv(preset, encoder, cfg, seed=seed)
    if args.task == "exploration":
        nav = None
        if args.nav_policy:
            from .controllers import LearnedNavigator

            nav = LearnedNavigator.from_file(args.nav_policy, preset, encoder, shield=bool(args.shield))
        cfg = ExplEnvConfig(n_agents=n, max_ticks=args.expl_max_ticks, difficulty=tuple(args.difficulty), teacher=teacher,
                            teacher_planner=args.expl_teacher, label_every=args.label_every if teacher else 0)
        return ExplorationVecEnv(preset, encoder, cfg, seed=seed, navigator=nav)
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
        from .features import RelativeFeatures

        policy_kwargs.update(features_extractor_class=RelativeFeatures, features_extractor_kwargs=dict(
            task=args.task, latent_dim=obs_dim - (6 if args.task == "navigation" else 4) - 4 * preset.mind.max_neighbours,
            max_neighbours=preset.mind.max_neighbours, map_side=float(preset.world.size),
            neighbour_scale=float(preset.world.sensing_radius),
            probe_side=int(args.probe_side) if args.task == "navigation" else 0))
        if args.crop_decoder and args.task == "navigation":
            from .autoencoder import config_to_dict

            if encoder is None:
                raise ValueError("the crop decoder needs the autoencoder the observations are encoded with")
            policy_kwargs["features_extractor_kwargs"].update(
                decoder_config=config_to_dict(encoder.cfg), crop_side=2 * round(0.6 * preset.world.sensing_radius) + 1)
        if args.map_decoder and args.task == "exploration":
            from .autoencoder import config_to_dict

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
        from .waypoint_policy import ProposalSACPolicy

        policy = ProposalSACPolicy
    model = SAC(
        policy, env, learning_rate=args.learning_rate, buffer_size=buf, batch_size=args.batch_size,
        gamma=args.gamma, tau=args.tau, train_freq=1, gradient_steps=args.gradient_steps,
        learning_starts=0 if demos else args.learning_starts, ent_coef=args.ent_coef, seed=args.seed,
        device="cpu", verbose=0,
        policy_kwargs=policy_kwargs,
    )
    if (args.crop_decoder and args.task == "navigation") or (args.map_decoder and args.task == "exploration"):
        for net in (model.actor, model.critic, model.critic_target):
            net.features_extractor.crop.load_from(encoder)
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


def _next_obs(next_obs: np.ndarray, dones: np.ndarray, infos: list[dict]) -> np.ndarray:
    real = next_obs.copy()
    for i in np.flatnonzero(dones):
        real[i] = infos[i]["terminal_observation"]
    return real


def collect_demonstrations(model, env, steps: int, noise: float, rng: np.random.Generator, log: Callable[[str], None],
                           actor: Callable[[np.ndarray], np.ndarray] | None = None, beta: float = 1.0,
                           crops: list | None = None):
    """Run ``steps`` VecEnv steps and label every visited state with the teacher's action.

    Round 1 (``actor`` None) executes the teacher; a DAgger round executes, per robot and
    step, the teacher with probability ``beta`` and ``actor`` otherwise; Gaussian ``noise``
    is added to what is executed.  Every transition also goes into the replay buffer.
    Returns (obs, teacher labels, outcome counts)."""
    obs = env.reset()
    xs, ys = [], []
    arrived = collided = 0
    for _ in range(int(steps)):
        label = env.teacher_action.copy()
        base = label
        if actor is not None:
            student = actor(obs)
            base = np.where((rng.random(len(label)) < beta)[:, None], label, student)
        act = np.clip(base + rng.normal(0.0, noise, label.shape), -1.0, 1.0).astype(np.float32)
        if crops is not None:
            crops.append(env.builder.crops(env.view))
        nxt, rew, dones, infos = env.step(act)
        model.replay_buffer.add(obs, _next_obs(nxt, dones, infos), act, rew, dones, infos)
        xs.append(obs.astype(np.float32))
        ys.append(label)
        extra = getattr(env, "extra_labels", None)  # exploration: labels from inside the macro step
        if extra:
            xs += [xo.astype(np.float32) for xo, _ in extra]
            ys += [yl for _, yl in extra]
            extra.clear()
        arrived += sum(bool(infos[i].get("arrived")) for i in np.flatnonzero(dones))
        collided += sum(bool(infos[i].get("collided")) for i in np.flatnonzero(dones))
        obs = nxt
    who = "teacher" if actor is None else f"cloned actor (DAgger, teacher share {beta:.2f})"
    log(f"demonstrations: {steps * env.num_envs} transitions, {who} arrived {arrived}, collided {collided}")
    return np.concatenate(xs), np.concatenate(ys), {"arrived": arrived, "collided": collided, "beta": beta}


class _FrozenOptimizer:
    """Stands in for the actor's optimizer during critic warm-up: its step does nothing."""

    def __init__(self, real) -> None:
        self.param_groups = [dict(g) for g in real.param_groups]

    def zero_grad(self, *a, **k) -> None:
        pass

    def step(self, *a, **k) -> None:
        pass


def warm_up_critic(model, updates: int, batch: int) -> None:
    """``updates`` SAC updates with the actor's parameters left unchanged (critics and the
    entropy coefficient learn); needs a filled replay buffer."""
    from stable_baselines3.common.logger import configure

    if updates <= 0:
        return
    if getattr(model, "_logger", None) is None:
        model.set_logger(configure(None, []))
    real = model.actor.optimizer
    before = {k: v.clone() for k, v in model.actor.state_dict().items()}
    model.actor.optimizer = _FrozenOptimizer(real)
    try:
        model.train(gradient_steps=int(updates), batch_size=int(batch))
    finally:
        model.actor.optimizer = real
        model.actor.zero_grad(set_to_none=True)
    after = model.actor.state_dict()
    assert all(bool((before[k] == after[k]).all()) for k in before), "actor changed during critic warm-up"


def decode_crops(model, x: np.ndarray, batch: int = 256) -> np.ndarray | None:
    """The actor's decoded crops (n, c, c) float32 of observations ``x`` (None without a
    crop decoder): what its features extractor would compute, once per state."""
    import torch

    crop = getattr(model.actor.features_extractor, "crop", None)
    if crop is None:
        return None
    d = model.actor.features_extractor.d
    with torch.no_grad():
        return np.concatenate([crop(torch.as_tensor(x[k:k + batch, :d])).numpy() for k in range(0, len(x), batch)])


def behaviour_clone(model, x: np.ndarray, y: np.ndarray, epochs: int, batch: int, seed: int, log: Callable[[str], None],
                    std: float = 0.2, occupancy: np.ndarray | None = None, lr: float = 1e-3) -> list[float]:
    """MSE of the actor's deterministic (tanh-squashed) action against the teacher's labels.

    The Gaussian's log std (which MSE never sees) is pulled toward ``log(std)`` at the same
    time, so the SAC rollouts that follow start from a policy that acts like the clone plus
    modest noise rather than from a near-uniform one (SB3 initialises log std at 0, i.e. std 1
    before the tanh).  ``occupancy``: :func:`decode_crops` of ``x``, for a crop-decoder actor.
    An exploration map read-out (``--map-decoder``) also learns its waypoint proposal: the
    cross-entropy of its cell scores against the teacher's waypoint cell is added to the loss."""
    import torch

    actor = model.actor
    fe = actor.features_extractor
    occ = torch.as_tensor(occupancy) if occupancy is not None else None
    opt = torch.optim.Adam([q for q in actor.parameters() if q.requires_grad], lr=float(lr))
    g = torch.Generator().manual_seed(int(seed))
    xt, yt = torch.as_tensor(x), torch.as_tensor(np.clip(y, -0.995, 0.995))
    losses = []
    propose = bool(getattr(fe, "has_proposal", False))
    actor.train()
    for ep in range(int(epochs)):
        perm = torch.randperm(len(xt), generator=g)
        total = total_ce = 0.0
        for k in range(0, len(xt), batch):
            idx = perm[k: k + batch]
            if occ is not None:
                fe.occupancy_override = occ[idx]
            try:
                mean, log_std, _ = actor.get_action_dist_params(xt[idx])
            finally:
                fe.occupancy_override = None
            loss = torch.nn.functional.mse_loss(torch.tanh(mean), yt[idx])
            reg = ((log_std - math.log(std)) ** 2).mean()
            loss_all = loss + 0.1 * reg
            if propose:
                ce = fe.proposal_loss(xt[idx][:, fe.d:fe.d + 2], yt[idx])
                loss_all = loss_all + ce
                total_ce += float(ce.detach()) * len(idx)
            opt.zero_grad()
            loss_all.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(xt))
        log(f"behaviour cloning epoch {ep + 1}/{epochs}: mse {losses[-1]:.4f}"
            + (f", waypoint-cell cross-entropy {total_ce / len(xt):.3f}" if propose else ""))
    actor.train(False)
    return losses


def dagger(model, env, args: SacArgs, preset, encoder, log: Callable[[str], None]) -> dict[str, Any]:
    """Behaviour cloning + DAgger warm start of the actor from the env's classical teacher.

    Round 1 executes the teacher; round r > 1 executes the cloned actor, with the teacher's
    action in a share ``bc_beta ** (r - 1)`` of robot-steps; each round's states are labelled
    by the teacher, added to the aggregate and the actor is refit on all of it.  After every
    round the actor is scored on the first held-out seed (short run) and the best round's
    actor is kept.  Returns the record stored in the metadata."""
    import copy

    rng = np.random.default_rng(args.seed)
    rounds = max(1, int(args.bc_rounds))
    xs, ys, occs, stats, losses, scores = [], [], [], [], [], []
    best: tuple[float, int, Any] | None = None
    bar = _bar(rounds, "DAgger rounds", args.progress)
    for r in range(rounds):
        actor = None if r == 0 else (lambda o: model.predict(o, deterministic=True)[0])
        beta = 1.0 if r == 0 else float(args.bc_beta) ** r
        noise = args.bc_noise if r == 0 else args.bc_noise / 4.0
        want_crops = r == 0 and args.task == "navigation" and int(args.probe_side) > 0
        crops: list | None = [] if want_crops else None
        x, y, st = collect_demonstrations(model, env, args.bc_steps, noise, rng, log, actor=actor, beta=beta, crops=crops)
        if want_crops:
            _install_probe(model, x, np.concatenate(crops), int(args.probe_side), log)
        xs.append(x)
        ys.append(y)
        occ = decode_crops(model, x)
        if occ is not None:
            occs.append(occ)
        losses += behaviour_clone(model, np.concatenate(xs), np.concatenate(ys), args.bc_epochs, args.batch_size,
                                  args.seed + r, log, std=args.bc_std, occupancy=np.concatenate(occs) if occs else None)
        ev = _quick_eval(model, args, preset, encoder)
        st["eval"] = ev
        stats.append(st)
        sc = _score(args.task, ev)
        scores.append(sc)
        if best is None or sc > best[0]:
            best = (sc, r, copy.deepcopy(model.actor.state_dict()))
        log(f"DAgger round {r + 1}/{rounds}: score {sc:.3f} (best round {best[1] + 1})")
        bar.update(1)
        bar.set_postfix_str(f"score {sc:.3f}, best {best[0]:.3f}")
    bar.close()
    polished = None
    if int(args.bc_final_epochs) > 0:
        losses += behaviour_clone(model, np.concatenate(xs), np.concatenate(ys), args.bc_final_epochs, args.batch_size,
                                  args.seed + rounds, log, std=args.bc_std,
                                  occupancy=np.concatenate(occs) if occs else None, lr=3e-4)
        polished = _quick_eval(model, args, preset, encoder)
        sc = _score(args.task, polished)
        log(f"final fit on all {sum(len(x) for x in xs)} states, {args.bc_final_epochs} epochs: score {sc:.3f}")
        if sc > best[0]:
            best = (sc, rounds, copy.deepcopy(model.actor.state_dict()))
    model.actor.load_state_dict(best[2])
    if args.critic_warmup > 0:
        warm_up_critic(model, args.critic_warmup, args.batch_size)
        log(f"critic warm-up: {args.critic_warmup} updates with the actor frozen")
    kind = type(env.teacher)
    teacher = f"{kind.__module__}.{kind.__qualname__}"
    return {"teacher": teacher, "env_steps_per_round": args.bc_steps, "rounds": rounds, "dagger": rounds > 1,
            "beta": args.bc_beta, "labelled_states": int(sum(len(x) for x in xs)), "noise": args.bc_noise,
            "epochs": args.bc_epochs, "mse": losses, "round_outcomes": stats, "round_scores": scores,
            "kept_round": best[1] + 1, "critic_warmup_updates": int(args.critic_warmup),
            "final_epochs": int(args.bc_final_epochs), "final_eval": polished,
            "kept": "final fit" if best[1] == rounds else f"round {best[1] + 1}"}


def _install_probe(model, obs: np.ndarray, crops: np.ndarray, side: int, log: Callable[[str], None]) -> None:
    """Fit the crop probe on (latent, crop) pairs and put it into every features extractor."""
    from .features import fit_crop_probe, pool_crops

    fe = model.actor.features_extractor
    d = fe.d
    cut = int(0.9 * len(obs))
    w = fit_crop_probe(obs[:cut, :d], crops[:cut], side)
    pred = np.clip(np.c_[obs[cut:, :d], np.ones(len(obs) - cut)] @ w, 0, 1) > 0.5
    true = pool_crops(crops[cut:], side).reshape(len(pred), -1) > 0.5
    iou = float((pred & true).sum() / max(1, (pred | true).sum()))
    for ext in (model.actor.features_extractor, model.critic.features_extractor, model.critic_target.features_extractor):
        ext.set_probe(w)
    log(f"crop probe {side}x{side} fitted on {cut} crops: held-out accuracy {float((pred == true).mean()):.3f}, IoU {iou:.3f}")


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, mininterval=2.0)


def _score(task: str, ev: dict) -> float:
    """One number per evaluation, higher is better (navigation: arrivals minus twice collisions,
    as shares of all target episodes begun, so a robot that stalls to the end of the world
    counts as a failure, not as nothing; exploration: mean coverage plus a bonus per world that
    reached 80 %, 1 / (1 + T80 / 100 s))."""
    if task == "navigation":
        begun = ev["finished"] + ev["unfinished"]
        return (ev["arrived"] - 2.0 * ev["collided"]) / begun if begun else 0.0
    # Exploration: mean coverage, plus for each world that reached 80 % a bonus in (0, 1] that
    # falls with T80, so reaching beats not reaching and sooner beats later.
    bonus = [1.0 / (1.0 + t / 100.0) if t is not None else 0.0 for t in ev["t80_s"]]
    return float(np.mean(ev["coverage"])) + float(np.mean(bonus))


def _quick_eval(model, args: SacArgs, preset, encoder) -> dict[str, Any]:
    """The held-out check of a DAgger round: navigation on the first evaluation seed only (a
    short world), exploration on every evaluation seed (one episode each)."""
    def predict(o):
        return model.predict(o, deterministic=True)[0]
    seeds = tuple(args.eval_seeds or (NAV_EVAL_SEEDS if args.task == "navigation" else EXPL_EVAL_SEEDS))
    if args.task == "navigation":
        return evaluate_navigation(predict, args, preset, encoder, seeds=seeds[:1], ticks=min(400, args.eval_ticks))
    return evaluate_exploration(predict, args, preset, encoder, seeds=seeds)


# ------------------------------------------------------------------------------ evaluation
def evaluate_navigation(predict: Callable[[np.ndarray], np.ndarray] | None, args: SacArgs, preset, encoder,
                        seeds=None, ticks: int | None = None, drain: bool = False) -> dict[str, Any]:
    """Held-out worlds: deterministic actions; counts finished target episodes by outcome
    (a collision also by kind, ``collision_kinds``; the robot then restarts at a free spot,
    :class:`policies.envs.NavEnvConfig` ``respawn``).

    ``predict(obs (n, D)) -> actions (n, 2)``; None evaluates the classical teacher
    (PathNavigator) on the same worlds and targets.  ``success_rate`` = arrived / finished.

    ``drain=False``: each world runs ``ticks`` ticks and the target episodes its end cuts short
    are left out (``unfinished``, one per robot or so).  The cut falls more often on long
    target episodes, such as a stalled robot's, so this flatters a controller that stalls.
    ``drain=True``: the world runs ``target_timeout`` ticks longer and only the target episodes
    begun in the first ``ticks`` ticks are counted, each to its end (arrival, collision or the
    time limit), so ``unfinished`` is 0 and every counted target had its full time limit.  The
    robots keep flying later targets meanwhile, so the traffic around them stays the same.
    ``shielded_share`` covers the first ``ticks`` ticks either way.
    """
    seeds = tuple(args.eval_seeds if seeds is None else seeds)
    ticks = int(ticks or args.eval_ticks)
    run = ticks + (int(args.target_timeout) if drain else 0)
    out = {"arrived": 0, "collided": 0, "world_collided": 0, "timeout": 0, "unfinished": 0, "ticks_to_arrive": [], "return": []}
    steps = shielded = 0
    kinds: dict[str, int] = {}
    for s in seeds:
        env = make_env(args, preset, encoder, seed=s, world_ticks=run, teacher=predict is None)
        obs = env.reset()
        ret = np.zeros(env.num_envs)
        for t in range(run):
            obs, rew, dones, infos = env.step(env.teacher_action.copy() if predict is None else predict(obs))
            ret += rew
            if t < ticks:
                steps += len(infos)
                shielded += sum(bool(info.get("shielded")) for info in infos)
            for i in np.flatnonzero(dones):
                info = infos[i]
                begun_at = t + 1 - int(info.get("ticks", 0))  # world tick at which this target was set
                if begun_at >= ticks:  # drain: a target set after the counted span
                    ret[i] = 0.0
                    continue
                if info.get("arrived"):
                    out["arrived"] += 1
                    out["ticks_to_arrive"].append(info["ticks"])
                elif info.get("collided"):
                    out["collided"] += 1
                    out["world_collided"] += int(bool(info.get("world_collision")))
                    kinds[info.get("collision_kind", "")] = kinds.get(info.get("collision_kind", ""), 0) + 1
                elif info.get("ticks", 0) >= args.target_timeout:
                    out["timeout"] += 1
                else:
                    out["unfinished"] += 1
                out["return"].append(float(ret[i]))
                ret[i] = 0.0
    fin = out["arrived"] + out["collided"] + out["timeout"]
    return {
        "seeds": list(seeds), "ticks": ticks, "drain": bool(drain), "finished": fin, "arrived": out["arrived"], "collided": out["collided"],
        "world_collided": out["world_collided"], "collision_kinds": dict(sorted(kinds.items())),
        "timeout": out["timeout"], "unfinished": out["unfinished"],
        "success_rate": out["arrived"] / fin if fin else 0.0, "collision_rate": out["collided"] / fin if fin else 0.0,
        "world_collision_rate": out["world_collided"] / fin if fin else 0.0,
        "mean_ticks_to_arrive": float(np.mean(out["ticks_to_arrive"])) if out["ticks_to_arrive"] else None,
        "mean_return": float(np.mean(out["return"])) if out["return"] else 0.0,
        "shielded_share": shielded / steps if steps else 0.0,
    }


def merge_navigation_evals(evals: list[dict[str, Any]]) -> dict[str, Any]:
    """One :func:`evaluate_navigation` record from several over disjoint worlds of the same
    length (counts summed, means weighted by what they average over)."""
    if not evals:
        raise ValueError("no navigation evaluations to merge")
    if len({(int(e["ticks"]), bool(e.get("drain", False))) for e in evals}) != 1:
        raise ValueError("navigation evaluations of different world lengths (or drain settings) cannot be merged")
    counts = ("finished", "arrived", "collided", "world_collided", "timeout", "unfinished")
    out: dict[str, Any] = {"seeds": [s for e in evals for s in e["seeds"]], "ticks": int(evals[0]["ticks"]),
                           "drain": bool(evals[0].get("drain", False))}
    out.update({k: int(sum(e[k] for e in evals)) for k in counts})
    kinds: dict[str, int] = {}
    for e in evals:
        for k, v in e["collision_kinds"].items():
            kinds[k] = kinds.get(k, 0) + int(v)
    out["collision_kinds"] = dict(sorted(kinds.items()))
    fin = out["finished"]
    out["success_rate"] = out["arrived"] / fin if fin else 0.0
    out["collision_rate"] = out["collided"] / fin if fin else 0.0
    out["world_collision_rate"] = out["world_collided"] / fin if fin else 0.0
    arrived = [(e["mean_ticks_to_arrive"], e["arrived"]) for e in evals if e["mean_ticks_to_arrive"] is not None]
    out["mean_ticks_to_arrive"] = (sum(m * n for m, n in arrived) / sum(n for _, n in arrived)) if arrived else None
    ended = [(e["mean_return"], e["finished"] + e["unfinished"]) for e in evals]
    total = sum(n for _, n in ended)
    out["mean_return"] = sum(m * n for m, n in ended) / total if total else 0.0
    worlds = [(e["shielded_share"], len(e["seeds"])) for e in evals]  # every world: same robots x ticks
    out["shielded_share"] = sum(m * n for m, n in worlds) / sum(n for _, n in worlds)
    return out


def evaluate_exploration(predict, args: SacArgs, preset, encoder, seeds=None) -> dict[str, Any]:
    """Held-out worlds: one exploration episode each; final coverage and T80 (s)."""
    seeds = tuple(args.eval_seeds if seeds is None else seeds)
    cov, t80, ret = [], [], []
    for s in seeds:
        env = make_env(args, preset, encoder, seed=s)
        obs = env.reset()
        total = 0.0
        while True:
            obs, rew, dones, infos = env.step(predict(obs))
            total += float(np.mean(rew))
            if dones[0]:
                cov.append(float(infos[0]["coverage"]))
                t80.append(infos[0]["ticks"] * preset.world.dt if infos[0]["is_success"] else None)
                break
        ret.append(total)
    return {"seeds": list(seeds), "coverage": cov, "t80_s": t80, "mean_return": float(np.mean(ret)),
            "success_rate": float(np.mean([c >= preset.episode.stop_coverage for c in cov]))}


# ------------------------------------------------------------------------------ outputs
def paths_for(out: str | Path) -> dict[str, Path]:
    out = Path(out)
    stem = out.with_suffix("")
    ck = Path(str(stem) + ".ckpt")
    return {"weights": out, "meta": Path(str(stem) + ".json"), "curve": Path(str(stem) + ".curve.png"),
            "ckpt": ck, "last": ck / "last.zip", "state": ck / "state.json", "buffer": ck / "buffer.pkl"}


def plot_curve(path: Path, history: list[dict], train_log: list[dict], task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    if history:
        x = [h["timesteps"] for h in history]
        if task == "navigation":
            ax[0].plot(x, [h["eval"]["success_rate"] for h in history], "o-", label="arrived (held-out)")
            ax[0].plot(x, [h["eval"]["collision_rate"] for h in history], "s-", label="collided (held-out)")
        else:
            ax[0].plot(x, [np.mean(h["eval"]["coverage"]) for h in history], "o-", label="final coverage (held-out)")
        ax[0].set_ylim(-0.02, 1.02)
        ax[0].legend()
    ax[0].set_xlabel("transitions")
    ax[0].set_title(f"{task}: evaluation")
    if train_log:
        ax[1].plot([t["timesteps"] for t in train_log], [t["value"] for t in train_log], ".-")
    ax[1].set_xlabel("transitions")
    ax[1].set_title("training: arrived fraction (last 100)" if task == "navigation" else "training: mean macro reward")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__, "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gymnasium.__version__, "numpy": np.__version__}


# ------------------------------------------------------------------------------ training
def train(args: SacArgs, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train (or resume) one policy; returns the metadata written beside the weights."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(max(1, int(args.threads)))
    t_start = time.time()
    preset = _preset(args)
    encoder, ae_source = _encoder(args, preset)
    p = paths_for(args.out)
    p["ckpt"].mkdir(parents=True, exist_ok=True)
    use_teacher = args.bc_steps > 0
    env = make_env(args, preset, encoder, seed=args.seed, teacher=use_teacher)
    if args.reward_scale != 1.0:
        from .envs import ScaledReward

        env = ScaledReward(env, float(args.reward_scale))
    state: dict[str, Any] = {"timesteps": 0, "history": [], "train_log": [], "bc": None, "best": None, "wall_s": 0.0}
    if args.resume:
        if not p["last"].exists() or not p["state"].exists():
            raise FileNotFoundError(f"nothing to resume: no checkpoint at {p['last']} (start without --resume)")
        state = json.loads(p["state"].read_text())
        state["wall_s_before"] = float(state.get("wall_s", 0.0))
        if state.get("task") != args.task or state.get("preset") != preset.name:
            raise ValueError(f"checkpoint {p['last']} is for {state.get('task')}/{state.get('preset')}, not {args.task}/{preset.name}")
        model = SAC.load(p["last"], env=env, device="cpu")
        share_frozen_decoder(model)
        arch, buf = state["net_arch"], model.buffer_size
        if p["buffer"].exists():
            model.load_replay_buffer(p["buffer"])
        model.learning_starts = min(model.learning_starts, model.num_timesteps + args.batch_size)
        log(f"resumed at {model.num_timesteps} transitions from {p['last']}")
    else:
        model, arch, buf = make_model(args, env, preset, encoder)
        state.update(task=args.task, preset=preset.name, net_arch=arch, buffer_size=buf)
        if use_teacher:
            state["bc"] = dagger(model, env, args, preset, encoder, log)
            env.reset()  # the learner starts on fresh worlds after the demonstrations
    model.set_random_seed(args.seed)

    def predict(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    def evaluate() -> dict[str, Any]:
        if args.task == "navigation":
            return evaluate_navigation(predict, args, preset, encoder)
        return evaluate_exploration(predict, args, preset, encoder)

    def score(ev: dict) -> float:
        return _score(args.task, ev)

    def write_outputs(final: bool = False) -> dict[str, Any]:
        state["wall_s"] = state.get("wall_s_before", 0.0) + time.time() - t_start
        state["timesteps"] = int(model.num_timesteps)
        model.save(p["last"])
        if args.save_buffer:
            model.save_replay_buffer(p["buffer"])
        p["state"].write_text(json.dumps(state, indent=1, default=float))
        if not p["weights"].exists() or state.get("best") is None:
            model.save(p["weights"])
        plot_curve(p["curve"], state["history"], state["train_log"], args.task)
        meta = {
            "format": "swarm-sac/1", "task": args.task, "preset": preset.name,
            "obs_dim": int(env.observation_space.shape[0]), "action_dim": 2,
            "latent_dim": int(encoder.latent_dim), "max_neighbours": int(preset.mind.max_neighbours),
            "net_arch": arch, "activation": "LeakyReLU", "buffer_size": int(buf),
            "timesteps": int(model.num_timesteps), "n_agents": args.n_agents, "seed": args.seed,
            "autoencoder": ae_source,
            "tricks": {"behaviour_cloning": state.get("bc"), "robots_per_world": args.n_agents,
                       "batched_encoder": True, "target_max_px": args.target_max_px if args.task == "navigation" else None},
            "navigator": ((args.nav_policy + (" behind the safety shield" if args.shield else "")) if args.nav_policy
                          else "classical PathNavigator") if args.task == "exploration" else None,
            "best": state.get("best"), "evaluations": state["history"], "wall_s": state["wall_s"],
            "finished": final, "args": {f.name: getattr(args, f.name) if f.name != "preset" else preset.name for f in fields(args)},
            "versions": _versions(), "weights": str(p["weights"]),
        }
        p["meta"].write_text(json.dumps(meta, indent=1, default=float))
        return meta

    class Callback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_eval = (state["timesteps"] // args.eval_every + 1) * args.eval_every
            self.outcomes: list[float] = []
            self.bar = None

        def _on_training_start(self) -> None:
            if args.progress:
                from tqdm import tqdm

                self.bar = tqdm(total=args.steps, initial=min(self.model.num_timesteps, args.steps), unit="tr",
                                desc=f"{args.task} SAC", mininterval=5.0)

        def _on_step(self) -> bool:
            n = self.training_env.num_envs
            if self.bar is not None:
                self.bar.update(n)
            for info, done, r in zip(self.locals["infos"], self.locals["dones"], self.locals["rewards"]):
                if args.task == "navigation" and done and "arrived" in info:
                    self.outcomes.append(float(info["arrived"]))
                elif args.task == "exploration":
                    self.outcomes.append(float(r))
            if self.num_timesteps >= self.next_eval:
                self.next_eval += args.eval_every
                self.checkpoint()
            if args.max_minutes is not None and time.time() - t_start > 60.0 * args.max_minutes:
                log(f"wall-time limit of {args.max_minutes} min reached at {self.num_timesteps} transitions")
                return False
            return True

        def checkpoint(self) -> None:
            ev = evaluate()
            t = int(self.model.num_timesteps)
            state["history"].append({"timesteps": t, "wall_s": time.time() - t_start, "eval": ev})
            if self.outcomes:
                state["train_log"].append({"timesteps": t, "value": float(np.mean(self.outcomes[-100:]))})
            sc = score(ev)
            if state.get("best") is None or sc > state["best"]["score"]:
                state["best"] = {"timesteps": t, "score": sc, "eval": ev}
                self.model.save(p["weights"])
            log(f"[{t} transitions, {time.time() - t_start:.0f} s] eval: " + json.dumps(
                {k: v for k, v in ev.items() if k not in ("seeds",)}, default=float))
            write_outputs()

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.close()

    cb = Callback()
    if not args.resume and state["timesteps"] == 0 and state.get("history") == []:
        # evaluation of the starting point (after behaviour cloning, if any)
        model.num_timesteps = 0
        cb.model = model
        cb.checkpoint()
    remaining = max(0, args.steps - int(model.num_timesteps))
    if remaining:
        model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=False, progress_bar=False)
    if not state["history"] or state["history"][-1]["timesteps"] != model.num_timesteps:
        cb.model = model
        cb.checkpoint()
    meta = write_outputs(final=True)
    env.close()
    return meta


# ------------------------------------------------------------------------------ CLI
def _add_arguments(p: argparse.ArgumentParser, task: str) -> None:
    d = SacArgs()
    p.add_argument("--preset", default="small", help="config preset (small | paper)")
    p.add_argument("--steps", type=int, default=d.steps, help="transitions to train (robot-steps)")
    p.add_argument("--out", required=True, help="weights file (.zip); metadata, curve, checkpoints beside it")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-agents", type=int, default=d.n_agents if task == "navigation" else 5)
    p.add_argument("--net-arch", type=lambda s: [int(v) for v in s.split(",")], default=None,
                   help="hidden layers, e.g. 1024,512,512,128 (default: paper nets for paper, 256,256 for small)")
    p.add_argument("--buffer-gib", type=float, default=d.buffer_gib)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--gradient-steps", type=int, default=d.gradient_steps)
    p.add_argument("--eval-every", type=int, default=d.eval_every if task == "navigation" else 500)
    p.add_argument("--eval-seeds", type=lambda s: tuple(int(v) for v in s.split(",")), default=None,
                   help="held-out evaluation seeds, comma-separated")
    p.add_argument("--eval-ticks", type=int, default=d.eval_ticks, help="ticks per navigation evaluation world")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (with a checkpoint) after this wall time")
    p.add_argument("--resume", action="store_true", help="continue from <out stem>.ckpt/last.zip")
    p.add_argument("--save-buffer", action="store_true", help="checkpoint the replay buffer too (large)")
    p.add_argument("--autoencoder", default="preset", help="preset | random | PATH.pt")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads")
    p.add_argument("--learning-rate", type=float, default=d.learning_rate)
    p.add_argument("--ent-coef", default=d.ent_coef, help="SAC entropy coefficient: a number, auto or auto_<initial>")
    p.add_argument("--probe-side", type=int, default=d.probe_side, help="navigation: crop probe side in cells (odd; 0 = off)")
    if task == "navigation":
        p.add_argument("--crop-decoder", action="store_true",
                       help="read the latent through the autoencoder's frozen decoder + a CNN (instead of --probe-side)")
        p.add_argument("--teacher-margin", type=float, default=d.teacher_margin,
                       help="extra obstacle clearance (px) of the classical teacher")
        p.add_argument("--teacher-sight", type=int, default=d.teacher_sight,
                       help="the teacher plans on this many cells around the robot only (18 = the crop; 0: whole map)")
        p.add_argument("--shield", action="store_true",
                       help="the policy acts through the classical safety shield (training and evaluations)")
        p.add_argument("--shield-goal-pull", type=float, default=d.shield_goal_pull,
                       help="with --shield: a replaced action is steered this much (share of vmax) toward the target")
        p.add_argument("--guide-ahead", type=float, default=d.guide_ahead,
                       help="route guidance: observe the point this far (px) ahead on the grid path to the target "
                            "instead of the target itself (0: off, the paper's observation)")
        p.add_argument("--shield-slide-ticks", type=int, default=d.shield_slide_ticks,
                       help="with --shield-goal-pull: ticks a robot the shield holds at rest slides along the wall (0: off)")
        p.add_argument("--shield-stall-ticks", type=int, default=d.shield_stall_ticks,
                       help="with --shield-goal-pull: ticks a robot may barely move before the shield steers it "
                            "toward its target for as long (0: off)")
    p.add_argument("--reward-scale", type=float, default=d.reward_scale, help="factor on the rewards the learner sees")
    p.add_argument("--bc-std", type=float, default=d.bc_std, help="std the cloned Gaussian policy is pulled toward")
    p.add_argument("--features", choices=("flat", "relative"), default=None,
                   help="network input layer (default: flat = the paper's MLP for paper, relative for small)")
    p.add_argument("--bc-steps", type=int, default=0,
                   help="teacher VecEnv steps per round of the behaviour-cloning warm start (0: SAC from scratch; "
                        "the shipped small weights used 2000 x 6 rounds for navigation (--teacher-sight 18), 80 x 10 for exploration "
                        "(--map-decoder), "
                        "see policies/weights/*.json)")
    p.add_argument("--bc-epochs", type=int, default=d.bc_epochs)
    p.add_argument("--bc-noise", type=float, default=d.bc_noise if task == "navigation" else 0.1)
    p.add_argument("--bc-final-epochs", type=int, default=d.bc_final_epochs,
                   help="after the rounds, more epochs on the whole aggregate (kept if it scores best)")
    p.add_argument("--bc-rounds", type=int, default=d.bc_rounds, help="demonstration rounds; > 1 adds DAgger rounds")
    p.add_argument("--bc-beta", type=float, default=d.bc_beta, help="DAgger: teacher share bc_beta**(round-1)")
    p.add_argument("--critic-warmup", type=int, default=d.critic_warmup, help="critic-only SAC updates after cloning")
    if task == "navigation":
        p.add_argument("--target-max-px", type=float, default=d.target_max_px, help="max target distance (<= 0: anywhere)")
    else:
        p.add_argument("--nav-policy", default=None, help="frozen navigation weights (.zip); default: classical PathNavigator")
        p.add_argument("--nav-shield", action="store_true",
                       help="with --nav-policy: its accelerations pass the safety shield, tuned as the learned-shield "
                            "planner's (train the waypoints over the navigator they will fly with)")
        p.add_argument("--max-ticks", type=int, default=None, help="tick limit per exploration episode")
        p.add_argument("--label-every", type=int, default=0, help="DAgger: extra teacher labels every K ticks of a macro step")
        p.add_argument("--map-decoder", action="store_true",
                       help="read the latent through the autoencoder's frozen decoder: the exploration map centred on "
                            "the robot, into a CNN")
        p.add_argument("--map-grid", type=int, default=d.map_grid, help="with --map-decoder: cells per side of that map")
        p.add_argument("--neighbour-knots", type=int, default=d.neighbour_knots,
                       help="with --map-decoder: the waypoint proposal also scores each cell's distance to the "
                            "neighbours, piecewise linear over this many map cells (0: off)")
        p.add_argument("--teacher", choices=CONTROLLERS, default=d.expl_teacher,
                       help="the classical planner the warm start clones (frontier: nearest frontier; utility: "
                            "coordinated cost-utility)")


def args_from_namespace(ns: argparse.Namespace, task: str) -> SacArgs:
    a = SacArgs(task=task, preset=ns.preset, out=ns.out, steps=ns.steps, seed=ns.seed, n_agents=ns.n_agents,
                net_arch=ns.net_arch, buffer_gib=ns.buffer_gib, batch_size=ns.batch_size, gradient_steps=ns.gradient_steps,
                eval_every=ns.eval_every, max_minutes=ns.max_minutes, resume=ns.resume, save_buffer=ns.save_buffer,
                autoencoder=ns.autoencoder, progress=not ns.no_progress, eval_ticks=ns.eval_ticks)
    if ns.eval_seeds:
        a.eval_seeds = ns.eval_seeds
    elif task == "exploration":
        a.eval_seeds = EXPL_EVAL_SEEDS
    a.bc_steps, a.bc_epochs, a.bc_noise, a.bc_rounds = ns.bc_steps, ns.bc_epochs, ns.bc_noise, ns.bc_rounds
    a.bc_beta, a.critic_warmup, a.features, a.threads = ns.bc_beta, ns.critic_warmup, ns.features, max(1, ns.threads)
    a.learning_rate, a.ent_coef, a.reward_scale, a.bc_std = ns.learning_rate, ns.ent_coef, ns.reward_scale, ns.bc_std
    a.probe_side, a.bc_final_epochs = ns.probe_side, max(0, ns.bc_final_epochs)
    if a.probe_side and (a.probe_side < 3 or a.probe_side % 2 == 0):
        raise ValueError(f"--probe-side must be 0 or an odd number >= 3, got {a.probe_side}")
    if not (a.reward_scale > 0 and math.isfinite(a.reward_scale)):
        raise ValueError(f"--reward-scale must be a finite number > 0, got {a.reward_scale}")
    if not a.bc_std > 0:
        raise ValueError(f"--bc-std must be > 0, got {a.bc_std}")
    if not 0.0 <= a.bc_beta <= 1.0:
        raise ValueError(f"--bc-beta must be in [0, 1], got {a.bc_beta}")
    if task == "navigation":
        a.target_max_px = None if ns.target_max_px is None or ns.target_max_px <= 0 else ns.target_max_px
        a.crop_decoder, a.teacher_margin, a.shield = bool(ns.crop_decoder), float(ns.teacher_margin), bool(ns.shield)
        a.teacher_sight, a.shield_goal_pull = int(ns.teacher_sight), float(ns.shield_goal_pull)
        a.shield_slide_ticks, a.guide_ahead = int(ns.shield_slide_ticks), float(ns.guide_ahead)
        if not (a.guide_ahead == 0.0 or 16.0 <= a.guide_ahead <= 200.0):
            raise ValueError(f"--guide-ahead must be 0 (off) or in [16, 200] px (beyond the 15 px arrival radius), "
                             f"got {ns.guide_ahead}")
        a.shield_stall_ticks = int(ns.shield_stall_ticks)
        for flag, value in (("--shield-slide-ticks", a.shield_slide_ticks), ("--shield-stall-ticks", a.shield_stall_ticks)):
            if value < 0:
                raise ValueError(f"{flag} must be >= 0 ticks, got {value}")
        if not (0.0 <= a.shield_goal_pull <= 2.0):
            raise ValueError(f"--shield-goal-pull must be in [0, 2] (share of vmax), got {a.shield_goal_pull}")
        if a.teacher_sight < 0:
            raise ValueError(f"--teacher-sight must be >= 0 cells, got {a.teacher_sight}")
        if a.crop_decoder and a.probe_side:
            raise ValueError("--crop-decoder and --probe-side are two ways to read the crop: give one")
        if not (0.0 <= a.teacher_margin <= 5.0):
            raise ValueError(f"--teacher-margin must be in [0, 5] px, got {a.teacher_margin}")
    else:
        a.nav_policy, a.expl_max_ticks, a.label_every = ns.nav_policy, ns.max_ticks, max(0, ns.label_every)
        a.shield = bool(ns.nav_shield)
        if a.shield and not a.nav_policy:
            raise ValueError("--nav-shield shields the learned navigator: it needs --nav-policy")
        a.map_decoder, a.map_grid = bool(ns.map_decoder), int(ns.map_grid)
        if not 4 <= a.map_grid <= 256:
            raise ValueError(f"--map-grid must be in [4, 256] cells, got {a.map_grid}")
        a.neighbour_knots, a.expl_teacher = int(ns.neighbour_knots), str(ns.teacher)
        if not 0 <= a.neighbour_knots <= 64:
            raise ValueError(f"--neighbour-knots must be in [0, 64] map cells, got {a.neighbour_knots}")
        if a.neighbour_knots and not a.map_decoder:
            raise ValueError("--neighbour-knots is part of the waypoint proposal: it needs --map-decoder")
    return a


def _run(task: str) -> Callable[[argparse.Namespace], int]:
    def run(ns: argparse.Namespace) -> int:
        from sim.config import get_preset

        import sys

        try:
            get_preset(ns.preset)  # ValueError naming the presets
            args = args_from_namespace(ns, task)
            meta = train(args, log=lambda s: print(s, flush=True))
        except (FileNotFoundError, ValueError) as exc:  # missing AE weights, bad checkpoint, bad preset
            print(f"swarm train {task}: error: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 2
        best = meta.get("best") or {}
        print(f"wrote {meta['weights']} ({meta['timesteps']} transitions); best evaluation: "
              f"{json.dumps(best.get('eval', {}), default=float)}")
        return 0

    return run


def register_sac_commands(train_sub: argparse._SubParsersAction) -> dict[str, argparse.ArgumentParser]:
    """Add ``swarm train navigation`` and ``swarm train exploration`` (argparse only, no torch);
    returns their parsers by name."""
    parsers = {}
    for task, help_ in (("navigation", "train the navigation SAC policy (paper Sec. 6.2)"),
                        ("exploration", "train the exploration SAC policy over a frozen navigator (paper Sec. 6.3)")):
        p = train_sub.add_parser(task, help=help_, description=help_ + "; writes PATH, PATH stem .json/.curve.png/.ckpt")
        _add_arguments(p, task)
        p.set_defaults(func=_run(task))
        parsers[task] = p
    return parsers


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m policies.train_sac")
    sub = parser.add_subparsers(dest="task", required=True)
    register_sac_commands(sub)
    ns = parser.parse_args(argv)
    return ns.func(ns)


if __name__ == "__main__":
    raise SystemExit(main())
