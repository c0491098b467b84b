"""ERTD3: TD3 with the expanded state-reward space of ERSAC (``EpisodicExpansion``)."""

from __future__ import annotations

from typing import ClassVar

from stable_baselines3 import TD3
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.td3.policies import TD3Policy

from sb3_ersac.common.expansion import EpisodicExpansion
from sb3_ersac.common.policies import ExpandedStatePolicy

__all__ = ["ERTD3", "ERTD3Policy"]


class ERTD3Policy(ExpandedStatePolicy, TD3Policy):
    """TD3's policy, built by ERTD3 on the expanded observation space (``policy.predict`` takes ``s^e``)."""


class ERTD3(EpisodicExpansion, TD3):
    """SB3's TD3 (Fujimoto et al., 2018) with ERSAC's episodic memory.

    The memory's arguments are :class:`~sb3_ersac.common.expansion.EpisodicExpansion`'s; every other
    one is TD3's, with its defaults.
    The packaged rl-zoo3 config ``ertd3.yml`` holds the paper's memory settings for a 100k-step budget.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": ERTD3Policy}
    log_prefix: ClassVar[str] = "ertd3"
