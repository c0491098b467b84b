"""ERTQC: TQC with the expanded state-reward space of ERSAC (``EpisodicExpansion``)."""

from __future__ import annotations

from typing import ClassVar

from stable_baselines3.common.policies import BasePolicy

from sb3_ersac.common.expansion import EpisodicExpansion
from sb3_ersac.common.policies import ExpandedStatePolicy

try:
    from sb3_contrib import TQC
    from sb3_contrib.tqc.policies import TQCPolicy
except ImportError as error:  # the optional extra `contrib`
    raise ImportError(f"ERTQC needs sb3-contrib ({error}): pip install 'sb3-ersac[contrib]'.") from error

__all__ = ["ERTQC", "ERTQCPolicy"]


class ERTQCPolicy(ExpandedStatePolicy, TQCPolicy):
    """TQC's policy, built by ERTQC on the expanded observation space (``policy.predict`` takes ``s^e``)."""


class ERTQC(EpisodicExpansion, TQC):
    """sb3-contrib's TQC (Kuznetsov et al., 2020) with ERSAC's episodic memory.

    The memory's arguments are :class:`~sb3_ersac.common.expansion.EpisodicExpansion`'s; every other
    one is TQC's, with its defaults.
    The packaged rl-zoo3 config ``ertqc.yml`` holds the paper's memory settings for a 100k-step budget.
    Needs ``pip install 'sb3-ersac[contrib]'``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": ERTQCPolicy}
    log_prefix: ClassVar[str] = "ertqc"
