"""The explainer network: a ReLU MLP state -> player attributions, as NumPy arrays for inference.

Layout: inputs standardised (``(x - input_mean) / input_std``), hidden ``Linear + ReLU`` layers, a linear
output of ``m * n_outputs`` numbers read as ``(m, n_outputs)`` and multiplied by ``output_scale`` (per
output: the outputs' units differ, kN against degrees on docking). The efficiency normalisation
(:func:`xaiframe_shap_amortized.game.efficient_normalisation`) comes after, with the black box's ``f(x)``.

:class:`AmortizedNetwork` folds the standardisation into the first layer and the output scale into the last
once, so :meth:`AmortizedNetwork.forward_one` is ``depth + 1`` small matrix products in float64, no torch.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["AmortizedNetwork", "torch_network"]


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

    @property
    def layer_sizes(self) -> list[list[int]]:
        return [[int(W.shape[0]), int(W.shape[1])] for W, _ in self.layers]

    def forward(self, X: np.ndarray) -> np.ndarray:
        """Unnormalised attributions ``(n, m, n_outputs)`` of the states ``X`` ``(n, d)``."""
        h = np.asarray(X, dtype=np.float64)
        last = len(self._folded) - 1
        for i, (W, b) in enumerate(self._folded):
            h = h @ W
            h += b
            if i < last:
                np.maximum(h, 0.0, out=h)
        return h.reshape(len(h), self.n_players, self.n_outputs)

    def forward_one(self, x: np.ndarray) -> np.ndarray:
        """:meth:`forward` of one state ``(d,)``: ``(m, n_outputs)`` (the per-step path, no batch axis)."""
        h = x
        last = len(self._folded) - 1
        for i, (W, b) in enumerate(self._folded):
            h = h @ W
            h += b
            if i < last:
                np.maximum(h, 0.0, out=h)
        return h.reshape(self.n_players, self.n_outputs)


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
