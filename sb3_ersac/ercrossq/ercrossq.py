"""ERCrossQ: CrossQ with the expanded state-reward space of ERSAC (``EpisodicExpansion``)."""

from __future__ import annotations

from typing import ClassVar

from stable_baselines3.common.policies import BasePolicy

from sb3_ersac.common.expansion import EpisodicExpansion
from sb3_ersac.common.policies import ExpandedStatePolicy

try:
    from sb3_contrib import CrossQ
    from sb3_contrib.crossq.policies import CrossQPolicy
except ImportError as error:  # the optional extra `contrib`
    raise ImportError(f"ERCrossQ needs sb3-contrib ({error}): pip install 'sb3-ersac[contrib]'.") from error

__all__ = ["ERCrossQ", "ERCrossQPolicy"]


class ERCrossQPolicy(ExpandedStatePolicy, CrossQPolicy):
    """CrossQ's policy, built by ERCrossQ on the expanded observation space (``policy.predict`` takes ``s^e``)."""


class ERCrossQ(EpisodicExpansion, CrossQ):
    """sb3-contrib's CrossQ (Bhatt et al., 2024) with ERSAC's episodic memory.

    The memory's arguments are :class:`~sb3_ersac.common.expansion.EpisodicExpansion`'s; every other
    one is CrossQ's, with its defaults.
    The packaged rl-zoo3 config ``ercrossq.yml`` holds the paper's memory settings for a 100k-step budget.
    Needs ``pip install 'sb3-ersac[contrib]'``. The batch renormalisation sees each batch's expanded states
    and next states together, as it sees CrossQ's own.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": ERCrossQPolicy}
    log_prefix: ClassVar[str] = "ercrossq"
