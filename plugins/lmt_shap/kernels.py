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

__all__ = ["DENSE_MAX", "shap_rows", "shap_rows_walk"]

#: default ``dense_max``: a background point's clipped game with at most this many free features is enumerated in
#: full (2^m subsets); beyond it only the subsets where the clip changes the value are searched for
DENSE_MAX = 7


@njit
def _popcount(m):
    c = 0
    while m:
        m &= m - 1
        c += 1
    return c


@njit
def _pairs(inter_o, members, n_mem, p_mask_local, value, p, q, SAA, SAB, SBB):
    """Add ``value`` times the halved interaction indices of ``I_{A,B}`` (``|A| = p``, ``|B| = q``) to ``inter_o``.

    ``members[:n_mem]`` are the features of ``A`` and ``B``; bit ``t`` of ``p_mask_local`` says member ``t`` is in ``A``.
    """
    for s in range(n_mem):
        fi = members[s]
        in_a = (p_mask_local >> s) & 1
        for u in range(s + 1, n_mem):
            fj = members[u]
            in_b = (p_mask_local >> u) & 1
            if in_a and in_b:
                v = SAA[p, q]
            elif in_a or in_b:
                v = SAB[p, q]
            else:
                v = SBB[p, q]
            h = 0.5 * value * v
            inter_o[fi, fj] += h
            inter_o[fj, fi] += h


@njit
def _group_generic(phi_o, inter_o, want_inter, Fm, xm, nb, W, V, w, c, linear, x, pf, p0, d, F,
                   Atab, Btab, SAA, SAB, SBB, inpath, members):
    """One background group (``W`` weight, ``V`` weighted feature sums, fail set ``Fm``) of one leaf, non-aggregated."""
    k = _popcount(Fm)
    a0 = Atab[k, nb]
    a1 = Atab[k + 1, nb]
    b0 = Btab[k, nb]
    b1 = Btab[k + 1, nb]
    T = W * c
    R = 0.0
    if linear:
        sumF = 0.0
        sumB = 0.0
        tot = 0.0
        for f in range(F):
            wf = w[f]
            if wf != 0.0:
                lin = wf * (x[f] * W - V[f])
                tot += lin
                T += wf * V[f]
                bit = inpath[f]
                if bit >= 0 and (Fm >> bit) & 1:
                    sumF += lin
                elif bit >= 0 and (xm >> bit) & 1:
                    sumB += lin
                else:
                    phi_o[f] += a1 * lin
        T += sumF
        R = tot - sumF - sumB
    vF = T * a0 + R * a1
    vB = T * b0 + R * b1
    for t in range(d):
        f = pf[p0 + t]
        if (Fm >> t) & 1:
            phi_o[f] += vF
        elif (xm >> t) & 1:
            phi_o[f] += vB
    if not want_inter:
        return
    # members of F and B (local bit set = in A)
    n_mem = 0
    amask = 0
    for t in range(d):
        if (Fm >> t) & 1:
            members[n_mem] = pf[p0 + t]
            amask |= 1 << n_mem
            n_mem += 1
        elif (xm >> t) & 1:
            members[n_mem] = pf[p0 + t]
            n_mem += 1
    _pairs(inter_o, members, n_mem, amask, T, k, nb, SAA, SAB, SBB)
    if linear:
        for f in range(F):
            wf = w[f]
            bit = inpath[f]
            if wf == 0.0 or (bit >= 0 and ((Fm >> bit) & 1 or (xm >> bit) & 1)):
                continue
            lin = wf * (x[f] * W - V[f])
            if lin == 0.0:
                continue
            members[n_mem] = f
            _pairs(inter_o, members, n_mem + 1, amask | (1 << n_mem), lin, k + 1, nb, SAA, SAB, SBB)


@njit
def _clip(v, lo, hi):
    if v < lo:
        v = lo
    if v > hi:
        v = hi
    return v


