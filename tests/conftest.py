import os

import torch as th

# One torch thread per test process: the suite is sized for a 2-core machine. Child processes inherit
# it through OMP_NUM_THREADS, so a model loaded in a fresh process sums in the same order as here
# (another thread count may move an action by a float32 ulp).
th.set_num_threads(1)
os.environ["OMP_NUM_THREADS"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")
