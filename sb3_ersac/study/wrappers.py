"""The reward-scale control's wrapper (a named class, so rl-zoo3's ``env_wrapper`` hyperparameter can build it)."""

from __future__ import annotations

from typing import SupportsFloat

import gymnasium as gym
from gymnasium.core import ActType, ObsType

from sb3_ersac.common.checks import check_positive_number


class ScaleReward(gym.RewardWrapper, gym.utils.RecordConstructorArgs):
    """Multiply every reward by ``scale``.

    rl-zoo3 puts the ``env_wrapper`` outside SB3's ``Monitor``, so the episode returns that training logs and
    ``EvalCallback`` report are the task's own, unscaled ones: only what the agent learns from changes."""

    def __init__(self, env: gym.Env[ObsType, ActType], scale: float):
        check_positive_number("ScaleReward: scale", scale)
        gym.utils.RecordConstructorArgs.__init__(self, scale=scale)
        gym.RewardWrapper.__init__(self, env)
        self.scale = float(scale)

    def reward(self, reward: SupportsFloat) -> float:
        return self.scale * float(reward)


__all__ = ["ScaleReward"]
