"""What a training run writes beside its weights: paths, the learning curve, versions; its
progress bars."""

from __future__ import annotations

import platform
from pathlib import Path

import numpy as np


def progress_bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, mininterval=2.0)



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


def versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__, "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gymnasium.__version__, "numpy": np.__version__}
