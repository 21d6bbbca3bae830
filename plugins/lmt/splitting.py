"""Split search for one node from sufficient statistics (the hot loop of the tree builder).

A node's data ``X`` (n, F) and normalised outputs ``Y`` (n, O) are centred and
scaled inside the node (for conditioning), extended by a constant column to
``Z`` (n, p) and turned into per-sample moments ``q_i = [triu(z_i z_i^T),
z_i y_i^T]``. For every candidate split feature the samples are binned by the
sorted union of the threshold grids (Paper D eq. 8, one grid of ``T_s`` and
one of ``T_psv`` thresholds), the moments are summed per bin with one sparse
matrix product (chunked so the moments stay in cache), and cumulative sums
over the bins give each child's Gram matrix ``Z^T Z`` and cross moments
``Z^T Y`` at every threshold. One batched solve per node then gives every
candidate's ridge least-squares fit and its squared error:
``SSE = y^T y - c^T beta - beta^T Lambda beta`` with ``(G + Lambda) beta = c``.
So a search costs one pass over the node's data plus small p x p solves per
threshold, instead of one least-squares refit per threshold.

The loss is the sum over outputs of the children's squared errors, i.e.
``n`` times the mean-over-outputs MSE that Paper C §3.1 uses (all outputs are
normalised by the builder), so ``loss(D_L) + loss(D_R)`` of eq. 6 compares
children of any size fairly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Split", "NodeSearch", "search_node", "fit_node"]

_CHUNK = 4096
#: standardised coefficients below this (normalised output per node-std of the
#: feature) are numerical noise of a constant function and are set to zero
COEF_TOL = 1e-9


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


def _standardise(X: np.ndarray, reg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Xr = X[:, reg]
    mu = Xr.mean(axis=0)
    sd = Xr.std(axis=0)
    const = sd <= 1e-12 * np.maximum(1.0, np.abs(mu))
    sd = np.where(const, 1.0, sd)
    Zs = (Xr - mu) / sd
    if const.any():
        Zs[:, const] = 0.0  # constant inside the node: no information, coefficient stays 0
    return Zs, mu, sd


def _ridge_diag(p: int, ridge: float, n: np.ndarray) -> np.ndarray:
    """Ridge penalty per candidate on the feature part (not the intercept): ``ridge * n``."""
    lam = np.zeros(n.shape + (p,))
    lam[..., :-1] = ridge * n[..., None]
    return lam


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


def search_node(X: np.ndarray, Y: np.ndarray, reg: np.ndarray, split_features: np.ndarray,
                grids: list[int], min_samples_leaf: int, ridge: float, rng: np.random.Generator | None,
                jitter: float = 0.0) -> NodeSearch:
    """Fit the node and find its best split on each threshold grid in ``grids``.

    ``reg``: feature indices used in the linear functions; ``split_features``:
    features allowed in the split (OFS minus excluded); ``grids``: grid sizes
    ``N`` of eq. 8 (thresholds ``t_n = min + (n + r)(max - min)/N``,
    ``n = 0..N``, ``r ~ U(-jitter, jitter)`` per threshold).
    """
    import scipy.sparse as sp  # here: importing the plugin (xaiframe plugins) does not load scipy

    n, F = X.shape
    O = Y.shape[1]
    Zs, mu, sd = _standardise(X, reg)
    q = Zs.shape[1]
    p = q + 1
    ym = Y.mean(axis=0)
    Yc = Y - ym
    yy = float(np.einsum("no,no->", Yc, Yc))

    # the node's own fit
    Z = np.empty((n, p))
    Z[:, :q] = Zs
    Z[:, q] = 1.0
    G0 = Z.T @ Z
    C0 = Z.T @ Yc
    lam0 = _ridge_diag(p, ridge, np.array(float(n)))
    beta0 = _solve(G0 + np.diag(lam0), C0)
    sse0 = yy - float(np.sum(C0 * beta0)) - float(np.sum(lam0[:, None] * beta0 * beta0))
    sse0 = max(sse0, 0.0)
    coef, intercept = _to_raw(beta0, mu, sd, ym, reg, F)

    feats = np.asarray(split_features, dtype=np.int64)
    if not grids or feats.size == 0 or n < 2 * min_samples_leaf:
        return NodeSearch(coef, intercept, sse0, [None] * len(grids))

    # threshold grids per feature (eq. 8): t_n = lo + (n + r_n)(hi - lo)/N, n = 0..N, per grid
    lo = X[:, feats].min(axis=0)
    hi = X[:, feats].max(axis=0)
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
        # padded with +inf so that index N + 1 is always safe in the binning below
        per_grid.append(np.concatenate([t, np.full((Fa, 1), np.inf)], axis=1))
    thr = np.concatenate([t[:, :-1] for t in per_grid], axis=1)
    gid = np.concatenate([np.full(N + 1, g) for g, N in enumerate(grids)])
    order = np.argsort(thr, axis=1, kind="stable")
    thr = np.take_along_axis(thr, order, axis=1)
    gid = gid[order]  # (Fa, K)
    K = thr.shape[1]
    B = K + 1

    # bin of every sample per feature = number of (union) thresholds below it, so bin b of
    # feature j holds thr[j, b-1] < x <= thr[j, b]. Per grid, with |r| < 1/2 only thresholds
    # m and m + 1 (m = floor of the grid coordinate) can lie on either side of x, so two
    # exact comparisons replace a binary search. Stored (n, Fa): each chunk's rows are contiguous.
    rows = np.empty((n, Fa), dtype=np.int64)
    for j, f in enumerate(feats):
        x = X[:, f]
        cnt = np.full(n, j * B, dtype=np.int64)
        for N, t in zip(grids, per_grid):
            m = np.minimum(((x - lo[j]) * (N / span[j])).astype(np.int64), N)
            tj = t[j]
            cnt += m
            cnt += x > tj[m]
            cnt += x > tj[m + 1]
        rows[:, j] = cnt

    # per-bin moments, chunked: S[j*B + b] = sum over the bin of [triu(z z^T), z y^T];
    # the binning matrix is built column-per-sample (CSC), so no sorting is needed
    nt = p * (p + 1) // 2
    Cn = nt + p * O
    S = np.zeros((Fa * B, Cn))
    ZT = Z.T.copy()
    YT = Yc.T.copy()
    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        m = e - s
        zc = ZT[:, s:e]
        Qc = np.empty((m, Cn)).T  # (Cn, m) view of a row-major (m, Cn) block
        c = 0
        for a in range(p):
            np.multiply(zc[a], zc[a:], out=Qc[c:c + p - a])
            c += p - a
        np.multiply(zc[:, None, :], YT[None, :, s:e], out=Qc[nt:].reshape(p, O, m))
        M = sp.csc_matrix((np.ones(m * Fa), rows[s:e].ravel(), np.arange(0, m * Fa + 1, Fa)),
                          shape=(Fa * B, m))
        S += M @ Qc.T
    S = S.reshape(Fa, B, Cn)
    left = np.cumsum(S, axis=1)[:, :K]  # x <= thr[k]
    right = np.cumsum(S[:, ::-1], axis=1)[:, ::-1][:, 1:]  # x > thr[k]
    iu0, iu1 = np.triu_indices(p)
    count_col = nt - 1  # triu entry (p-1, p-1): sum of 1*1
    nL = np.rint(left[..., count_col]).astype(np.int64)
    nR = np.rint(right[..., count_col]).astype(np.int64)
    valid = (nL >= min_samples_leaf) & (nR >= min_samples_leaf)
    # neighbouring thresholds with no sample between them give the same children: solve each
    # distinct partition once (its representative is the first threshold of the run)
    same = np.zeros_like(valid)
    same[:, 1:] = nL[:, 1:] == nL[:, :-1]
    k_idx = np.broadcast_to(np.arange(K), (Fa, K))
    rep = np.maximum.accumulate(np.where(same, 0, k_idx), axis=1)  # (Fa, K) representative of each k
    fj, kk = np.nonzero(valid)
    best: list[Split | None] = [None] * len(grids)
    if fj.size == 0:
        return NodeSearch(coef, intercept, sse0, best)
    key = fj * K + rep[fj, kk]
    uniq, inverse = np.unique(key, return_inverse=True)
    uj, uk = uniq // K, uniq % K

    stats = np.concatenate([left[uj, uk], right[uj, uk]])  # (2U, Cn)
    counts = np.concatenate([nL[uj, uk], nR[uj, uk]]).astype(np.float64)
    V2 = stats.shape[0]
    G = np.empty((V2, p, p))
    G[:, iu0, iu1] = stats[:, :nt]
    G[:, iu1, iu0] = stats[:, :nt]
    Cxy = stats[:, nt:].reshape(V2, p, O)
    lam = _ridge_diag(p, ridge, counts)
    idx = np.arange(p)
    G[:, idx, idx] += lam
    beta = _solve(G, Cxy)
    expl = np.einsum("vpo,vpo->v", Cxy, beta) + np.einsum("vp,vpo->v", lam, beta * beta)
    U = uniq.size
    improvement = (sse0 - (yy - expl[:U] - expl[U:]))[inverse.ravel()]
    g_of = gid[fj, kk]
    for g in range(len(grids)):
        sel = np.flatnonzero(g_of == g)
        if sel.size == 0:
            continue
        i = sel[int(np.argmax(improvement[sel]))]
        j, k = fj[i], kk[i]
        best[g] = Split(float(improvement[i]), int(feats[j]), float(thr[j, k]), int(nL[j, k]), int(nR[j, k]))
    return NodeSearch(coef, intercept, sse0, best)
