from sb3_ersac.ertqc.ertqc import ERTQC

__all__ = ["ERTQC"]
