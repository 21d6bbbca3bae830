"""The explainer network: a ReLU MLP state -> player attributions, as NumPy arrays for inference.

Layout: inputs standardised (``(x - input_mean) / input_std``), hidden ``Linear + ReLU`` layers, a linear
output of ``m * n_outputs`` numbers read as ``(m, n_outputs)`` and multiplied by ``output_scale`` (per
output: the outputs' units differ, kN against degrees on docking). The efficiency normalisation
(:func:`xaiframe_shap_amortized.game.efficient_normalisation`) comes after, with the black box's ``f(x)``.

:class:`AmortizedNetwork` folds the standardisation into the first layer and the output scale into the last
once (float64; the training report uses it); :class:`AttributionHead` also folds the normalisation in, so a step
is ``depth + 1`` small matrix products and one add, no torch, compiled (:mod:`.head_kernel`: the hidden layers
in float32, the precision the network was trained in, the centred last layer in float64).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["AmortizedNetwork", "AttributionHead", "torch_network"]


def hidden(h: np.ndarray, layers: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The hidden ``Linear + ReLU`` layers on ``h`` (one state or a batch); ReLU in place."""
    for W, b in layers:
        h = h @ W
        h += b
        np.maximum(h, 0.0, out=h)
    return h


class AmortizedNetwork:
    """The trained MLP in NumPy: ``forward(X)`` ``(n, d)`` -> unnormalised attributions ``(n, m, n_outputs)``."""

    def __init__(self, layers: Sequence[tuple[np.ndarray, np.ndarray]], input_mean: np.ndarray,
                 input_std: np.ndarray, output_scale: np.ndarray, n_players: int) -> None:
        self.layers = [(np.asarray(W, dtype=np.float64), np.asarray(b, dtype=np.float64)) for W, b in layers]
        self.input_mean = np.asarray(input_mean, dtype=np.float64)
        self.input_std = np.asarray(input_std, dtype=np.float64)
        self.output_scale = np.asarray(output_scale, dtype=np.float64)
        self.n_players = int(n_players)
        self.n_outputs = len(self.output_scale)
        # folded: x @ W0' + b0' = ((x - mean) / std) @ W0 + b0, the last layer's columns times the output scale
        W0, b0 = self.layers[0]
        W0f = W0 / self.input_std[:, None]
        b0f = b0 - (self.input_mean / self.input_std) @ W0
        folded = [(W0f, b0f)] + self.layers[1:]
        Wl, bl = folded[-1]
        col_scale = np.tile(self.output_scale, self.n_players)  # column j = player j // o, output j % o
        folded[-1] = (Wl * col_scale[None, :], bl * col_scale)
        self._folded = [(np.ascontiguousarray(W), np.ascontiguousarray(b)) for W, b in folded]

    def attribution_head(self, players: np.ndarray, n_features: int) -> AttributionHead:
        """The per-step form: efficient attributions ``(n_outputs, n_features)`` with one add after the forward."""
        return AttributionHead(self._folded, np.asarray(players, dtype=np.int64), int(n_features), self.n_outputs)

    @property
    def layer_sizes(self) -> list[list[int]]:
        return [[int(W.shape[0]), int(W.shape[1])] for W, _ in self.layers]

    def forward(self, X: np.ndarray) -> np.ndarray:
        """Unnormalised attributions ``(n, m, n_outputs)`` of the states ``X`` ``(n, d)``."""
        W, b = self._folded[-1]
        h = hidden(np.asarray(X, dtype=np.float64), self._folded[:-1]) @ W + b
        return h.reshape(len(h), self.n_players, self.n_outputs)


class AttributionHead:
    """The network with FastSHAP's normalisation and the players' scatter folded into its last layer.

    ``φ = raw + (δ - Σ_j raw_j) / m`` is ``C raw + δ / m`` with the centring ``C = I - 11ᵀ/m`` over the players,
    and ``C raw`` is linear in the last hidden layer: so the last layer is replaced by its centred version,
    its columns laid out as the ``(n_outputs, n_features)`` attributions (zero for features that are not
    players), and :meth:`explain_one` is the forward plus ``δ ⊗ u`` (``u`` = ``1/m`` on the players). The
    attributions sum to ``δ`` up to rounding (≈ 1e-15 relative).
    """

    def __init__(self, folded: list[tuple[np.ndarray, np.ndarray]], players: np.ndarray, n_features: int,
                 n_outputs: int) -> None:
        m, o, d = len(players), n_outputs, n_features
        Wl, bl = folded[-1]
        Wl = Wl.reshape(len(Wl), m, o)
        bl = bl.reshape(m, o)
        Wc, bc = Wl - Wl.mean(axis=1, keepdims=True), bl - bl.mean(axis=0, keepdims=True)
        W_full = np.zeros((len(Wl), o, d))
        b_full = np.zeros((o, d))
        W_full[:, :, players] = np.transpose(Wc, (0, 2, 1))
        b_full[:, players] = bc.T
        # the compiled path's hidden layers: float32, the precision the network was trained in
        self._hidden_w = tuple(np.ascontiguousarray(W, dtype=np.float32) for W, _ in folded[:-1])
        self._hidden_b = tuple(np.ascontiguousarray(b, dtype=np.float32) for _, b in folded[:-1])
        self.W = np.ascontiguousarray(W_full.reshape(len(Wl), o * d))
        self.b = b_full.reshape(o * d)
        self.u = np.zeros(d)
        self.u[players] = 1.0 / m

    def explain_one(self, x: np.ndarray, prediction: np.ndarray, expected: np.ndarray) -> np.ndarray:
        """Efficient attributions ``(n_outputs, n_features)`` of one state: they sum to ``prediction - expected``.

        Compiled (:mod:`xaiframe_shap_amortized.head_kernel`): the per-step path, where NumPy's per-operation
        overhead was most of the time. All arguments float64 arrays (``x`` ``(d,)``, the others ``(n_outputs,)``).
        """
        return _kernels().attributions_one(x, self._hidden_w, self._hidden_b, self.W, self.b, prediction, expected,
                                           self.u)

    def explain_many(self, X: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """:meth:`explain_one` of each row, bitwise: ``(n, n_outputs, n_features)``."""
        return _kernels().attributions_many(np.ascontiguousarray(X, dtype=np.float64), self._hidden_w,
                                            self._hidden_b, self.W, self.b,
                                            np.ascontiguousarray(delta, dtype=np.float64), self.u)


def _kernels() -> Any:
    """:mod:`xaiframe_shap_amortized.head_kernel`, imported on the first explanation (numba is not a start-up cost)."""
    from . import head_kernel  # lazy: numba, at the first forward pass, not at 'xaiframe --help'

    return head_kernel


def torch_network(n_in: int, width: int, depth: int, n_out: int) -> Any:
    """The trainable torch module of the layout above (standardised inputs, unscaled outputs)."""
    from torch import nn

    layers: list[Any] = []
    size = n_in
    for _ in range(depth):
        layers += [nn.Linear(size, width), nn.ReLU()]
        size = width
    layers.append(nn.Linear(size, n_out))
    return nn.Sequential(*layers)
