"""Layout of the past-state block appended to the observation (the paper's ``s^p``).

The expanded observation ``s^e = [s ; s^p]`` is one flat vector, so that stock SAC networks,
``predict`` and the replay samples keep their usual shapes::

    [ s (obs_dim) | steps (K * d * (obs_dim + action_dim)) | mask (K * d) | weights (K) ]

The buffer packs it, the policy's features extractor (:class:`PastStateExtractor`) unpacks and encodes it
(:class:`PastStateEncoder`): this module is their contract.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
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


class PastStateEncoder(nn.Module):
    """``f(s^p)``, the paper's feature network, on expanded observations ``s^e = [s ; s^p]``.

    A per-step MLP on ``[s_j ; a_j]`` of each neighbour's trajectory, a masked mean over the d steps, then the
    sum over the K neighbours weighted by the retrieval weights; 0 for a block with no valid neighbour.

    :param layout: the expanded observation's layout
    :param features_dim: size of ``f(s^p)``
    """

    def __init__(self, layout: PastBlockLayout, features_dim: int) -> None:
        super().__init__()
        self.layout = layout
        self.features_dim = features_dim
        self.step_encoder = nn.Sequential(
            nn.Linear(layout.step_dim, features_dim),
            nn.ReLU(),
            nn.Linear(features_dim, features_dim),
            nn.ReLU(),
        )

    def forward(self, expanded: th.Tensor) -> th.Tensor:
        _, steps, mask, weights = self.layout.unpack(expanded)
        encoded = self.step_encoder(steps)  # (B, K, d, F)
        step_mask = mask.to(encoded.dtype)
        # masked mean over the d steps, then the weighted sum over the K neighbours, as one weighted
        # sum (a product and a sum cost less than a batch of tiny matrix products, backward included)
        coefficient = step_mask * (weights / step_mask.sum(2).clamp_min(1.0)).unsqueeze(-1)  # (B, K, d)
        return (encoded * coefficient.unsqueeze(-1)).sum((1, 2))  # (B, F)


class PastStateExtractor(BaseFeaturesExtractor):
    """Features ``[g(s) ; f(s^p)]`` of an expanded observation ``s^e = [s ; s^p]``.

    ``g`` is a features extractor of the env observation, SB3's ``FlattenExtractor`` (``g(s) = s``) unless the
    user names another (``policy_kwargs=dict(features_extractor_class=...)``, built on the env's observation
    space with the user's ``features_extractor_kwargs``); ``f`` is the
    :class:`PastStateEncoder`. A BatchNorm or Dropout in ``g`` trains and switches between train and eval mode
    as it does under SB3.

    :param observation_space: the expanded observation space
    :param obs_dim: size of the env's observation ``s``
    :param action_dim: size of the action
    :param n_neighbors: K
    :param trajectory_length: d
    :param past_features_dim: size of ``f(s^p)``
    :param observation_extractor_class: the features extractor ``g`` of the env observation
    :param observation_extractor_kwargs: its keyword arguments
    :param env_observation_space: the env's observation space, on which ``g`` is built (None: an unbounded
        float32 Box of size ``obs_dim``)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        obs_dim: int,
        action_dim: int,
        n_neighbors: int,
        trajectory_length: int,
        past_features_dim: int = 32,
        observation_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        observation_extractor_kwargs: dict[str, Any] | None = None,
        env_observation_space: spaces.Box | None = None,
    ) -> None:
        layout = PastBlockLayout(obs_dim, action_dim, n_neighbors, trajectory_length)
        if observation_space.shape != (obs_dim + layout.size,):
            raise ValueError(
                f"PastStateExtractor expects observations of size {obs_dim + layout.size}; "
                f"got {observation_space.shape}. Build it through ERSAC or another EpisodicExpansion algorithm, "
                "which widens the space."
            )
        env_space = env_observation_space
        if env_space is None:
            env_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        observation_extractor = observation_extractor_class(env_space, **(observation_extractor_kwargs or {}))
        super().__init__(observation_space, features_dim=observation_extractor.features_dim + past_features_dim)
        self.layout = layout
        self.observation_extractor = observation_extractor
        self.past_encoder = PastStateEncoder(layout, past_features_dim)
        self._given_past_features: th.Tensor | None = None

    @contextmanager
    def given_past_features(self, past_features: th.Tensor) -> Iterator[None]:
        """Within the block, :meth:`forward` reads ``f(s^p)`` from ``past_features`` instead of computing it:
        a training step computes the encoder once per batch and hands the result to every network call."""
        self._given_past_features = past_features
        try:
            yield
        finally:
            self._given_past_features = None

    def forward(self, observations: th.Tensor) -> th.Tensor:
        past = self._given_past_features
        if past is None:
            past = self.past_encoder(observations)
        elif past.shape[0] != observations.shape[0]:
            raise ValueError(
                f"The given past-state features are for {past.shape[0]} observations, but {observations.shape[0]} came."
            )
        return th.cat([self.observation_extractor(observations[:, : self.layout.obs_dim]), past], dim=1)
