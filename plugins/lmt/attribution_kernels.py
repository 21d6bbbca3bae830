"""Compiled per-row kernels for the LMT: traversal, leaf functions, eq. 8/12 attributions in one pass.

Why: :func:`xaiframe_lmt.attributions.explain_arrays` as a chain of whole-array NumPy passes wrote and
re-read every ``(n, O, F)`` array several times; one loop over the rows descends the tree(s), gathers the
leaf functions and writes each output exactly once. The per-state explanation (:func:`explain_state`, the
batch's per-output arithmetic inlined into a one-row kernel that also sums the feature groups),
``TreeArrays.apply`` and ``TreeArrays.predict`` use the same code, so every path gives the same bits.

The arithmetic order, the definition every path shares (no fastmath, so the compiled code follows it):

* ``c_f = w_f * x_f``; the prediction is ``((c_0 + c_1) + c_2) + ... + intercept`` (left to right);
* the eq. 8 denominator ``d = ((|c_0| + |c_1|) + ...)``; a row with ``d <= 0`` (constant leaf function,
  or every term zero) is divided by 1 and keeps its zeros; ``I_f = c_f / d`` (a division, not a product
  with ``1 / d``);
* eq. 12 ``combined_f = |I_{0,f}| + |I_{1,f}| + ...`` over the outputs in order;
* bounds: ``min(max(raw, low), high)`` (NaN stays NaN and counts as saturated), ``saturated = clipped != raw``.

Import lazily (inside the functions that call a kernel): ``import numba`` costs about 0.3 s, which the
CLI's start-up must not pay. The trees are passed as :func:`pack_trees` arrays.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from xaiframe.core.jit import njit, njit_inline

__all__ = ["PackedTrees", "pack_trees", "explain_rows", "explain_state", "apply_rows", "predict_rows"]


class PackedTrees(NamedTuple):
    """One or more trees (one multi-output tree, or one tree per output) as flat arrays for the kernels.

    Nodes of all trees are numbered globally (tree ``t``'s node ``k`` is ``trees[t, 1] + k``); a node's
    leaf functions are rows ``rowstart[g] .. rowstart[g] + n_outputs_t`` of ``coef``/``intercept``.
    A single tree is packed without copying its arrays.
    """

    feature: np.ndarray  # (N,) int64, -1 at leaves
    threshold: np.ndarray  # (N,) float64
    left: np.ndarray  # (N,) int64, global ids
    right: np.ndarray  # (N,) int64, global ids
    rowstart: np.ndarray  # (N,) int64: first row of the node's leaf functions
    trees: np.ndarray  # (T, 4) int64: root (global), node offset, first output, number of outputs
    coef: np.ndarray  # (R, F) float64
    intercept: np.ndarray  # (R,) float64
    constant: np.ndarray  # (R,) bool: the function has no non-zero coefficient
    n_outputs: int
    n_features: int


def _c(a: np.ndarray, dtype: type) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def pack_trees(trees: Sequence) -> PackedTrees:
    """Flatten ``trees`` (:class:`~xaiframe_lmt.structure.TreeArrays`, their outputs in order) for the kernels."""
    if not trees:
        raise ValueError("pack_trees needs at least one tree")
    F = trees[0].n_features
    feat, thr, left, right, rowstart, table, coef, icpt = [], [], [], [], [], [], [], []
    n_off = r_off = o_off = 0
    for t in trees:
        if t.n_features != F:
            raise ValueError(f"trees disagree on the number of features: {t.n_features} vs {F}")
        n, O = t.n_nodes, t.n_outputs
        feat.append(t.feature)
        thr.append(t.threshold)
        inner = t.feature >= 0
        left.append(t.left if n_off == 0 else np.where(inner, t.left + n_off, -1))
        right.append(t.right if n_off == 0 else np.where(inner, t.right + n_off, -1))
        rowstart.append(r_off + O * np.arange(n, dtype=np.int64))
        table.append([n_off, n_off, o_off, O])
        coef.append(t.coef.reshape(n * O, F))
        icpt.append(t.intercept.reshape(n * O))
        n_off, r_off, o_off = n_off + n, r_off + n * O, o_off + O
    cat = (lambda parts: parts[0]) if len(trees) == 1 else np.concatenate
    C = _c(cat(coef), np.float64)
    return PackedTrees(feature=_c(cat(feat), np.int64), threshold=_c(cat(thr), np.float64),
                       left=_c(cat(left), np.int64), right=_c(cat(right), np.int64),
                       rowstart=_c(cat(rowstart), np.int64), trees=np.array(table, dtype=np.int64), coef=C,
                       intercept=_c(cat(icpt), np.float64), constant=~np.any(C != 0.0, axis=1),
                       n_outputs=o_off, n_features=F)


@njit
def _descend(X, i, feature, threshold, left, right, g):
    """Leaf of row ``i`` from node ``g``: ``x <= t`` goes left, anything else (NaN too) right."""
    f = feature[g]
    while f >= 0:
        if X[i, f] <= threshold[g]:
            g = left[g]
        else:
            g = right[g]
        f = feature[g]
    return g


@njit
def apply_rows(X, feature, threshold, left, right, out):
    """Leaf node id of every row of ``X`` into ``out`` (n,), for one tree rooted at node 0."""
    for i in range(X.shape[0]):
        out[i] = _descend(X, i, feature, threshold, left, right, 0)


@njit
def predict_rows(X, feature, threshold, left, right, coef, intercept, out):
    """Leaf-function outputs ``sum_f w_f x_f + c`` (left to right, then the intercept) of one tree into ``out`` (n, O)."""
    F = X.shape[1]
    for i in range(X.shape[0]):
        g = _descend(X, i, feature, threshold, left, right, 0)
        for o in range(coef.shape[1]):
            s = 0.0
            for k in range(F):
                c = coef[g, o, k] * X[i, k]
                if k == 0:
                    s = c
                else:
                    s += c
            out[i, o] = s + intercept[g, o]


@njit_inline
def _leaf_output(xrow, r, o, coef, intercept, low, high, has_bounds, terms, coef_row, I_row, comb_row):
    """One leaf function ``r`` at state ``xrow`` as output ``o``: its coefficients into ``coef_row``, eq. 8 into
    ``I_row``, eq. 12's terms added to ``comb_row``; returns ``(intercept, denominator, zero, prediction,
    saturated)``. The arithmetic order of the module docstring; every kernel here calls this one (inlined)."""
    F = xrow.shape[0]
    b = intercept[r]
    s = 0.0
    d = 0.0
    for k in range(F):
        w = coef[r, k]
        coef_row[k] = w
        c = w * xrow[k]
        terms[k] = c
        if k == 0:
            s = c
        else:
            s += c
        d += abs(c)
    denom = d
    z = d <= 0.0
    if z:
        d = 1.0
    for k in range(F):
        v = terms[k] / d
        I_row[k] = v
        comb_row[k] += abs(v)
    raw = s + b
    p = raw
    sat = False
    if has_bounds:
        if p < low[o]:
            p = low[o]
        if p > high[o]:
            p = high[o]
        sat = p != raw
    return b, denom, z, p, sat


@njit
def explain_rows(X, feature, threshold, left, right, rowstart, trees, coef, intercept, constant, low, high,
                 has_bounds, leaf, coef_out, base, const_out, I, pred, zero, comb, saturated, denom):
    """Everything :func:`~xaiframe_lmt.attributions.explain_arrays` returns, row by row, each output written once.

    ``denom`` is (n, O) to receive the raw eq. 8 denominators (for the overflow check), or (0, 0) for none.
    """
    n, F = X.shape
    want_denom = denom.shape[0] > 0
    terms = np.empty(F)
    for i in range(n):
        for k in range(F):
            comb[i, k] = 0.0
        for t in range(trees.shape[0]):
            g = _descend(X, i, feature, threshold, left, right, trees[t, 0])
            leaf[i, t] = g - trees[t, 1]
            r0 = rowstart[g]
            for j in range(trees[t, 3]):
                r = r0 + j
                o = trees[t, 2] + j
                b, d, z, p, sat = _leaf_output(X[i], r, o, coef, intercept, low, high, has_bounds, terms,
                                               coef_out[i, o], I[i, o], comb[i])
                base[i, o] = b
                const_out[i, o] = constant[r]
                if want_denom:
                    denom[i, o] = d
                zero[i, o] = z
                saturated[i, o] = sat
                pred[i, o] = p


@njit
def explain_state(X, feature, threshold, left, right, rowstart, trees, coef, intercept, constant, bounds, groups,
                  coef_out, base, I, pred, comb, g_I, g_comb, flags):
    """One state (``X`` (1, F)): :func:`explain_rows`'s outputs of its row with the same arithmetic, plus the
    feature-group sums, in one compiled call for the per-step explanation (whose cost is the call's set-up).

    ``bounds`` (2, O) low/high rows, or (0, O) for none; ``groups`` the (F, G) 0/1 membership matrix ((F, 0):
    none), ``g_I[o, g]`` / ``g_comb[g]`` the members' sums in feature order. ``flags`` (T + 3 O + 1,) int64:
    each tree's leaf, then per output its constant-leaf, zero-attribution and saturated flags, then 1 if a
    denominator ``sum |w x|`` is not finite (overflow or NaN), else 0.
    """
    F = X.shape[1]
    T = trees.shape[0]
    O = base.shape[0]
    G = groups.shape[1]
    has_bounds = bounds.shape[0] > 0
    low = bounds[0] if has_bounds else base
    high = bounds[1] if has_bounds else base
    terms = np.empty(F)
    for k in range(F):
        comb[k] = 0.0
    bad = 0
    for t in range(T):
        g = _descend(X, 0, feature, threshold, left, right, trees[t, 0])
        flags[t] = g - trees[t, 1]
        r0 = rowstart[g]
        for j in range(trees[t, 3]):
            r = r0 + j
            o = trees[t, 2] + j
            b, d, z, p, sat = _leaf_output(X[0], r, o, coef, intercept, low, high, has_bounds, terms, coef_out[o],
                                           I[o], comb)
            base[o] = b
            pred[o] = p
            flags[T + o] = constant[r]
            flags[T + O + o] = z
            flags[T + 2 * O + o] = sat
            if not d < np.inf:
                bad = 1
    flags[T + 3 * O] = bad
    for q in range(G):
        for o in range(O):
            s = 0.0
            for k in range(F):
                if groups[k, q] != 0.0:
                    s += I[o, k]
            g_I[o, q] = s
        s = 0.0
        for k in range(F):
            if groups[k, q] != 0.0:
                s += comb[k]
        g_comb[q] = s
