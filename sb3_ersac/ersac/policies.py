"""ERSAC's policy: SAC's, with a features extractor that encodes the past-state block."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_ersac.common.past_block import PastBlockLayout


class PastStateExtractor(BaseFeaturesExtractor):
    """Features ``[s ; f(s^p)]`` of an expanded observation ``s^e = [s ; s^p]``.

    ``f``: a per-step MLP on ``[s_j ; a_j]`` of each neighbour's trajectory, a masked mean over
    the d steps, then the sum over the K neighbours weighted by the retrieval weights.

    :param observation_space: the expanded observation space
    :param obs_dim: size of the env's observation ``s``
    :param action_dim: size of the action
    :param n_neighbors: K
    :param trajectory_length: d
    :param past_features_dim: size of ``f(s^p)``
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        obs_dim: int,
        action_dim: int,
        n_neighbors: int,
        trajectory_length: int,
        past_features_dim: int = 32,
    ) -> None:
        super().__init__(observation_space, features_dim=obs_dim + past_features_dim)
        self.layout = PastBlockLayout(obs_dim, action_dim, n_neighbors, trajectory_length)
        if observation_space.shape != (obs_dim + self.layout.size,):
            raise ValueError(
                f"PastStateExtractor expects observations of size {obs_dim + self.layout.size}; "
                f"got {observation_space.shape}. Build it through ERSAC, which widens the space."
            )
        self.step_encoder = nn.Sequential(
            nn.Linear(self.layout.step_dim, past_features_dim),
            nn.ReLU(),
            nn.Linear(past_features_dim, past_features_dim),
            nn.ReLU(),
        )

    def forward(self, observations: th.Tensor) -> th.Tensor:
        state, steps, mask, weights = self.layout.unpack(observations)
        encoded = self.step_encoder(steps)  # (B, K, d, F)
        step_mask = mask.to(state.dtype)
        # masked mean over the d steps, then the weighted sum over the K neighbours, as one weighted
        # sum (a product and a sum cost less than a batch of tiny matrix products, backward included)
        coefficient = step_mask * (weights / step_mask.sum(2).clamp_min(1.0)).unsqueeze(-1)  # (B, K, d)
        past = (encoded * coefficient.unsqueeze(-1)).sum((1, 2))  # (B, F); 0 with no valid neighbour
        return th.cat([state, past], dim=1)


class ERSACPolicy(SACPolicy):
    """SAC's actor-critic policy, built by ERSAC on the expanded observation space.

    ERSAC passes :class:`PastStateExtractor` as ``features_extractor_class``; with
    ``share_features_extractor=False`` (SAC's default) the actor, the critic and the target
    critic each own one.
    """


MlpPolicy = ERSACPolicy
