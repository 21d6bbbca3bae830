"""Compiled explanation pass: the exact interventional Shapley values of a linear model tree, one walk per state.

The game of output ``o`` at state ``x`` over a weighted background ``{(b, w_b)}`` is
``v(S) = sum_b w_b f_o(x_S, b_~S)``. A hybrid point ``z = (x_S, b_~S)`` reaches leaf ``l`` iff every
feature on ``l``'s path where ``x`` fails the path's conditions is out of ``S`` (the set ``B``) and every
such feature where ``b`` fails them is in ``S`` (``F``; ``b`` is reachable at all only when ``F`` and ``B``
are disjoint). So per leaf the game is a sum of *indicator games* ``I_{F,B}(S) = [F <= S, B & S = {}]``
(Zern, Broelemann & Kasneci, AAAI 2023) times the leaf's value there:

* a linear leaf ``c + w . z`` gives ``T * I_{F,B} + sum_{j not in F, B} w_j (x_j - b_j) * I_{F+j,B}`` with
  ``T = c + w . b + sum_{j in F} w_j (x_j - b_j)``; the Shapley value of ``I_{A,B}`` is
  ``(|A|-1)! |B|! / (|A|+|B|)!`` for ``i`` in ``A`` and ``-|A|! (|B|-1)! / (|A|+|B|)!`` for ``i`` in ``B``;
  the background points of a leaf with the same ``F`` are one group (weighted count and sums, at fit);
* a clipped output (the action bounds) is a constant ``low``/``high`` indicator game where the leaf's value
  stays beyond a bound over every reachable hybrid point (checked with a box bound per leaf, then per
  background point), the linear game where it stays inside; otherwise the point's game
  ``I_{F,B}(S) clip(...)`` is enumerated over its free features with a non-zero term (exact up to
  ``max_enumerated`` of them; beyond, the unclipped closed form rescaled to the clipped game's total, which
  keeps efficiency but is not exact: ``counts[:, 4]`` says how often).

Pairwise SHAP interaction values (shap's convention: ``Phi_ij = SII_ij / 2`` for ``i != j``, the main effect
``Phi_ii = phi_i - sum_{j != i} Phi_ij``) come from the same pass with the indicator games' closed forms.
A leaf term ``w_j z_j`` with ``w_j == 0`` is skipped (so a NaN in a feature no leaf function uses only
routes: ``x <= t`` goes left, anything else, NaN too, right, as the tree's own kernels).
"""
from __future__ import annotations

import numpy as np

from xaiframe.core.jit import njit

from .games import (aggregated_leaf_output, clip, clipped_dense_game, clipped_sparse_game, enumerate_game, group_game,
                    outside_sums, popcount)

__all__ = ["DENSE_MAX", "shap_rows"]

#: default ``dense_max``: a background point's clipped game with at most this many free features is enumerated in
#: full (2^m subsets); beyond it only the subsets where the clip changes the value are searched for
DENSE_MAX = 7


