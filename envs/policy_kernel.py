"""The shipped actor's forward pass on one state, compiled (see :mod:`xaiframe.core.jit`).

:class:`xaiframe_envs.numpy_policy.NumpyPolicy` calls it for one-row inputs, the agent call of every control
step and of every per-step explanation. In NumPy that call is about 15 array operations, each with ~1 µs of
dispatch around microseconds of arithmetic (docking: 28 µs, of which the 400 x 400 product is 10 µs); compiled
it is one pass (docking: 16 µs, the product skipping the rows of the ReLU's zeros). The arithmetic is
:class:`NumpyPolicy`'s, in float32 in the same order, except that the sums of a product are accumulated row by
row here and blocked inside BLAS there: outputs agree to a few float32 roundings (tested), as a one-row and a
many-row batch already did.

The arguments are few arrays rather than many scalars: numba's dispatch costs ~0.3 µs per scalar argument.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from xaiframe.core.jit import njit
from xaiframe.core.kernels import dense

__all__ = ["forward_one"]


@njit
def forward_one(x: Any, norm: Any, weights: Any, biases: Any, flags: Any, scale: Any) -> Any:  # pragma: no cover
    """The actor's output (float64 ``(n_out,)``) for one state ``x`` (float64 ``(n_in,)``).

    * ``norm``: float32 ``(3, n_in)`` rows mean, std, clip (``(0, n_in)``: no observation normalisation);
    * ``weights``/``biases``: tuples of float32 ``(n_in, n_out)`` matrices and ``(n_out,)`` vectors, per layer;
    * ``flags``: int64 ``[relu, squash]`` (hidden activation ReLU, else tanh; tanh on the output);
    * ``scale``: float64 ``(2, n_out)`` rows low, high - low: the action ``a`` in [-1, 1] becomes
      ``low + (a + 1) * 0.5 * (high - low)`` as :meth:`xaiframe.core.environment.XaiEnv.scale_action` computes it
      (``(0, n_out)``: the action in [-1, 1]).

    Comparisons are written so that a NaN passes through (as ``np.maximum``/``np.minimum`` let it), and the
    black box's output check then reports it.
    """
    n = x.shape[0]
    h = np.empty(n, np.float32)
    normalize = norm.shape[0] > 0
    for i in range(n):
        v = np.float32(x[i])
        if normalize:
            v = (v - norm[0, i]) / norm[1, i]
            c = norm[2, i]
            if v > c:
                v = c
            elif v < -c:
                v = -c
        h[i] = v
    relu, squash = flags[0] != 0, flags[1] != 0
    last = len(weights) - 1
    for i in range(last + 1):
        W = weights[i]
        out = np.empty(W.shape[1], np.float32)
        dense(h, W, biases[i], out)
        if i < last:
            for j in range(out.shape[0]):
                if relu:
                    if out[j] < 0:
                        out[j] = 0
                else:
                    out[j] = np.tanh(out[j])
        h = out
    a = np.empty(h.shape[0])
    scaled = scale.shape[0] > 0
    for j in range(h.shape[0]):
        v = h[j]
        if squash:
            v = np.tanh(v)
        if v > 1:
            v = 1
        elif v < -1:
            v = -1
        a[j] = v
        if scaled:
            a[j] = scale[0, j] + (a[j] + 1.0) * 0.5 * scale[1, j]
    return a
