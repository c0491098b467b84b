from sb3_ersac.ertd3.ertd3 import ERTD3

__all__ = ["ERTD3"]
