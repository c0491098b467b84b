import os

import torch as th

# One torch thread per test process: the suite is sized for a 2-core machine.
th.set_num_threads(1)
os.environ.setdefault("MUJOCO_GL", "egl")
