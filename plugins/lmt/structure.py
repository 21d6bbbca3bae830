"""The fitted tree as flat arrays: the shared representation of a linear model tree.

Node ``0`` is the root. Internal nodes split ``x[feature] <= threshold`` to
``left`` and ``x[feature] > threshold`` to ``right``; leaves have
``feature == -1`` and carry, per output, a linear function
``y_o = coef[node, o] @ x + intercept[node, o]`` in the units of the data the
tree was fitted on. Internal nodes keep the linear fit of their own data too
(useful for pruning views), so every node has valid ``coef``/``intercept``.

The counterfactual search (``xaiframe_cfe``), the explanations, the JSON file
format and the plots all read this structure, never the builder's internals.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TreeArrays", "PathStep"]

@dataclass(frozen=True)
class PathStep:
    """One decision on the way from the root to a leaf."""

    node: int
    feature: int
    threshold: float
    went_left: bool  # True: x[feature] <= threshold


@dataclass
class TreeArrays:
    feature: np.ndarray  # (n_nodes,) int64, -1 at leaves
    threshold: np.ndarray  # (n_nodes,) float64, nan at leaves
    left: np.ndarray  # (n_nodes,) int64, -1 at leaves
    right: np.ndarray  # (n_nodes,) int64, -1 at leaves
    parent: np.ndarray  # (n_nodes,) int64, -1 at the root
    depth: np.ndarray  # (n_nodes,) int64, root depth 0
    coef: np.ndarray  # (n_nodes, n_outputs, n_features) float64
    intercept: np.ndarray  # (n_nodes, n_outputs) float64
    n_samples: np.ndarray  # (n_nodes,) int64, training samples that reached the node

    def __post_init__(self) -> None:
        n = len(self.feature)
        for name in ("threshold", "left", "right", "parent", "depth", "n_samples"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"tree array {name!r} has length {len(getattr(self, name))}, expected {n}")
        if self.coef.ndim != 3 or self.coef.shape[0] != n or self.intercept.shape != self.coef.shape[:2]:
            raise ValueError(f"coef/intercept shapes {self.coef.shape}/{self.intercept.shape} do not match {n} nodes")

    # ------------------------------------------------------------------ shape
    @property
    def n_nodes(self) -> int:
        return len(self.feature)

    @property
    def n_outputs(self) -> int:
        return self.coef.shape[1]

    @property
    def n_features(self) -> int:
        return self.coef.shape[2]

    @property
    def is_leaf(self) -> np.ndarray:
        return self.feature < 0

    @property
    def leaves(self) -> np.ndarray:
        """Node ids of the leaves, ascending."""
        return np.flatnonzero(self.feature < 0)

    # ------------------------------------------------------------- traversal
    def apply(self, X: np.ndarray) -> np.ndarray:
        """Leaf node id of every row of ``X`` (one compiled pass; ``x <= t`` goes left, anything else right)."""
        from .attribution_kernels import apply_rows  # lazy: numba, at the first tree pass, not at 'xaiframe --help'

        X = _rows(X)
        node = np.empty(len(X), dtype=np.int64)
        apply_rows(X, *self._kernel_nodes(), node)
        return node

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Leaf-function outputs ``(n, n_outputs)``: ``w . x`` summed left to right, then the intercept.

        The same arithmetic as the explanations' predictions (:mod:`~xaiframe_lmt.attribution_kernels`),
        so the tree as a driver and its explanations agree to the bit.
        """
        from .attribution_kernels import predict_rows  # lazy: numba, at the first tree pass, not at 'xaiframe --help'

        X = _rows(X)
        out = np.empty((len(X), self.n_outputs))
        predict_rows(X, *self._kernel_nodes(), np.ascontiguousarray(self.coef, dtype=np.float64),
                     np.ascontiguousarray(self.intercept, dtype=np.float64), out)
        return out

    def _kernel_nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``feature, threshold, left, right`` as the kernels take them (no copy when they already are)."""
        return (np.ascontiguousarray(self.feature, dtype=np.int64), np.ascontiguousarray(self.threshold, dtype=np.float64),
                np.ascontiguousarray(self.left, dtype=np.int64), np.ascontiguousarray(self.right, dtype=np.int64))

    def path(self, node: int) -> list[PathStep]:
        """The decisions from the root down to ``node``."""
        steps: list[PathStep] = []
        child = int(node)
        parent = int(self.parent[child])
        while parent >= 0:
            steps.append(PathStep(parent, int(self.feature[parent]), float(self.threshold[parent]),
                                  bool(self.left[parent] == child)))
            child, parent = parent, int(self.parent[parent])
        return steps[::-1]

    def region(self, node: int, low: np.ndarray | None = None,
               high: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The box ``(lo, hi)`` of inputs that reach ``node``, intersected with ``[low, high]``.

        A left branch gives ``x_f <= t`` (``hi_f = min(hi_f, t)``); a right
        branch ``x_f > t`` (``lo_f = max(lo_f, t)``; the strict inequality is
        the caller's business, e.g. nudging by a tiny margin).
        """
        lo = np.full(self.n_features, -np.inf) if low is None else np.array(low, dtype=np.float64)
        hi = np.full(self.n_features, np.inf) if high is None else np.array(high, dtype=np.float64)
        for step in self.path(node):
            if step.went_left:
                hi[step.feature] = min(hi[step.feature], step.threshold)
            else:
                lo[step.feature] = max(lo[step.feature], step.threshold)
        return lo, hi


def _rows(X: np.ndarray) -> np.ndarray:
    """``X`` as a C-contiguous float64 (n, F) array (a copy only when it is not one already)."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X must have shape (n, n_features), got {X.shape}")
    return X
