"""The stack's processes (simulator, controller, router, launcher) and their zenoh plumbing.

Math libraries run single-threaded here: a 1 kHz loop does small matrix operations, and a BLAS
thread pool that busy-waits between them would take a core from the loop.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
