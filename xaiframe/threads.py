"""Cap a process's compute threads: torch's intra-op pool and the OpenMP/BLAS pools (threadpoolctl).

One thread is what small policy networks explained step by step want: with two threads on a loaded
2-core machine a 2x64 torch policy ran 30x slower, and OpenBLAS's threads on a 600-row NumPy product 25x.
The environment variables cover libraries loaded later (torch imported by an SB3 agent, a live worker's
children); threadpoolctl and ``torch.set_num_threads`` the ones already loaded.
"""
from __future__ import annotations

import os
import sys

__all__ = ["limit_threads"]


def limit_threads(n: int) -> None:
    """Cap this process's compute threads at ``n`` (torch, OpenMP/BLAS pools)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)
    torch = sys.modules.get("torch")
    if torch is not None:
        try:
            torch.set_num_threads(n)
        except Exception:  # noqa: BLE001 - a torch without thread control still works
            pass
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(n)
