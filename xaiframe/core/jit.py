"""Compiled kernels: numba's ``njit`` with xaiframe's settings, for the few loops NumPy cannot make fast.

Where it is used and why: a one-state forward of an MLP (the agent's ``f(x)`` in every control step and
explanation) spends most of its time in NumPy's per-call overhead around a few microseconds of arithmetic,
and per-row tree work (traversal, leaf sums) is either a Python loop or a chain of whole-array passes.
A kernel compiled once does either in one pass.

Settings, the same for every kernel:

* ``cache=True``: compiled code is kept beside the source (or in numba's user cache when that is not
  writable), so a kernel compiles once per machine, not once per process (about 1 s each the first time);
* ``nogil=True``: threads (Kernel SHAP's ``n_jobs``, the live server) run kernels side by side;
* ``error_model="numpy"``: a float division by zero gives inf/nan as in NumPy instead of raising;
* no ``fastmath``: results are reproducible bit for bit and follow IEEE rounding in the order written.

numba checks a cached kernel against its own source file only: a kernel that calls one from another file
(:func:`xaiframe.core.kernels.dense`) is not recompiled when only that other file changes. An install replaces
every file, so this matters only when editing a checkout: delete the ``__pycache__/*.nbi`` and ``*.nbc``
files after changing :mod:`xaiframe.core.kernels`.

Import the kernel modules lazily, inside the functions that need a kernel: ``import numba`` alone takes
about 0.3 s, which the CLI's start-up (``--help``, ``plugins``) must not pay. This module itself imports numba
only when :func:`njit` compiles something, so :func:`warm_kernels` costs nothing where no kernel runs.

A read-only array is another compiled signature than a writable one, and a live worker's states are
read-only: :func:`warm_kernels` compiles (or loads) both where an explainer is fitted, so that neither is
compiled inside a recorded explanation.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

__all__ = ["njit", "njit_inline", "warm_kernels"]


def njit(fn: Callable[..., Any]) -> Any:
    """``numba.njit`` with xaiframe's settings (cached, GIL released, NumPy's float error model)."""
    import numba

    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


def njit_inline(fn: Callable[..., Any]) -> Any:
    """:func:`njit` that numba inlines into each compiled caller (``inline="always"``): one piece of kernel code
    shared by several kernels without the cost of a compiled call with dozens of array arguments on a hot path."""
    import numba

    return numba.njit(inline="always", cache=True, nogil=True, error_model="numpy")(fn)


def warm_kernels(call: Callable[[np.ndarray], Any], X: Any) -> None:
    """``call`` on a float64 copy of ``X``, writable and then read-only: the kernels it reaches are compiled (or
    loaded from numba's cache) for both signatures now, not on a first step (a live worker's first step was
    20-130 ms late before)."""
    warm = np.array(X, dtype=np.float64)
    call(warm)
    warm.setflags(write=False)
    call(warm)
