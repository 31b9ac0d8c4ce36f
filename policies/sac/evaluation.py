"""Held-out evaluations of a policy during training: navigation target episodes by outcome,
exploration coverage and T80, and the one score by which the best round is kept."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .args import EXPL_EVAL_SEEDS, NAV_EVAL_SEEDS, SacArgs
from .factories import make_env


def score_of(task: str, ev: dict) -> float:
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


def quick_eval(model, args: SacArgs, preset, encoder) -> dict[str, Any]:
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
    out = {"arrived": 0, "collided": 0, "world_collided": 0, "timeout": 0, "unfinished": 0}
    ticks_to_arrive: list[int] = []
    returns: list[float] = []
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
                    ticks_to_arrive.append(info["ticks"])
                elif info.get("collided"):
                    out["collided"] += 1
                    out["world_collided"] += int(bool(info.get("world_collision")))
                    kinds[info.get("collision_kind", "")] = kinds.get(info.get("collision_kind", ""), 0) + 1
                elif info.get("ticks", 0) >= args.target_timeout:
                    out["timeout"] += 1
                else:
                    out["unfinished"] += 1
                returns.append(float(ret[i]))
                ret[i] = 0.0
    fin = out["arrived"] + out["collided"] + out["timeout"]
    return {
        "seeds": list(seeds), "ticks": ticks, "drain": bool(drain), "finished": fin, "arrived": out["arrived"], "collided": out["collided"],
        "world_collided": out["world_collided"], "collision_kinds": dict(sorted(kinds.items())),
        "timeout": out["timeout"], "unfinished": out["unfinished"],
        "success_rate": out["arrived"] / fin if fin else 0.0, "collision_rate": out["collided"] / fin if fin else 0.0,
        "world_collision_rate": out["world_collided"] / fin if fin else 0.0,
        "mean_ticks_to_arrive": float(np.mean(ticks_to_arrive)) if ticks_to_arrive else None,
        "mean_return": float(np.mean(returns)) if returns else 0.0,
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
