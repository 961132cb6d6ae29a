"""One torch thread per test process: the suite runs on two processes (pytest-xdist, one per
core), and two processes of two OpenMP threads each on two cores spin against each other. The
commands set one thread themselves; this covers agents the tests build directly, and the
variable covers the subprocesses the tests start."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # after the variable: OpenMP reads it when torch loads

torch.set_num_threads(1)
