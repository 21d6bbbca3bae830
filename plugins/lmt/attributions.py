"""The tree as an explanation: leaf, decision path, leaf functions and their attributions.

For output ``a`` in the leaf of ``x`` with function ``y_a = w_a . x + c_a``
(Paper A eq. 7-8, Paper C eq. 11)::

    I_{a,F} = w_{a,F} x_F / sum_f |w_{a,f} x_f|

The constant ``c_a`` is not attributed. A leaf whose function is constant
(all ``w_a = 0``) has no attribution: the row is zeros and ``constant_leaf``
says so; the same zeros (flag ``zero_attribution``) appear when every term
``w_{a,f} x_f`` vanishes at this ``x``. Never NaN. When the tree has
output bounds (the action range) and the leaf function exceeds them, the
prediction is the bound and ``saturated`` says so; the attributions still
describe the leaf function, i.e. what pushed the action to its limit. Combined over outputs
(operator view, Paper C eq. 12): ``I^F = sum_a |I_{a,F}|``. Feature groups
(Paper C Table 4) sum the attributions of their members.

:class:`CompiledTree` keeps the arrays as Python lists for a lean scalar
traversal (one step in microseconds); :func:`explain_arrays` is the
vectorised batch form.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from .ofs import resolve_features
from .structure import TreeArrays

__all__ = ["leaf_attributions", "combined_attributions", "FeatureGroups", "CompiledTree", "explain_arrays"]

#: rows per block in :func:`explain_arrays` (the block's temporaries stay in cache)
_BLOCK = 4096


def leaf_attributions(coef: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 8 for leaf coefficients ``coef`` (O, F) at ``x`` (F,) -> ``(I (O, F), zero (O,) bool)``.

    Broadcasts over leading axes. A row whose terms all vanish (a constant
    leaf function, or ``w x = 0`` term by term) has ``sum |w x| = 0``: it is
    divided by 1 instead, which leaves its zeros as they are, so one division
    serves every row (no masked second pass).
    """
    contrib = coef * x
    denom = np.abs(contrib).sum(axis=-1)
    zero = denom <= 0.0
    denom += zero
    contrib /= denom[..., None]
    return contrib, zero


def combined_attributions(I: np.ndarray) -> np.ndarray:
    """Eq. 12: ``sum_a |I_{a,F}|`` over the output axis (-2)."""
    return np.abs(I).sum(axis=-2)


class FeatureGroups:
    """User-defined feature groups (Paper C Table 4): ``{"Distance": ["x~", "y~"], ...}``.

    ``apply(I)`` sums the signed per-output attributions of each group's
    members, ``apply_combined(I_comb)`` the combined ones.
    """

    def __init__(self, groups: Mapping[str, Sequence[Any]], feature_names: Sequence[str]) -> None:
        if not isinstance(groups, Mapping) or not groups:
            raise ValueError(f"feature_groups must be a non-empty mapping name -> features, got {groups!r}")
        self.names = tuple(str(k) for k in groups)
        F = len(feature_names)
        self.matrix = np.zeros((F, len(self.names)))
        for g, (name, members) in enumerate(groups.items()):
            if isinstance(members, str) or not isinstance(members, Sequence) or not members:
                raise ValueError(f"feature group {name!r} must list at least one feature, got {members!r}")
            for i in resolve_features(list(members), feature_names, f"feature group {name!r}"):
                self.matrix[i, g] = 1.0

    def apply(self, I: np.ndarray) -> np.ndarray:
        """Group attributions ``(..., O, G)`` from ``(..., O, F)``."""
        return I @ self.matrix

    def apply_combined(self, comb: np.ndarray) -> np.ndarray:
        return comb @ self.matrix


