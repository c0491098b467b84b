"""Episodic control with an expanded state-reward space (ERSAC) for Stable-Baselines3."""

from typing import Any

from sb3_ersac.common.buffers import EpisodicReplayBuffer
from sb3_ersac.common.expansion import EpisodicExpansion
from sb3_ersac.common.memory import EpisodicMemory
from sb3_ersac.emac import EMAC
from sb3_ersac.ersac import ERSAC
from sb3_ersac.ertd3 import ERTD3

__version__ = "0.1.0"

__all__ = [
    "EMAC",
    "ERSAC",
    "ERTD3",
    "ERTQC",
    "ERCrossQ",
    "EpisodicExpansion",
    "EpisodicMemory",
    "EpisodicReplayBuffer",
    "__version__",
]  # fmt: skip

# sb3-contrib's bases are an optional extra: imported on first use, with a clear error where it is missing.
_CONTRIB = {"ERTQC": "sb3_ersac.ertqc", "ERCrossQ": "sb3_ersac.ercrossq"}


def __getattr__(name: str) -> Any:
    if name in _CONTRIB:
        import importlib

        return getattr(importlib.import_module(_CONTRIB[name]), name)
    raise AttributeError(f"module 'sb3_ersac' has no attribute {name!r}")
