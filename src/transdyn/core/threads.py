"""How many CPU threads a job's numerical libraries may use.

OpenBLAS (numpy, scipy), OpenMP (torch) and TensorFlow size their thread
pools from environment variables read when they load, and by default take
every core: with -j2 on two cores, two jobs of two spinning threads each.
So the variables are set before a job imports any of them
(transdyn.stages.run_job), and threadpoolctl and torch hold whatever had
loaded already. This module imports nothing numerical.
"""

from __future__ import annotations

import os
import sys

from threadpoolctl import threadpool_limits   # inspects loaded libraries only: imports none

from transdyn.core.lazy import is_loaded

#: what OpenBLAS, MKL, OpenMP (torch) and TensorFlow read at load for their CPU thread pools
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "TF_NUM_INTRAOP_THREADS",
                    "TF_NUM_INTEROP_THREADS")


def limit_threads(threads: int | None) -> None:
    """Hold the job's numerical libraries to `threads` CPU threads (None or
    0: their defaults). Where the user set any of THREAD_VARIABLES, all are
    left alone: torch reads MKL_NUM_THREADS before OMP_NUM_THREADS, so a
    partial override would contradict the user's choice."""
    if not threads or any(name in os.environ for name in THREAD_VARIABLES):
        return
    for name in THREAD_VARIABLES:
        os.environ[name] = str(int(threads))
    if "numpy" in sys.modules:   # loaded already: its pools are sized, so resize them
        threadpool_limits(int(threads))
    if is_loaded("torch"):   # a lazily registered torch reads the variables when it loads
        sys.modules["torch"].set_num_threads(int(threads))
