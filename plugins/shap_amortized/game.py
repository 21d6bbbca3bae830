"""The game ``shap_amortized`` learns, and FastSHAP's objective over it.

The game is ``shap_kernel``'s (native backend): ``v(S) = Σ_k w_k f(x_S, c_k)``, the weighted mean over the
k-means background centres ``c_k`` of the black box with the features outside ``S`` taken from the centre.
Its players (:func:`game_players`) are the features the background varies in or the training states leave
its one value in: a feature equal to every centre's value in a state is a dummy player there (Shapley value
0), which is what ``shap_kernel`` computes too (shap's ``varying_groups`` test drops it). Docking's contact
flag ``l`` is 0 in every centre and every state the agent or ``sample_states`` produces, so docking's game has
eight players; a state outside that (``l = 1``) is flagged by the explainer, not explained as if it were.

FastSHAP (Jethani et al. 2022) trains ``φ(x)`` to minimise, over states and coalitions ``S`` drawn from the
Shapley kernel ``k(S) = (m - 1) / (C(m, |S|) |S| (m - |S|))``,

    L(x, φ) = Σ_S k(S) (v(S) - v(∅) - 1_S·φ)²,

after the additive efficient normalisation ``φ ← φ + (f(x) - E[f] - 1·φ) / m`` (so ``Σ φ = f(x) - E[f]``
exactly). With every coalition enumerated (``2^m - 2`` of them: 6 for the pendulum, 254 for docking's eight
varying features) ``L`` is a quadratic in ``φ`` whose minimiser over efficient ``φ`` is the exact Kernel SHAP
value ``φ*`` and

    L(x, φ) = L(x, φ*) + (φ - φ*)ᵀ A (φ - φ*),   A = Zᵀ W Z

(the cross term vanishes: at ``φ*`` the gradient is a multiple of ``1`` and ``1·(φ - φ*) = 0``). So
:func:`fastshap_loss` evaluates ``(φ - φ*)ᵀ A (φ - φ*)``: the same objective less a constant per state,
without the cancellation of expanding the square in float32. ``A`` is ``a I + b 11ᵀ`` for the symmetric
Shapley kernel, so on efficient ``φ`` this is ``a ‖φ - φ*‖²``: FastSHAP with full enumeration is a regression
onto the exact values (tested).

With more than :data:`MAX_ENUMERATED_PLAYERS` players (or a number of coalitions asked for), each training
state gets paired coalitions drawn from the Shapley kernel (:meth:`ShapleyGame.sample_coalitions`) and
:func:`sampled_fastshap_loss` is the objective: the kernel-weighted sum estimated by a plain mean. FastSHAP
draws fresh coalitions for every batch; here each coalition costs ``k`` black-box rows, so a state's
coalitions are drawn once and reused every epoch.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from xaiframe_shap.sampled import exact_map, kernel_weight, shap_order_coalitions

__all__ = ["MAX_ENUMERATED_PLAYERS", "MAX_ROWS_PER_CALL", "ShapleyGame", "efficient_normalisation", "fastshap_loss",
           "game_players", "sampled_fastshap_loss"]

#: most black-box rows per call while computing coalition values (bounds memory: 60 000 x 9 float64 ~ 4 MiB)
MAX_ROWS_PER_CALL = 60_000
#: most players whose coalitions are all enumerated (2046 coalitions); beyond, coalitions are sampled
MAX_ENUMERATED_PLAYERS = 11


def _same_as_first(background: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``(n, d)`` bool: ``X`` equal to the first centre (shap's ``isclose`` tolerance) feature by feature."""
    return np.isclose(X, background[0][None, :], rtol=1e-05, atol=1e-08)


