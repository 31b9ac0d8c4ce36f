"""The arguments of one SAC training run (one flat dataclass, CleanRL style), the networks
and replay-buffer sizes they imply."""

from __future__ import annotations

from dataclasses import dataclass

from agents.planning.shield import ShieldParams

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
    safety_weight: float = 0.0
    """Navigation warm start: weight of the braking-safety term beside the imitation MSE
    (:mod:`policies.sac.safety`: pay for actions from which the robot could no longer stop
    clear of the paper's collision rule); 0: the plain clone."""
    safety_margin: float = 0.5
    """With ``safety_weight``: clearance (px) the term keeps beyond the forbidden cells and
    beyond two collision radii from another robot."""
    shield: bool = False
    """Navigation: the policy's actions pass the classical safety shield in training and in the
    evaluations (:class:`agents.planning.shield.SafetyShield`; a change of design on top of the paper).
    Exploration: the frozen ``nav_policy`` flies behind that shield, tuned as ``learned-shield``."""
    shield_goal_pull: float = ShieldParams.goal_pull
    """With ``shield``: how strongly a replaced action is steered toward the target
    (:attr:`agents.planning.shield.ShieldParams.goal_pull`)."""
    shield_slide_ticks: int = ShieldParams.slide_ticks
    """With ``shield_goal_pull``: ticks a robot held at rest slides along the wall
    (:attr:`agents.planning.shield.ShieldParams.slide_ticks`)."""
    shield_stall_ticks: int = ShieldParams.stall_ticks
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
    init_from: str | None = None
    """Start SAC from the policy weights of this SB3 file (e.g. a shipped clone) instead of
    random ones or a fresh clone (:mod:`policies.sac.finetune`)."""
    actor_delay: int = 0
    """SAC gradient updates at the start during which only the critics (and the entropy
    coefficient) learn; the actor stays as it started."""
    anchor: float = 0.0
    """Weight of the pull of the actor's deterministic action toward the starting policy's,
    on a replay batch, in every actor update (0: off)."""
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


def features_for(args: SacArgs, preset) -> str:
    """The network input layer of a run: ``args.features`` or the preset's default."""
    f = args.features or ("flat" if preset.name == "paper" else "relative")
    if f not in ("flat", "relative"):
        raise ValueError(f"features must be 'flat' or 'relative', got {f!r}")
    return f


def buffer_size_for(obs_dim: int, gib: float = 24.0) -> int:
    """Transitions that fit ``gib`` GiB: obs + next obs float32, action, reward, done, timeout."""
    per = 2 * 4 * obs_dim + 4 * 2 + 4 + 4 + 4
    return int(gib * 2**30 // per)
