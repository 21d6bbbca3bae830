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
bin, and a scan over the bins carries each left child's ``G`` and ``c`` (the
right child's are the node's total minus the left); each distinct partition's
two ``p x p`` refits are solved (Cholesky) as the scan reaches it. A search
costs one pass over the node's data plus small solves per threshold, instead
of one least-squares refit per threshold. The passes over the rows, the scan
and the solves are compiled loops (``split_kernels``, numba): NumPy spent the
time in per-call overhead on a few hundred nodes' small arrays, not in
arithmetic (docking, 300 leaves: ~2.5x faster, the same tree). The node's
own SSE is summed from its residuals (``yy - c^T beta`` cancels to rounding
noise when the node's linear function fits).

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

float32 moments were tried and not kept (<= 5 % faster in the NumPy search):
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

    def __init__(self, X: np.ndarray, reg: np.ndarray, mu: np.ndarray, sd: np.ndarray, const: np.ndarray) -> None:
        self.X = X
        self.reg = reg
        self.all_reg = reg.size == X.shape[1] and bool(np.all(reg == np.arange(X.shape[1])))
        self.mu, self.sd, self.const = mu, sd, const  # from split_kernels.node_stats (sd is 1 where const)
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
    thresholds drawn from ``rng`` do not depend on ``screen``. The passes
    over the rows are compiled kernels (``split_kernels``; the first search
    in a fresh environment compiles them, about a second each, cached on disk).
    """
    from . import split_kernels as sk  # lazy: numba, at the first tree pass, not at 'xaiframe --help'

    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    reg = np.asarray(reg, dtype=np.int64)
    if screen == "auto":
        screen = auto_screen(reg.size)
    n, F = X.shape
    feats = np.asarray(split_features, dtype=np.int64)
    mu, sd, const, ym, G0, C0, lo, hi = sk.node_stats(X, Y, reg, feats)
    p = reg.size + 1

    # the node's own fit
    lam0 = _ridge_diag(p, ridge, np.array(float(n)))
    beta0 = _solve(G0 + np.diag(lam0), C0)
    coef, intercept = _to_raw(beta0, mu, sd, ym, reg, F)

    def own_sse() -> float:  # the split scan sums the residuals' squares itself; other nodes need this pass
        return float(sk.residual_sse(X, Y, reg, mu, sd, const, ym, beta0))

    if not grids or feats.size == 0 or n < 2 * min_samples_leaf:
        return NodeSearch(coef, intercept, own_sse(), [None] * len(grids))

    # threshold grids per feature (eq. 8): t_n = lo + (n + r_n)(hi - lo)/N, n = 0..N, per grid
    usable = hi > lo
    feats, lo, hi = feats[usable], lo[usable], hi[usable]
    if feats.size == 0:
        return NodeSearch(coef, intercept, own_sse(), [None] * len(grids))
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
    grid_n = np.asarray(grids, dtype=np.int64)
    tpad = np.ascontiguousarray(np.concatenate(per_grid, axis=1))  # (Fa, sum(N + 2)): grid g from goff[g]
    goff = np.concatenate([[0], np.cumsum(grid_n + 2)[:-1]]).astype(np.int64)
    thr = np.concatenate([t[:, :-1] for t in per_grid], axis=1)
    gid = np.concatenate([np.full(N + 1, g) for g, N in enumerate(grids)])
    order = np.argsort(thr, axis=1, kind="stable")
    rows = np.arange(Fa)[:, None]
    thr = thr[rows, order]
    gid = gid[order]  # (Fa, K)
    K = thr.shape[1]

    sel = np.arange(Fa)
    keep = np.ones((Fa, K), dtype=np.bool_)
    if screen is not None and Fa > screen:
        step = max(1, -(-n // _SCREEN_ROWS))
        proxy = sk.screen_scores(X, Y, ym, beta0, mu, sd, const, reg, feats, lo, span, grid_n, tpad, goff, K,
                                 step, min_samples_leaf)
        sel = np.sort(np.argsort(-proxy.max(axis=1), kind="stable")[:screen])
        proxy = proxy[sel]
        # only the proxy's best thresholds per feature and grid get the full evaluation
        keep = np.zeros(proxy.shape, dtype=bool)
        gsel = gid[sel]
        for g, N in enumerate(grids):
            pg = np.where(gsel == g, proxy, -np.inf)
            top = np.argsort(-pg, axis=1, kind="stable")[:, :max(1, int(np.ceil(_SCREEN_THRESHOLD_SHARE * (N + 1))))]
            keep[rows[:sel.size], top] = True
        if p > _KEPT_DIRECT_MIN_P:
            D = _Design(X, reg, mu, sd, const)
            R = np.empty((n, Y.shape[1]))
            for s, e in _chunks(n):
                R[s:e] = (Y[s:e] - ym) - D.chunk(s, e) @ beta0
            best = _search_kept(X, R, D, G0, feats, sel, thr, gid, keep, len(grids), min_samples_leaf, ridge)
            return NodeSearch(coef, intercept, float(np.einsum("no,no->", R, R)), best)

    imp, bj, bk, bnl, sse0 = sk.scan_node(X, Y, ym, beta0, mu, sd, const, reg, feats[sel], lo[sel], span[sel], grid_n,
                                    np.ascontiguousarray(tpad[sel]), goff, np.ascontiguousarray(gid[sel]),
                                    np.ascontiguousarray(keep), int(min_samples_leaf), float(ridge))
    best: list[Split | None] = [None] * len(grids)
    for g in range(len(grids)):
        if bj[g] >= 0:
            j, k = sel[bj[g]], int(bk[g])
            best[g] = Split(float(imp[g]), int(feats[j]), float(thr[j, k]), int(bnl[g]), int(n - bnl[g]))
    return NodeSearch(coef, intercept, float(sse0), best)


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
