"""Cap a process's compute threads: torch's intra-op pool and the OpenMP/BLAS pools (threadpoolctl).

One thread is what small policy networks explained step by step want: with two threads on a loaded
2-core machine a 2x64 torch policy ran 30x slower, and OpenBLAS's threads on a 600-row NumPy product 25x.
The environment variables cover libraries loaded later (torch imported by an SB3 agent, a live worker's
children); threadpoolctl and ``torch.set_num_threads`` the ones already loaded.

Fanned-out work (:mod:`xaiframe.distributed`) instead copies the driver's counts: a float sum split over another
number of threads (OpenBLAS's matrix products, torch's forward pass) can differ in its last bits, and Ray starts
its workers with one thread while the driver uses the machine's cores (BLAS) and ``--threads`` (torch); Kernel
SHAP and LIME attributions were 1e-9 apart between a 2-thread driver and a 1-thread worker, identical with the
same counts. The driver takes :func:`driver_threads` and ships it with the task's shared object; the task calls
:func:`use_threads` first.
"""
from __future__ import annotations

import os
import sys

__all__ = ["limit_threads", "driver_threads", "use_threads"]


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


def driver_threads() -> dict[str, int]:
    """This process's compute threads: ``{"blas": n}`` (when a BLAS library is loaded) and ``{"torch": n}``
    (when torch is imported)."""
    # threadpoolctl: a dependency of scikit-learn, hence of xaiframe
    from threadpoolctl import threadpool_info

    out: dict[str, int] = {}
    blas = [int(i["num_threads"]) for i in threadpool_info() if i.get("user_api") == "blas"]
    if blas:
        out["blas"] = max(blas)
    torch = sys.modules.get("torch")
    if torch is not None:
        out["torch"] = int(torch.get_num_threads())
    return out


def use_threads(threads: dict[str, int] | None) -> None:
    """Set this process's BLAS and torch threads to ``threads`` (from :func:`driver_threads`); ``None``: as is."""
    if not threads:
        return
    if "blas" in threads:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=int(threads["blas"]), user_api="blas")
    if "torch" in threads:
        import torch

        if torch.get_num_threads() != threads["torch"]:
            torch.set_num_threads(int(threads["torch"]))
