"""Small compiled building blocks shared by xaiframe's one-state kernels (see :mod:`xaiframe.core.jit`)."""
from __future__ import annotations

from typing import Any

from xaiframe.core.jit import njit

__all__ = ["dense"]


@njit
def dense(h: Any, W: Any, b: Any, out: Any) -> None:  # pragma: no cover - compiled
    """``out[:] = h @ W + b`` for one vector ``h`` ``(n_in,)`` and a row-major ``W`` ``(n_in, n_out)``.

    Accumulated one row of ``W`` at a time (``out += h[k] * W[k]``): the loop over the outputs is contiguous
    and independent, so it vectorises without reordering any sum; the bias is added last, as NumPy's
    ``h @ W`` then ``+= b`` does. Rows whose input is exactly 0 add nothing and are skipped: the product is
    memory-bound (docking's 400 x 400 float32 layer is 640 KiB, more than a core's L2), and a ReLU layer's
    output is about half zeros.
    """
    n_in, n_out = W.shape
    for j in range(n_out):
        out[j] = 0.0
    for k in range(n_in):
        hk = h[k]
        if hk != 0.0:  # after a ReLU about half the inputs are 0: their rows are skipped, not read (a NaN is not)
            for j in range(n_out):
                out[j] += hk * W[k, j]
    for j in range(n_out):
        out[j] += b[j]
