"""Learned parts: the map autoencoder and its latent codec, SAC controllers, Gym envs,
training and checkpoints (torch, stable-baselines3, gymnasium)."""
