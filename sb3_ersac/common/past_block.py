"""Layout of the past-state block appended to the observation (the paper's ``s^p``).

The expanded observation ``s^e = [s ; s^p]`` is one flat vector, so that stock SAC networks,
``predict`` and the replay samples keep their usual shapes::

    [ s (obs_dim) | steps (K * d * (obs_dim + action_dim)) | mask (K * d) | weights (K) ]

The buffer packs it, the policy's features extractor (:class:`PastStateExtractor`) unpacks and encodes it:
this module is their contract.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


@dataclass(frozen=True)
class PastBlockLayout:
    obs_dim: int
    action_dim: int
    n_neighbors: int
    trajectory_length: int

    @property
    def step_dim(self) -> int:
        return self.obs_dim + self.action_dim

    @property
    def size(self) -> int:
        """Length of the past block, without the state itself."""
        k, d = self.n_neighbors, self.trajectory_length
        return k * d * self.step_dim + k * d + k

    def expanded_space(self) -> spaces.Box:
        """The observation space the policy is built on."""
        return spaces.Box(-np.inf, np.inf, shape=(self.obs_dim + self.size,), dtype=np.float32)

    def pack(self, state: th.Tensor, steps: th.Tensor, mask: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """``state (B, obs_dim)``, ``steps (B, K, d, step_dim)``, ``mask (B, K, d)``, ``weights (B, K)``."""
        batch = state.shape[0]
        return th.cat(
            [state, steps.reshape(batch, -1), mask.reshape(batch, -1).to(state.dtype), weights.to(state.dtype)], dim=1
        )

    def unpack(self, expanded: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """Inverse of :meth:`pack`; the mask comes back as bool."""
        k, d = self.n_neighbors, self.trajectory_length
        sizes = [self.obs_dim, k * d * self.step_dim, k * d, k]
        state, steps, mask, weights = th.split(expanded, sizes, dim=1)
        batch = expanded.shape[0]
        return state, steps.reshape(batch, k, d, self.step_dim), mask.reshape(batch, k, d) > 0.5, weights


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
                f"got {observation_space.shape}. Build it through ERSAC or another EpisodicExpansion algorithm, "
                "which widens the space."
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