@njit
def _enumerate(phi_o, inter_o, want_inter, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d,
               wtab, w2tab, members, vals, hv):
    """The clipped game ``wb * I_{F,B}(S) clip(start + sum_{j in S & M} dl_j)`` of one background point, by enumeration.

    ``free[:m]`` are the features of ``M`` (free, non-zero term ``dl_j``); ``start`` already holds ``F``'s terms.
    """
    k = _popcount(Fm)
    n_all = k + nb + m
    nsub = 1 << m
    for T in range(nsub):  # h(T) for T a subset of M
        s = start
        for u in range(m):
            if (T >> u) & 1:
                s += dl[free[u]]
        hv[T] = _clip(s, lo, hi)
    for u in range(m):  # i in M
        f = free[u]
        acc = 0.0
        for T in range(nsub):
            if (T >> u) & 1:
                continue
            acc += wtab[_popcount(T) + k, n_all] * (hv[T | (1 << u)] - hv[T])
        phi_o[f] += wb * acc
    accF = 0.0
    accB = 0.0
    for T in range(nsub):
        sz = _popcount(T)
        if k > 0:
            accF += wtab[sz + k - 1, n_all] * hv[T]
        if nb > 0:
            accB -= wtab[sz + k, n_all] * hv[T]
    for t in range(d):
        f = pf[p0 + t]
        if (Fm >> t) & 1:
            phi_o[f] += wb * accF
        elif (xm >> t) & 1:
            phi_o[f] += wb * accB
    if not want_inter or n_all < 2:
        return
    # generic enumeration over all players R = F + B + M (local bits: F members, B members, then M)
    n_mem = 0
    fbits = 0
    bbits = 0
    for t in range(d):
        if (Fm >> t) & 1:
            members[n_mem] = pf[p0 + t]
            fbits |= 1 << n_mem
            n_mem += 1
        elif (xm >> t) & 1:
            members[n_mem] = pf[p0 + t]
            bbits |= 1 << n_mem
            n_mem += 1
    off = n_mem
    for u in range(m):
        members[off + u] = free[u]
    n_r = off + m
    for S in range(1 << n_r):
        if (S & fbits) == fbits and (S & bbits) == 0:
            vals[S] = hv[S >> off]
        else:
            vals[S] = 0.0
    for s in range(n_r):
        for u in range(s + 1, n_r):
            bs = 1 << s
            bu = 1 << u
            acc = 0.0
            for S in range(1 << n_r):
                if S & bs or S & bu:
                    continue
                acc += w2tab[_popcount(S), n_r] * (vals[S | bs | bu] - vals[S | bs] - vals[S | bu] + vals[S])
            h = 0.5 * wb * acc
            inter_o[members[s], members[u]] += h
            inter_o[members[u], members[s]] += h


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
                    pred[i, o] = _clip(raw, low[o], high[o]) if has_bounds else raw
            nreach = 0
            for g in range(g_ptr[L], g_ptr[L + 1]):
                if g_mask[g] & xm == 0:
                    reach[nreach] = g
                    nreach += 1
            if nreach == 0:
                continue
            nb = _popcount(xm)
            for t in range(d):
                inpath[pf[p0 + t]] = t
            # output-independent sums over the reachable groups, for the features outside F and B
            SA = 0.0
            for f in range(F):
                SV[f] = 0.0
            for u in range(nreach):
                g = reach[u]
                a1 = Atab[_popcount(g_mask[g]) + 1, nb]
                SA += a1 * g_w[g]
                for f in range(F):
                    SV[f] += a1 * g_v[g, f]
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
                        _group_generic(phi[i, o], inter[i, o], True, g_mask[g], xm, nb, g_w[g], g_v[g],
                                       w_eff, c, linear, x, pf, p0, d, F, Atab, Btab, SAA, SAB,
                                       SBB, inpath, members)
                    continue
                # the aggregated closed form: features outside F and B first, then per group F and B
                phi_o = phi[i, o]
                wxs = 0.0
                if linear:
                    for f in range(F):
                        wf = w[f]
                        if wf != 0.0:
                            y[f] = wf * x[f]
                            wxs += y[f]
                            phi_o[f] += y[f] * SA - wf * SV[f]
                        else:
                            y[f] = 0.0
                sB = 0.0
                for u in range(nreach):
                    g = reach[u]
                    Fm = g_mask[g]
                    k = _popcount(Fm)
                    a0 = Atab[k, nb]
                    a1 = Atab[k + 1, nb]
                    Wg = g_w[g]
                    T = Wg * c
                    R = 0.0
                    if linear:
                        sumF = 0.0
                        sumB = 0.0
                        for t in range(d):
                            f = pf[p0 + t]
                            wf = w[f]
                            if wf == 0.0:
                                continue
                            if (Fm >> t) & 1:
                                lin = Wg * y[f] - wf * g_v[g, f]
                                sumF += lin
                                phi_o[f] -= a1 * lin
                            elif (xm >> t) & 1:
                                lin = Wg * y[f] - wf * g_v[g, f]
                                sumB += lin
                                phi_o[f] -= a1 * lin
                        wv = g_wv[g, j]
                        T += wv + sumF
                        R = Wg * wxs - wv - sumF - sumB
                    vF = T * a0 + R * a1
                    for t in range(d):
                        if (Fm >> t) & 1:
                            phi_o[pf[p0 + t]] += vF
                    sB += T * Btab[k, nb] + R * Btab[k + 1, nb]
                if nb > 0:
                    for t in range(d):
                        if (xm >> t) & 1:
                            phi_o[pf[p0 + t]] += sB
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
def _clipped_dense(phi_o, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d, wtab, sv, pc, acc):
    """The clipped game of one background point, every subset of its ``m`` free features enumerated (small ``m``).

    ``phi_i = sum_T h(T) (w(|T| - 1 + k) [i in T] - w(|T| + k) [i not in T])`` for ``i`` in ``M``, the sums of
    ``h(T)`` with the Shapley weights for ``F`` and ``B``; subset sums built from the subset without its lowest bit.
    """
    k = _popcount(Fm)
    n_all = k + nb + m
    nsub = 1 << m
    sv[0] = start
    pc[0] = 0
    common = 0.0
    accF = 0.0
    accB = 0.0
    for u in range(m):
        acc[u] = 0.0
    for T in range(nsub):
        if T > 0:
            low = T & (-T)
            u = 0
            while (low >> u) != 1:
                u += 1
            sv[T] = sv[T ^ low] + dl[free[u]]
            pc[T] = pc[T ^ low] + 1
        sz = pc[T]
        h = _clip(sv[T], lo, hi)
        cout = wtab[sz + k, n_all] if sz + k < n_all else 0.0
        common += h * cout
        if sz > 0:
            g = h * (wtab[sz - 1 + k, n_all] + cout)
            for u in range(m):
                if (T >> u) & 1:
                    acc[u] += g
        if k > 0:
            accF += wtab[sz + k - 1, n_all] * h
        if nb > 0:
            accB -= cout * h
    for u in range(m):
        phi_o[free[u]] += wb * (acc[u] - common)
    for t in range(d):
        f = pf[p0 + t]
        if (Fm >> t) & 1:
            phi_o[f] += wb * accF
        elif (xm >> t) & 1:
            phi_o[f] += wb * accB


