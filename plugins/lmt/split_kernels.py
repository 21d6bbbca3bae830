"""Compiled loops of the LMT builder: one pass per node for its statistics, the threshold scan, the partition.

``splitting.search_node`` spent its time in NumPy's per-call overhead around small arrays (a few hundred
nodes, each a dozen passes of chunked array operations, a sparse product per chunk, one batched LAPACK call
for a few dozen 10 x 10 systems) rather than in arithmetic. Here each of those is one loop:

* :func:`node_stats` - means, standard deviations, the standardised Gram matrix and cross moments of the
  node's own fit, and each split feature's range, in two passes over the node's rows;
* :func:`screen_scores` - the screening proxy (children refit the residuals on ``[1, u]``) from per-bin sums
  over a strided subsample;
* :func:`scan_node` - per-bin moments ``[triu(z z^T), z r^T]`` of the candidate features in one pass (the
  residuals ``r`` computed on the fly, no ``(n, O)`` array), then the left-to-right scan of the thresholds
  with each child's ridge refit solved by a ``p x p`` Cholesky factorisation inside the loop;
* :func:`partition` - the builder's stable in-place partition of a node's rows.

Everything is float64: a child in which a feature is almost constant has a near-singular Gram matrix, and
its pivots need float64's cancellation margin. A pivot at or below ``_PIVOT_TOL`` times its diagonal entry
(a singular system, possible only with ``ridge=0``) drops that regressor from the child's refit, which
gives the pseudo-inverse's answer for the consistent systems these are.

The thresholds are binned exactly as ``splitting._Grid`` does it (two comparisons per grid), so every
candidate split has exactly the rows the NumPy search gave it. The kernels compile on first use (about a
second each, cached on disk by :mod:`xaiframe.core.jit`); import this module lazily (``numba`` takes 0.3 s).
"""
from __future__ import annotations

import numpy as np

from xaiframe.core.jit import njit

__all__ = ["node_stats", "residual_sse", "screen_scores", "scan_node", "partition"]

#: a Cholesky pivot at or below this share of its diagonal entry is taken as zero (the regressor is dropped)
_PIVOT_TOL = 1e-13


#: rows a kernel standardises (and bins) at a time: the block's ``[z, r]`` and bins stay in the L1/L2 cache
_BLOCK = 512


@njit
def _bin_of(x, u, grids, t, goff):
    """Bin of ``x`` (``u = (x - lo) / span``) in one feature's union grid ``t``: the number of its thresholds below ``x``.

    As ``splitting._Grid.bins`` did: per grid of ``N`` thresholds with jitter below half a step only the
    thresholds ``m = floor(u N)`` and ``m + 1`` can lie on either side of ``x`` (``t`` is padded with +inf).
    """
    b = 0
    for g in range(grids.size):
        N = grids[g]
        m = min(np.int64(u * N), N)
        base = goff[g] + m
        b += m + np.int64(x > t[base]) + np.int64(x > t[base + 1])
    return b


@njit
def _fill_block(X, Y, s, step, m, reg, mu, sd, const, ym, beta0, W):
    """``W[i] = [z, r]`` for the rows ``s + i step``, ``i < m``: the standardised design row and its residual."""
    q = reg.size
    p = q + 1
    O = Y.shape[1]
    for i in range(m):
        row = s + i * step
        w = W[i]
        for a in range(q):
            w[a] = 0.0 if const[a] else (X[row, reg[a]] - mu[a]) / sd[a]
        w[q] = 1.0
        for o in range(O):
            acc = 0.0
            for a in range(p):
                acc += w[a] * beta0[a, o]
            w[p + o] = (Y[row, o] - ym[o]) - acc


