"""Split search for one node from sufficient statistics (the hot loop of the tree builder).

A node's data ``X`` (n, F) and normalised outputs ``Y`` (n, O) are centred and
scaled inside the node (for conditioning) and extended by a constant column to
``Z`` (n, p). The node's own ridge fit gives the residuals ``R = Y - Z beta0``.
A child of a split refits ``R`` on its own rows: its squared error drops by
``expl = c^T beta + beta^T Lambda beta`` with ``(G + Lambda) beta = c``,
``G = Z_c^T Z_c``, ``c = Z_c^T R_c``, so the split's improvement (the node's
SSE minus the children's, Paper D eq. 6) is ``expl_L + expl_R``: a sum of two
non-negative quadratic forms, with no cancellation against ``y^T y`` (the
children's fits equal refits of ``Y``; only the 1e-8 ridge shrinks toward the
parent's coefficients instead of toward zero).

For every candidate split feature the samples are binned by the sorted union
of the threshold grids (eq. 8, one grid of ``T_s`` and one of ``T_psv``
thresholds), the per-sample moments ``[triu(z z^T), z r^T]`` are summed per
bin with one sparse matrix product per chunk of rows, and cumulative sums over
the bins give each left child's ``G`` and ``c`` at every threshold (the right
child's are the node's total minus the left). One batched solve per node then
scores every distinct partition. A search costs one pass over the node's data
plus small p x p solves per threshold, instead of one least-squares refit per
threshold.

**Screening** (``screen``): with more candidate split features than
``screen``, each feature and threshold is first scored by a cheap proxy - the
children refit the residuals on ``[1, x_f]`` only (2 x 2 closed-form fits from
per-bin sums of ``1, x_f, x_f^2, r, x_f r``, on a strided subsample of large
nodes) - and only the ``screen`` best features, at the proxy's best quarter of
each grid's thresholds, get the full evaluation. The full search's Gram work
per node grows with ``F_split x p^2`` (``p`` = regressors + 1) and its solves
with ``F_split x T x p^3``, so this is what makes many features affordable.
``"auto"`` (the builder's default) keeps 4 features up to 12 regressors and 2
beyond; nodes with at most 4 candidates (pendulum; docking under its OFS) get
the exhaustive search. With many regressors the kept thresholds are scored
from the node's rows sorted by the feature: BLAS Gram products of the row
segments between consecutive cut points, no per-bin moment vectors.

float32 moments were tried and not kept: the per-bin sums are not where the
time goes (per-node work and the batched solves are), they gained <= 5 %, and
a near-singular child Gram (a feature almost constant in the child) needs the
float64 cancellation margin.

The loss is the sum over outputs of the children's squared errors, i.e. ``n``
times the mean-over-outputs MSE that Paper C §3.1 uses (all outputs are
normalised by the builder), so ``loss(D_L) + loss(D_R)`` of eq. 6 compares
children of any size fairly.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

__all__ = ["Split", "NodeSearch", "search_node", "fit_node", "auto_screen"]

_CHUNK = 4096
#: rows a node's feature screening looks at (an evenly strided subsample of larger nodes)
_SCREEN_ROWS = 8192
#: largest sorted copy (elements) of a node's design that a screened node's full evaluation keeps at once
_SORTED_DESIGN_MAX = 4_000_000
#: with screening on, the full search of a screened-in feature evaluates only this share of each grid's
#: thresholds (the proxy's best; at least one)
_SCREEN_THRESHOLD_SHARE = 0.25
#: standardised coefficients below this (normalised output per node-std of the
#: feature) are numerical noise of a constant function and are set to zero
COEF_TOL = 1e-9
#: ``screen="auto"``: the full search keeps 4 candidate features while the leaf functions have at most
#: ``_AUTO_MANY_REGRESSORS`` regressors, 2 beyond (its solves grow with the cube of the regressor count). On the
#: docking data (9 features, 300 leaves, 8 seeds) 4 of 9 gives the exhaustive search's held-out MAE
#: (1.745 +- 0.003 % vs 1.746 +- 0.005 %); 3 of 9 lost about 0.015 points (3 seeds), 2 of 9 about 0.03 (1 seed)
_AUTO_MANY_REGRESSORS = 12
#: with p (regressors + 1) above this, a screened node's kept thresholds are scored from sorted row segments
#: (BLAS Gram products) instead of per-bin moments, whose per-row vector has p(p+1)/2 + p O entries
_KEPT_DIRECT_MIN_P = 13


def auto_screen(n_regressors: int) -> int:
    """The ``screen`` that ``"auto"`` means for leaf functions with ``n_regressors`` features."""
    return 4 if n_regressors <= _AUTO_MANY_REGRESSORS else 2


@dataclass(frozen=True)
class Split:
    """The best split found on one threshold grid."""

    improvement: float  # loss(node) - loss(left) - loss(right), in summed squared normalised error
    feature: int
    threshold: float
    n_left: int
    n_right: int


@dataclass
class NodeSearch:
    """A node's own linear fit and its best splits, one per requested grid (None: no valid split)."""

    coef: np.ndarray  # (O, F) in the units of X and the normalised outputs
    intercept: np.ndarray  # (O,)
    sse: float  # summed squared error of the node's own fit (over outputs)
    best: list[Split | None]


