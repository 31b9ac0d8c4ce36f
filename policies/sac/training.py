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
(docs/design.md "Learning on CPUs"), so in a two-hour CPU budget the small net gets ~3x the updates, and the input
(2066 floats) is dominated by the 2048-d latent, whose first layer sets most of the cost
anyway.  The replay buffer is sized for 24 GiB (obs + next obs float32) and capped at the
number of transitions the run can produce.

CPU tricks (docs/design.md "Learning on CPUs", all optional, all recorded in the metadata):
``--bc-steps`` runs the classical :class:`agents.planning.navigation.PathNavigator` as a
teacher (DART-style: its action plus Gaussian noise is executed, the clean action is the
label), pre-fills the replay buffer with those transitions and warm-starts the actor by
behaviour cloning (MSE of the deterministic action); N robots per world (N transitions per
tick); encoder calls batched once per tick.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import fields
from typing import Any

import numpy as np

from .args import SacArgs
from .evaluation import evaluate_exploration, evaluate_navigation, score_of
from .factories import encoder_of, make_env, make_model, preset_of, share_frozen_decoder
from .finetune import install_anchor, load_start
from .imitation import dagger
from .outputs import paths_for, plot_curve, save_policy, versions


def _sha256_of(source: str) -> str | None:
    """sha256 of the autoencoder file a run reads (None for a random encoder)."""
    import hashlib
    from pathlib import Path

    path = Path(source)
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def _start_actor(path: str) -> dict[str, Any]:
    """The actor state dict of the SB3 file ``path``."""
    from stable_baselines3 import SAC

    return SAC.load(path, device="cpu").actor.state_dict()


def train(args: SacArgs, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train (or resume) one policy; returns the metadata written beside the weights."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(max(1, int(args.threads)))
    t_start = time.time()
    preset = preset_of(args)
    encoder, ae_source = encoder_of(args, preset)
    ae_sha = _sha256_of(ae_source)
    p = paths_for(args.out)
    p["ckpt"].mkdir(parents=True, exist_ok=True)
    use_teacher = args.bc_steps > 0
    env = make_env(args, preset, encoder, seed=args.seed, teacher=use_teacher)
    if args.reward_scale != 1.0:
        from ..envs import ScaledReward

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
        if args.init_from:
            state["init_from"] = load_start(model, args.init_from, ae_sha)
            model.learning_starts = 0  # the buffer fills with the starting policy's own actions
            log(f"starting from {args.init_from} ({state['init_from']['its_timesteps']} SAC transitions in it)")
        if use_teacher:
            state["bc"] = dagger(model, env, args, preset, encoder, log)
            env.reset()  # the learner starts on fresh worlds after the demonstrations
        state["sac_start_updates"] = int(model._n_updates)
        state["sac_start_timesteps"] = int(model.num_timesteps)
    anchor = install_anchor(model, args.anchor, args.actor_delay, args.batch_size)
    if anchor is not None and args.resume:
        if args.init_from:  # the anchor is the run's starting point, not the resumed actor
            anchor.start.load_state_dict(_start_actor(args.init_from))
        anchor.updates = int(model._n_updates) - int(state.get("sac_start_updates", 0))
    model.set_random_seed(args.seed)

    def predict(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    def evaluate() -> dict[str, Any]:
        if args.task == "navigation":
            return evaluate_navigation(predict, args, preset, encoder)
        return evaluate_exploration(predict, args, preset, encoder)

    def score(ev: dict) -> float:
        return score_of(args.task, ev)

    def write_outputs(final: bool = False) -> dict[str, Any]:
        state["wall_s"] = state.get("wall_s_before", 0.0) + time.time() - t_start
        state["timesteps"] = int(model.num_timesteps)
        model.save(p["last"])
        if args.save_buffer:
            model.save_replay_buffer(p["buffer"])
        p["state"].write_text(json.dumps(state, indent=1, default=float))
        if not p["weights"].exists() or state.get("best") is None:
            save_policy(model, p["weights"])
        actor_from = None
        if anchor is not None and anchor.delay > 0:  # the first actor update, in transitions
            actor_from = int(state.get("sac_start_timesteps", 0)) + anchor.delay * int(args.n_agents) // max(1, args.gradient_steps)
        plot_curve(p["curve"], state["history"], state["train_log"], args.task, actor_from=actor_from,
                   kept=(state.get("best") or {}).get("timesteps"))
        meta = {
            "format": "swarm-sac/1", "task": args.task, "preset": preset.name,
            "obs_dim": int(env.observation_space.shape[0]), "action_dim": 2,
            "latent_dim": int(encoder.latent_dim), "max_neighbours": int(preset.mind.max_neighbours),
            "net_arch": arch, "activation": "LeakyReLU", "buffer_size": int(buf),
            "timesteps": int(model.num_timesteps), "n_agents": args.n_agents, "seed": args.seed,
            "autoencoder": ae_source, "autoencoder_sha256": ae_sha,
            "tricks": {"behaviour_cloning": state.get("bc"), "robots_per_world": args.n_agents,
                       "fine_tune": {"init_from": state.get("init_from"), "actor_delay": args.actor_delay,
                                     "anchor": args.anchor,
                                     "actor_updates": max(0, (anchor.updates - anchor.delay) if anchor is not None
                                                          else int(model._n_updates) - int(state.get("sac_start_updates", 0)))},
                       "batched_encoder": True, "target_max_px": args.target_max_px if args.task == "navigation" else None},
            "navigator": ((args.nav_policy + (" behind the safety shield" if args.shield else "")) if args.nav_policy
                          else "classical PathNavigator") if args.task == "exploration" else None,
            "best": state.get("best"), "evaluations": state["history"], "wall_s": state["wall_s"],
            "finished": final, "args": {f.name: getattr(args, f.name) if f.name != "preset" else preset.name for f in fields(args)},
            "versions": versions(), "weights": str(p["weights"]),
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
                save_policy(self.model, p["weights"])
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
