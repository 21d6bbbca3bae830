"""``TreeShapModel``: a tree's background statistics, precomputed at fit, and the exact explanation pass over them.

Why precompute: the interventional game of a leaf depends on a background point ``b`` only through the set
``F`` of the leaf's path features whose conditions ``b`` fails (and, for linear leaves, through ``b``'s
weighted values). Points with the same ``F`` at a leaf are one *group*: its weighted count ``W`` and weighted
sums ``V`` (one per feature) are all the closed form needs, so an explanation visits a leaf's groups, not its
background points (docking: about one reachable group per leaf instead of 100 points). The per-point fail
sets, values and a per-feature box of the leaf terms are kept too, for the clipped outputs whose value may
cross a bound (see :mod:`xaiframe_lmt_shap.kernels`).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from xaiframe_lmt import TreeArrays

#: the kernel's default dense enumeration limit, without importing numba here (``kernels.DENSE_MAX`` says the same)
_DENSE_MAX = 7

__all__ = ["COUNT_NAMES", "MAX_ENUMERATED", "MAX_PATH_FEATURES", "TreeShapModel"]

#: distinct features on one leaf's path at most (a fail set is a bit mask in one int64)
MAX_PATH_FEATURES = 62
#: largest ``max_enumerated``: 2^20 evaluations of one background point's clipped game is already seconds
MAX_ENUMERATED = 20
#: the columns of ``TreeShapModel.explain(...)["counts"]``: leaf-output terms by the linear closed form, by the
#: constant one (beyond a bound), background points whose clipped game was enumerated, background points checked
#: one by one (a leaf-output that may cross a bound), points beyond ``max_enumerated`` (not exact)
COUNT_NAMES = ("closed_form_terms", "constant_terms", "enumerated_points", "checked_points", "inexact_points")


def _tables(F: int) -> dict[str, np.ndarray]:
    """Shapley coefficients of the indicator games and the Shapley (interaction) weights, for up to ``F + 1`` players."""
    n = F + 2
    # Python integers, divided once per coefficient (exact, and no factorial is ever a float: 171! overflows one,
    # which 105 features reach)
    fact = [math.factorial(k) for k in range(2 * n + 2)]
    A = np.zeros((n, n))
    B = np.zeros((n, n))
    SAA = np.zeros((n, n))
    SAB = np.zeros((n, n))
    SBB = np.zeros((n, n))
    for p in range(n):
        for q in range(n):
            if p >= 1:
                A[p, q] = fact[p - 1] * fact[q] / fact[p + q]
            if q >= 1:
                B[p, q] = -fact[p] * fact[q - 1] / fact[p + q]
            if p >= 2:
                SAA[p, q] = fact[p - 2] * fact[q] / fact[p + q - 1]
            if p >= 1 and q >= 1:
                SAB[p, q] = -fact[p - 1] * fact[q - 1] / fact[p + q - 1]
            if q >= 2:
                SBB[p, q] = fact[p] * fact[q - 2] / fact[p + q - 1]
    w = np.zeros((n, n))  # w[s, m] = s! (m - s - 1)! / m!: a coalition of size s without the player, m players
    w2 = np.zeros((n, n))  # w2[s, m] = s! (m - s - 2)! / (m - 1)!: without both players of a pair
    for m in range(1, n):
        for s in range(m):
            w[s, m] = fact[s] * fact[m - s - 1] / fact[m]
            if s <= m - 2:
                w2[s, m] = fact[s] * fact[m - s - 2] / fact[m - 1]
    return {"Atab": A, "Btab": B, "SAA": SAA, "SAB": SAB, "SBB": SBB, "wtab": w, "w2tab": w2}


class TreeShapModel:
    """Exact interventional SHAP of one multi-output tree or of one tree per output, over a weighted background.

    ``trees``: :class:`~xaiframe_lmt.TreeArrays` whose outputs, in order, are the model's outputs (all with
    the same features); ``background`` ``(K, F)`` finite states with positive ``weights`` ``(K,)`` (normalised
    here); ``bounds``: ``(low, high)`` per output, the clipping of the predictions, or ``None``;
    ``max_enumerated``: most free features of a background point whose clipped game is enumerated exactly;
    ``dense_max``: up to how many of them every subset is enumerated, beyond which only the subsets the clip
    changes are searched for (default :data:`~xaiframe_lmt_shap.kernels.DENSE_MAX`; the values are the same).
    """

    def __init__(self, trees: Sequence[TreeArrays], background: Any, weights: Any,
                 bounds: tuple[Any, Any] | None = None, max_enumerated: int = 12, dense_max: int | None = None) -> None:
        trees = list(trees)
        if not trees or not all(isinstance(t, TreeArrays) for t in trees):
            raise ValueError("TreeShapModel needs a non-empty list of TreeArrays")
        F = trees[0].n_features
        if any(t.n_features != F for t in trees):
            raise ValueError("the trees disagree on the number of features")
        bg = np.ascontiguousarray(background, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if bg.ndim != 2 or bg.shape[1] != F or bg.shape[0] == 0:
            raise ValueError(f"background must have shape (K, {F}) with K >= 1, got {bg.shape}")
        if not np.isfinite(bg).all():
            raise ValueError("background contains NaN or inf")
        if w.shape != (bg.shape[0],) or not np.isfinite(w).all() or (w <= 0).any():
            raise ValueError(f"weights must be {bg.shape[0]} positive finite numbers (one per background state)")
        if not (isinstance(max_enumerated, (int, np.integer)) and not isinstance(max_enumerated, bool)
                and 0 <= max_enumerated <= MAX_ENUMERATED):
            raise ValueError(f"max_enumerated must be an integer from 0 to {MAX_ENUMERATED}, got {max_enumerated!r}")
        w = w / w.sum()
        O = sum(t.n_outputs for t in trees)
        if bounds is None:
            low, high, has_bounds = np.zeros(O), np.zeros(O), False
        else:
            low, high = (np.array(v, dtype=np.float64).reshape(-1) for v in bounds)
            if low.shape != (O,) or high.shape != (O,) or np.isnan(low).any() or np.isnan(high).any() or (low > high).any():
                raise ValueError(f"bounds must be (low, high) with {O} numbers each and low <= high")
            has_bounds = True
        self.trees = trees
        self.n_features, self.n_outputs = F, O
        self.background, self.weights = bg, w
        self.bounds = None if not has_bounds else (low, high)
        self.max_enumerated = int(max_enumerated)
        self.dense_max = _DENSE_MAX if dense_max is None else int(dense_max)
        if not 0 <= self.dense_max <= MAX_ENUMERATED:
            raise ValueError(f"dense_max must be an integer from 0 to {MAX_ENUMERATED}, got {dense_max!r}")
        self._build(trees, bg, w, low, high, has_bounds)
        self.base_values = self._base_values()

    # ---------------------------------------------------------------- fit-time statistics
    def _build(self, trees: list[TreeArrays], bg: np.ndarray, w: np.ndarray, low: np.ndarray, high: np.ndarray,
               has_bounds: bool) -> None:
        F, K = self.n_features, len(bg)
        leaf_row0, leaf_nout, leaf_out0 = [], [], []
        st_ptr, st_feat, st_thr, st_left, st_bit = [0], [], [], [], []
        pf_ptr, pf = [0], []
        g_ptr, g_mask, g_w, g_v, g_wv = [0], [], [], [], []
        coef, icpt, bm, bbase, hiB, loB = [], [], [], [], [], []
        max_out = max(t.n_outputs for t in trees)
        rows = out0 = 0
        for t in trees:
            O_t = t.n_outputs
            for leaf in t.leaves.tolist():
                steps = t.path(leaf)
                feats: list[int] = []
                for s in steps:
                    if s.feature not in feats:
                        feats.append(s.feature)
                if len(feats) > MAX_PATH_FEATURES:
                    raise ValueError(f"leaf {leaf} has {len(feats)} distinct features on its path; at most "
                                     f"{MAX_PATH_FEATURES} are supported")
                bit = {f: i for i, f in enumerate(feats)}
                mask = np.zeros(K, dtype=np.int64)
                for s in steps:
                    ok = (bg[:, s.feature] <= s.threshold) == s.went_left
                    mask[~ok] |= np.int64(1) << np.int64(bit[s.feature])
                    st_feat.append(s.feature)
                    st_thr.append(s.threshold)
                    st_left.append(s.went_left)
                    st_bit.append(bit[s.feature])
                st_ptr.append(len(st_feat))
                pf.extend(feats)
                pf_ptr.append(len(pf))
                uniq, inv = np.unique(mask, return_inverse=True)
                inv = inv.reshape(-1)
                V = np.zeros((len(uniq), F))
                np.add.at(V, inv, w[:, None] * bg)
                W_leaf = t.coef[leaf]  # (O_t, F)
                wv = np.zeros((len(uniq), max_out))
                wv[:, :O_t] = V @ W_leaf.T
                g_mask.append(uniq)
                g_w.append(np.bincount(inv, weights=w, minlength=len(uniq)))
                g_v.append(V)
                g_wv.append(wv)
                g_ptr.append(g_ptr[-1] + len(uniq))
                leaf_row0.append(rows)
                leaf_nout.append(O_t)
                leaf_out0.append(out0)
                coef.append(W_leaf)
                icpt.append(t.intercept[leaf])
                bm.append(mask)
                bbase.append(t.intercept[leaf][:, None] + W_leaf @ bg.T)
                # per feature, the extreme leaf terms w_f b_f over the background points that may supply b_f
                hi = np.full((O_t, F), -np.inf)
                lo = np.full((O_t, F), np.inf)
                for f in range(F):
                    allowed = np.ones(K, dtype=bool) if f not in bit else ((mask >> bit[f]) & 1) == 0
                    if allowed.any():
                        vals = W_leaf[:, f][:, None] * bg[allowed, f][None, :]
                        hi[:, f] = vals.max(axis=1)
                        lo[:, f] = vals.min(axis=1)
                hiB.append(hi)
                loB.append(lo)
                rows += O_t
            out0 += O_t
        i64 = np.int64
        self._arrays = dict(
            leaf_row0=np.array(leaf_row0, dtype=i64), leaf_nout=np.array(leaf_nout, dtype=i64),
            leaf_out0=np.array(leaf_out0, dtype=i64), st_ptr=np.array(st_ptr, dtype=i64),
            st_feat=np.array(st_feat, dtype=i64), st_thr=np.array(st_thr, dtype=np.float64),
            st_left=np.array(st_left, dtype=np.bool_), st_bit=np.array(st_bit, dtype=i64),
            pf_ptr=np.array(pf_ptr, dtype=i64), pf=np.array(pf, dtype=i64), g_ptr=np.array(g_ptr, dtype=i64),
            g_mask=np.concatenate(g_mask).astype(i64), g_w=np.concatenate(g_w),
            g_v=np.ascontiguousarray(np.concatenate(g_v)), g_wv=np.ascontiguousarray(np.concatenate(g_wv)),
            coef=np.ascontiguousarray(np.concatenate(coef)), intercept=np.ascontiguousarray(np.concatenate(icpt)),
            bm=np.ascontiguousarray(np.stack(bm)), bg=bg, bw=w, bbase=np.ascontiguousarray(np.concatenate(bbase)),
            hiB=np.ascontiguousarray(np.concatenate(hiB)), loB=np.ascontiguousarray(np.concatenate(loB)),
            low=low, high=high, has_bounds=has_bounds)
        self._arrays.update(_tables(F))
        self.n_leaves = len(leaf_row0)
        self.n_groups = int(self._arrays["g_ptr"][-1])
        self._build_walk(trees, bg, g_mask)

    def _build_walk(self, trees: list[TreeArrays], bg: np.ndarray, g_masks: list[np.ndarray]) -> None:
        """The walk pass's arrays (``walk.shap_rows_walk``): the trees' nodes in one forest, per node the bit set
        of the background points its parent's split sends to it, and per group its member points."""
        a, i64 = self._arrays, np.int64
        K = len(bg)
        nW = (K + 63) // 64
        roots, pfeat, pthr, isleft, left, right, leaf_of, side = [], [], [], [], [], [], [], []
        off = L = 0
        for t in trees:
            n = t.n_nodes
            roots.append(off)
            pf_t = np.zeros(n, dtype=i64)
            pt_t = np.zeros(n)
            il_t = np.zeros(n, dtype=i64)
            sd = np.ones((n, K), dtype=bool)
            for nd in range(n):
                par = int(t.parent[nd])
                if par >= 0:
                    pf_t[nd], pt_t[nd] = t.feature[par], t.threshold[par]
                    il_t[nd] = int(t.left[par] == nd)
                    sd[nd] = (bg[:, pf_t[nd]] <= pt_t[nd]) == bool(il_t[nd])
            lf = np.full(n, -1, dtype=i64)
            for leaf in t.leaves.tolist():  # the leaf order of _build
                lf[leaf] = L
                L += 1
            is_int = t.feature >= 0
            left.append(np.where(is_int, t.left + off, -1))
            right.append(np.where(is_int, t.right + off, -1))
            pfeat.append(pf_t), pthr.append(pt_t), isleft.append(il_t), leaf_of.append(lf), side.append(sd)
            off += n
        sd = np.concatenate(side)
        padded = np.zeros((len(sd), nW * 64), dtype=np.uint64)
        padded[:, :K] = sd
        words = (padded.reshape(len(sd), nW, 64) << np.arange(64, dtype=np.uint64)).sum(axis=2, dtype=np.uint64)
        # group members: the background points of each group, in the groups' order
        g_pptr, g_pts = [0], []
        for L, uniq in enumerate(g_masks):
            inv = np.searchsorted(uniq, a["bm"][L])
            order = np.argsort(inv, kind="stable")
            g_pts.append(order)
            g_pptr.extend((g_pptr[-1] + np.cumsum(np.bincount(inv, minlength=len(uniq)))).tolist())
        nsub = 1 << min(self.dense_max, self.max_enumerated, self.n_features)
        pc = np.array([v.bit_count() for v in range(nsub)], dtype=i64)
        c = np.ascontiguousarray
        self._walk_ints = (np.array(roots, dtype=i64), c(np.concatenate(pfeat)), c(np.concatenate(left), dtype=i64),
                           c(np.concatenate(right), dtype=i64), c(np.concatenate(leaf_of)), c(np.concatenate(isleft)),
                           c(words.view(i64)), a["leaf_row0"], a["leaf_nout"], a["leaf_out0"], a["pf_ptr"], a["pf"],
                           a["g_ptr"], a["g_mask"], np.array(g_pptr, dtype=i64),
                           c(np.concatenate(g_pts), dtype=i64), a["bm"], pc)
        lo, hi = (a["low"], a["high"]) if a["has_bounds"] else (np.zeros(0), np.zeros(0))
        self._walk_floats = (c(np.concatenate(pthr)), a["g_w"], a["g_v"], a["g_wv"], a["coef"], a["intercept"],
                             a["bg"], a["bw"], a["bbase"], a["hiB"], a["loB"], lo, hi)
        self._walk_tabs = (a["Atab"], a["Btab"], a["SAA"], a["SAB"], a["SBB"], a["wtab"])
        #: ``"walk"`` (default) or ``"scan"``: the pass without interactions (the scan is the reference the walk is
        #: tested against; interactions always take it)
        self.path = "walk"

    def predict(self, X: Any) -> np.ndarray:
        """The trees' (clipped) outputs ``(n, O)``, with the trees' own arithmetic (``TreeArrays.predict``)."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        Y = np.concatenate([t.predict(X) for t in self.trees], axis=1)
        if self.bounds is not None:
            Y = np.minimum(np.maximum(Y, self.bounds[0]), self.bounds[1])
        return Y

    def _base_values(self) -> np.ndarray:
        """``E_b f(b)``: the weighted background mean of the (clipped) prediction, the value of the empty coalition."""
        return self.weights @ self.predict(self.background)

    # ---------------------------------------------------------------- explanation
    def explain(self, X: Any, interactions: bool = False) -> dict[str, np.ndarray]:
        """Shapley values of every row of ``X`` ``(n, F)`` (NaN allowed: it routes right and counts only where a
        leaf function uses it).

        Returns ``attributions (n, O, F)``, ``base_values (n, O)``, ``prediction (n, O)`` (the clipped tree output
        at the row), ``counts (n, 5)`` (see :data:`COUNT_NAMES`) and, with ``interactions``,
        ``interactions (n, O, F, F)``: symmetric, each row summing to the Shapley value.
        """
        from .kernels import shap_rows  # lazy: numba, at the first explanation or fit-time warm-up

        X = np.ascontiguousarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"X must have shape (n, {self.n_features}), got {X.shape}")
        n, F, O = len(X), self.n_features, self.n_outputs
        phi = np.empty((n, O, F))
        pred = np.full((n, O), np.nan)
        inter = np.empty((n, O, F, F) if interactions else (0, 0, 0, 0))
        counts = np.zeros((n, len(COUNT_NAMES)), dtype=np.int64)
        a = self._arrays
        if not interactions and self.path == "walk":
            from .walk import shap_rows_walk  # lazy as shap_rows: numba

            shap_rows_walk(X, self._walk_ints, self._walk_floats, self._walk_tabs, self.max_enumerated,
                           self.dense_max, phi, pred, counts)
        else:
            shap_rows(X, a["leaf_row0"], a["leaf_nout"], a["leaf_out0"], a["st_ptr"], a["st_feat"], a["st_thr"],
                      a["st_left"], a["st_bit"], a["pf_ptr"], a["pf"], a["g_ptr"], a["g_mask"], a["g_w"], a["g_v"],
                      a["g_wv"], a["coef"], a["intercept"], a["bm"], a["bg"], a["bw"], a["bbase"], a["hiB"],
                      a["loB"], a["low"], a["high"], a["has_bounds"], a["Atab"], a["Btab"], a["SAA"], a["SAB"],
                      a["SBB"], a["wtab"], a["w2tab"], self.max_enumerated, self.dense_max, bool(interactions), phi,
                      pred, inter, counts)
        out = {"attributions": phi, "base_values": np.broadcast_to(self.base_values, (n, O)).copy(),
               "prediction": pred, "counts": counts}
        if interactions:
            out["interactions"] = inter
        return out

