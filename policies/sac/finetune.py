"""RL after imitation: SAC that starts from a cloned policy and is kept from forgetting it.

Three pieces, each optional and recorded in the weights' metadata:

- **Start from a file** (``--init-from PATH.zip``): actor and critics take the weights of an
  earlier run (a shipped clone), instead of cloning again.  SAC's usual random-action warm-up
  is skipped: the buffer fills with the clone's own (stochastic) actions, the states the
  fine-tune has to improve on.
- **Actor delay** (``--actor-delay K``): the first K gradient updates leave the actor as it
  is, so the critics learn the clone's values before they steer it: a clone's critics are
  untrained (cloning fits the actor only), and an actor update follows whatever the critic
  says.
- **Anchor** (``--anchor W``): every actor update also pulls the deterministic action
  toward the starting policy's on a separate replay batch, ``W * mean ||mu(s) - mu_0(s)||^2``
  (a KL anchor for a fixed-variance Gaussian, up to scale).  It bounds how far SAC's noisy
  gradient can drift from a policy that already works while leaving room where the reward
  disagrees with the teacher.

Why an optimizer wrapper rather than a SAC subclass: SB3's ``SAC.train`` computes the actor
loss, calls ``backward()`` and then ``actor.optimizer.step()``; adding the anchor's gradient
just before that step changes nothing else in SB3's update, and needs none of its code.
"""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path
from typing import Any

__all__ = ["AnchoredOptimizer", "load_start", "install_anchor"]


def load_start(model: Any, path: str | Path, encoder_sha256: str | None = None) -> dict[str, Any]:
    """Copy the policy weights (actor, critics, targets, features extractors) of the SB3 SAC
    file ``path`` into ``model``; returns a record of where they came from.  ValueError (one
    line) when the file is missing, unreadable or of another architecture, or when its
    metadata names another autoencoder than the run's (``encoder_sha256``): its crop probe and
    frozen decoder were fitted to those latents."""
    import json

    from stable_baselines3 import SAC

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--init-from: no file {path}")
    try:
        source = SAC.load(path, device="cpu")
    except Exception as exc:  # noqa: BLE001 - any unreadable zip is the same user error
        raise ValueError(f"--init-from {path}: not a readable SB3 SAC file ({type(exc).__name__})") from None
    try:
        model.policy.load_state_dict(source.policy.state_dict(), strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ValueError(f"--init-from {path}: another network ({first}); give the flags it was trained with") from None
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    theirs = meta.get("autoencoder_sha256")
    if encoder_sha256 and theirs and theirs != encoder_sha256:
        raise ValueError(f"--init-from {path} was trained on the latents of {meta.get('autoencoder')}, not of this "
                         f"run's autoencoder: pass --autoencoder {meta.get('autoencoder')}")
    return {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "its_timesteps": int(meta.get("timesteps", 0)),
            "its_imitation": bool((meta.get("tricks") or {}).get("behaviour_cloning"))}


class AnchoredOptimizer:
    """Stands in for the actor's optimizer: skips the first ``delay`` steps (the actor stays
    put while the critics learn), then adds the anchor's gradient before each real step.

    ``actor``: the SB3 actor being trained; ``start``: a frozen copy of it at the start (None
    when ``weight`` is 0);
    ``buffer``: the replay buffer the anchor states come from; ``weight``, ``batch``: the
    anchor's weight and batch size.  ``updates`` counts calls to :meth:`step`."""

    def __init__(self, real: Any, actor: Any, start: Any, buffer: Any, weight: float, batch: int, delay: int) -> None:
        self.real = real
        self.actor = actor
        self.start = start
        self.buffer = buffer
        self.weight = float(weight)
        self.batch = int(batch)
        self.delay = int(delay)
        self.updates = 0
        self.last_anchor_loss = 0.0

    @property
    def param_groups(self) -> list[dict]:
        return self.real.param_groups

    def zero_grad(self, *a: Any, **k: Any) -> None:
        self.real.zero_grad(*a, **k)

    def state_dict(self) -> dict:
        return self.real.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.real.load_state_dict(state)

    def step(self, *a: Any, **k: Any) -> None:
        import torch

        self.updates += 1
        if self.updates <= self.delay:
            self.real.zero_grad(set_to_none=True)
            return
        if self.weight > 0:
            obs = self.buffer.sample(self.batch).observations
            with torch.no_grad():
                target = self.start(obs, deterministic=True)
            pred = self.actor(obs, deterministic=True)
            loss = self.weight * ((pred - target) ** 2).sum(dim=1).mean()
            loss.backward()
            self.last_anchor_loss = float(loss.detach())
        self.real.step(*a, **k)


def install_anchor(model: Any, weight: float, delay: int, batch: int) -> AnchoredOptimizer | None:
    """Wrap ``model``'s actor optimizer (see :class:`AnchoredOptimizer`) with the current actor
    as the anchor; None (nothing installed) when both ``weight`` and ``delay`` are 0."""
    if weight <= 0 and delay <= 0:
        return None
    start = copy.deepcopy(model.actor)
    start.eval()
    start.requires_grad_(False)
    wrapper = AnchoredOptimizer(model.actor.optimizer, model.actor, start, model.replay_buffer, weight, batch, delay)
    model.actor.optimizer = wrapper
    return wrapper