def game_players(background: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Features that are players for some state of ``X``: the background varies in them or ``X`` leaves its value."""
    background = np.asarray(background, dtype=np.float64)
    constant = np.all(_same_as_first(background, background), axis=0)
    stays = np.all(_same_as_first(background, np.asarray(X, dtype=np.float64)), axis=0)
    return np.flatnonzero(~(constant & stays))


class ShapleyGame:
    """``shap_kernel``'s coalition game for many states: values, exact Shapley values, the FastSHAP matrix."""

    def __init__(self, black_box: Callable[[np.ndarray], np.ndarray], background: np.ndarray, weights: np.ndarray,
                 expected_value: np.ndarray, players: np.ndarray) -> None:
        self.black_box = black_box
        self.background = np.ascontiguousarray(background, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        self.weights = w / w.sum()
        self.expected_value = np.asarray(expected_value, dtype=np.float64).reshape(-1)
        self.n_features = self.background.shape[1]
        #: the features the game has as players (:func:`game_players`), increasing
        self.players = np.asarray(players, dtype=np.int64)
        m = len(self.players)
        self.m = m
        #: whether every coalition can be enumerated (the exact values and the full objective exist)
        self.enumerable = m <= MAX_ENUMERATED_PLAYERS
        if 2 <= m <= MAX_ENUMERATED_PLAYERS:
            self.Z = shap_order_coalitions(m)
            _, self.L, self.a = exact_map(m)
            w_s = kernel_weight(m, self.Z.sum(axis=1))
            self.kernel = w_s / w_s.sum()
            Zf = self.Z.astype(np.float64)
            self.A = Zf.T @ (self.kernel[:, None] * Zf)
        else:  # nothing to enumerate (the one player, if any, gets f(x) - E[f]), or too much
            self.Z = np.zeros((0, m), dtype=bool)
            self.L = np.zeros((m, 0))
            self.a = np.ones(m)
            self.kernel = np.zeros(0)
            self.A = np.eye(m)

    def outside_players(self, X: np.ndarray) -> np.ndarray:
        """``(n, d)`` bool: a state leaves the background's one value at a feature that is not a player."""
        out = ~_same_as_first(self.background, np.atleast_2d(X))
        out[:, self.players] = False
        return out

    def values(self, X: np.ndarray) -> np.ndarray:
        """``v(S) - E[f]`` of every coalition (:attr:`Z` order) for each state: ``(n, 2^m - 2, n_outputs)``."""
        if not self.enumerable:
            raise ValueError(f"{self.m} players have 2^{self.m} coalitions, too many to enumerate (at most "
                             f"{MAX_ENUMERATED_PLAYERS} players): sample coalitions instead")
        return self.coalition_values(X, self.Z)

    def coalition_values(self, X: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """``v(S) - E[f]`` ``(n, c, n_outputs)`` of coalitions ``masks``: ``(c, m)`` for all states or ``(n, c, m)``."""
        X = np.asarray(X, dtype=np.float64)
        masks = np.asarray(masks, dtype=bool)
        n_c, k = masks.shape[-2], len(self.background)
        out = np.empty((len(X), n_c, len(self.expected_value)))
        if n_c == 0:
            return out
        for lo, hi in self._chunks(len(X), n_c * k):
            rows = np.broadcast_to(self.background, (hi - lo, n_c, k, self.n_features)).copy()
            take = np.zeros((hi - lo, n_c, self.n_features), dtype=bool)
            take[:, :, self.players] = masks if masks.ndim == 2 else masks[lo:hi]
            np.copyto(rows, X[lo:hi, None, None, :], where=take[:, :, None, :])
            Y = np.asarray(self.black_box(rows.reshape(-1, self.n_features)), dtype=np.float64)
            out[lo:hi] = np.einsum("ncko,k->nco", Y.reshape(hi - lo, n_c, k, -1), self.weights) - self.expected_value
        return out

    def sample_coalitions(self, n_states: int, n_pairs: int, rng: np.random.Generator) -> np.ndarray:
        """``(n_states, 2 n_pairs, m)`` coalitions from the Shapley kernel, each followed by its complement.

        A coalition of size ``s`` (``1 .. m-1``) has kernel weight ``k(S)``; there are ``C(m, s)`` of them, so the
        size is drawn with probability proportional to ``(m - 1) / (s (m - s))`` and then the members uniformly.
        Pairs ``(S, complement)`` (antithetic sampling) cancel much of each other's error; the complement of a
        coalition drawn from the kernel is one too (the kernel is symmetric in ``s`` and ``m - s``).
        """
        m = self.m
        sizes = np.arange(1, m)
        p = (m - 1.0) / (sizes * (m - sizes))
        s = rng.choice(sizes, size=(n_states, n_pairs), p=p / p.sum())
        rank = np.argsort(np.argsort(rng.random((n_states, n_pairs, m)), axis=2), axis=2)
        z = rank < s[:, :, None]
        return np.concatenate([z, ~z], axis=1)

    @staticmethod
    def _chunks(n: int, rows_per_state: int) -> Iterator[tuple[int, int]]:
        """State ranges of at most :data:`MAX_ROWS_PER_CALL` rows (at least one state)."""
        step = max(1, MAX_ROWS_PER_CALL // max(rows_per_state, 1))
        for lo in range(0, n, step):
            yield lo, min(n, lo + step)

    def exact(self, V: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Exact Kernel SHAP ``(n, m, n_outputs)`` from :meth:`values` and ``delta = f(x) - E[f]`` ``(n, n_outputs)``."""
        phi = np.einsum("mc,nco->nmo", self.L, V) + self.a[None, :, None] * delta[:, None, :]
        phi += ((delta - phi.sum(axis=1)) / max(self.m, 1))[:, None, :]
        return phi

    def full(self, phi: np.ndarray) -> np.ndarray:
        """Player attributions ``(n, m, o)`` as ``(n, o, d)``: zero for the features that are not players."""
        out = np.zeros((phi.shape[0], phi.shape[2], self.n_features))
        out[:, :, self.players] = np.transpose(phi, (0, 2, 1))
        return out


def efficient_normalisation(phi: Any, delta: Any) -> Any:
    """FastSHAP's additive efficient normalisation: ``φ + (δ - Σφ) / m`` over axis 1 (players).

    Works on NumPy arrays and torch tensors alike: ``phi`` ``(n, m, o)``, ``delta`` ``(n, o)``.
    """
    m = phi.shape[1]
    return phi + ((delta - phi.sum(1)) / m)[:, None, :]


def fastshap_loss(phi: Any, phi_star: Any, A: Any, scale: Any) -> Any:
    """Mean over states of ``Σ_o (φ_o - φ*_o)ᵀ A (φ_o - φ*_o) / scale_o²`` (the module docstring's objective).

    ``phi`` efficient (after :func:`efficient_normalisation`), ``(n, m, o)`` like ``phi_star``; ``A`` ``(m, m)``;
    ``scale`` ``(o,)`` puts the outputs (kN, degrees) on one footing. NumPy or torch.
    """
    e = (phi - phi_star) / scale
    return ((e * (A @ e)).sum((1, 2))).mean()


def sampled_fastshap_loss(phi: Any, Z: Any, V: Any, scale: Any) -> Any:
    """FastSHAP's objective over sampled coalitions: the mean over states and coalitions of
    ``Σ_o ((v(S) - v(∅) - 1_S·φ_o) / scale_o)²``; the coalitions were drawn from the Shapley kernel
    (:meth:`ShapleyGame.sample_coalitions`), so plain means stand for the kernel weights.

    ``phi`` ``(n, m, o)`` efficient, ``Z`` ``(n, c, m)`` as floats, ``V`` ``(n, c, o)``; NumPy or torch.
    """
    e = (V - Z @ phi) / scale
    return (e * e).sum(2).mean()
