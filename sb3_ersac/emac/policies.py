"""EMAC's policy: SB3's deterministic actor-critic policy (``TD3Policy``), one critic by default.

EMAC acts without its memory (the memory only shapes the critic loss), so the policy is the stock
one; it is re-exported here so that EMAC follows the sb3-contrib layout.
"""

from stable_baselines3.td3.policies import TD3Policy

EMACPolicy = TD3Policy
MlpPolicy = TD3Policy

__all__ = ["EMACPolicy", "MlpPolicy"]
