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

:func:`explain_arrays` is the batch form: one compiled pass over the rows
(:mod:`xaiframe_lmt.attribution_kernels`, imported on first use). The
per-state explanation (:class:`StateKernel`) runs the same per-output
arithmetic in a one-row kernel, and :func:`leaf_attributions` /
:func:`combined_attributions` sum in the same order (features left to right,
outputs in order), so every path gives the same bits. :class:`CompiledTree`
keeps a tree's decision paths for the records.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from .ofs import resolve_features
from .structure import TreeArrays

if TYPE_CHECKING:
    from .attribution_kernels import PackedTrees

__all__ = ["leaf_attributions", "combined_attributions", "FeatureGroups", "CompiledTree", "StateKernel",
           "explain_arrays", "explain_packed"]

def leaf_attributions(coef: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 8 for leaf coefficients ``coef`` (O, F) at ``x`` (F,) -> ``(I (O, F), zero (O,) bool)``.

    Broadcasts over leading axes. A row whose terms all vanish (a constant
    leaf function, or ``w x = 0`` term by term) has ``sum |w x| = 0``: it is
    divided by 1 instead, which leaves its zeros as they are, so one division
    serves every row (no masked second pass). The denominator sums the
    features left to right, as the compiled kernel does (the same bits).
    """
    contrib = np.multiply(coef, x)
    mag = np.abs(contrib)
    denom = mag[..., 0].copy() if mag.shape[-1] else np.zeros(mag.shape[:-1])
    for f in range(1, mag.shape[-1]):
        denom += mag[..., f]
    zero = denom <= 0.0
    denom += zero
    contrib /= denom[..., None]
    return contrib, zero


def combined_attributions(I: np.ndarray) -> np.ndarray:
    """Eq. 12: ``sum_a |I_{a,F}|`` over the output axis (-2), outputs in order (the kernel's bits)."""
    A = np.abs(I)
    out = np.zeros(A.shape[:-2] + A.shape[-1:])
    for a in range(A.shape[-2]):
        out += A[..., a, :]
    return out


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

        self._members = [np.flatnonzero(self.matrix[:, g]).tolist() for g in range(len(self.names))]

    def apply(self, I: np.ndarray) -> np.ndarray:
        """Group attributions ``(..., O, G)`` from ``(..., O, F)``: each group's members summed in feature order
        from 0.0, as the per-state kernel does (the same bits)."""
        return self._sums(I)

    def apply_combined(self, comb: np.ndarray) -> np.ndarray:
        """Group sums ``(..., G)`` of combined attributions ``(..., F)``."""
        return self._sums(comb)

    def _sums(self, A: np.ndarray) -> np.ndarray:
        out = np.zeros(A.shape[:-1] + (len(self.names),))
        for g, members in enumerate(self._members):
            for f in members:
                out[..., g] += A[..., f]
        return out


class CompiledTree:
    """One :class:`TreeArrays`'s decision paths for the explanation records (cached per leaf), its constant leaf
    functions and a scalar traversal (the explanations themselves go through the kernels)."""

    def __init__(self, tree: TreeArrays, feature_names: Sequence[str]) -> None:
        self.tree = tree
        self.feature_names = tuple(feature_names)
        self._feature = tree.feature.tolist()
        self._threshold = [float(t) for t in tree.threshold.tolist()]
        self._left = tree.left.tolist()
        self._right = tree.right.tolist()
        self.constant = ~np.any(tree.coef != 0.0, axis=2)  # (n_nodes, O)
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
    from .attribution_kernels import pack_trees  # lazy: numba, at the first tree pass, not at 'xaiframe --help'

    return explain_packed(pack_trees(trees), X, bounds)


def explain_packed(packed: "PackedTrees", X: np.ndarray, bounds: tuple[np.ndarray, np.ndarray] | None = None,
                   denominators: bool = False) -> dict[str, np.ndarray]:
    """:func:`explain_arrays` for trees already packed by :func:`~xaiframe_lmt.attribution_kernels.pack_trees`.

    One compiled pass over the rows: descend, gather the leaf functions, eq. 8/12, prediction and bounds,
    each output written once. ``denominators=True`` adds ``denominator`` (n, O), the raw ``sum |w x|``
    (callers check it for overflow).
    """
    from .attribution_kernels import explain_rows  # lazy: numba, at the first tree pass, not at 'xaiframe --help'

    if type(X) is not np.ndarray or X.dtype != np.float64 or not X.flags.c_contiguous:
        X = np.ascontiguousarray(X, dtype=np.float64)
    n, F = X.shape
    if F != packed.n_features:
        raise ValueError(f"X has {F} features, the tree(s) {packed.n_features}")
    O = packed.n_outputs
    low, high = (_NO_BOUNDS, _NO_BOUNDS) if bounds is None else (_bound(bounds[0], O), _bound(bounds[1], O))
    empty = np.empty
    leaf, coef, base, const = (empty((n, len(packed.trees)), dtype=np.int64), empty((n, O, F)), empty((n, O)),
                               empty((n, O), dtype=bool))
    I, pred, zero, comb, sat = (empty((n, O, F)), empty((n, O)), empty((n, O), dtype=bool), empty((n, F)),
                                empty((n, O), dtype=bool))
    denom = empty((n, O) if denominators else (0, 0))
    explain_rows(X, packed.feature, packed.threshold, packed.left, packed.right, packed.rowstart, packed.trees,
                 packed.coef, packed.intercept, packed.constant, low, high, bounds is not None,
                 leaf, coef, base, const, I, pred, zero, comb, sat, denom)
    out = {"leaf": leaf, "coef": coef, "prediction": pred, "base_values": base, "attributions": I, "combined": comb,
           "zero_attribution": zero, "constant_leaf": const, "saturated": sat}
    if denominators:
        out["denominator"] = denom
    return out


class StateKernel:
    """The per-step explanation of packed trees: one compiled call
    (:func:`~xaiframe_lmt.attribution_kernels.explain_state`) with the trees, bounds and group matrix bound once.

    Why: a step's explanation costs a few microseconds of arithmetic inside tens of microseconds of call set-up
    (argument checks, ten output arrays, a matrix product per feature-group sum); bound here once, a step pays
    one call and eight small arrays. The values are :func:`explain_packed`'s and
    :meth:`FeatureGroups.apply`'s, bit for bit.
    """

    def __init__(self, packed: "PackedTrees", bounds: tuple[np.ndarray, np.ndarray] | None,
                 groups: FeatureGroups | None) -> None:
        O, F = packed.n_outputs, packed.n_features
        self._packed = packed
        self._bounds = np.empty((0, O)) if bounds is None else np.ascontiguousarray(
            np.vstack([_bound(bounds[0], O), _bound(bounds[1], O)]))
        self._groups = np.zeros((F, 0)) if groups is None else np.ascontiguousarray(groups.matrix, dtype=np.float64)
        self._shapes = ((O, F), (O,), (O, self._groups.shape[1]), (self._groups.shape[1],), (F,))
        self._n_flags = len(packed.trees) + 3 * O + 1

    def __call__(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                np.ndarray, np.ndarray, list[int]]:
        """``X`` (1, F) C-contiguous float64 -> ``(coef, base, attributions, prediction, combined,
        group_attributions, group_combined, flags)``; ``flags`` the kernel's (leaves, per-output constant, zero
        and saturated flags, then 1 when a denominator overflowed) as a list."""
        from .attribution_kernels import explain_state  # lazy: numba, at the first tree pass

        OF, O, OG, G, F = self._shapes
        empty = np.empty
        W, I, b, p, comb, gI, gc = empty(OF), empty(OF), empty(O), empty(O), empty(F), empty(OG), empty(G)
        flags = empty(self._n_flags, dtype=np.int64)
        pk = self._packed
        explain_state(X, pk.feature, pk.threshold, pk.left, pk.right, pk.rowstart, pk.trees, pk.coef, pk.intercept,
                      pk.constant, self._bounds, self._groups, W, b, I, p, comb, gI, gc, flags)
        return W, b, I, p, comb, gI, gc, flags.tolist()


def _bound(b: Any, O: int) -> np.ndarray:
    """A bound as the kernel takes it: (O,) float64, contiguous and writable (one compiled signature)."""
    if type(b) is np.ndarray and b.dtype == np.float64 and b.shape == (O,) and b.flags.c_contiguous \
            and b.flags.writeable:
        return b
    return np.array(np.broadcast_to(np.asarray(b, dtype=np.float64), (O,)))


_NO_BOUNDS = np.empty(0)
