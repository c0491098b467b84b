"""ERSAC's policy: SAC's, with a features extractor that encodes the past-state block."""

from __future__ import annotations

from stable_baselines3.sac.policies import SACPolicy

from sb3_ersac.common.past_block import PastStateEncoder, PastStateExtractor
from sb3_ersac.common.policies import ExpandedStatePolicy

__all__ = ["ERSACPolicy", "MlpPolicy", "PastStateEncoder", "PastStateExtractor"]


class ERSACPolicy(ExpandedStatePolicy, SACPolicy):
    """SAC's actor-critic policy, built by ERSAC on the expanded observation space.

    ERSAC passes :class:`PastStateExtractor` as ``features_extractor_class``; with
    ``share_features_extractor=False`` (SAC's default) the actor, the critic and the target
    critic each own one.
    """


MlpPolicy = ERSACPolicy
