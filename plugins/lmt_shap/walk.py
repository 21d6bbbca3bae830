"""The walk pass (no interactions): only the reachable nodes, groups and points are visited.

``shap_rows_walk`` gives the same values as ``shap_rows`` without interactions, with three changes in how they are computed: (1) the tree is
walked depth first with the row and a bit set of the background points still compatible (a point ``b`` is compatible
while no path feature fails both ``x``'s and ``b``'s conditions), so a subtree that no point can reach with ``x`` is
never entered and the leaf-path scan of every leaf disappears; (2) a leaf-output that may cross a bound visits the
members of its reachable groups only, not all ``K`` points, and settles a point that stays inside (beyond) the
bounds from the terms already summed for its check; (3) a point's clipped game over its ``m`` free features is
enumerated in ``O(2^m)`` (subset sums by doubling, the per-player sums by halving folds) instead of ``O(m 2^m)``.
The per-leaf and per-point work is inlined in the walk: a compiled call with dozens of array arguments cost more
than the small games it settled.
"""
from __future__ import annotations

import numpy as np

from xaiframe.core.jit import njit

from .games import (aggregated_leaf_output, clip, clipped_sparse_game, group_coefficients, group_game, outside_sums,
                    popcount)

__all__ = ["shap_rows_walk"]