def _solve(G: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Batched ``G beta = C``; falls back to the pseudo-inverse if a system is singular (ridge = 0)."""
    try:
        return np.linalg.solve(G, C)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(G) @ C


def _chunks(n: int) -> Iterator[tuple[int, int]]:
    for s in range(0, n, _CHUNK):
        yield s, min(n, s + _CHUNK)


class _Design:
    """The node's standardised design ``Z = [(X[:, reg] - mu) / sd, 1]``, produced chunk by chunk.

    No (n, p) copy of the node's data is kept: each chunk of rows is
    standardised when it is needed (the node's rows are a view of the
    builder's arrays).
    """

    def __init__(self, X: np.ndarray, reg: np.ndarray) -> None:
        self.X = X
        self.reg = reg
        self.all_reg = reg.size == X.shape[1] and bool(np.all(reg == np.arange(X.shape[1])))
        n = X.shape[0]
        mu = X.mean(axis=0)[reg]
        ss = np.zeros(reg.size)
        for s, e in _chunks(n):
            d = self.cols(s, e) - mu
            ss += np.einsum("nq,nq->q", d, d)
        sd = np.sqrt(ss / n)
        const = sd <= 1e-12 * np.maximum(1.0, np.abs(mu))
        self.mu, self.sd, self.const = mu, np.where(const, 1.0, sd), const
        self.any_const = bool(const.any())
        self.p = reg.size + 1
        self._last: tuple[tuple[int, int], np.ndarray] | None = None

    def cols(self, s: int, e: int) -> np.ndarray:
        return self.X[s:e] if self.all_reg else self.X[s:e, self.reg]

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """``Z[idx]`` (len(idx), p) float64 for arbitrary row indices."""
        Xr = self.X[idx] if self.all_reg else self.X[idx][:, self.reg]
        Z = np.empty((len(idx), self.p))
        np.subtract(Xr, self.mu, out=Z[:, :-1])
        Z[:, :-1] /= self.sd
        if self.any_const:
            Z[:, :-1][:, self.const] = 0.0
        Z[:, -1] = 1.0
        return Z

    def chunk(self, s: int, e: int) -> np.ndarray:
        """``Z[s:e]`` (m, p) float64; a node of one chunk (most nodes) computes it once for all its passes."""
        if self._last is not None and self._last[0] == (s, e):
            return self._last[1]
        Z = self._make(s, e)
        self._last = ((s, e), Z) if e - s == self.X.shape[0] else None
        return Z

    def _make(self, s: int, e: int) -> np.ndarray:
        Z = np.empty((e - s, self.p))
        np.subtract(self.cols(s, e), self.mu, out=Z[:, :-1])
        Z[:, :-1] /= self.sd
        if self.any_const:
            Z[:, :-1][:, self.const] = 0.0  # constant inside the node: no information, coefficient stays 0
        Z[:, -1] = 1.0
        return Z


def _ridge_diag(p: int, ridge: float, n: np.ndarray) -> np.ndarray:
    """Ridge penalty per candidate on the feature part (not the intercept): ``ridge * n``."""
    lam = np.zeros(n.shape + (p,))
    lam[..., :-1] = ridge * n[..., None]
    return lam


def _explained(G: np.ndarray, C: np.ndarray, counts: np.ndarray, ridge: float) -> np.ndarray:
    """Drop in squared error when each system ``(G (V, p, p), C (V, p, O))`` refits its residuals.

    ``c^T beta + beta^T Lambda beta`` with ``(G + Lambda) beta = c``: one batched LAPACK solve (a batched
    Cholesky with substitutions vectorised over the batch was measured slower, 0.4-3x).
    """
    p = G.shape[-1]
    lam = _ridge_diag(p, ridge, counts)
    idx = np.arange(p)
    G = G.copy()
    G[:, idx, idx] += lam
    beta = _solve(G, C)
    return np.einsum("vpo,vpo->v", C, beta) + np.einsum("vp,vpo->v", lam, beta * beta)


def _to_raw(beta: np.ndarray, mu: np.ndarray, sd: np.ndarray, ym: np.ndarray, reg: np.ndarray,
            n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """Standardised-node coefficients ``beta`` (p, O) -> raw (O, F) coefficients and (O,) intercepts."""
    b = beta[:-1].copy()
    b[np.abs(b) < COEF_TOL] = 0.0
    w = b / sd[:, None]  # (q, O)
    coef = np.zeros((beta.shape[1], n_features))
    coef[:, reg] = w.T
    intercept = ym + beta[-1] - mu @ w
    return coef, intercept


def fit_node(X: np.ndarray, Y: np.ndarray, reg: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Ridge least-squares fit of one node: ``(coef (O, F), intercept (O,), sse)``."""
    res = search_node(X, Y, reg, np.zeros(0, dtype=np.int64), [], 1, ridge, None)
    return res.coef, res.intercept, res.sse


class _Grid:
    """The union threshold grid of the candidate features and the exact binning of samples into it.

    Bin ``b`` of feature ``j`` holds ``thr[j, b-1] < x <= thr[j, b]`` (the
    number of thresholds below ``x``). Per grid, with ``|r| < 1/2`` only
    thresholds ``m`` and ``m + 1`` (``m`` = floor of the grid coordinate) can
    lie on either side of ``x``, so two exact comparisons replace a binary
    search; all features of a block of rows are binned in one set of array
    operations.
    """

    def __init__(self, lo: np.ndarray, span: np.ndarray, grids: list[int], per_grid: list[np.ndarray]) -> None:
        self.lo, self.span, self.grids = lo, span, grids
        # per grid: flattened (Fa, N + 2) thresholds (padded with +inf) and each feature's row offset
        self.flat = [t.ravel() for t in per_grid]
        self.base = [np.arange(lo.size, dtype=np.int64) * (N + 2) for N in grids]

    def bins(self, x: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Bins (m, len(cols)) int32 of ``x`` (m, len(cols)) for the candidate features ``cols``."""
        out = np.zeros(x.shape, dtype=np.int32)
        u = (x - self.lo[cols]) / self.span[cols]
        for N, flat, base in zip(self.grids, self.flat, self.base):
            m = np.minimum((u * N).astype(np.int64), N)
            out += m.astype(np.int32)
            m += base[cols]
            out += x > flat[m]
            m += 1
            out += x > flat[m]
        return out


def _screen_scores(X: np.ndarray, R: np.ndarray, feats: np.ndarray, grid: _Grid, B: int, K: int,
                   min_samples_leaf: int) -> np.ndarray:
    """Proxy score (Fa, K) per candidate feature and threshold: ``expl_L + expl_R`` when the children refit ``R`` on ``[1, u]``.

    ``u = (x_f - lo) / span`` in [0, 1]. Large nodes are scored on an evenly
    strided subsample of ``_SCREEN_ROWS`` rows (the scores only rank the
    features; ``min_samples_leaf`` is scaled with the sample). Per (feature,
    bin) sums of ``1, u, u^2`` times ``[1, r]`` come from one sparse product
    (three one-hot matrices with weights ``1, u, u^2``); cumulative sums give
    both children at every threshold and the 2 x 2 fits are closed form.
    """
    import scipy.sparse as sp

    n, O = R.shape
    Fa = feats.size
    step = max(1, -(-n // _SCREEN_ROWS))
    cols = np.arange(Fa)
    x = X[::step, feats]
    Rs = R[::step]
    m = x.shape[0]
    M_eff = min_samples_leaf * m / n
    rows = grid.bins(x, cols)
    rows += (cols * B).astype(np.int32)[None, :]
    u = (x - grid.lo) / grid.span
    idx = np.concatenate([rows, rows + Fa * B, rows + 2 * Fa * B], axis=1).ravel()
    data = np.concatenate([np.ones((m, Fa)), u, u * u], axis=1).ravel()
    Mx = sp.csc_matrix((data, idx, np.arange(0, m * 3 * Fa + 1, 3 * Fa)), shape=(3 * Fa * B, m))
    W = np.empty((m, 1 + O))
    W[:, 0] = 1.0
    W[:, 1:] = Rs
    acc = (Mx @ W).reshape(3, Fa, B, 1 + O)
    cs = np.cumsum(acc, axis=2)
    left = cs[:, :, :K]
    right = cs[:, :, K:K + 1] - left

    def expl(st: np.ndarray) -> np.ndarray:
        n_ = st[0, ..., 0]
        su, suu = st[1, ..., 0], st[2, ..., 0]
        sr, sur = st[0, ..., 1:], st[1, ..., 1:]
        rr = np.einsum("fko,fko->fk", sr, sr)
        ru = np.einsum("fko,fko->fk", sr, sur)
        uu = np.einsum("fko,fko->fk", sur, sur)
        det = n_ * suu - su * su
        ok = det > 1e-12 * np.maximum(n_ * suu, 1e-300)
        two = (suu * rr - 2 * su * ru + n_ * uu) / np.where(ok, det, 1.0)
        return np.where(ok, two, rr / np.maximum(n_, 1.0))

    valid = (left[0, ..., 0] >= M_eff) & (right[0, ..., 0] >= M_eff)
    return np.where(valid, expl(left) + expl(right), -np.inf)


def search_node(X: np.ndarray, Y: np.ndarray, reg: np.ndarray, split_features: np.ndarray,
                grids: list[int], min_samples_leaf: int, ridge: float, rng: np.random.Generator | None,
                jitter: float = 0.0, screen: int | str | None = None) -> NodeSearch:
    """Fit the node and find its best split on each threshold grid in ``grids``.

    ``reg``: feature indices used in the linear functions; ``split_features``:
    features allowed in the split (OFS minus excluded); ``grids``: grid sizes
    ``N`` of eq. 8 (thresholds ``t_n = min + (n + r)(max - min)/N``,
    ``n = 0..N``, ``r ~ U(-jitter, jitter)`` per threshold); ``screen``: at
    most this many features (the proxy's best) get the full search (None:
    all; ``"auto"``: :func:`auto_screen` of the regressor count). The
    thresholds drawn from ``rng`` do not depend on ``screen``.
    """
    import scipy.sparse as sp  # here: importing the plugin (xaiframe plugins) does not load scipy

    reg = np.asarray(reg, dtype=np.int64)
    if screen == "auto":
        screen = auto_screen(reg.size)
    n, F = X.shape
    O = Y.shape[1]
    D = _Design(X, reg)
    p = D.p
    ym = Y.mean(axis=0)

    # the node's own fit
    G0 = np.zeros((p, p))
    C0 = np.zeros((p, O))
    yy = 0.0
    for s, e in _chunks(n):
        Z = D.chunk(s, e)
        Yc = Y[s:e] - ym
        G0 += Z.T @ Z
        C0 += Z.T @ Yc
        yy += float(np.einsum("no,no->", Yc, Yc))
    lam0 = _ridge_diag(p, ridge, np.array(float(n)))
    beta0 = _solve(G0 + np.diag(lam0), C0)
    sse0 = max(yy - float(np.sum(C0 * beta0)) - float(np.sum(lam0[:, None] * beta0 * beta0)), 0.0)
    coef, intercept = _to_raw(beta0, D.mu, D.sd, ym, reg, F)

    feats = np.asarray(split_features, dtype=np.int64)
    if not grids or feats.size == 0 or n < 2 * min_samples_leaf:
        return NodeSearch(coef, intercept, sse0, [None] * len(grids))

    # threshold grids per feature (eq. 8): t_n = lo + (n + r_n)(hi - lo)/N, n = 0..N, per grid
    lo = X.min(axis=0)[feats]
    hi = X.max(axis=0)[feats]
    usable = hi > lo
    feats, lo, hi = feats[usable], lo[usable], hi[usable]
    if feats.size == 0:
        return NodeSearch(coef, intercept, sse0, [None] * len(grids))
    Fa = feats.size
    span = hi - lo
    per_grid = []
    for N in grids:
        pos = np.arange(N + 1, dtype=np.float64)[None, :]
        if jitter > 0 and rng is not None:
            pos = pos + rng.uniform(-jitter, jitter, size=(Fa, N + 1))
        t = lo[:, None] + pos * (span / N)[:, None]
        # padded with +inf so that index N + 1 is always safe in the binning
        per_grid.append(np.concatenate([t, np.full((Fa, 1), np.inf)], axis=1))
    thr = np.concatenate([t[:, :-1] for t in per_grid], axis=1)
    gid = np.concatenate([np.full(N + 1, g) for g, N in enumerate(grids)])
    order = np.argsort(thr, axis=1, kind="stable")
    thr = np.take_along_axis(thr, order, axis=1)
    gid = gid[order]  # (Fa, K)
    K = thr.shape[1]
    B = K + 1

    # residuals of the node's fit, kept only as (n, O)
    R = np.empty((n, O))
    for s, e in _chunks(n):
        R[s:e] = (Y[s:e] - ym) - D.chunk(s, e) @ beta0

    grid = _Grid(lo, span, grids, per_grid)
    sel = np.arange(Fa)
    proxy = None
    if screen is not None and Fa > screen:
        proxy = _screen_scores(X, R, feats, grid, B, K, min_samples_leaf)
        sel = np.sort(np.argsort(-proxy.max(axis=1), kind="stable")[:screen])
        proxy = proxy[sel]
    Fs = sel.size
    sel_feats = feats[sel]

    if proxy is not None:
        # only the proxy's best thresholds per feature and grid get the full evaluation
        keep = np.zeros(proxy.shape, dtype=bool)
        for g, N in enumerate(grids):
            pg = np.where(gid[sel] == g, proxy, -np.inf)
            top = np.argsort(-pg, axis=1, kind="stable")[:, :max(1, int(np.ceil(_SCREEN_THRESHOLD_SHARE * (N + 1))))]
            np.put_along_axis(keep, top, True, axis=1)
        if p > _KEPT_DIRECT_MIN_P:
            best = _search_kept(X, R, D, G0, feats, sel, thr, gid, keep, len(grids), min_samples_leaf, ridge)
            return NodeSearch(coef, intercept, sse0, best)

    # per-bin moments of the selected features, chunked: S[j*B + b] = sum over the bin of [triu(z z^T), z r^T]
    nt = p * (p + 1) // 2
    Cn = nt + p * O
    iu0, iu1 = np.triu_indices(p)
    S = np.zeros((Fs * B, Cn))
    offs = (np.arange(Fs, dtype=np.int32) * B)[None, :]
    ones = np.ones(_CHUNK * Fs)
    for s, e in _chunks(n):
        m = e - s
        Z = D.chunk(s, e)
        rows = grid.bins(X[s:e, sel_feats], sel)
        rows += offs
        ZT = Z.T.copy()  # (p, m), rows contiguous
        Qc = np.empty((m, Cn)).T  # (Cn, m) view of a row-major (m, Cn) block
        c = 0
        for a in range(p):
            np.multiply(ZT[a], ZT[a:], out=Qc[c:c + p - a])
            c += p - a
        np.multiply(ZT[:, None, :], R[s:e].T[None, :, :], out=Qc[nt:].reshape(p, O, m))
        Q = Qc.T
        M = sp.csc_matrix((ones[:m * Fs], rows.ravel(), np.arange(0, m * Fs + 1, Fs)), shape=(Fs * B, m))
        S += M @ Q
    S = S.reshape(Fs, B, Cn)
    cs = np.cumsum(S, axis=1)
    left = cs[:, :K]  # x <= thr[k]
    right = cs[:, K:K + 1] - left  # x > thr[k]: the node's total minus the left
    count_col = nt - 1  # triu entry (p-1, p-1): sum of 1*1
    nL = np.rint(left[..., count_col]).astype(np.int64)
    nR = n - nL
    valid = (nL >= min_samples_leaf) & (nR >= min_samples_leaf)
    if proxy is not None:
        valid &= keep
    best: list[Split | None] = [None] * len(grids)
    if not valid.any():
        return NodeSearch(coef, intercept, sse0, best)
    # neighbouring thresholds with no sample between them give the same children: solve each
    # distinct partition once (its representative is the first threshold of the run)
    same = np.zeros_like(valid)
    same[:, 1:] = nL[:, 1:] == nL[:, :-1]
    k_idx = np.broadcast_to(np.arange(K), (Fs, K))
    rep = np.maximum.accumulate(np.where(same, 0, k_idx), axis=1)
    fj, kk = np.nonzero(valid)
    key = fj * K + rep[fj, kk]
    uniq, inverse = np.unique(key, return_inverse=True)
    uj, uk = uniq // K, uniq % K

    stats = np.concatenate([left[uj, uk], right[uj, uk]])  # (2U, Cn)
    counts = np.concatenate([nL[uj, uk], nR[uj, uk]]).astype(np.float64)
    V2 = stats.shape[0]
    full = np.empty((p, p), dtype=np.int64)  # triu column of every (a, b)
    full[iu0, iu1] = np.arange(nt)
    full[iu1, iu0] = np.arange(nt)
    G = stats[:, full.ravel()].reshape(V2, p, p)
    Cxy = stats[:, nt:].reshape(V2, p, O)
    expl = _explained(G, Cxy, counts, ridge)
    U = uniq.size
    improvement = (expl[:U] + expl[U:])[inverse.ravel()]
    g_of = gid[sel[fj], kk]
    for g in range(len(grids)):
        cand = np.flatnonzero(g_of == g)
        if cand.size == 0:
            continue
        i = cand[int(np.argmax(improvement[cand]))]
        j, k = sel[fj[i]], kk[i]
        best[g] = Split(float(improvement[i]), int(feats[j]), float(thr[j, k]), int(nL[fj[i], k]),
                        int(nR[fj[i], k]))
    return NodeSearch(coef, intercept, sse0, best)


def _search_kept(X: np.ndarray, R: np.ndarray, D: _Design, G0: np.ndarray, feats: np.ndarray, sel: np.ndarray,
                 thr: np.ndarray, gid: np.ndarray, keep: np.ndarray, n_grids: int, min_samples_leaf: int,
                 ridge: float) -> list[Split | None]:
    """The full evaluation of a screened node: only the kept thresholds ``keep`` (Fs, K) of the features ``sel``.

    With a few dozen candidates per feature, per-bin moments over the whole
    grid are wasted work: the rows are sorted by the feature once, and the
    Gram matrices and cross moments of the row segments between consecutive
    candidate cut points come from BLAS products of the standardised
    segments; their running sums are each candidate's left child, the node's
    totals minus them its right child. Same candidates and same scores as the
    binned search restricted to them.
    """
    n, O = R.shape
    p = D.p
    best_imp = [-np.inf] * n_grids
    best: list[Split | None] = [None] * n_grids
    for jj, j in enumerate(sel):
        ks = np.flatnonzero(keep[jj])
        if ks.size == 0:
            continue
        x = X[:, feats[j]]
        order = np.argsort(x, kind="stable")
        cut = np.searchsorted(x[order], thr[j, ks], side="right")  # n_left of each candidate (x <= t)
        ok = (cut >= min_samples_leaf) & (n - cut >= min_samples_leaf)
        ks, cut = ks[ok], cut[ok]
        if ks.size == 0:
            continue
        ucut, inverse = np.unique(cut, return_inverse=True)
        G = np.empty((2 * ucut.size, p, p))
        C = np.empty((2 * ucut.size, p, O))
        g_acc = np.zeros((p, p))
        c_acc = np.zeros((p, O))
        # the sorted design at once when it is small, else gathered segment by segment (bounded memory)
        whole = n * p <= _SORTED_DESIGN_MAX
        Zs, Rs = (D.rows(order), R[order]) if whole else (None, None)
        bounds = np.append(ucut, n)
        start = 0
        for u, stop in enumerate(bounds):
            if whole:
                Z, Rz = Zs[start:stop], Rs[start:stop]
            else:
                rows = order[start:stop]
                Z, Rz = D.rows(rows), R[rows]
            g_acc += Z.T @ Z
            c_acc += Z.T @ Rz
            if u < ucut.size:
                G[u], C[u] = g_acc, c_acc
            start = stop
        c_tot = c_acc
        U = ucut.size
        G[U:] = G0 - G[:U]
        C[U:] = c_tot - C[:U]
        counts = np.concatenate([ucut, n - ucut]).astype(np.float64)
        expl = _explained(G, C, counts, ridge)
        improvement = (expl[:U] + expl[U:])[inverse]
        g_of = gid[j, ks]
        for g in range(n_grids):
            cand = np.flatnonzero(g_of == g)
            if cand.size == 0:
                continue
            i = cand[int(np.argmax(improvement[cand]))]
            if improvement[i] > best_imp[g]:  # ties: the earlier feature, as in the binned search
                best_imp[g] = improvement[i]
                best[g] = Split(float(improvement[i]), int(feats[j]), float(thr[j, ks[i]]), int(cut[i]),
                                int(n - cut[i]))
    return best