class CompiledTree:
    """One :class:`TreeArrays` prepared for fast single-state explanations."""

    def __init__(self, tree: TreeArrays, feature_names: Sequence[str]) -> None:
        self.tree = tree
        self.feature_names = tuple(feature_names)
        self._feature = tree.feature.tolist()
        self._threshold = [float(t) for t in tree.threshold.tolist()]
        self._left = tree.left.tolist()
        self._right = tree.right.tolist()
        self.coef = tree.coef
        self.intercept = tree.intercept
        self.constant = ~np.any(tree.coef != 0.0, axis=2)  # (n_nodes, O)
        self.constant_lists = self.constant.tolist()
        self._paths: dict[int, list[dict[str, Any]]] = {}

    def leaf(self, x: Sequence[float]) -> int:
        """Leaf id of one state (``x`` a list or 1-D array)."""
        feature, threshold, left, right = self._feature, self._threshold, self._left, self._right
        node = 0
        f = feature[0]
        while f >= 0:
            node = left[node] if x[f] <= threshold[node] else right[node]
            f = feature[node]
        return node

    def path(self, leaf: int) -> list[dict[str, Any]]:
        """Root -> leaf decisions as dicts ``node, feature, feature_index, threshold, went_left`` (a fresh list)."""
        steps = self._paths.get(leaf)
        if steps is None:
            steps = [{"node": s.node, "feature": self.feature_names[s.feature], "feature_index": s.feature,
                      "threshold": s.threshold, "went_left": s.went_left} for s in self.tree.path(leaf)]
            self._paths[leaf] = steps
        return [dict(s) for s in steps]


def explain_arrays(trees: Sequence[TreeArrays], X: np.ndarray,
                   bounds: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Vectorised explanation of every row of ``X`` (n, F).

    ``trees`` is one multi-output tree or one tree per output; ``bounds``
    ``(low, high)`` clips the prediction (the tree's ``output_bounds``). Returns
    ``leaf`` (n, n_trees), ``coef`` (n, O, F) leaf coefficients, ``prediction`` (n, O), ``base_values`` (n, O),
    ``attributions`` (n, O, F), ``combined`` (n, F), ``zero_attribution``,
    ``constant_leaf`` and ``saturated`` (n, O; the leaf function left the bounds and was clipped).
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    n, F = X.shape
    O = sum(t.n_outputs for t in trees)
    leaf = np.zeros((n, len(trees)), dtype=np.int64)
    coef = np.empty((n, O, F))
    base = np.empty((n, O))
    const = np.empty((n, O), dtype=bool)
    I = np.empty((n, O, F))
    pred = np.empty((n, O))
    zero = np.empty((n, O), dtype=bool)
    comb = np.empty((n, F))
    absc = np.empty((min(n, _BLOCK), O, F))
    ones = np.ones(F)
    tables = [(t, slice(sum(u.n_outputs for u in trees[:i]), sum(u.n_outputs for u in trees[:i + 1])),
               ~np.any(t.coef != 0.0, axis=2), np.stack([t.left, t.right], axis=1).ravel())
              for i, t in enumerate(trees)]  # per tree: its outputs, constant leaves per node, children
    # everything block by block, so each output array is written once while the block's inputs are in cache.
    # Eq. 8: I = w x / sum |w x|; a row whose terms all vanish (constant leaf, or w x = 0 term by term) is
    # divided by 1 and keeps its zeros - one division for every row, no masked second pass. Sums over the
    # short feature axis are matrix-vector products (a length-F last-axis reduction is a slow per-row loop).
    for s in range(0, n, _BLOCK):
        e = min(n, s + _BLOCK)
        m = e - s
        for i, (t, o, cst, child) in enumerate(tables):
            lf = leaf[s:e, i]
            if t.feature[0] >= 0:
                t._apply_block(X[s:e], lf, child)
            np.take(t.coef, lf, axis=0, out=coef[s:e, o])
            np.take(t.intercept, lf, axis=0, out=base[s:e, o])
            np.take(cst, lf, axis=0, out=const[s:e, o])
        Ib, ab = I[s:e], absc[:m]
        np.multiply(coef[s:e], X[s:e, None, :], out=Ib)
        pred[s:e] = (Ib.reshape(m * O, F) @ ones).reshape(m, O)
        np.abs(Ib, out=ab)
        denom = (ab.reshape(m * O, F) @ ones).reshape(m, O)
        zb = denom <= 0.0
        zero[s:e] = zb
        denom += zb
        Ib /= denom[..., None]  # a division, not a reciprocal's product: the same bits as leaf_attributions
        np.einsum("nof,no->nf", ab, 1.0 / denom, out=comb[s:e])  # eq. 12: sum over outputs of |I|
    pred += base
    if bounds is not None:
        clipped = np.clip(pred, bounds[0], bounds[1])
        saturated = clipped != pred
        pred = clipped
    else:
        saturated = np.zeros(pred.shape, dtype=bool)
    return {
        "leaf": leaf,
        "coef": coef,
        "prediction": pred,
        "base_values": base,
        "attributions": I,
        "combined": comb,
        "zero_attribution": zero,
        "constant_leaf": const,
        "saturated": saturated,
    }
