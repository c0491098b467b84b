from sb3_ersac.emac.buffers import EMACReplayBuffer, EMACReplayBufferSamples
from sb3_ersac.emac.emac import EMAC, emac_critic_loss
from sb3_ersac.emac.policies import EMACPolicy, MlpPolicy

__all__ = ["EMAC", "EMACPolicy", "EMACReplayBuffer", "EMACReplayBufferSamples", "MlpPolicy", "emac_critic_loss"]
