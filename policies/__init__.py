"""Learned parts: the map autoencoder and its latent codec, SAC controllers, Gym envs,
training and checkpoints (torch, stable-baselines3, gymnasium).

Importing the package registers the Gymnasium ids ``swarm_explore/Navigation-v0`` and
``swarm_explore/Exploration-v0`` (:mod:`policies.gym_envs`); ``parallel_env`` builds the
PettingZoo view of a team.
"""

from typing import Any

import gymnasium as _gym

ENV_IDS = {"navigation": "swarm_explore/Navigation-v0", "exploration": "swarm_explore/Exploration-v0"}

for _task, _id in ENV_IDS.items():
    if _id not in _gym.registry:
        _gym.register(id=_id, entry_point=f"policies.gym_envs:{_task.capitalize()}Env")


def parallel_env(**kwargs: Any):
    """The PettingZoo ``ParallelEnv`` of a team (:func:`policies.gym_envs.parallel_env`)."""
    from .gym_envs import parallel_env as build

    return build(**kwargs)