@njit
def _inexact_point(phi_o, Fm, xm, nb, wb, b, w, c, x, start, base, dl, free, m, lo, hi, bg, pf, p0, d, F, inpath,
                   Atab, Btab, SAA, SAB, SBB, members, Vb, tmp_phi, tmp_inter):
    """Beyond ``max_enumerated``: the unclipped closed form rescaled to the clipped game's total (as ``_per_point``)."""
    for f in range(F):
        Vb[f] = wb * bg[b, f]
        tmp_phi[f] = 0.0
    group_game(tmp_phi, tmp_inter, False, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab,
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
    if lin_total == 0.0 and total != 0.0:  # spread evenly over the players with a stake
        n_p = k + nb + m
        for t in range(d):
            if ((Fm >> t) & 1) or ((xm >> t) & 1):
                phi_o[pf[p0 + t]] += total / n_p
        for u in range(m):
            phi_o[free[u]] += total / n_p


@njit
def shap_rows_walk(X, ints, floats, tabs, max_enum, dense_max, phi, pred, counts):
    """``shap_rows`` without interactions, by the walk (see above); the model's arrays come packed (fewer arguments:
    a compiled call's dispatch cost grows with their number):

    ``ints = (roots, nd_pfeat, nd_left, nd_right, nd_leaf, nd_isleft, nd_side, leaf_row0, leaf_nout, leaf_out0,
    pf_ptr, pf, g_ptr, g_mask, g_pptr, g_pts, bm, pc)``, ``floats = (nd_pthr, g_w, g_v, g_wv, coef, intercept, bg, bw,
    bbase, hiB, loB, low, high)`` (``low``/``high`` empty without bounds), ``tabs = (Atab, Btab, SAA, SAB, SBB, wtab)``.
    ``nd_side[n]``: the bit set of the background points that go to node ``n`` at its parent's split.
    """
    (roots, nd_pfeat, nd_left, nd_right, nd_leaf, nd_isleft, nd_side, leaf_row0, leaf_nout, leaf_out0, pf_ptr, pf,
     g_ptr, g_mask, g_pptr, g_pts, _bm, pc) = ints
    (nd_pthr, g_w, g_v, g_wv, coef, intercept, bg, bw, _bbase, hiB, loB, low, high) = floats
    Atab, Btab, SAA, SAB, SBB, wtab = tabs
    has_bounds = low.shape[0] > 0
    n, F = X.shape
    K = bg.shape[0]
    nW = nd_side.shape[1]
    rem = K - 64 * (nW - 1)
    full_last = (1 << rem) - 1 if rem < 64 else -1
    n_groups_max = 1
    for L in range(leaf_row0.shape[0]):
        if g_ptr[L + 1] - g_ptr[L] > n_groups_max:
            n_groups_max = g_ptr[L + 1] - g_ptr[L]
    n_nodes = nd_pfeat.shape[0]
    # the walk's state: per depth the compatible points; per feature x's fail flag and the bit set of the points
    # failing it, undone on the way back up (undo slot t: what entering depth t changed)
    stack_n = np.empty(n_nodes + 1, dtype=np.int64)
    stack_d = np.empty(n_nodes + 1, dtype=np.int64)
    alive = np.empty((n_nodes + 1, nW), dtype=np.int64)
    xfail = np.zeros(F, dtype=np.int64)
    bfail = np.zeros((F, nW), dtype=np.int64)
    undo_f = np.empty(n_nodes + 1, dtype=np.int64)
    undo_x = np.empty(n_nodes + 1, dtype=np.int64)
    undo_b = np.empty((n_nodes + 1, nW), dtype=np.int64)
    reach = np.empty(n_groups_max, dtype=np.int64)
    inpath = np.full(F, -1, dtype=np.int64)
    y = np.empty(F)
    SV = np.empty(F)
    Vb = np.empty(F)
    dl = np.empty(F)
    free = np.empty(F, dtype=np.int64)
    members = np.empty(F + 1, dtype=np.int64)
    tmp_phi = np.empty(F)
    tmp_inter = np.empty((1, 1))
    Bl = np.empty(F, dtype=np.int64)
    Ol = np.empty(F, dtype=np.int64)
    Obit = np.empty(F, dtype=np.int64)
    fr = np.empty(F, dtype=np.int64)
    order = np.empty(F, dtype=np.int64)
    stack_u = np.empty(2 * F + 2, dtype=np.int64)
    stack_s = np.empty(2 * F + 2)
    stack_t = np.empty(2 * F + 2, dtype=np.int64)
    pos_rem = np.empty(F + 1)
    neg_rem = np.empty(F + 1)
    nsub_max = 1 << min(dense_max, max_enum, F)
    sv = np.empty(nsub_max)
    G = np.empty(nsub_max)
    c_in = np.empty(F + 2)
    c_out = np.empty(F + 2)
    c_f = np.empty(F + 2)
    O = phi.shape[1]
    x = np.empty(F)
    for i in range(n):
        for f in range(F):
            x[f] = X[i, f]
        for o in range(O):
            for f in range(F):
                phi[i, o, f] = 0.0
        for q in range(counts.shape[1]):
            counts[i, q] = 0
        cnt = counts[i]
        for tr in range(roots.shape[0]):
            top = 1
            stack_n[0] = roots[tr]
            stack_d[0] = 0
            for q in range(nW):
                alive[0, q] = -1
            alive[0, nW - 1] = full_last
            cur = 0
            while top > 0:
                top -= 1
                nd = stack_n[top]
                t = stack_d[top]
                while cur >= t and cur > 0:  # back up to the parent's state
                    f = undo_f[cur]
                    xfail[f] = undo_x[cur]
                    for q in range(nW):
                        bfail[f, q] = undo_b[cur, q]
                    cur -= 1
                if t > 0:  # the edge into nd (its parent's split on feature f)
                    f = nd_pfeat[nd]
                    undo_f[t] = f
                    undo_x[t] = xfail[f]
                    if (x[f] <= nd_pthr[nd]) != nd_isleft[nd]:
                        xfail[f] = 1
                    xf = xfail[f]
                    nz = 0
                    for q in range(nW):
                        bq = bfail[f, q]
                        undo_b[t, q] = bq
                        bq |= ~nd_side[nd, q]
                        if q == nW - 1:
                            bq &= full_last
                        bfail[f, q] = bq
                        aq = (alive[t - 1, q] & ~bq) if xf else alive[t - 1, q]
                        alive[t, q] = aq
                        nz |= aq
                    cur = t
                    if nz == 0:  # no background point reaches anything below with x
                        continue
                L = nd_leaf[nd]
                if L < 0:
                    stack_n[top] = nd_right[nd]
                    stack_d[top] = t + 1
                    stack_n[top + 1] = nd_left[nd]
                    stack_d[top + 1] = t + 1
                    top += 2
                    continue
                # one leaf the walk reached: its reachable groups, and per output the closed form or the points
                p0 = pf_ptr[L]
                d = pf_ptr[L + 1] - p0
                xm = 0
                for t in range(d):
                    if xfail[pf[p0 + t]]:
                        xm |= 1 << t
                if xm == 0:  # x's own leaf: the prediction, summed as the tree's kernels do (see shap_rows)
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
                have_sv = False
                SA = 0.0
                for j in range(leaf_nout[L]):
                    r = leaf_row0[L] + j
                    o = leaf_out0[L] + j
                    w = coef[r]
                    c = intercept[r]
                    phi_o = phi[i, o]
                    mode = 0  # 0 linear, 1 constant low, 2 constant high, 3 per background point
                    lo = 0.0
                    hi = 0.0
                    if has_bounds:
                        lo = low[o]
                        hi = high[o]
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
                        if up <= lo:
                            mode = 1
                        elif dn >= hi:
                            mode = 2
                        elif not (dn >= lo and up <= hi):
                            mode = 3
                    if mode == 3:
                        # x's fail features (z_f = b_f for every point) and the others, once per leaf-output
                        nBl = 0
                        nOl = 0
                        for f in range(F):
                            if w[f] != 0.0:
                                bit = inpath[f]
                                if bit >= 0 and (xm >> bit) & 1:
                                    Bl[nBl] = f
                                    nBl += 1
                                else:
                                    Ol[nOl] = f
                                    Obit[nOl] = bit
                                    nOl += 1
                        for u in range(nreach):
                            g = reach[u]
                            Fm = g_mask[g]
                            k, a0, a1, b0, b1 = group_coefficients(Fm, nb, Atab, Btab)
                            cF = c  # the intercept and the terms of the group's fail features (z_f = x_f)
                            nfr = 0
                            for q in range(nOl):
                                f = Ol[q]
                                bit = Obit[q]
                                if bit >= 0 and (Fm >> bit) & 1:
                                    cF += w[f] * x[f]
                                else:
                                    fr[nfr] = f
                                    nfr += 1
                            for pi in range(g_pptr[g], g_pptr[g + 1]):
                                b = g_pts[pi]
                                wb = bw[b]
                                # start = the value at z = (x_F, b_rest), from bg's row (in cache); the free
                                # features' terms without a branch per feature (a point's signs are unpredictable)
                                start = cF
                                for q in range(nBl):
                                    f = Bl[q]
                                    start += w[f] * bg[b, f]
                                pos = 0.0
                                neg = 0.0
                                m = 0
                                for q in range(nfr):
                                    f = fr[q]
                                    bf = bg[b, f]
                                    start += w[f] * bf
                                    dlt = w[f] * (x[f] - bf)
                                    dl[f] = dlt
                                    free[m] = f
                                    m += dlt != 0.0
                                    pos += max(dlt, 0.0)
                                    neg += min(dlt, 0.0)
                                cnt[3] += 1
                                dn = start + neg
                                up = start + pos
                                if dn >= lo and up <= hi:  # linear over all its hybrid points: the closed form
                                    sM = pos + neg
                                    for u2 in range(m):
                                        f = free[u2]
                                        phi_o[f] += wb * a1 * dl[f]
                                    vF = wb * (start * a0 + sM * a1)
                                    vB = wb * (start * b0 + sM * b1)
                                elif up <= lo or dn >= hi:  # a constant bound over all of them
                                    bound = lo if up <= lo else hi
                                    vF = wb * bound * a0
                                    vB = wb * bound * b0
                                elif m <= min(max_enum, dense_max):  # every subset T of M, inlined (a call with this many
                                    # arrays costs more than a small game): phi_u = wb (sum_{T ni u} h(T) (w(k+|T|-1) +
                                    # w(k+|T|)) - sum_T h(T) w(k+|T|)) for u in M, wb sum_T h(T) w(k+|T|-1) for F's and
                                    # -wb sum_T h(T) w(k+|T|) for B's players (w over the k + nb + m players with a
                                    # stake); subset sums by doubling, sum_{T ni u} for every u by folding in halves
                                    cnt[2] += 1
                                    n_all = k + nb + m
                                    for tt in range(m + 1):
                                        co = wtab[k + tt, n_all]
                                        c_out[tt] = co
                                        c_in[tt] = (wtab[k + tt - 1, n_all] + co) if tt > 0 else 0.0
                                        c_f[tt] = wtab[k + tt - 1, n_all] if k > 0 else 0.0
                                    sv[0] = start
                                    for uu in range(m):
                                        du = dl[free[uu]]
                                        h0 = 1 << uu
                                        for T in range(h0):
                                            sv[h0 + T] = sv[T] + du
                                    common = 0.0
                                    accF = 0.0
                                    for T in range(1 << m):
                                        h = sv[T]
                                        if h < lo:
                                            h = lo
                                        if h > hi:
                                            h = hi
                                        tt = pc[T]
                                        common += h * c_out[tt]
                                        accF += h * c_f[tt]
                                        G[T] = h * c_in[tt]
                                    half = 1 << m
                                    for uu in range(m - 1, -1, -1):
                                        half >>= 1
                                        acc_u = 0.0
                                        for T in range(half):
                                            gg = G[half + T]
                                            acc_u += gg
                                            G[T] += gg
                                        phi_o[free[uu]] += wb * (acc_u - common)
                                    vF = wb * accF
                                    vB = -wb * common
                                elif m <= max_enum:
                                    cnt[2] += 1
                                    for f in range(F):
                                        Vb[f] = wb * bg[b, f]
                                    clipped_sparse_game(phi_o, Fm, xm, nb, wb, Vb, w, c, x, start, dn, up, dl, free, m, lo, hi, pf, p0, d, F,
                                                    inpath, Atab, Btab, SAA, SAB, SBB, wtab, members, order, stack_u, stack_s, stack_t,
                                                    pos_rem, neg_rem, tmp_inter)
                                    continue
                                else:
                                    cnt[4] += 1
                                    base = c
                                    for f in range(F):
                                        if w[f] != 0.0:
                                            base += w[f] * bg[b, f]
                                    _inexact_point(phi_o, Fm, xm, nb, wb, b, w, c, x, start, base, dl, free, m, lo, hi, bg, pf, p0, d, F,
                                                   inpath, Atab, Btab, SAA, SAB, SBB, members, Vb, tmp_phi, tmp_inter)
                                    continue
                                for t in range(d):
                                    if (Fm >> t) & 1:
                                        phi_o[pf[p0 + t]] += vF
                                    elif (xm >> t) & 1:
                                        phi_o[pf[p0 + t]] += vB
                        continue
                    linear = mode == 0
                    if mode == 1:
                        c = lo
                    elif mode == 2:
                        c = hi
                    cnt[0 if linear else 1] += 1
                    # the aggregated closed form (shared with shap_rows, inlined)
                    if linear and not have_sv:  # once per leaf, only when a linear output needs them
                        have_sv = True
                        SA = outside_sums(SV, reach, nreach, g_mask, g_w, g_v, Atab, nb, F)
                    aggregated_leaf_output(phi_o, linear, w, c, x, y, F, SA, SV, reach, nreach, g_mask, g_w, g_v,
                                           g_wv, j, Atab, Btab, nb, xm, pf, p0, d)
                for t in range(d):
                    inpath[pf[p0 + t]] = -1
            while cur > 0:
                f = undo_f[cur]
                xfail[f] = undo_x[cur]
                for q in range(nW):
                    bfail[f, q] = undo_b[cur, q]
                cur -= 1