@njit
def _clipped_sparse(phi_o, Fm, xm, nb, wb, Vb, w, c, x, start, dn, up, dl, free, m, lo, hi, pf, p0, d, F, inpath,
                    Atab, Btab, SAA, SAB, SBB, wtab, members, order, stack_u, stack_s, stack_t, pos_rem, neg_rem,
                    tmp_inter):
    """The clipped game of one background point as a closed-form reference game plus a sparse correction.

    ``h(T) = clip(s(T))`` equals the linear ``s(T)`` or a bound on most subsets ``T`` of the free features: that
    reference (chosen by where the mean of ``s`` lies) is the closed form, and only the subsets where ``h``
    differs from it are enumerated, by a depth-first search that skips every branch whose range of sums
    cannot leave the reference's region.
    """
    mid = start
    for u in range(m):
        mid += 0.5 * dl[free[u]]
    ref = 0  # 0 linear, 1 the low bound, 2 the high bound
    if mid < lo:
        ref = 1
    elif mid > hi:
        ref = 2
    if ref == 0:
        _group_generic(phi_o, tmp_inter, False, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab,
                       Btab, SAA, SAB, SBB, inpath, members)
    else:
        bound = lo if ref == 1 else hi
        _group_generic(phi_o, tmp_inter, False, Fm, xm, nb, wb, Vb, w, bound, False, x, pf, p0, d, F,
                       Atab, Btab, SAA, SAB, SBB, inpath, members)
    k = _popcount(Fm)
    n_all = k + nb + m
    # free features by |term|, largest first: the search's ranges shrink fastest
    for u in range(m):
        order[u] = free[u]
    for u in range(1, m):
        v = order[u]
        a = abs(dl[v])
        t = u - 1
        while t >= 0 and abs(dl[order[t]]) < a:
            order[t + 1] = order[t]
            t -= 1
        order[t + 1] = v
    # suffix ranges of what the remaining features can add
    pos_rem[m] = 0.0
    neg_rem[m] = 0.0
    for u in range(m - 1, -1, -1):
        dv = dl[order[u]]
        pos_rem[u] = pos_rem[u + 1] + (dv if dv > 0.0 else 0.0)
        neg_rem[u] = neg_rem[u + 1] + (dv if dv < 0.0 else 0.0)
    accF = 0.0
    accB = 0.0
    top = 0
    stack_u[0] = 0
    stack_s[0] = start
    stack_t[0] = 0
    top = 1
    while top > 0:
        top -= 1
        u = stack_u[top]
        s = stack_s[top]
        T = stack_t[top]
        r_lo = s + neg_rem[u]
        r_hi = s + pos_rem[u]
        if ref == 0:
            if r_lo >= lo and r_hi <= hi:
                continue
        elif ref == 1:
            if r_hi <= lo:
                continue
        elif r_lo >= hi:
            continue
        if u < m:
            stack_u[top] = u + 1
            stack_s[top] = s
            stack_t[top] = T
            stack_u[top + 1] = u + 1
            stack_s[top + 1] = s + dl[order[u]]
            stack_t[top + 1] = T | (1 << u)
            top += 2
            continue
        hval = _clip(s, lo, hi)
        if ref == 0:
            corr = hval - s
        elif ref == 1:
            corr = hval - lo
        else:
            corr = hval - hi
        if corr == 0.0:
            continue
        sz = _popcount(T)
        cin = wtab[sz - 1 + k, n_all] if sz >= 1 else 0.0
        cout = wtab[sz + k, n_all] if sz + k < n_all else 0.0
        for v in range(m):
            if (T >> v) & 1:
                phi_o[order[v]] += wb * corr * cin
            else:
                phi_o[order[v]] -= wb * corr * cout
        if k > 0:
            accF += wtab[sz + k - 1, n_all] * corr
        if nb > 0:
            accB -= wtab[sz + k, n_all] * corr
    for t in range(d):
        f = pf[p0 + t]
        if (Fm >> t) & 1:
            phi_o[f] += wb * accF
        elif (xm >> t) & 1:
            phi_o[f] += wb * accB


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
            _group_generic(phi_o, inter_o, want_inter, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab, Btab,
                           SAA, SAB, SBB, inpath, members)
        elif up <= lo or dn >= hi:
            for f in range(F):
                Vb[f] = wb * bg[b, f]
            bound = lo if up <= lo else hi
            _group_generic(phi_o, inter_o, want_inter, Fm, xm, nb, wb, Vb, w, bound, False, x, pf,
                           p0, d, F, Atab, Btab, SAA, SAB, SBB, inpath, members)
        elif not want_inter and m <= min(max_enum, dense_max):
            cnt[2] += 1
            _clipped_dense(phi_o, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d, wtab, sv, pc, acc)
        elif not want_inter and m <= max_enum:
            cnt[2] += 1
            for f in range(F):
                Vb[f] = wb * bg[b, f]
            _clipped_sparse(phi_o, Fm, xm, nb, wb, Vb, w, c, x, start, dn, up, dl, free, m, lo, hi, pf, p0, d, F,
                            inpath, Atab, Btab, SAA, SAB, SBB, wtab, members, order, stack_u, stack_s, stack_t, pos_rem,
                            neg_rem, tmp_inter)
        elif m <= max_enum and _popcount(Fm) + nb + m <= max_enum:
            cnt[2] += 1
            _enumerate(phi_o, inter_o, want_inter, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d, wtab,
                       w2tab, members, vals, hv)
        else:  # too many free features to enumerate: the unclipped closed form, rescaled to the clipped total
            cnt[4] += 1
            for f in range(F):
                Vb[f] = wb * bg[b, f]
                tmp_phi[f] = 0.0
                if want_inter:
                    for g in range(F):
                        tmp_inter[f, g] = 0.0
            _group_generic(tmp_phi, tmp_inter, want_inter, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab,
                           Btab, SAA, SAB, SBB, inpath, members)
            top = start
            for u in range(m):
                top += dl[free[u]]
            k = _popcount(Fm)
            total = wb * ((_clip(top, lo, hi) if nb == 0 else 0.0) - (_clip(base, lo, hi) if k == 0 else 0.0))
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