@njit
def _bins_block(X, s, step, m, feats, lo, span, grids, tpad, goff, out):
    """``out[j, i]``: bin of row ``s + i step`` in feature ``feats[j]``'s grid (feature by feature: no stalls)."""
    for j in range(feats.size):
        f = feats[j]
        l = lo[j]
        sp = span[j]
        t = tpad[j]
        o = out[j]
        for i in range(m):
            x = X[s + i * step, f]
            o[i] = _bin_of(x, (x - l) / sp, grids, t, goff)


@njit
def node_stats(X, Y, reg, feats):
    """``(mu, sd, const, ym, G0, C0, lo, hi)`` of a node: its fit's sufficient statistics in two passes.

    ``mu``/``sd``: mean and standard deviation of the regressors ``reg`` (``sd`` 1 where ``const``: a column
    constant to 1e-12 of its magnitude carries no information and gets coefficient 0); ``G0`` (p, p) and
    ``C0`` (p, O) the Gram matrix and cross moments of the standardised design ``[z, 1]`` with the centred
    outputs ``Y - ym``; ``lo``/``hi`` the range of each split feature ``feats``.
    The means are sums relative to the first row (a constant column has exactly zero deviation).
    """
    n, O = Y.shape
    q = reg.size
    p = q + 1
    Fa = feats.size
    x0 = np.empty(q)
    for a in range(q):
        x0[a] = X[0, reg[a]]
    y0 = Y[0].copy()
    sx = np.zeros(q)
    sy = np.zeros(O)
    lo = np.empty(Fa)
    hi = np.empty(Fa)
    for j in range(Fa):
        lo[j] = X[0, feats[j]]
        hi[j] = lo[j]
    for i in range(n):
        for a in range(q):
            sx[a] += X[i, reg[a]] - x0[a]
        for o in range(O):
            sy[o] += Y[i, o] - y0[o]
        for j in range(Fa):
            v = X[i, feats[j]]
            lo[j] = min(lo[j], v)
            hi[j] = max(hi[j], v)
    mu = x0 + sx / n
    ym = y0 + sy / n
    Gc = np.zeros((p, p))
    Cc = np.zeros((p, O))
    d = np.empty(p)
    e = np.empty(O)
    d[q] = 1.0
    for i in range(n):
        for a in range(q):
            d[a] = X[i, reg[a]] - mu[a]
        for o in range(O):
            e[o] = Y[i, o] - ym[o]
        for a in range(p):
            da = d[a]
            for b in range(a, p):
                Gc[a, b] += da * d[b]
            for o in range(O):
                Cc[a, o] += da * e[o]
    sd = np.ones(q)
    const = np.zeros(q, dtype=np.bool_)
    sc = np.ones(p)
    for a in range(q):
        v = np.sqrt(Gc[a, a] / n)
        if v <= 1e-12 * max(1.0, abs(mu[a])):
            const[a] = True
            sc[a] = 0.0  # the column is zeroed: its rows of G0 and C0 vanish
        else:
            sd[a] = v
            sc[a] = 1.0 / v
    G0 = np.empty((p, p))
    C0 = np.empty((p, O))
    for a in range(p):
        for b in range(a, p):
            G0[a, b] = Gc[a, b] * sc[a] * sc[b]
            G0[b, a] = G0[a, b]
        for o in range(O):
            C0[a, o] = Cc[a, o] * sc[a]
    return mu, sd, const, ym, G0, C0, lo, hi


@njit
def residual_sse(X, Y, reg, mu, sd, const, ym, beta0):
    """Summed squared residual of the node's own fit, from the residuals themselves.

    ``yy - c^T beta - beta^T Lambda beta`` from the moments cancels: a node that its linear function fits to
    rounding would get an SSE of rounding noise (even 0) below its children's improvements.
    """
    n, O = Y.shape
    p = reg.size + 1
    W = np.empty((_BLOCK, p + O))
    sse = 0.0
    for s in range(0, n, _BLOCK):
        m = min(_BLOCK, n - s)
        _fill_block(X, Y, s, 1, m, reg, mu, sd, const, ym, beta0, W)
        for i in range(m):
            for o in range(O):
                sse += W[i, p + o] * W[i, p + o]
    return sse


