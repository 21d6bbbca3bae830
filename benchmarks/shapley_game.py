"""The Shapley games of ``bench_shapley_estimators.py``, in NumPy only (the shapiq venv imports this file too).

A game file (npz) holds a PPO actor's weights (``W0, b0, W1, b1, W2, b2``: tanh MLP, action mean), the action
bounds, ``background`` ``(k, m)`` and ``states`` ``(n, m)``. The black box is the action SB3's deterministic
``predict`` returns (the mean, clipped to the bounds); the game of state ``x`` is the background-marginalised
``v(S) = mean_k f(x_S, c_k)``, one game row costing ``k`` black-box rows.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: coalitions per black-box call (``k`` rows each), to bound memory on 105 features
CHUNK = 4096


class Policy:
    """The actor MLP of a game file, evaluated in float64 with a row counter."""

    def __init__(self, data: dict[str, np.ndarray]) -> None:
        self.layers = [(np.asarray(data[f"W{i}"], dtype=np.float64), np.asarray(data[f"b{i}"], dtype=np.float64))
                       for i in range(3)]
        self.low = np.asarray(data["low"], dtype=np.float64)
        self.high = np.asarray(data["high"], dtype=np.float64)
        self.rows = 0

    def __call__(self, X: np.ndarray) -> np.ndarray:
        h = np.asarray(X, dtype=np.float64)
        self.rows += len(h)
        for i, (W, b) in enumerate(self.layers):
            h = h @ W + b
            if i < 2:
                h = np.tanh(h)
        return np.clip(h, self.low, self.high)


def load(path: str) -> tuple[Policy, np.ndarray, np.ndarray]:
    """``(policy, background, states)`` of a game file."""
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    return Policy(data), data["background"], data["states"]


def value_function(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray,
                   background: np.ndarray) -> tuple[Callable[[np.ndarray], np.ndarray], np.ndarray]:
    """``(game, delta)``: ``game(masks)`` = ``v(S) - v(∅)`` ``(n, n_out)`` for bool masks ``(n, m)``; ``delta = v(N) - v(∅)``."""
    k, m = background.shape
    v0 = f(background).mean(axis=0)

    def game(masks: np.ndarray) -> np.ndarray:
        masks = np.asarray(masks, dtype=bool).reshape(-1, m)
        out = []
        for a in range(0, len(masks), CHUNK):
            mk = masks[a:a + CHUNK]
            X = np.where(mk[:, None, :], x[None, None, :], background[None, :, :]).reshape(-1, m)
            out.append(f(X).reshape(len(mk), k, -1).mean(axis=1))
        return (np.concatenate(out) if out else np.zeros((0, len(v0)))) - v0

    delta = f(x[None, :])[0] - v0
    return game, delta


def row_games(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray,
              background: np.ndarray) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], np.ndarray]:
    """``(rows_game, deltas)``: ``rows_game(masks, rows)`` = ``f(x_S, c_rows) - f(c_rows)``, one black-box row each."""
    fb = f(background)

    def rows_game(masks: np.ndarray, rows: np.ndarray) -> np.ndarray:
        masks = np.asarray(masks, dtype=bool)
        step = CHUNK * 8
        out = [f(np.where(masks[a:a + step], x, background[rows[a:a + step]])) - fb[rows[a:a + step]]
               for a in range(0, len(masks), step)]
        return np.concatenate(out) if out else np.zeros((0, fb.shape[1]))

    return rows_game, f(x[None, :])[0] - fb
