"""Efficient attributions through the attribution head, compiled (see :mod:`xaiframe.core.jit`).

:meth:`xaiframe_shap_amortized.network.AttributionHead.explain_one` is a handful of small products and adds:
through NumPy about 18 µs on docking, most of it per-operation dispatch; compiled, one pass. The hidden ReLU
layers run in float32, the precision the network was trained in (and half the memory traffic and twice the
vector width of float64: 4.5 -> 1.9 µs a 128 x 128 layer here); the last layer, whose columns are centred
over the players so that the attributions sum to ``f(x) - E[f]``, runs in float64, so that sum stays exact to
float64 rounding. :func:`attributions_many` is :func:`attributions_one` row by row: a batch's explanations are
bitwise those of one state at a time.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from xaiframe.core.jit import njit
from xaiframe.core.kernels import dense

__all__ = ["attributions_one", "attributions_many"]


@njit
def _into(x: Any, weights: Any, biases: Any, W: Any, b: Any, delta: Any, u: Any, out: Any) -> None:  # pragma: no cover
    h = np.empty(x.shape[0], np.float32)
    for i in range(x.shape[0]):
        h[i] = x[i]
    for i in range(len(weights)):
        Wi = weights[i]
        z = np.empty(Wi.shape[1], np.float32)
        dense(h, Wi, biases[i], z)
        for j in range(z.shape[0]):
            if z[j] < 0:  # a NaN passes through, as np.maximum lets it
                z[j] = 0
        h = z
    h64 = np.empty(h.shape[0])
    for j in range(h.shape[0]):
        h64[j] = h[j]
    flat = out.reshape(-1)
    dense(h64, W, b, flat)
    n_out, n_feat = out.shape
    for o in range(n_out):
        for f in range(n_feat):
            out[o, f] += delta[o] * u[f]


@njit
def attributions_one(x: Any, weights: Any, biases: Any, W: Any, b: Any, prediction: Any, expected: Any,
                     u: Any) -> Any:  # pragma: no cover
    """``(n_outputs, n_features)`` attributions of one state ``x`` (float64 ``(d,)``).

    ``weights``/``biases``: float32 ReLU layers; ``W``/``b`` float64: the centred last layer, its columns laid out
    as ``(n_outputs, n_features)``; plus ``delta[o] * u[f]`` with ``delta = prediction - expected`` (``f(x) - E[f]``).
    """
    delta = prediction - expected
    out = np.empty((delta.shape[0], u.shape[0]))
    _into(x, weights, biases, W, b, delta, u, out)
    return out


@njit
def attributions_many(X: Any, weights: Any, biases: Any, W: Any, b: Any, delta: Any, u: Any) -> Any:  # pragma: no cover
    """:func:`attributions_one` of each row of ``X`` ``(n, d)`` with ``delta`` ``(n, n_outputs)``: ``(n, o, d)``."""
    out = np.empty((X.shape[0], delta.shape[1], u.shape[0]))
    for r in range(X.shape[0]):
        _into(X[r], weights, biases, W, b, delta[r], u, out[r])
    return out
