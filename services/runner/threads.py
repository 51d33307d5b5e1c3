"""One BLAS/OpenMP thread per emulator process.

Batch runs, edges, the world, the channel and the cloud each do one core's work per step, and
many of them share a host's cores. A 2-thread OpenBLAS pool under that contention spins instead
of working: the edge's NumPy GRU and the cloud training ran ~6x slower with it (measured during
issue 13). Spawned processes get the limit through their environment (:func:`one_thread_env`);
a process that runs episodes itself calls :func:`one_thread` before the first one.
"""
from __future__ import annotations

import sys

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_thread_env(env: dict) -> dict:
    """``env`` with one BLAS/OpenMP thread unless the caller set its own."""
    for var in THREAD_VARS:
        env.setdefault(var, "1")
    return env


def one_thread() -> None:
    """Limit this process's BLAS pools (and torch's, if loaded) to one thread."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