@njit
def screen_scores(X, Y, ym, beta0, mu, sd, const, reg, feats, lo, span, grids, tpad, goff, K, step,
                  min_samples_leaf):
    """Proxy score (Fa, K) per feature and threshold (``-inf``: a child too small).

    The children refit the node's residuals on ``[1, u]``, ``u = (x_f - lo) / span``: closed-form 2 x 2 fits
    from per-bin sums of ``1, u, u^2, r, u r`` over the rows ``0, step, 2 step, ...``; ``min_samples_leaf``
    is scaled to the subsample.
    """
    n, O = Y.shape
    Fa = feats.size
    B = K + 1
    p = reg.size + 1
    Wd = 3 + 2 * O
    acc = np.zeros((Fa, B, Wd))
    W = np.empty((_BLOCK, p + O))
    U = np.empty(_BLOCK)
    bins = np.empty(_BLOCK, dtype=np.int64)
    n_sub = (n + step - 1) // step
    for s0 in range(0, n_sub, _BLOCK):
        m = min(_BLOCK, n_sub - s0)
        s = s0 * step
        _fill_block(X, Y, s, step, m, reg, mu, sd, const, ym, beta0, W)
        for j in range(Fa):
            f = feats[j]
            l = lo[j]
            sp = span[j]
            t = tpad[j]
            for i in range(m):  # the block's u and bins first: the sums below then do not wait on them
                x = X[s + i * step, f]
                U[i] = (x - l) / sp
                bins[i] = _bin_of(x, U[i], grids, t, goff)
            for i in range(m):
                u = U[i]
                w = W[i]
                cell = acc[j, bins[i]]
                cell[0] += 1.0
                cell[1] += u
                cell[2] += u * u
                for o in range(O):
                    r = w[p + o]
                    cell[3 + o] += r
                    cell[3 + O + o] += u * r
    m_eff = min_samples_leaf * n_sub / n
    out = np.empty((Fa, K))
    left = np.empty(Wd)
    tot = np.empty(Wd)
    right = np.empty(Wd)
    for j in range(Fa):
        tot[:] = 0.0
        for b in range(B):
            for w in range(Wd):
                tot[w] += acc[j, b, w]
        left[:] = 0.0
        for k in range(K):
            for w in range(Wd):
                left[w] += acc[j, k, w]
                right[w] = tot[w] - left[w]
            if left[0] >= m_eff and right[0] >= m_eff:
                out[j, k] = _proxy_expl(left, O) + _proxy_expl(right, O)
            else:
                out[j, k] = -np.inf
    return out


@njit
def _proxy_expl(st, O):
    """Explained squared residual of a 2 x 2 refit on ``[1, u]`` from its sums ``[n, su, suu, r(O), ur(O)]``."""
    n_, su, suu = st[0], st[1], st[2]
    rr = 0.0
    ru = 0.0
    uu = 0.0
    for o in range(O):
        sr = st[3 + o]
        sur = st[3 + O + o]
        rr += sr * sr
        ru += sr * sur
        uu += sur * sur
    det = n_ * suu - su * su
    if det > 1e-12 * max(n_ * suu, 1e-300):
        return (suu * rr - 2 * su * ru + n_ * uu) / det
    return rr / max(n_, 1.0)


