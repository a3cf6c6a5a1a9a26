"""Import first, before numpy: one BLAS/OpenMP/numba thread for every library in the process.

The variables are read when a library loads its thread pool, so they must be set before numpy
(and scipy, numba, torch) are imported; :func:`harness.pin_threads` then also limits any pool
already loaded with threadpoolctl. Every benchmark's JSON records both (``machine.threads``).
"""

import os
import sys

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS",
               "NUMBA_NUM_THREADS")

NUMPY_LOADED_BEFORE_PIN = "numpy" in sys.modules
for _var in THREAD_VARS:
    os.environ[_var] = "1"
