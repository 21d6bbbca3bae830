"""The shipped actor's forward pass in NumPy float32: what xaiframe's black boxes for shipped agents run.

The same arithmetic as :class:`xaiframe_envs.torch_policy.PolicyNetwork` (normalise and clip the
observation, hidden layers with the activation applied in place, the output layer, optional tanh squash,
clip to [-1, 1]), all in float32. Elementwise steps round exactly as torch's do; the matrix products are
NumPy's BLAS instead of torch's, so an output may differ from the torch module's in its last bits
(at most a few 1e-7 of the action range on the shipped agents; tested).

Why not torch: for the small policy networks explained step by step a torch call costs 50-100 µs of
dispatch for microseconds of arithmetic (a pendulum state: 9 µs here against 53 µs; docking 24 µs
against 93 µs), the same is true in a live control loop, where it is the agent's forward that the loop's
period error measures, and importing torch alone takes about a second and 200+ MiB. Large batches
(Kernel SHAP's coalitions) run at least as fast as torch with one BLAS thread (docking's 25 400 rows:
134 ms against 227 ms). Batches go through in blocks of :data:`BLOCK_ROWS` rows, so memory stays bounded
and a row's output does not depend on how large a batch it came in beyond its block. Give BLAS one thread (``xaiframe --threads 1``, the default, does) when the
machine is shared: OpenBLAS threads on a 600-row product cost 25x on a loaded 2-core machine.
"""
from __future__ import annotations

import copy
from typing import Any, Sequence

import numpy as np

__all__ = ["NumpyPolicy", "BLOCK_ROWS"]

_F32 = np.float32
#: rows evaluated at once: a batch's hidden activations stay ~26 MiB a layer (docking's 400 units) whatever its
#: size; labelling the LMT's 150 000 docking states in one go held 240 MiB a layer and set compare's peak memory
BLOCK_ROWS = 16_384
#: :func:`xaiframe_envs.policy_kernel.forward_one`, imported on the first one-state call
_forward_one_kernel: Any = None


class NumpyPolicy:
    """A deterministic MLP actor, states ``(n, n_in)`` -> actions in [-1, 1] ``(n, n_out)`` (float64 out).

    :meth:`scaled` gives the same actor with its actions in physical units.
    """

    def __init__(self, weights: Sequence[tuple[np.ndarray, np.ndarray]], activation: str = "tanh",
                 squash: bool = False, obs_mean: np.ndarray | None = None, obs_var: np.ndarray | None = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8) -> None:
        if activation not in ("relu", "tanh"):
            raise ValueError(f"unknown activation {activation!r}; known: ['relu', 'tanh']")
        # W transposed once, so that a layer is h @ W + b on row-major states
        self.weights = [(np.ascontiguousarray(np.asarray(W, dtype=_F32).T), np.asarray(b, dtype=_F32))
                        for W, b in weights]
        self.activation = activation
        self.squash = bool(squash)
        self.normalize = obs_mean is not None
        if self.normalize:
            self.obs_mean = np.asarray(obs_mean).astype(_F32)
            # as PolicyNetwork: the square root in float64, then stored as float32
            self.obs_std = np.sqrt(np.asarray(obs_var, dtype=np.float64) + epsilon).astype(_F32)
        self.clip_obs = _F32(clip_obs)
        self._scale: np.ndarray | None = None  # (2, n_out) low, high - low: see scaled()
        self._kernel_args: tuple | None = None  # the one-state kernel's arguments, built on its first call

    @property
    def n_inputs(self) -> int:
        return self.weights[0][0].shape[0]

    @property
    def n_outputs(self) -> int:
        return self.weights[-1][0].shape[1]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X)
        if X.ndim == 2 and len(X) == 1:
            return self._forward_one(X[0])[None, :]
        if len(X) <= BLOCK_ROWS:
            return self._forward(X)
        out = np.empty((len(X), self.n_outputs))
        for s in range(0, len(X), BLOCK_ROWS):
            out[s:s + BLOCK_ROWS] = self._forward(X[s:s + BLOCK_ROWS])
        return out

    def scaled(self, low: np.ndarray, high: np.ndarray) -> "NumpyPolicy":
        """This policy with its actions mapped from [-1, 1] to ``[low, high]`` in the same pass.

        The map is :meth:`xaiframe.core.environment.XaiEnv.scale_action`'s ``low + (a + 1) * 0.5 * (high - low)``
        in float64, bitwise (its clip is the forward's own last step): a separate call was 4 more array
        operations, 8 of a one-state docking call's 37 µs.
        """
        out = copy.copy(self)
        low = np.asarray(low, dtype=np.float64)
        out._scale = np.stack([low, np.asarray(high, dtype=np.float64) - low])
        if out._scale.shape != (2, self.n_outputs):
            raise ValueError(f"low/high must have {self.n_outputs} entries, got {low.shape}")
        out._kernel_args = None
        return out

    def _forward_one(self, x: np.ndarray) -> np.ndarray:
        """One state ``(n_in,)`` -> ``(n_out,)``, compiled (:mod:`xaiframe_envs.policy_kernel`).

        A control loop and every per-step explanation call the agent on one state; through NumPy that call
        was 28 µs on docking, two thirds of it per-operation overhead around a 10 µs product.
        """
        global _forward_one_kernel
        if _forward_one_kernel is None:
            from .policy_kernel import forward_one as _forward_one_kernel  # lazy: numba, on the first one-state call
        if self._kernel_args is None:
            n = self.n_inputs
            norm = (np.stack([self.obs_mean, self.obs_std, np.full(n, self.clip_obs, dtype=_F32)]) if self.normalize
                    else np.zeros((0, n), _F32))
            self._kernel_args = (norm, tuple(W for W, _ in self.weights), tuple(b for _, b in self.weights),
                                 np.array([self.activation == "relu", self.squash], dtype=np.int64),
                                 self._scale if self._scale is not None else np.zeros((0, self.n_outputs)))
        return _forward_one_kernel(np.ascontiguousarray(x, dtype=np.float64), *self._kernel_args)

    def _forward(self, X: np.ndarray) -> np.ndarray:
        # in place throughout, and clipping by minimum/maximum: np.clip's dispatch alone was 3 µs of a 41 µs
        # one-state call (now 30 µs, bitwise the same)
        h = X.astype(_F32)  # a copy: the caller's array is never written
        if self.normalize:
            h -= self.obs_mean
            h /= self.obs_std
            np.minimum(h, self.clip_obs, out=h)
            np.maximum(h, -self.clip_obs, out=h)
        last = len(self.weights) - 1
        relu = self.activation == "relu"
        for i, (W, b) in enumerate(self.weights):
            h = h @ W
            h += b
            if i < last:
                if relu:
                    np.maximum(h, 0, out=h)
                else:
                    np.tanh(h, out=h)
        if self.squash:
            np.tanh(h, out=h)
        np.minimum(h, 1.0, out=h)
        np.maximum(h, -1.0, out=h)
        a = h.astype(np.float64)
        if self._scale is not None:  # XaiEnv.scale_action's arithmetic, in place and in its order
            a += 1.0
            a *= 0.5
            a *= self._scale[1]
            a += self._scale[0]
        return a