@njit
def _explained(st, count, p, O, ridge, A, Wt, Bt, dg):
    """Drop in squared error when a child with moments ``st`` (``[triu(G), C]``) refits its residuals.

    ``c^T beta + beta^T Lambda beta`` with ``(G + Lambda) beta = c``, ``Lambda = ridge * count`` on the
    feature part: the Cholesky factor ``U`` (``U^T U = G + Lambda``) gives ``w = U^-T c``
    (``c^T beta = |w|^2``, in ``Wt``) and ``beta = U^-1 w`` (in ``Bt``). Right-looking on the upper triangle
    and with the ``O`` right-hand sides side by side, so the work is independent row updates rather than one
    chain of dependent operations (the solve was latency-bound); each entry still gets its terms in the
    textbook order. ``A`` (p, p), ``Wt``/``Bt`` (p, O) and ``dg`` (p) are scratch.
    """
    lam = ridge * count
    c = 0
    for a in range(p):
        for b in range(a, p):
            A[a, b] = st[c]
            c += 1
    for a in range(p - 1):
        A[a, a] += lam
    for a in range(p):
        dg[a] = A[a, a]
    nt = c
    for a in range(p):
        for o in range(O):
            Wt[a, o] = st[nt + a * O + o]
    for j in range(p):  # U^T U = A: row j is final once the rows above have been subtracted from it
        d = A[j, j]
        if not d > _PIVOT_TOL * abs(dg[j]):
            for i in range(j, p):
                A[j, i] = 0.0
            continue
        ujj = np.sqrt(d)
        A[j, j] = ujj
        for i in range(j + 1, p):
            A[j, i] = A[j, i] / ujj
        for k in range(j + 1, p):
            ujk = A[j, k]
            for i in range(k, p):
                A[k, i] -= ujk * A[j, i]
    for a in range(p):  # forward: U^T w = c
        uaa = A[a, a]
        if uaa == 0.0:
            for o in range(O):
                Wt[a, o] = 0.0
            continue
        for o in range(O):
            Wt[a, o] = Wt[a, o] / uaa
        for k in range(a + 1, p):
            uak = A[a, k]
            for o in range(O):
                Wt[k, o] -= uak * Wt[a, o]
    if lam > 0.0:  # back: U beta = w (needed only for the ridge term)
        for a in range(p - 1, -1, -1):
            uaa = A[a, a]
            for o in range(O):
                Bt[a, o] = Wt[a, o]
            if uaa == 0.0:
                for o in range(O):
                    Bt[a, o] = 0.0
                continue
            for k in range(a + 1, p):
                uak = A[a, k]
                for o in range(O):
                    Bt[a, o] -= uak * Bt[k, o]
            for o in range(O):
                Bt[a, o] = Bt[a, o] / uaa
    expl = 0.0
    for o in range(O):
        for a in range(p):
            if A[a, a] != 0.0:
                expl += Wt[a, o] * Wt[a, o]
        if lam > 0.0:
            for a in range(p - 2, -1, -1):
                if A[a, a] != 0.0:
                    expl += lam * Bt[a, o] * Bt[a, o]
    return expl