@njit
def shap_rows(X, leaf_row0, leaf_nout, leaf_out0, st_ptr, st_feat, st_thr, st_left, st_bit, pf_ptr, pf,
              g_ptr, g_mask, g_w, g_v, g_wv, coef, intercept, bm, bg, bw, bbase, hiB, loB, low, high, has_bounds,
              Atab, Btab, SAA, SAB, SBB, wtab, w2tab, max_enum, dense_max, want_inter, phi, pred, inter, counts):
    """Shapley values ``phi (n, O, F)``, the clipped tree prediction ``pred (n, O)`` and, when ``want_inter``,
    interaction values ``inter (n, O, F, F)`` of every row of ``X``.

    ``counts[i]``: (leaf-output terms by the linear closed form, by the constant one, background points whose
    clipped game was enumerated, background points by the box check per point, inexact points).
    """
    n, F = X.shape
    nL = leaf_row0.shape[0]
    K = bg.shape[0]
    n_groups_max = 1
    for L in range(nL):
        if g_ptr[L + 1] - g_ptr[L] > n_groups_max:
            n_groups_max = g_ptr[L + 1] - g_ptr[L]
    reach = np.empty(n_groups_max, dtype=np.int64)
    inpath = np.full(F, -1, dtype=np.int64)
    y = np.empty(F)
    SV = np.empty(F)
    zero_w = np.zeros(F)
    Vb = np.empty(F)
    dl = np.empty(F)
    free = np.empty(F, dtype=np.int64)
    members = np.empty(F + 1, dtype=np.int64)
    hv = np.empty(1 << min(max_enum, F) if want_inter else 1)  # only the interaction path enumerates into it
    vals = np.empty(1 << min(max_enum, F) if want_inter else 1)
    tmp_phi = np.empty(F)
    order = np.empty(F, dtype=np.int64)
    stack_u = np.empty(2 * F + 2, dtype=np.int64)
    stack_s = np.empty(2 * F + 2)
    stack_t = np.empty(2 * F + 2, dtype=np.int64)
    pos_rem = np.empty(F + 1)
    sv = np.empty(1 << min(dense_max, F))
    pc = np.empty(1 << min(dense_max, F), dtype=np.int64)
    acc = np.empty(F)
    neg_rem = np.empty(F + 1)
    tmp_inter = np.empty((F, F) if want_inter else (1, 1))
    O = phi.shape[1]
    x = np.empty(F)  # the row in a writable buffer: the helpers compile once, for read-only inputs too
    for i in range(n):
        for f in range(F):
            x[f] = X[i, f]
        for o in range(O):
            for f in range(F):
                phi[i, o, f] = 0.0
                if want_inter:
                    for g in range(F):
                        inter[i, o, f, g] = 0.0
        for q in range(counts.shape[1]):
            counts[i, q] = 0
        for L in range(nL):
            xm = 0
            for s in range(st_ptr[L], st_ptr[L + 1]):
                if (x[st_feat[s]] <= st_thr[s]) != st_left[s]:
                    xm |= 1 << st_bit[s]
            p0 = pf_ptr[L]
            d = pf_ptr[L + 1] - p0
            if xm == 0:  # x's own leaf: the prediction, summed left to right as the tree's kernels do (a zero
                # term adds nothing there, so skipping it keeps their bits and lets a NaN the leaf ignores through)
                for j in range(leaf_nout[L]):
                    r = leaf_row0[L] + j
                    o = leaf_out0[L] + j
                    s = 0.0
                    for f in range(F):
                        if coef[r, f] != 0.0:
                            s += coef[r, f] * x[f]
                    raw = s + intercept[r]
                    pred[i, o] = clip(raw, low[o], high[o]) if has_bounds else raw
            nreach = 0
            for g in range(g_ptr[L], g_ptr[L + 1]):
                if g_mask[g] & xm == 0:
                    reach[nreach] = g
                    nreach += 1
            if nreach == 0:
                continue
            nb = popcount(xm)
            for t in range(d):
                inpath[pf[p0 + t]] = t
            # output-independent sums over the reachable groups, for the features outside F and B
            SA = outside_sums(SV, reach, nreach, g_mask, g_w, g_v, Atab, nb, F)
            for j in range(leaf_nout[L]):
                r = leaf_row0[L] + j
                o = leaf_out0[L] + j
                w = coef[r]
                c = intercept[r]
                mode = 0  # 0 linear, 1 constant low, 2 constant high, 3 per background point
                if has_bounds:
                    up = c
                    dn = c
                    for f in range(F):
                        wf = w[f]
                        if wf == 0.0:
                            continue
                        hb = hiB[r, f]
                        lb = loB[r, f]
                        bit = inpath[f]
                        if bit < 0 or not (xm >> bit) & 1:
                            wx = wf * x[f]
                            if wx > hb:
                                hb = wx
                            if wx < lb:
                                lb = wx
                        up += hb
                        dn += lb
                    if up <= low[o]:
                        mode = 1
                    elif dn >= high[o]:
                        mode = 2
                    elif not (dn >= low[o] and up <= high[o]):
                        mode = 3
                if mode == 3:
                    inter_o = inter[i, o] if want_inter else tmp_inter
                    _per_point(phi[i, o], inter_o, want_inter, L, r, xm, nb, x, w,
                               c, low[o], high[o], bm, bg, bw, bbase, pf, p0, d, F, K, inpath, Atab, Btab, SAA, SAB,
                               SBB, wtab, w2tab, max_enum, Vb, dl, free, members, hv, vals, tmp_phi, tmp_inter,
                               counts[i], order, stack_u, stack_s, stack_t, pos_rem, neg_rem, sv, pc, acc, dense_max)
                    continue
                linear = mode == 0
                if mode == 1:
                    c = low[o]
                elif mode == 2:
                    c = high[o]
                counts[i, 0 if linear else 1] += 1
                if want_inter:
                    w_eff = w if linear else zero_w
                    for u in range(nreach):
                        g = reach[u]
                        group_game(phi[i, o], inter[i, o], True, g_mask[g], xm, nb, g_w[g], g_v[g],
                                       w_eff, c, linear, x, pf, p0, d, F, Atab, Btab, SAA, SAB,
                                       SBB, inpath, members)
                    continue
                # the aggregated closed form: features outside F and B first, then per group F and B
                aggregated_leaf_output(phi[i, o], linear, w, c, x, y, F, SA, SV, reach, nreach, g_mask, g_w, g_v, g_wv,
                                       j, Atab, Btab, nb, xm, pf, p0, d)
            for t in range(d):
                inpath[pf[p0 + t]] = -1
        if want_inter:  # main effects: each row of Phi sums to phi
            for o in range(O):
                for f in range(F):
                    s = 0.0
                    for g in range(F):
                        if g != f:
                            s += inter[i, o, f, g]
                    inter[i, o, f, f] = phi[i, o, f] - s


