"""The indicator games' compiled pieces both explanation passes share (:mod:`xaiframe_lmt_shap.kernels`'s scan and
:mod:`xaiframe_lmt_shap.walk`): one leaf-output's aggregated closed form over its groups (inlined into both
passes), one background group's closed form (Shapley and interaction values), and one
background point's clipped game by enumeration (dense, or sparse around a closed-form reference). The maths is
in :mod:`xaiframe_lmt_shap.kernels`' docstring."""
from __future__ import annotations

from xaiframe.core.jit import njit, njit_inline

__all__ = ["add_pair_interactions", "aggregated_leaf_output", "clip", "clipped_dense_game", "clipped_sparse_game",
           "enumerate_game", "gather_members", "group_coefficients", "group_game", "outside_sums", "popcount"]


@njit
def popcount(m):
    c = 0
    while m:
        m &= m - 1
        c += 1
    return c


@njit_inline
def group_coefficients(Fm, nb, Atab, Btab):
    """A group's indicator-game coefficients: ``(k, a0, a1, b0, b1)`` for its ``k = |F|`` (bits ``Fm``) and
    ``nb = |B|``, ``a`` for F's players and ``b`` for B's, ``0`` for the constant term and ``1`` for a linear term
    joined to ``F`` (the ``Atab``/``Btab`` tables the model precomputes). Inlined."""
    k = popcount(Fm)
    return k, Atab[k, nb], Atab[k + 1, nb], Btab[k, nb], Btab[k + 1, nb]


@njit
def gather_members(members, Fm, xm, pf, p0, d):
    """The features of a point's ``F`` and ``B`` (path bits ``Fm``/``xm``) into ``members`` in path order; returns
    ``(count, local bits of F's members, local bits of B's members)`` for the interaction passes."""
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
    return n_mem, fbits, bbits


@njit
def add_pair_interactions(inter_o, members, n_mem, p_mask_local, value, p, q, SAA, SAB, SBB):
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
def group_game(phi_o, inter_o, want_inter, Fm, xm, nb, W, V, w, c, linear, x, pf, p0, d, F,
                   Atab, Btab, SAA, SAB, SBB, inpath, members):
    """One background group (``W`` weight, ``V`` weighted feature sums, fail set ``Fm``) of one leaf, non-aggregated."""
    k, a0, a1, b0, b1 = group_coefficients(Fm, nb, Atab, Btab)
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
    n_mem, amask, _ = gather_members(members, Fm, xm, pf, p0, d)
    add_pair_interactions(inter_o, members, n_mem, amask, T, k, nb, SAA, SAB, SBB)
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
            add_pair_interactions(inter_o, members, n_mem + 1, amask | (1 << n_mem), lin, k + 1, nb, SAA, SAB, SBB)


@njit
def clip(v, lo, hi):
    if v < lo:
        v = lo
    if v > hi:
        v = hi
    return v


@njit
def enumerate_game(phi_o, inter_o, want_inter, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d,
               wtab, w2tab, members, vals, hv):
    """The clipped game ``wb * I_{F,B}(S) clip(start + sum_{j in S & M} dl_j)`` of one background point, by enumeration.

    ``free[:m]`` are the features of ``M`` (free, non-zero term ``dl_j``); ``start`` already holds ``F``'s terms.
    """
    k = popcount(Fm)
    n_all = k + nb + m
    nsub = 1 << m
    for T in range(nsub):  # h(T) for T a subset of M
        s = start
        for u in range(m):
            if (T >> u) & 1:
                s += dl[free[u]]
        hv[T] = clip(s, lo, hi)
    for u in range(m):  # i in M
        f = free[u]
        acc = 0.0
        for T in range(nsub):
            if (T >> u) & 1:
                continue
            acc += wtab[popcount(T) + k, n_all] * (hv[T | (1 << u)] - hv[T])
        phi_o[f] += wb * acc
    accF = 0.0
    accB = 0.0
    for T in range(nsub):
        sz = popcount(T)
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
    n_mem, fbits, bbits = gather_members(members, Fm, xm, pf, p0, d)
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
                acc += w2tab[popcount(S), n_r] * (vals[S | bs | bu] - vals[S | bs] - vals[S | bu] + vals[S])
            h = 0.5 * wb * acc
            inter_o[members[s], members[u]] += h
            inter_o[members[u], members[s]] += h


@njit
def clipped_dense_game(phi_o, Fm, xm, nb, wb, start, dl, free, m, lo, hi, pf, p0, d, wtab, sv, pc, acc):
    """The clipped game of one background point, every subset of its ``m`` free features enumerated (small ``m``).

    ``phi_i = sum_T h(T) (w(|T| - 1 + k) [i in T] - w(|T| + k) [i not in T])`` for ``i`` in ``M``, the sums of
    ``h(T)`` with the Shapley weights for ``F`` and ``B``; subset sums built from the subset without its lowest bit.
    """
    k = popcount(Fm)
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
        h = clip(sv[T], lo, hi)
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
def clipped_sparse_game(phi_o, Fm, xm, nb, wb, Vb, w, c, x, start, dn, up, dl, free, m, lo, hi, pf, p0, d, F, inpath,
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
        group_game(phi_o, tmp_inter, False, Fm, xm, nb, wb, Vb, w, c, True, x, pf, p0, d, F, Atab,
                       Btab, SAA, SAB, SBB, inpath, members)
    else:
        bound = lo if ref == 1 else hi
        group_game(phi_o, tmp_inter, False, Fm, xm, nb, wb, Vb, w, bound, False, x, pf, p0, d, F,
                       Atab, Btab, SAA, SAB, SBB, inpath, members)
    k = popcount(Fm)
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
        hval = clip(s, lo, hi)
        if ref == 0:
            corr = hval - s
        elif ref == 1:
            corr = hval - lo
        else:
            corr = hval - hi
        if corr == 0.0:
            continue
        sz = popcount(T)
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


@njit_inline
def aggregated_leaf_output(phi_o, linear, w, c, x, y, F, SA, SV, reach, nreach, g_mask, g_w, g_v, g_wv, j, Atab, Btab,
                           nb, xm, pf, p0, d):
    """The closed form of one leaf-output over its reachable groups (``reach[:nreach]``) into ``phi_o``: the
    features outside ``F`` and ``B`` first (``SA``/``SV``: the output-independent sums over the groups, read only
    when ``linear``), then per group ``F`` and ``B``. ``y`` is scratch (``F``). Inlined into both passes."""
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
        _, a0, a1, b0, b1 = group_coefficients(Fm, nb, Atab, Btab)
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
        sB += T * b0 + R * b1
    if nb > 0:
        for t in range(d):
            if (xm >> t) & 1:
                phi_o[pf[p0 + t]] += sB


@njit_inline
def outside_sums(SV, reach, nreach, g_mask, g_w, g_v, Atab, nb, F):
    """The output-independent sums over a leaf's reachable groups for the features outside ``F`` and ``B``:
    ``SV`` (``F``) filled in place, ``SA`` returned (what :func:`aggregated_leaf_output` reads). Inlined."""
    SA = 0.0
    for f in range(F):
        SV[f] = 0.0
    for u in range(nreach):
        g = reach[u]
        a1 = Atab[popcount(g_mask[g]) + 1, nb]
        SA += a1 * g_w[g]
        for f in range(F):
            SV[f] += a1 * g_v[g, f]
    return SA
