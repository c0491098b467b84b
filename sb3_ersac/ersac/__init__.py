from sb3_ersac.ersac.ersac import ERSAC
from sb3_ersac.ersac.policies import ERSACPolicy, MlpPolicy, PastStateEncoder, PastStateExtractor

__all__ = ["ERSAC", "ERSACPolicy", "MlpPolicy", "PastStateEncoder", "PastStateExtractor"]
