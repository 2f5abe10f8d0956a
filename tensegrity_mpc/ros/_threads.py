# SPDX-License-Identifier: Apache-2.0
"""Limit BLAS/OpenMP to one thread in control processes.

The matrices here are tiny (6x6 .. 80x80); on a 2-core machine a multi-threaded BLAS spends
more time waking threads than computing (measured: one Hp=40 MPC step 8 ms with default
threading, 0.8 ms with one thread). Every entry point calls ``limit_blas_threads()`` first.
"""

import os

_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')
_limiter = None


def limit_blas_threads(n: int = 1) -> None:
    """Set BLAS to ``n`` threads for this process (and, via env, for its children)."""
    global _limiter
    for var in _VARS:
        os.environ[var] = str(n)
    from threadpoolctl import threadpool_limits
    _limiter = threadpool_limits(limits=n)