# ---------------------------------------------------------------------------------------------------------------
# The walk pass (no interactions): only the reachable nodes, groups and points are visited
#
# ``shap_rows_walk`` gives the same values as ``shap_rows`` without interactions, with three changes in how they are
# computed: (1) the tree is walked depth first with the row and a bit set of the background points still compatible
# (a point ``b`` is compatible while no path feature fails both ``x``'s and ``b``'s conditions), so a subtree that no
# point can reach with ``x`` is never entered and the leaf-path scan of every leaf disappears; (2) a leaf-output that
# may cross a bound visits the members of its reachable groups only, not all ``K`` points, and settles a point that
# stays inside (beyond) the bounds from the terms already summed for its check; (3) a point's clipped game over its
# ``m`` free features is enumerated in ``O(2^m)`` (subset sums by doubling, the per-player sums by halving folds)
# instead of ``O(m 2^m)``. The per-leaf and per-point work is inlined in the walk: a compiled call with dozens of
# array arguments cost more than the small games it settled.


@njit
def _inexact_point(phi_o, Fm, xm, nb, wb, b, w, c, x, start, base, dl, free, m, lo, hi, bg, pf, p0, d, F, inpath,
                   Atab, Btab, SAA, SAB, SBB, members, Vb, tmp_phi, tmp_inter):
    """Beyond ``max_enumerated``: the unclipped closed form rescaled to the clipped game's total (as ``_per_point``)."""
    for f in range(F):
        Vb[f] = wb * bg[b, f]
        tmp_phi[f] = 0.0
    _group_generic(tmp_phi, tmp_inter, False, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab,
                   Btab, SAA, SAB, SBB, inpath, members)
    top = start
    for u in range(m):
        top += dl[free[u]]
    k = _popcount(Fm)
    total = wb * ((_clip(top, lo, hi) if nb == 0 else 0.0) - (_clip(base, lo, hi) if k == 0 else 0.0))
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
                        pred[i, o] = _clip(raw, low[o], high[o]) if has_bounds else raw
                nreach = 0
                for g in range(g_ptr[L], g_ptr[L + 1]):
                    if g_mask[g] & xm == 0:
                        reach[nreach] = g
                        nreach += 1
                if nreach == 0:
                    continue
                nb = _popcount(xm)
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
                            k = _popcount(Fm)
                            a0 = Atab[k, nb]
                            a1 = Atab[k + 1, nb]
                            b0 = Btab[k, nb]
                            b1 = Btab[k + 1, nb]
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
                                    _clipped_sparse(phi_o, Fm, xm, nb, wb, Vb, w, c, x, start, dn, up, dl, free, m, lo, hi, pf, p0, d, F,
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
                    # the aggregated closed form (as shap_rows): features outside F and B first, then per group F and B
                    wxs = 0.0
                    if linear:
                        if not have_sv:  # output-independent sums over the reachable groups, for the features outside F and B
                            have_sv = True
                            for f in range(F):
                                SV[f] = 0.0
                            for u in range(nreach):
                                g = reach[u]
                                a1 = Atab[_popcount(g_mask[g]) + 1, nb]
                                SA += a1 * g_w[g]
                                for f in range(F):
                                    SV[f] += a1 * g_v[g, f]
                        for f in range(F):
                            wf = w[f]
                            if wf != 0.0:
                                y[f] = wf * x[f]
                                wxs += y[f]
                                phi_o[f] += y[f] * SA - wf * SV[f]
                            else:
                                y[f] = 0.0
                    sB = 0.0
                    for u in range(nreach):
                        g = reach[u]
                        Fm = g_mask[g]
                        k = _popcount(Fm)
                        a0 = Atab[k, nb]
                        a1 = Atab[k + 1, nb]
                        Wg = g_w[g]
                        T = Wg * c
                        R = 0.0
                        if linear:
                            sumF = 0.0
                            sumB = 0.0
                            for t in range(d):
                                f = pf[p0 + t]
                                wf = w[f]
                                if wf == 0.0:
                                    continue
                                if (Fm >> t) & 1:
                                    lin = Wg * y[f] - wf * g_v[g, f]
                                    sumF += lin
                                    phi_o[f] -= a1 * lin
                                elif (xm >> t) & 1:
                                    lin = Wg * y[f] - wf * g_v[g, f]
                                    sumB += lin
                                    phi_o[f] -= a1 * lin
                            wv = g_wv[g, j]
                            T += wv + sumF
                            R = Wg * wxs - wv - sumF - sumB
                        vF = T * a0 + R * a1
                        for t in range(d):
                            if (Fm >> t) & 1:
                                phi_o[pf[p0 + t]] += vF
                        sB += T * Btab[k, nb] + R * Btab[k + 1, nb]
                    if nb > 0:
                        for t in range(d):
                            if (xm >> t) & 1:
                                phi_o[pf[p0 + t]] += sB
                for t in range(d):
                    inpath[pf[p0 + t]] = -1
            while cur > 0:
                f = undo_f[cur]
                xfail[f] = undo_x[cur]
                for q in range(nW):
                    bfail[f, q] = undo_b[cur, q]
                cur -= 1
