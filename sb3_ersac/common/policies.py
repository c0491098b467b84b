"""What a policy built on the expanded observation space adds to its base policy: a ``predict`` that says how to
act when it is handed the env's observation."""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.policies import BasePolicy

from sb3_ersac.common.past_block import PastStateExtractor

__all__ = ["ExpandedStatePolicy"]


class ExpandedStatePolicy(BasePolicy):
    """Mixin (list it before the base policy) for the policies that :class:`~sb3_ersac.common.expansion.EpisodicExpansion`
    builds on the expanded space ``s^e = [s ; s^p]``.

    The policy holds no memory, so it cannot retrieve ``s^p`` itself: ``policy.predict`` takes ``s^e``, and an
    env-shaped observation is refused in one sentence that names the two ways to act (``model.predict``, or
    ``model.policy.predict(model.expand_observation(obs))``). A policy saved alone (``policy.save``) keeps its
    networks, not the memory: it acts on expanded observations that a model with the memory makes.
    """

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        obs_dim = self.env_observation_dim
        if obs_dim is not None and isinstance(observation, np.ndarray) and observation.ndim in (1, 2):
            expanded_dim = int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]
            if observation.shape[-1] == obs_dim != expanded_dim:
                raise ValueError(
                    f"{type(self).__name__}.predict takes the expanded observation [s ; s^p] of size {expanded_dim}, "
                    f"not the env's of size {obs_dim}, because the past state s^p comes from the model's episodic "
                    "memory: call model.predict(obs), or model.policy.predict(model.expand_observation(obs))."
                )
        return super().predict(observation, state, episode_start, deterministic)

    @property
    def env_observation_dim(self) -> int | None:
        """Size of the env's observation when the networks read the expanded one, else None."""
        features_extractor_class: Any = getattr(self, "features_extractor_class", None)
        if isinstance(features_extractor_class, type) and issubclass(features_extractor_class, PastStateExtractor):
            return int(self.features_extractor_kwargs["obs_dim"])
        return None