@njit
def scan_node(X, Y, ym, beta0, mu, sd, const, reg, feats, lo, span, grids, tpad, goff, thr_gid, keep,
              min_samples_leaf, ridge):
    """Best split per grid among features ``feats`` (Fs) and their sorted thresholds: ``(imp, j, k, n_left, sse)``.

    One pass bins every row in each feature's union grid and adds its moments ``[triu(z z^T), z r^T]`` to
    the bin; a scan over each feature's bins then carries the left child's moments (the right child's are
    the node's total minus them) and, for each threshold ``k`` with ``keep[j, k]`` and both children of at
    least ``min_samples_leaf`` rows, solves both refits. ``thr_gid[j, k]`` is the grid of the ``k``-th
    smallest threshold. Ties go to the earlier feature, then the earlier threshold; neighbouring thresholds
    with no row between them are the same partition and are solved once. Per grid, ``imp`` is ``-inf`` and
    ``j`` is -1 when it had no valid candidate. ``sse``: the node's summed squared residual (as
    :func:`residual_sse`).
    """
    n, O = Y.shape
    Fs = feats.size
    K = thr_gid.shape[1]
    B = K + 1
    p = reg.size + 1
    nt = p * (p + 1) // 2
    Cn = nt + p * O
    S = np.zeros((Fs, B, Cn))
    cnt = np.zeros((Fs, B), dtype=np.int64)
    # moment c of a row is w[ia[c]] * w[ib[c]], w = [z, r]: triu(z z^T) row by row, then z_a r_o
    ia = np.empty(Cn, dtype=np.int64)
    ib = np.empty(Cn, dtype=np.int64)
    c = 0
    for a in range(p):
        for b in range(a, p):
            ia[c] = a
            ib[c] = b
            c += 1
    for a in range(p):
        for o in range(O):
            ia[c] = a
            ib[c] = p + o
            c += 1
    W = np.empty((_BLOCK, p + O))
    bins = np.empty((Fs, _BLOCK), dtype=np.int64)
    qv = np.empty(Cn)
    sse = 0.0
    for s in range(0, n, _BLOCK):
        m = min(_BLOCK, n - s)
        _fill_block(X, Y, s, 1, m, reg, mu, sd, const, ym, beta0, W)
        _bins_block(X, s, 1, m, feats, lo, span, grids, tpad, goff, bins)
        for i in range(m):
            w = W[i]
            for o in range(O):
                sse += w[p + o] * w[p + o]
            for c in range(Cn):
                qv[c] = w[ia[c]] * w[ib[c]]
            for j in range(Fs):
                b = bins[j, i]
                cnt[j, b] += 1
                row = S[j, b]
                for c in range(Cn):
                    row[c] += qv[c]
    ng = grids.size
    best_imp = np.full(ng, -np.inf)
    best_j = np.full(ng, -1, dtype=np.int64)
    best_k = np.full(ng, -1, dtype=np.int64)
    best_nl = np.zeros(ng, dtype=np.int64)
    left = np.empty(Cn)
    tot = np.empty(Cn)
    right = np.empty(Cn)
    A = np.empty((p, p))
    Wt = np.empty((p, O))
    Bt = np.empty((p, O))
    dg = np.empty(p)
    for j in range(Fs):
        tot[:] = 0.0
        for b in range(B):
            for w in range(Cn):
                tot[w] += S[j, b, w]
        left[:] = 0.0
        nl = 0
        last_nl = -1
        last_val = 0.0
        for k in range(K):
            for w in range(Cn):
                left[w] += S[j, k, w]
            nl += cnt[j, k]
            nr = n - nl
            if nl < min_samples_leaf or nr < min_samples_leaf or not keep[j, k]:
                continue
            if nl != last_nl:
                for w in range(Cn):
                    right[w] = tot[w] - left[w]
                last_val = (_explained(left, float(nl), p, O, ridge, A, Wt, Bt, dg)
                            + _explained(right, float(nr), p, O, ridge, A, Wt, Bt, dg))
                last_nl = nl
            g = thr_gid[j, k]
            if last_val > best_imp[g]:
                best_imp[g] = last_val
                best_j[g] = j
                best_k[g] = k
                best_nl[g] = nl
    return best_imp, best_j, best_k, best_nl, sse


@njit
def partition(X, Y, start, end, feature, threshold):
    """Reorder rows ``[start, end)`` of ``X`` and ``Y`` in place, ``x_feature <= threshold`` first; the left count.

    Stable; column by column with one scratch column of the right-going rows.
    """
    n = end - start
    go = np.empty(n, dtype=np.bool_)
    nl = 0
    for i in range(n):
        go[i] = X[start + i, feature] <= threshold
        if go[i]:
            nl += 1
    tmp = np.empty(n - nl)
    for c in range(X.shape[1]):
        _partition_column(X, c, start, go, tmp)
    for c in range(Y.shape[1]):
        _partition_column(Y, c, start, go, tmp)
    return nl


@njit
def _partition_column(A, c, start, go, tmp):
    w = start
    t = 0
    for i in range(go.size):
        v = A[start + i, c]
        if go[i]:
            A[w, c] = v
            w += 1
        else:
            tmp[t] = v
            t += 1
    for i in range(t):
        A[w + i, c] = tmp[i]
