from sb3_ersac.ercrossq.ercrossq import ERCrossQ

__all__ = ["ERCrossQ"]
