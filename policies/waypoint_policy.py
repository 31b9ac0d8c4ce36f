"""The exploration actor whose mean waypoint is the map read-out's proposal (SB3 SAC policy).

With ``--map-decoder`` the features extractor (:class:`policies.features.RelativeFeatures`)
scores every cell of the robot-centred exploration map and proposes the best one as a
waypoint (:meth:`~policies.features.RelativeFeatures.proposal_loss` trains the scores by
cross-entropy on the teacher's cell).  :class:`ProposalActor` makes that proposal the mean of
SAC's squashed Gaussian, plus a small bounded correction from the usual MLP head::

    mean (pre-tanh) = atanh(clip(proposal, +-0.99)) + RESIDUAL * tanh(mu(latent_pi))

so the deterministic action is the proposal moved by at most about ``RESIDUAL`` (0.1 of the
half map side, ~13 px at 256 px) and the log std head, the critics and SAC's update rule are
SB3's own.

Why not the plain MLP head on the same features: cloned with mean-squared error, a head that
must *copy* a waypoint is pulled toward the average of the teacher's labels wherever two
frontiers compete, and an average of two frontiers lies in explored space, often at the robot
itself (an earlier MLP clone ended each run choosing waypoints ~5 px from its
robot and stopped at 78.5 % coverage).  The arg max of a classification does not average.
"""

from __future__ import annotations

import torch
from stable_baselines3.sac.policies import Actor, SACPolicy

__all__ = ["ProposalActor", "ProposalSACPolicy", "RESIDUAL"]

RESIDUAL = 0.1
"""Largest correction (pre-tanh units) the MLP head adds to the proposal."""


class ProposalActor(Actor):
    """SB3's SAC actor with the features extractor's waypoint proposal as the mean."""

    def get_action_dist_params(self, obs):
        mean, log_std, kwargs = super().get_action_dist_params(obs)
        proposal = getattr(self.features_extractor, "last_proposal", None)
        if proposal is None:
            raise TypeError("ProposalActor needs a features extractor with a waypoint proposal "
                            "(RelativeFeatures for exploration with decoder_config)")
        base = torch.atanh(proposal.clamp(-0.99, 0.99))
        return base + RESIDUAL * torch.tanh(mean), log_std, kwargs


class ProposalSACPolicy(SACPolicy):
    """SB3's SAC policy (``MlpPolicy``) with :class:`ProposalActor` as its actor."""

    def make_actor(self, features_extractor=None) -> ProposalActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return ProposalActor(**actor_kwargs).to(self.device)