@njit
def _per_point(phi_o, inter_o, want_inter, L, r, xm, nb, x, w, c, lo, hi, bm, bg, bw, bbase, pf, p0, d, F, K, inpath,
               Atab, Btab, SAA, SAB, SBB, wtab, w2tab, max_enum, Vb, dl, free, members, hv, vals, tmp_phi, tmp_inter,
               cnt, order, stack_u, stack_s, stack_t, pos_rem, neg_rem, sv, pc, acc, dense_max):
    """A leaf-output whose clipped value may cross a bound: each reachable background point on its own."""
    for b in range(K):
        Fm = bm[L, b]
        if Fm & xm:
            continue
        wb = bw[b]
        base = bbase[r, b]
        dn = base
        up = base
        m = 0
        start = base
        for f in range(F):
            wf = w[f]
            if wf == 0.0:
                continue
            bit = inpath[f]
            if bit >= 0 and (xm >> bit) & 1:
                continue  # z_f = b_f: its term is in base
            dlt = wf * (x[f] - bg[b, f])
            dl[f] = dlt
            if bit >= 0 and (Fm >> bit) & 1:
                dn += dlt
                up += dlt
                start += dlt
            elif dlt != 0.0:
                if dlt < 0.0:
                    dn += dlt
                else:
                    up += dlt
                free[m] = f
                m += 1
        cnt[3] += 1
        if dn >= lo and up <= hi:
            for f in range(F):
                Vb[f] = wb * bg[b, f]
            group_game(phi_o, inter_o, want_inter, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab, Btab,
                           SAA, SAB, SBB, inpath, members)
        elif up <= lo or dn >= hi:
            for f in range(F):
                Vb[f] = wb * bg[b, f]
            bound = lo if up <= lo else hi
            group_game(phi_o, inter_o, want_inter, Fm, xm, nb, wb, Vb, w, bound, False, x, pf,
                           p0, d, F, Atab, Btab, SAA, SAB, SBB, inpath, members)
        elif not want_inter and m <= min(max_enum, dense_max):
            cnt[2] += 1
            clipped_dense_game(phi_o, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d, wtab, sv, pc, acc)
        elif not want_inter and m <= max_enum:
            cnt[2] += 1
            for f in range(F):
                Vb[f] = wb * bg[b, f]
            clipped_sparse_game(phi_o, Fm, xm, nb, wb, Vb, w, c, x, start, dn, up, dl, free, m, lo, hi, pf, p0, d, F,
                            inpath, Atab, Btab, SAA, SAB, SBB, wtab, members, order, stack_u, stack_s, stack_t, pos_rem,
                            neg_rem, tmp_inter)
        elif m <= max_enum and popcount(Fm) + nb + m <= max_enum:
            cnt[2] += 1
            enumerate_game(phi_o, inter_o, want_inter, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d, wtab,
                       w2tab, members, vals, hv)
        else:  # too many free features to enumerate: the unclipped closed form, rescaled to the clipped total
            cnt[4] += 1
            for f in range(F):
                Vb[f] = wb * bg[b, f]
                tmp_phi[f] = 0.0
                if want_inter:
                    for g in range(F):
                        tmp_inter[f, g] = 0.0
            group_game(tmp_phi, tmp_inter, want_inter, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab,
                           Btab, SAA, SAB, SBB, inpath, members)
            top = start
            for u in range(m):
                top += dl[free[u]]
            k = popcount(Fm)
            total = wb * ((clip(top, lo, hi) if nb == 0 else 0.0) - (clip(base, lo, hi) if k == 0 else 0.0))
            lin_total = 0.0
            for f in range(F):
                lin_total += tmp_phi[f]
            scale = total / lin_total if lin_total != 0.0 else 0.0
            for f in range(F):
                phi_o[f] += scale * tmp_phi[f]
                if want_inter:
                    for g in range(F):
                        inter_o[f, g] += scale * tmp_inter[f, g]
            if lin_total == 0.0 and total != 0.0:  # spread evenly over the players with a stake
                n_p = k + nb + m
                for t in range(d):
                    if ((Fm >> t) & 1) or ((xm >> t) & 1):
                        phi_o[pf[p0 + t]] += total / n_p
                for u in range(m):
                    phi_o[free[u]] += total / n_p
