"""Train the candidate-choice head (:mod:`policies.choice`): clone cost-utility, then improve it
by evolution strategies on whole episodes, keeping what beats the clone on held-out worlds.

1. **Clone.** Cost-utility flies ``clone_tasks`` training worlds; every choice it makes is a
   label (the candidates' features, the index it picked).  The scorer is fitted by softmax
   cross-entropy over each choice's candidates (L2 ``weight_decay``).  Agreement (top-1, on the
   choices with two or more candidates) is reported on the validation worlds' labels.
   Cost-utility's decisions are often close (a tenth of them by less than 0.01 in ``U - V``), so
   the fit agrees on about 96 % of choices and the few it gets wrong cost time; with
   ``init = "rule"`` ES therefore starts from cost-utility's rule itself, written in the
   scorer's own parameters (:func:`rule_theta`: exactly cost-utility, by construction), and the
   clone stays a candidate for keeping.
2. **Improve.** OpenAI-style evolution strategies (Salimans et al. 2017): each generation draws
   ``es_tasks`` worlds from the training pool and ``es_pairs`` antithetic perturbations
   ``theta +- sigma eps``; each perturbed scorer flies every drawn world; its return is the mean
   over worlds of ``log(T_teacher / T)``, T the ticks to 80 % (the tick limit when never
   reached), so one number says "faster than cost-utility on the same world".  With
   ``fitness = "thresholds"`` the log ratio is averaged over the ticks to 50, 60, 70 and 80 %:
   a threshold crossing is a noisy readout of a chaotic team, and four of them along the same
   curve vary less than one while still rewarding only speed.  Returns are
   centred ranks; Adam follows the estimate.  Each episode's waypoint choices are the head's RL
   transitions, counted as ``transitions``.
3. **Keep.** The clone, the start and every ``eval_every``-th generation's mean are flown on
   the validation worlds (disjoint seeds from training and from ``swarm eval results``); the
   best by mean log speed-up is written, so a file ships RL transitions only when they beat
   both the clone and cost-utility's rule there.

Why episodes and T80 rather than the paper's per-step exploration reward: the head chooses
among a handful of candidates (a discrete action, which SAC's squashed Gaussian does not
model), and the paper's reward pays each robot for cells it explored itself, so a choice that
sends two robots over the same ground earns more of it, not less.  The measure users compare
(Table 3) is the time to 80 %, which is what the return here measures.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .choice import FEATURES, ChoiceScorer, save_scorer
from .choice_episodes import Task, run_task

__all__ = ["ChoiceArgs", "make_tasks", "fit_clone", "train", "agreement", "rule_theta", "plot_curve"]


@dataclass
class ChoiceArgs:
    """Arguments of ``swarm train choice`` (the flags are these names with dashes)."""

    preset: str = "small"
    """Preset whose worlds the episodes run in."""
    out: str = "runs/train/choice_small.json"
    """Where the kept scorer and its metadata go (the shipped file only when named here)."""
    seed: int = 0
    """Seeds the task draws, the scorer's initialisation and the perturbations."""
    hidden: int = 4
    """Width of the scorer's tanh layer."""
    agents: list[int] = field(default_factory=lambda: [5, 10])
    """Team sizes the worlds draw from."""
    difficulty: list[float] = field(default_factory=lambda: [0.1, 0.4])
    """Range of Algorithm 1's difficulty d the worlds draw from."""
    train_seeds: int = 10000
    """First run seed of the training pool (``pool`` seeds from here)."""
    pool: int = 48
    """Training worlds in the pool."""
    val_seeds: int = 20000
    """First run seed of the validation worlds."""
    val_tasks: int = 16
    """Validation worlds (the clone and the ES means are compared on these)."""
    clone_tasks: int = 24
    """Training worlds cost-utility flies for the cloning labels."""
    clone_epochs: int = 400
    """Full-batch Adam epochs of the cross-entropy fit."""
    clone_lr: float = 0.02
    weight_decay: float = 1e-3
    """L2 on the scorer's parameters in the clone's fit."""
    generations: int = 20
    """ES generations (0: ship the clone)."""
    es_pairs: int = 6
    """Antithetic perturbation pairs per generation."""
    es_tasks: int = 4
    """Training worlds each perturbation flies per generation."""
    sigma: float = 0.05
    """Perturbation scale, relative to the clone's parameter RMS."""
    es_lr: float = 0.02
    """Adam step of the ES update, relative to the clone's parameter RMS."""
    init: str = "rule"
    """Where ES starts: "rule" (the skip weights set to cost-utility's own rule U - V, the tanh
    layer's output weights zero: cost-utility exactly, by construction) or "clone" (the
    cross-entropy fit).  Both are evaluated on the validation worlds and may be kept."""
    fitness: str = "thresholds"
    """ES return and validation score: "t80" (log speed-up to 80 %) or "thresholds" (mean log
    speed-up to 50, 60, 70 and 80 %)."""
    es_params: str = "linear"
    """Which parameters ES perturbs: "linear" (the skip weights, one per feature: a small search
    that a few episodes per generation can steer) or "all"."""
    eval_every: int = 4
    """Generations between validation evaluations of the mean."""
    max_steps: int = 2400
    """Tick limit of every training and validation episode."""
    workers: int = 2
    """Worker processes for the episodes (0: in this process).  Results do not depend on it."""

    def check(self) -> None:
        if self.hidden < 1 or self.pool < 1 or self.val_tasks < 1 or self.clone_tasks < 1:
            raise ValueError("hidden, pool, val-tasks and clone-tasks must be >= 1")
        if self.clone_tasks > self.pool:
            raise ValueError(f"clone-tasks ({self.clone_tasks}) must not exceed pool ({self.pool})")
        if self.generations < 0 or self.es_pairs < 1 or self.es_tasks < 1 or self.eval_every < 1:
            raise ValueError("generations must be >= 0 and es-pairs, es-tasks, eval-every >= 1")
        if not (len(self.difficulty) == 2 and 0.0 <= self.difficulty[0] <= self.difficulty[1] <= 1.0):
            raise ValueError(f"difficulty must be two values 0 <= lo <= hi <= 1, got {self.difficulty}")
        if not self.agents or min(self.agents) < 1:
            raise ValueError(f"agents must be team sizes >= 1, got {self.agents}")
        ranges = {"training": (self.train_seeds, self.train_seeds + self.pool),
                  "validation": (self.val_seeds, self.val_seeds + self.val_tasks)}
        (a0, a1), (b0, b1) = ranges.values()
        if a0 < b1 and b0 < a1:
            raise ValueError(f"training seeds {a0}-{a1 - 1} overlap validation seeds {b0}-{b1 - 1}")
        if min(a0, b0) < 1000:
            raise ValueError("training and validation seeds must be >= 1000 (seeds below are the results page's)")
        if self.init not in ("rule", "clone"):
            raise ValueError(f"init must be 'rule' or 'clone', got {self.init!r}")
        if self.fitness not in ("t80", "thresholds"):
            raise ValueError(f"fitness must be 't80' or 'thresholds', got {self.fitness!r}")
        if self.es_params not in ("linear", "all"):
            raise ValueError(f"es-params must be 'linear' or 'all', got {self.es_params!r}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if self.sigma <= 0 or self.es_lr <= 0 or self.clone_lr <= 0 or self.max_steps < 1:
            raise ValueError("sigma, es-lr, clone-lr and max-steps must be > 0")


def make_tasks(first_seed: int, count: int, agents: list[int], difficulty: list[float], rng_seed: int) -> list[Task]:
    """``count`` tasks with run seeds ``first_seed + k``; team size and d drawn from ``rng_seed``."""
    rng = np.random.default_rng([rng_seed, first_seed])
    ns = rng.choice(np.asarray(agents), size=count)
    ds = rng.uniform(difficulty[0], difficulty[1], size=count)
    return [Task(first_seed + k, int(n), round(float(d), 4)) for k, (n, d) in enumerate(zip(ns, ds))]


def _jobs(tasks: list[Task], args: ChoiceArgs, theta: np.ndarray | None, record: bool = False) -> list[dict[str, Any]]:
    return [{"task": asdict(t), "preset": args.preset, "max_steps": args.max_steps, "hidden": args.hidden,
             "theta": None if theta is None else [float(x) for x in theta], "record": record} for t in tasks]


def _ticks(r: dict, limit: int) -> int:
    return int(r["t80"]) if r["t80"] is not None else int(limit)


def _times(r: dict, limit: int, fitness: str) -> np.ndarray:
    """The ticks the return compares: T80 alone, or the first ticks at 50/60/70/80 %."""
    ts = [r["times"][-1]] if fitness == "t80" else r["times"]
    return np.array([int(limit) if t is None else max(int(t), 1) for t in ts], dtype=np.float64)


def _log_speedup(results: list[dict], base: dict[int, dict], limit: int, fitness: str) -> np.ndarray:
    """Per episode, the mean log ratio of cost-utility's ticks to the scorer's (> 0: faster)."""
    return np.array([float(np.mean(np.log(_times(base[r["task"]["seed"]], limit, fitness) / _times(r, limit, fitness))))
                     for r in results])


def _padded(labels: list[tuple[np.ndarray, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Choices with >= 2 candidates as (n, S, F) features, (n, S) mask, (n,) teacher index."""
    keep = [(f, k) for f, k in labels if f.shape[0] >= 2]
    s = max((f.shape[0] for f, _ in keep), default=2)
    x = np.zeros((len(keep), s, len(FEATURES)))
    m = np.zeros((len(keep), s), dtype=bool)
    y = np.zeros(len(keep), dtype=np.int64)
    for j, (f, k) in enumerate(keep):
        x[j, : f.shape[0]] = f
        m[j, : f.shape[0]] = True
        y[j] = k
    return x, m, y


def agreement(scorer: ChoiceScorer, labels: list[tuple[np.ndarray, int]]) -> float:
    """Share of the choices (with >= 2 candidates) where the scorer's pick is the teacher's
    (ties broken as the planner breaks them is not modelled: a tie counts when the teacher's
    index is among the maxima)."""
    hits = [float(scorer.score(f)[k] >= scorer.score(f).max()) for f, k in labels if f.shape[0] >= 2]
    return float(np.mean(hits)) if hits else float("nan")


def fit_clone(labels: list[tuple[np.ndarray, int]], hidden: int, epochs: int, lr: float, weight_decay: float,
              seed: int) -> tuple[ChoiceScorer, list[float]]:
    """Cross-entropy fit of a :class:`ChoiceScorer` to teacher choices; returns it and the loss per epoch.
    Deterministic for a seed (one torch thread, float64)."""
    import torch

    torch.set_num_threads(1)
    x, m, y = _padded(labels)
    f = len(FEATURES)
    g = torch.Generator().manual_seed(int(seed))
    w = torch.zeros(f, dtype=torch.float64, requires_grad=True)
    a = (0.3 * torch.randn(hidden, f, generator=g, dtype=torch.float64)).requires_grad_(True)
    b = torch.zeros(hidden, dtype=torch.float64, requires_grad=True)
    v = (0.1 * torch.randn(hidden, generator=g, dtype=torch.float64)).requires_grad_(True)
    c = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    xt, mt, yt = torch.from_numpy(x), torch.from_numpy(m), torch.from_numpy(y)
    opt = torch.optim.Adam([w, a, b, v, c], lr=lr)
    losses = []
    for _ in range(int(epochs)):
        opt.zero_grad()
        s = xt @ w + torch.tanh(xt @ a.T + b) @ v + c
        s = s.masked_fill(~mt, -1e9)
        loss = torch.nn.functional.cross_entropy(s, yt)
        reg = weight_decay * sum((p * p).sum() for p in (w, a, b, v))
        (loss + reg).backward()
        opt.step()
        losses.append(float(loss.detach()))
    theta = torch.cat([w.detach(), a.detach().reshape(-1), b.detach(), v.detach(), c.detach()]).numpy().copy()
    return ChoiceScorer(hidden, FEATURES, theta), losses


class _Adam:
    def __init__(self, n: int, lr: float) -> None:
        self.lr, self.m, self.v, self.t = lr, np.zeros(n), np.zeros(n), 0

    def step(self, grad: np.ndarray) -> np.ndarray:
        self.t += 1
        self.m = 0.9 * self.m + 0.1 * grad
        self.v = 0.999 * self.v + 0.001 * grad * grad
        mh, vh = self.m / (1 - 0.9**self.t), self.v / (1 - 0.999**self.t)
        return self.lr * mh / (np.sqrt(vh) + 1e-8)


def rule_theta(like: ChoiceScorer) -> np.ndarray:
    """Parameters of ``like``'s shape that score ``U - V``, cost-utility's rule: skip weights 1 on
    ``utility_claimed`` and -1 on ``cost_relative``, the tanh layer's output weights 0 (its input
    weights kept, so ``es_params = "all"`` can grow it)."""
    theta = like.theta.copy()
    w, _, _, v, _ = like.unflat(theta)
    w[:] = 0.0
    w[FEATURES.index("utility_claimed")] = 1.0
    w[FEATURES.index("cost_relative")] = -1.0
    v[:] = 0.0
    theta[-1] = 0.0
    return theta


def _centred_ranks(x: np.ndarray) -> np.ndarray:
    r = np.empty(x.size)
    r[np.argsort(x, kind="stable")] = np.arange(x.size)
    return r / max(x.size - 1, 1) - 0.5


def train(args: ChoiceArgs, log=print) -> dict[str, Any]:
    """Clone, improve, keep (module docstring); writes ``args.out`` and a learning-curve plot
    beside it; returns the metadata written."""
    args.check()
    start = time.time()
    pool = make_tasks(args.train_seeds, args.pool, args.agents, args.difficulty, args.seed)
    val = make_tasks(args.val_seeds, args.val_tasks, args.agents, args.difficulty, args.seed)
    rng = np.random.default_rng([args.seed, 7])
    curve: list[dict[str, Any]] = []
    pool_ = ProcessPoolExecutor(max_workers=args.workers, mp_context=get_context("spawn")) if args.workers else None
    with pool_ if pool_ is not None else nullcontext():
        def run(jobs: list[dict], desc: str) -> list[dict]:
            done = pool_.map(run_task, jobs) if pool_ is not None else map(run_task, jobs)
            return list(tqdm(done, total=len(jobs), desc=desc, unit="episode", leave=False))

        # Recording flies cost-utility's own picks, so these runs are the baselines too.
        nc = args.clone_tasks
        teacher = run(_jobs(pool[:nc], args, None, record=True) + _jobs(pool[nc:], args, None)
                      + _jobs(val, args, None, record=True), "cost-utility (baselines, labels)")
        base = {r["task"]["seed"]: r for r in teacher}
        labels = [lab for r in teacher[:nc] for lab in r["labels"]]
        val_labels = [lab for r in teacher[len(pool):] for lab in r["labels"]]
        scorer, losses = fit_clone(labels, args.hidden, args.clone_epochs, args.clone_lr, args.weight_decay, args.seed)
        clone = {"labels": len(labels), "val_labels": len(val_labels), "train_agreement": agreement(scorer, labels),
                 "val_agreement": agreement(scorer, val_labels), "final_loss": losses[-1]}
        log(f"clone: {len(labels)} labels, agreement with cost-utility {clone['train_agreement']:.3f} (train) / "
            f"{clone['val_agreement']:.3f} (validation choices)")

        def validate(theta: np.ndarray, gen: int, transitions: int, episodes: int, name: str = "") -> dict[str, Any]:
            name = name or f"generation {gen}"
            res = run(_jobs(val, args, theta), f"validation ({name})")
            sp = _log_speedup(res, base, args.max_steps, args.fitness)
            t80 = _log_speedup(res, base, args.max_steps, "t80")
            row = {"name": name, "generation": gen, "transitions": transitions, "episodes": episodes,
                   "val_log_speedup": float(sp.mean()), "val_speedup_geo": float(np.exp(sp.mean())),
                   "val_t80_speedup_geo": float(np.exp(t80.mean())),
                   "val_reached": int(sum(r["t80"] is not None for r in res)),
                   "val_t80_mean": float(np.mean([_ticks(r, args.max_steps) for r in res])),
                   "val_wins": int((sp > 0).sum()), "val_losses": int((sp < 0).sum())}
            curve.append(row)
            log(f"{name}: validation speed-up x{row['val_speedup_geo']:.3f} over cost-utility "
                f"(T80 alone x{row['val_t80_speedup_geo']:.3f}) "
                f"(wins {row['val_wins']}, losses {row['val_losses']}, reached {row['val_reached']}/{len(val)})")
            return row

        clone_row = validate(scorer.theta, 0, 0, 0, "clone")
        best, best_theta = clone_row, scorer.theta.copy()
        if args.init == "rule":
            theta = rule_theta(scorer)
            row = validate(theta, 0, 0, 0, "cost-utility's rule (ES start)")
            if row["val_log_speedup"] > best["val_log_speedup"]:
                best, best_theta = row, theta.copy()
        else:
            theta = scorer.theta.copy()
        clone["val_t80_speedup_geo"] = clone_row["val_t80_speedup_geo"]
        clone["val_speedup_geo"] = clone_row["val_speedup_geo"]
        free = np.arange(theta.size) if args.es_params == "all" else np.arange(len(FEATURES))
        scale = float(np.sqrt(np.mean(theta[free] ** 2))) or 1.0
        sigma = args.sigma * scale
        adam = _Adam(free.size, args.es_lr * scale)
        transitions = episodes = 0
        train_curve = []
        for gen in tqdm(range(1, args.generations + 1), desc="ES generations", unit="gen"):
            drawn = [pool[k] for k in rng.choice(len(pool), size=min(args.es_tasks, len(pool)), replace=False)]
            eps = rng.standard_normal((args.es_pairs, free.size))
            cands = np.repeat(theta[None, :], 2 * args.es_pairs, axis=0)
            cands[:, free] += sigma * np.concatenate([eps, -eps])
            jobs = [j for c in cands for j in _jobs(drawn, args, c)]
            res = run(jobs, f"generation {gen}")
            transitions += sum(r["decisions"] for r in res)
            episodes += len(res)
            ret = np.array([_log_speedup(res[k * len(drawn):(k + 1) * len(drawn)], base, args.max_steps, args.fitness).mean()
                            for k in range(len(cands))])
            shaped = _centred_ranks(ret)
            grad = ((shaped[: args.es_pairs] - shaped[args.es_pairs:])[:, None] * eps).sum(0) / (2 * args.es_pairs * sigma)
            theta = theta.copy()
            theta[free] += adam.step(grad)
            train_curve.append({"generation": gen, "transitions": transitions, "train_log_speedup_mean": float(ret.mean()),
                                "train_log_speedup_best": float(ret.max())})
            if gen % args.eval_every == 0 or gen == args.generations:
                row = validate(theta, gen, transitions, episodes)
                if row["val_log_speedup"] > best["val_log_speedup"]:
                    best, best_theta = row, theta.copy()
    kept = ChoiceScorer(args.hidden, FEATURES, best_theta)
    meta = {
        "preset": args.preset, "args": asdict(args), "clone": clone,
        "rl": {"method": "evolution strategies (antithetic, centred ranks, Adam) on the mean log speed-up over "
                         + ("cost-utility's T80" if args.fitness == "t80" else "cost-utility's ticks to 50/60/70/80 %"),
               "transitions": int(best["transitions"]), "episodes": int(best["episodes"]),
               "transitions_run": int(transitions), "episodes_run": int(episodes),
               "kept_generation": int(best["generation"]),
               "start": args.init,
               "kept": best["name"],
               "kept_because": (f"{best['name']} scored best on the validation worlds" if best["generation"] == 0 else
                                f"generation {best['generation']}'s mean beat the clone, the start and every other "
                                "evaluated generation on the validation worlds")},
        "kept_evaluation": best, "curve": curve, "train_curve": train_curve,
        "validation_tasks": [asdict(t) for t in val], "train_seconds": round(time.time() - start, 1),
    }
    doc = save_scorer(kept, args.out, meta)
    plot_curve(doc, Path(args.out).with_suffix(".png"))
    log(f"kept {best['name']} ({best['transitions']} RL transitions): validation speed-up "
        f"x{best['val_speedup_geo']:.3f} over cost-utility -> {args.out}")
    return doc


def plot_curve(doc: dict[str, Any], path: Path) -> None:
    """The learning curve of a choice policy's metadata ``doc``: speed-up over cost-utility
    against RL transitions, on the training worlds (the perturbed scorers' mean return) and on
    the validation worlds (the mean scorer; its T80 alone beside the return's measure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    what = "T80" if doc["args"]["fitness"] == "t80" else "ticks to 50/60/70/80 %"
    curve = [r for r in doc["curve"] if r["name"] != "clone"]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    if doc["train_curve"]:
        ax.plot([r["transitions"] for r in doc["train_curve"]], [math.exp(r["train_log_speedup_mean"]) for r in doc["train_curve"]],
                ".-", alpha=0.5, label=f"training worlds, {what} (perturbed scorers' mean)")
    ax.plot([r["transitions"] for r in curve], [r["val_speedup_geo"] for r in curve], "o-", label=f"validation worlds, {what}")
    ax.plot([r["transitions"] for r in curve], [r["val_t80_speedup_geo"] for r in curve], "s--", label="validation worlds, T80")
    ax.plot([0], [doc["clone"]["val_t80_speedup_geo"]], "kx", label="cross-entropy clone, T80 (validation)")
    ax.axhline(1.0, color="k", lw=0.8, ls=":", label="cost-utility")
    ax.set_xlabel("RL transitions (waypoint choices)")
    ax.set_ylabel("speed-up over cost-utility (geometric mean)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
