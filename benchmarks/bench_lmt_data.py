"""Data for the LMT benchmarks: single-threaded setup and the docking-shaped random MLP.

``random_mlp(seed)`` is a random 9 -> 400 -> 400 -> 5 network with ReLU hidden
layers and a tanh output (the docking policy's shape, Paper A §II);
``random_mlp_data(n, seed)`` draws ``n`` states uniformly in ``[-1, 1]^9`` and
labels them with it. Run this file to print the data's shape and ranges.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402


def random_mlp(seed: int = 0, n_features: int = 9, hidden: int = 400, n_outputs: int = 5) -> Callable[[np.ndarray], np.ndarray]:
    """A random ReLU/tanh MLP as a NumPy function ``(n, 9) -> (n, 5)`` (He-initialised, small biases)."""
    rng = np.random.default_rng(seed)
    W1 = rng.normal(0, np.sqrt(2.0 / n_features), (n_features, hidden))
    W2 = rng.normal(0, np.sqrt(2.0 / hidden), (hidden, hidden))
    W3 = rng.normal(0, np.sqrt(1.0 / hidden), (hidden, n_outputs))
    b1, b2 = rng.normal(0, 0.1, hidden), rng.normal(0, 0.1, hidden)

    def f(X: np.ndarray) -> np.ndarray:
        return np.tanh(np.maximum(np.maximum(X @ W1 + b1, 0) @ W2 + b2, 0) @ W3)

    return f


def random_mlp_data(n: int = 100_000, seed: int = 0, data_seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``n`` states uniform in [-1, 1]^9 and the MLP's outputs there."""
    X = np.random.default_rng(data_seed).uniform(-1.0, 1.0, (n, 9))
    return X, random_mlp(seed)(X)


def mae_pct(Y: np.ndarray, P: np.ndarray) -> np.ndarray:
    """MAE per output in % of the output's range."""
    return 100 * np.abs(P - Y).mean(axis=0) / (Y.max(axis=0) - Y.min(axis=0))


if __name__ == "__main__":
    X, Y = random_mlp_data()
    print(f"random MLP data: X {X.shape}, Y {Y.shape}, output ranges {np.round(Y.max(0) - Y.min(0), 3).tolist()}, "
          f"output std {np.round(Y.std(0), 3).tolist()}")
