"""The warm start: demonstrations from a classical teacher (DART-style noise), behaviour
cloning of the actor, DAgger rounds, the crop probe, critic-only updates after cloning."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .args import SacArgs
from .evaluation import quick_eval, score_of
from .outputs import progress_bar


def _next_obs(next_obs: np.ndarray, dones: np.ndarray, infos: list[dict]) -> np.ndarray:
    real = next_obs.copy()
    for i in np.flatnonzero(dones):
        real[i] = infos[i]["terminal_observation"]
    return real


def collect_demonstrations(model, env, steps: int, noise: float, rng: np.random.Generator, log: Callable[[str], None],
                           actor: Callable[[np.ndarray], np.ndarray] | None = None, beta: float = 1.0,
                           crops: list | None = None, contexts: Any = None):
    """Run ``steps`` VecEnv steps and label every visited state with the teacher's action.

    ``contexts``: a :class:`policies.sac.safety.ContextRecorder` that also records each
    labelled state for the braking-safety term.  Round 1 (``actor`` None) executes the teacher; a DAgger round executes, per robot and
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
        if contexts is not None:
            contexts.record(env)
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


def warm_up_critic(model, updates: int, batch: int) -> None:
    """``updates`` SAC updates with the actor's parameters left unchanged (critics and the
    entropy coefficient learn); needs a filled replay buffer."""
    from stable_baselines3.common.logger import configure

    if updates <= 0:
        return
    if getattr(model, "_logger", None) is None:
        model.set_logger(configure(None, []))
    from .finetune import AnchoredOptimizer

    real = model.actor.optimizer
    before = {k: v.clone() for k, v in model.actor.state_dict().items()}
    # every one of these steps falls in the wrapper's delay: the actor never moves
    model.actor.optimizer = AnchoredOptimizer(real, model.actor, None, model.replay_buffer, 0.0, batch, delay=int(updates))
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
                    std: float = 0.2, occupancy: np.ndarray | None = None, lr: float = 1e-3,
                    safety: tuple[dict[str, np.ndarray], Any, Any] | None = None) -> list[float]:
    """MSE of the actor's deterministic (tanh-squashed) action against the teacher's labels.

    The Gaussian's log std (which MSE never sees) is pulled toward ``log(std)`` at the same
    time, so the SAC rollouts that follow start from a policy that acts like the clone plus
    modest noise rather than from a near-uniform one (SB3 initialises log std at 0, i.e. std 1
    before the tanh).  ``occupancy``: :func:`decode_crops` of ``x``, for a crop-decoder actor.
    An exploration map read-out (``--map-decoder``) also learns its waypoint proposal: the
    cross-entropy of its cell scores against the teacher's waypoint cell is added to the loss.
    ``safety``: (contexts of ``x``, :class:`policies.sac.safety.SafetyLossConfig`, the world
    config) adds ``weight`` x the braking-safety penalty of the deterministic action."""
    import torch

    actor = model.actor
    fe = actor.features_extractor
    occ = torch.as_tensor(occupancy) if occupancy is not None else None
    opt = torch.optim.Adam([q for q in actor.parameters() if q.requires_grad], lr=float(lr))
    g = torch.Generator().manual_seed(int(seed))
    xt, yt = torch.as_tensor(x), torch.as_tensor(np.clip(y, -0.995, 0.995))
    losses = []
    propose = bool(getattr(fe, "has_proposal", False))
    if safety is not None:
        from .safety import braking_penalty

        ctx_all, safe_cfg, world = safety
        if len(next(iter(ctx_all.values()))) != len(x):
            raise ValueError("safety contexts and states differ in number")
    actor.train()
    for ep in range(int(epochs)):
        perm = torch.randperm(len(xt), generator=g)
        total = total_ce = total_pen = 0.0
        for k in range(0, len(xt), batch):
            idx = perm[k: k + batch]
            if occ is not None:
                fe.occupancy_override = occ[idx]
            try:
                mean, log_std, _ = actor.get_action_dist_params(xt[idx])
            finally:
                fe.occupancy_override = None
            act = torch.tanh(mean)
            loss = torch.nn.functional.mse_loss(act, yt[idx])
            reg = ((log_std - math.log(std)) ** 2).mean()
            loss_all = loss + 0.1 * reg
            if safety is not None:
                rows = idx.numpy()
                pen = braking_penalty(act, {k: torch.as_tensor(v[rows]) for k, v in ctx_all.items()}, world, safe_cfg).mean()
                loss_all = loss_all + float(safe_cfg.weight) * pen
                total_pen += float(pen.detach()) * len(idx)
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
            + (f", waypoint-cell cross-entropy {total_ce / len(xt):.3f}" if propose else "")
            + (f", braking-safety penalty {total_pen / len(xt):.4f}" if safety is not None else ""))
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
    recorder, safety = None, None
    if args.task == "navigation" and float(args.safety_weight) > 0:
        from .safety import ContextRecorder, SafetyLossConfig

        recorder = ContextRecorder(SafetyLossConfig(weight=float(args.safety_weight), margin_px=float(args.safety_margin),
                                                    robot_margin_px=float(args.safety_margin)))
    best: tuple[float, int, Any] | None = None
    bar = progress_bar(rounds, "DAgger rounds", args.progress)
    for r in range(rounds):
        actor = None if r == 0 else (lambda o: model.predict(o, deterministic=True)[0])
        beta = 1.0 if r == 0 else float(args.bc_beta) ** r
        noise = args.bc_noise if r == 0 else args.bc_noise / 4.0
        want_crops = r == 0 and args.task == "navigation" and int(args.probe_side) > 0
        crops: list | None = [] if want_crops else None
        x, y, st = collect_demonstrations(model, env, args.bc_steps, noise, rng, log, actor=actor, beta=beta, crops=crops,
                                          contexts=recorder)
        if recorder is not None:
            safety = (recorder.arrays(), recorder.cfg, preset.world)
        if crops is not None:
            install_probe(model, x, np.concatenate(crops), int(args.probe_side), log)
        xs.append(x)
        ys.append(y)
        occ = decode_crops(model, x)
        if occ is not None:
            occs.append(occ)
        losses += behaviour_clone(model, np.concatenate(xs), np.concatenate(ys), args.bc_epochs, args.batch_size,
                                  args.seed + r, log, std=args.bc_std, occupancy=np.concatenate(occs) if occs else None,
                                  safety=safety)
        ev = quick_eval(model, args, preset, encoder)
        st["eval"] = ev
        stats.append(st)
        sc = score_of(args.task, ev)
        scores.append(sc)
        if best is None or sc > best[0]:
            best = (sc, r, copy.deepcopy(model.actor.state_dict()))
        log(f"DAgger round {r + 1}/{rounds}: score {sc:.3f} (best round {best[1] + 1})")
        bar.update(1)
        bar.set_postfix_str(f"score {sc:.3f}, best {best[0]:.3f}")
    bar.close()
    assert best is not None  # rounds >= 1
    polished = None
    if int(args.bc_final_epochs) > 0:
        losses += behaviour_clone(model, np.concatenate(xs), np.concatenate(ys), args.bc_final_epochs, args.batch_size,
                                  args.seed + rounds, log, std=args.bc_std,
                                  occupancy=np.concatenate(occs) if occs else None, lr=3e-4, safety=safety)
        polished = quick_eval(model, args, preset, encoder)
        sc = score_of(args.task, polished)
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
            "safety_loss": None if recorder is None else {"weight": recorder.cfg.weight, "margin_px": recorder.cfg.margin_px,
                                                          "robot_margin_px": recorder.cfg.robot_margin_px,
                                                          "horizon_ticks": recorder.cfg.horizon},
            "kept": "final fit" if best[1] == rounds else f"round {best[1] + 1}"}


def install_probe(model, obs: np.ndarray, crops: np.ndarray, side: int, log: Callable[[str], None]) -> None:
    """Fit the crop probe on (latent, crop) pairs and put it into every features extractor."""
    from ..features import fit_crop_probe, pool_crops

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
