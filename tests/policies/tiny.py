"""The small world the policy tests run on: 64 x 64 px, a 4-block autoencoder at 64 px (2048-d
latent, the observation layout of the presets), untrained weights from a fixed seed."""

import torch

from policies.autoencoder import MapAutoencoder
from sim.config import get_preset

TINY = get_preset("small").with_overrides(world={"size": 64, "clearing_radius": 12},
                                          autoencoder={"input_size": 64, "blocks": 4})
"""The tiny preset, episode limits as the small preset's."""

TINY_SHORT = TINY.with_overrides(episode={"max_steps": 150})
"""The tiny preset with 150-tick episodes."""


def tiny_autoencoder(seed: int = 0) -> MapAutoencoder:
    """Untrained weights of ``TINY``'s autoencoder, the same for the same ``seed``."""
    torch.manual_seed(seed)
    return MapAutoencoder(TINY.autoencoder).eval()
