"""``swarm train navigation|exploration``: flags (their defaults are :class:`SacArgs`'s), their
checks, and the command that runs :func:`policies.sac.training.train`."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path

from agents.planning.controller import CONTROLLERS

from .args import EXPL_EVAL_SEEDS, SacArgs
from .training import train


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
        p.add_argument("--safety-weight", type=float, default=d.safety_weight,
                       help="weight of the braking-safety term in the clone's loss (0: plain imitation)")
        p.add_argument("--safety-margin", type=float, default=d.safety_margin,
                       help="clearance (px) the braking-safety term keeps beyond the collision rule")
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
    p.add_argument("--init-from", default=None, metavar="PATH.zip",
                   help="start SAC from this policy's weights (e.g. the shipped clone) instead of cloning again")
    p.add_argument("--actor-delay", type=int, default=d.actor_delay,
                   help="first SAC updates that train the critics only (the actor keeps its start)")
    p.add_argument("--anchor", type=float, default=d.anchor,
                   help="weight of the pull toward the starting policy's actions in every actor update (0: off)")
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
    a.init_from, a.actor_delay, a.anchor = ns.init_from, int(ns.actor_delay), float(ns.anchor)
    if a.actor_delay < 0:
        raise ValueError(f"--actor-delay must be >= 0 updates, got {a.actor_delay}")
    if not (a.anchor >= 0 and math.isfinite(a.anchor)):
        raise ValueError(f"--anchor must be a finite number >= 0, got {ns.anchor}")
    if a.init_from and not Path(a.init_from).is_file():
        raise ValueError(f"--init-from: no file {a.init_from}")
    if a.init_from and a.bc_steps:
        raise ValueError("--init-from starts from a trained policy: drop --bc-steps (or clone from scratch without it)")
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
        a.safety_weight, a.safety_margin = float(ns.safety_weight), float(ns.safety_margin)
        if not (0.0 <= a.safety_weight < math.inf):
            raise ValueError(f"--safety-weight must be a finite number >= 0, got {ns.safety_weight}")
        if not (0.0 <= a.safety_margin <= 5.0):
            raise ValueError(f"--safety-margin must be in [0, 5] px, got {ns.safety_margin}")
        if a.safety_weight and not a.bc_steps:
            raise ValueError("--safety-weight shapes the imitation warm start: it needs --bc-steps")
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
        import sys

        from sim.config import get_preset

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
    parser = argparse.ArgumentParser(prog="python -m policies.sac.cli")
    sub = parser.add_subparsers(dest="task", required=True)
    register_sac_commands(sub)
    ns = parser.parse_args(argv)
    return ns.func(ns)


if __name__ == "__main__":
    raise SystemExit(main())
