"""Layout of the past-state block appended to the observation (the paper's ``s^p``).

The expanded observation ``s^e = [s ; s^p]`` is one flat vector, so that stock SAC networks,
``predict`` and the replay samples keep their usual shapes::

    [ s (obs_dim) | steps (K * d * (obs_dim + action_dim)) | mask (K * d) | weights (K) ]

The buffer packs it, the policy's features extractor unpacks it: this module is their contract.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch as th
from gymnasium import spaces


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
