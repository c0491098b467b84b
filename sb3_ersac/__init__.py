"""Episodic control with an expanded state-reward space (ERSAC) for Stable-Baselines3."""

from sb3_ersac.common.buffers import EpisodicReplayBuffer
from sb3_ersac.common.memory import EpisodicMemory
from sb3_ersac.emac import EMAC
from sb3_ersac.ersac import ERSAC

__version__ = "0.1.0"

__all__ = ["EMAC", "ERSAC", "EpisodicMemory", "EpisodicReplayBuffer", "__version__"]
