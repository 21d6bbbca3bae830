"""Data for the LMT benchmarks: single-threaded setup and the docking-shaped random MLP.

``random_mlp(seed)`` is a random 9 -> 400 -> 400 -> 5 network with ReLU hidden
layers and a tanh output (the docking policy's shape, Paper A §II);
``random_mlp_data(n, seed)`` draws ``n`` states uniformly in ``[-1, 1]^9`` and
labels them with it (``random_mlp_data_chunked`` in blocks, for millions of
rows). ``docking_data(n, n_test)`` is the real thing: docking states from
``sample_states`` labelled by the shipped agent (cached, sampling is slow).
Run this file to print the data's shape and ranges.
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


def random_mlp_data_chunked(n: int, seed: int = 0, data_seed: int = 1,
                            block: int = 50_000) -> tuple[np.ndarray, np.ndarray]:
    """``random_mlp_data`` labelled in blocks (the hidden layers of a million rows would take gigabytes)."""
    X = np.random.default_rng(data_seed).uniform(-1.0, 1.0, (n, 9))
    f = random_mlp(seed)
    return X, np.concatenate([f(X[s:s + block]) for s in range(0, n, block)])


def docking_data(n: int = 100_000, n_test: int = 20_000, seed: int = 1,
                 cache: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(X, Y, X_test, Y_test)``: docking states (``sample_states``) and the shipped agent's actions.

    Sampling is a Python loop (~3 000 states/s), so the arrays are kept in
    ``cache`` (a folder; an ``.npz`` per size and seed) when given.
    """
    path = None
    if cache is not None:
        os.makedirs(cache, exist_ok=True)
        path = os.path.join(cache, f"docking-{n}-{n_test}-{seed}.npz")
        if os.path.exists(path):
            with np.load(path) as d:
                return d["X"], d["Y"], d["Xt"], d["Yt"]
    import torch

    torch.set_num_threads(1)
    from xaiframe_envs.docking import DockingEnv
    from xaiframe_envs.docking.spec import DOCKING_SPEC

    A = DockingEnv().sample_states(n + n_test, np.random.default_rng(seed))
    agent = DOCKING_SPEC.load_agent()
    B = np.concatenate([agent(A[s:s + 20_000]) for s in range(0, len(A), 20_000)])
    out = A[:n], B[:n], A[n:], B[n:]
    if path is not None:
        np.savez(path, X=out[0], Y=out[1], Xt=out[2], Yt=out[3])
    return out


def mae_pct(Y: np.ndarray, P: np.ndarray) -> np.ndarray:
    """MAE per output in % of the output's range."""
    return 100 * np.abs(P - Y).mean(axis=0) / (Y.max(axis=0) - Y.min(axis=0))


if __name__ == "__main__":
    X, Y = random_mlp_data()
    print(f"random MLP data: X {X.shape}, Y {Y.shape}, output ranges {np.round(Y.max(0) - Y.min(0), 3).tolist()}, "
          f"output std {np.round(Y.std(0), 3).tolist()}")
