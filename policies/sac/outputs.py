"""What a training run writes beside its weights: paths, the learning curve, versions; its
progress bars."""

from __future__ import annotations

import platform
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np


def progress_bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, mininterval=2.0)



def save_policy(model: Any, path: str | Path) -> None:
    """Write the SB3 file a policy ships in: the networks, and its optimisers with their
    moment estimates emptied.  Acting and :meth:`SAC.load` need neither; Adam restarts from
    an empty state as from a fresh one, and the moments would double or triple the file (the
    resumable checkpoint beside it keeps them)."""
    opts = [getattr(o, "real", o) for o in (model.actor.optimizer, model.critic.optimizer,
                                             getattr(model, "ent_coef_optimizer", None)) if o is not None]
    kept = [o.state for o in opts]
    try:
        for o in opts:
            o.state = defaultdict(dict)
        model.save(path)
    finally:
        for o, s in zip(opts, kept):
            o.state = s


def paths_for(out: str | Path) -> dict[str, Path]:
    out = Path(out)
    stem = out.with_suffix("")
    ck = Path(str(stem) + ".ckpt")
    return {"weights": out, "meta": Path(str(stem) + ".json"), "curve": Path(str(stem) + ".curve.png"),
            "ckpt": ck, "last": ck / "last.zip", "state": ck / "state.json", "buffer": ck / "buffer.pkl"}


def plot_curve(path: Path, history: list[dict], train_log: list[dict], task: str,
               actor_from: int | None = None, kept: int | None = None) -> None:
    """The learning curve against transitions: held-out rates (navigation: arrived and
    collided shares; exploration: final coverage and the share of worlds at 80 %), the
    held-out mean return (exploration: also T80), and the training outcomes.  ``actor_from``:
    the transition at which SAC began to move the actor (a dashed line); ``kept``: the
    evaluation whose weights were kept (a ring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 3.6))
    if history:
        x = [h["timesteps"] for h in history]
        ev = [h["eval"] for h in history]
        if task == "navigation":
            ax[0].plot(x, [e["success_rate"] for e in ev], "o-", label="arrived")
            ax[0].plot(x, [e["collision_rate"] for e in ev], "s-", label="collided")
        else:
            ax[0].plot(x, [np.mean(e["coverage"]) for e in ev], "o-", label="final coverage")
            ax[0].plot(x, [e.get("success_rate", 0.0) for e in ev], "s-", label="worlds at 80 %")
            t80 = [np.mean([t for t in e["t80_s"] if t is not None]) if any(t is not None for t in e["t80_s"]) else np.nan
                   for e in ev]
            ax1 = ax[1].twinx()
            ax1.plot(x, t80, "^--", color="tab:green", label="T80 (s, worlds that reached it)")
            ax1.set_ylabel("T80 (s)")
            ax1.legend(loc="lower right")
        ax[1].plot(x, [e.get("mean_return", np.nan) for e in ev], "o-", color="tab:purple")
        if kept is not None and kept in x:
            i = x.index(kept)
            ax[0].plot([kept], [ev[i]["success_rate"] if task == "navigation" else np.mean(ev[i]["coverage"])], "o",
                       ms=14, mfc="none", color="k", label="kept")
        ax[0].set_ylim(-0.02, 1.02)
        ax[0].legend()
    for a in ax:
        if actor_from is not None:
            a.axvline(actor_from, ls="--", color="grey", lw=1)
        a.set_xlabel("transitions")
    ax[0].set_title(f"{task}: held-out evaluation")
    ax[1].set_title("held-out mean return")
    if train_log:
        ax[2].plot([t["timesteps"] for t in train_log], [t["value"] for t in train_log], ".-")
    ax[2].set_title("training: arrived fraction (last 100)" if task == "navigation" else "training: mean macro reward")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__, "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gymnasium.__version__, "numpy": np.__version__}
