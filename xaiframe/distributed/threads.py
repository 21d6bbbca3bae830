"""A worker computes with the driver's thread counts, so fanned-out numbers are the driver's own, bit for bit.

A float sum split over another number of threads (OpenBLAS's matrix products, torch's forward pass) can differ
in its last bits, and Ray starts its workers with one thread (``OMP_NUM_THREADS=1``) while the driver uses the
machine's cores (BLAS) and ``--threads`` (torch). Measured on the pendulum: Kernel SHAP and LIME attributions
1e-9 apart between a 2-thread driver and a 1-thread worker, identical with the same counts. The driver takes
:func:`driver_threads` and ships it with the task's shared object; the task calls :func:`use_threads` first.
"""
from __future__ import annotations

import sys

__all__ = ["driver_threads", "use_threads"]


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
