"""The compiled split kernels (``xaiframe_lmt.split_kernels``) against plain NumPy references.

The references compute the same quantities the obvious way - the node's statistics from its standardised
design, every candidate threshold's children refitted from their own rows (``np.linalg.solve`` /
``lstsq``), bins by ``searchsorted`` - and are swapped in for the kernels to build whole trees, which must
come out split for split the same.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from xaiframe_lmt import split_kernels as sk
from xaiframe_lmt.splitting import search_node
from xaiframe_lmt.tree import LinearModelTree


# ---------------------------------------------------------------------------------------------- references
def _design(X, reg, mu, sd, const):
    Z = (X[:, reg] - mu) / sd
    Z[:, const] = 0.0
    return np.column_stack([Z, np.ones(len(X))])


def _union(tpad, goff, grids, j):
    """Feature ``j``'s thresholds of all grids, sorted (the kernels' padded per-grid layout undone)."""
    return np.sort(np.concatenate([tpad[j, o:o + N + 1] for o, N in zip(goff, grids)]))


def ref_node_stats(X, Y, reg, feats):
    Xr = X[:, reg]
    mu = Xr.mean(axis=0)
    sd = Xr.std(axis=0)
    const = sd <= 1e-12 * np.maximum(1.0, np.abs(mu))
    sd = np.where(const, 1.0, sd)
    Z = _design(X, reg, mu, sd, const)
    ym = Y.mean(axis=0)
    return (mu, sd, const, ym, Z.T @ Z, Z.T @ (Y - ym), X[:, feats].min(axis=0), X[:, feats].max(axis=0))


def ref_screen_scores(X, Y, ym, beta0, mu, sd, const, reg, feats, lo, span, grids, tpad, goff, K, step, M):
    Xs, Ys = X[::step], Y[::step]
    R = (Ys - ym) - _design(Xs, reg, mu, sd, const) @ beta0
    m_eff = M * len(Xs) / len(X)
    out = np.full((feats.size, K), -np.inf)
    for j, f in enumerate(feats):
        u = (Xs[:, f] - lo[j]) / span[j]
        for k, t in enumerate(_union(tpad, goff, grids, j)):
            go = Xs[:, f] <= t
            if go.sum() < m_eff or (~go).sum() < m_eff:
                continue
            total = 0.0
            for side in (go, ~go):
                A = np.column_stack([np.ones(side.sum()), u[side]])
                beta, *_ = np.linalg.lstsq(A, R[side], rcond=None)
                total += float(np.sum(R[side] ** 2) - np.sum((R[side] - A @ beta) ** 2))
            out[j, k] = total
    return out


def _child_expl(Z, R, ridge):
    lam = np.full(Z.shape[1], ridge * len(Z))
    lam[-1] = 0.0
    G = Z.T @ Z + np.diag(lam)
    c = Z.T @ R
    beta = np.linalg.solve(G, c) if ridge > 0 else np.linalg.pinv(G) @ c
    return float(np.sum(c * beta) + np.sum(lam[:, None] * beta * beta))


def ref_scan_node(X, Y, ym, beta0, mu, sd, const, reg, feats, lo, span, grids, tpad, goff, thr_gid, keep, M,
                  ridge):
    Z = _design(X, reg, mu, sd, const)
    R = (Y - ym) - Z @ beta0
    ng = grids.size
    best = [(-np.inf, -1, -1, 0)] * ng
    for j, f in enumerate(feats):
        for k, t in enumerate(_union(tpad, goff, grids, j)):
            go = X[:, f] <= t
            nl = int(go.sum())
            if not keep[j, k] or nl < M or len(X) - nl < M:
                continue
            imp = _child_expl(Z[go], R[go], ridge) + _child_expl(Z[~go], R[~go], ridge)
            g = thr_gid[j, k]
            if imp > best[g][0]:
                best[g] = (imp, j, k, nl)
    imp, bj, bk, bnl = (np.array(v) for v in zip(*best))
    return imp, bj, bk, bnl, float(np.sum(R * R))


def ref_residual_sse(X, Y, reg, mu, sd, const, ym, beta0):
    return float(np.sum(((Y - ym) - _design(X, reg, mu, sd, const) @ beta0) ** 2))


def ref_partition(X, Y, start, end, feature, threshold):
    go = X[start:end, feature] <= threshold
    order = np.concatenate([np.flatnonzero(go), np.flatnonzero(~go)]) + start
    X[start:end], Y[start:end] = X[order], Y[order]
    return int(go.sum())


def _numpy_kernels(monkeypatch):
    for name in ("node_stats", "screen_scores", "scan_node", "residual_sse", "partition"):
        monkeypatch.setattr(sk, name, globals()[f"ref_{name}"])


def _data(seed: int, n: int = 1500, F: int = 5):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, F))
    X[:, 1] = np.round(X[:, 1] * 4) / 4  # a discrete feature: empty bins, repeated partitions, near-constant children
    Y = np.column_stack([np.abs(X[:, 0] - 0.2) + X[:, 1] * X[:, 2], np.maximum(X[:, 3], 0.1) - X[:, 4] ** 2])
    return X, Y + 0.01 * rng.normal(size=Y.shape)


# ------------------------------------------------------------------------------------------------ the tests
@pytest.mark.parametrize("screen", [None, 2])
@pytest.mark.parametrize("seed", [0, 1])
def test_tree_is_the_numpy_reference_tree(seed, screen, monkeypatch):
    X, Y = _data(seed)
    params = dict(max_leaves=10, min_samples_leaf=30, n_thresholds=12, n_thresholds_psv=5, random_state=seed,
                  screen_features=screen)
    fast = LinearModelTree(**params).fit(X, Y).tree_
    _numpy_kernels(monkeypatch)
    ref = LinearModelTree(**params).fit(X, Y).tree_
    assert fast.n_nodes == ref.n_nodes and fast.leaves.size == 10
    np.testing.assert_array_equal(fast.feature, ref.feature)
    np.testing.assert_array_equal(fast.threshold, ref.threshold)
    np.testing.assert_array_equal(fast.n_samples, ref.n_samples)
    np.testing.assert_allclose(fast.coef, ref.coef, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(fast.intercept, ref.intercept, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("ridge", [0.0, 1e-8])
def test_node_search_equals_the_reference_with_near_singular_children(ridge, monkeypatch):
    """A feature constant on one side (``max(x, 0)``): the children's Grams there are singular but for the ridge."""
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (800, 3))
    X[:, 0] = np.maximum(X[:, 0], 0.0)
    Y = np.column_stack([np.where(X[:, 0] > 0.3, X[:, 1], -X[:, 2]), X[:, 0] * X[:, 1]])
    args = (X, Y, np.arange(3), np.arange(3), [16, 4], 20, ridge)
    fast = search_node(*args, np.random.default_rng(0), 0.02, screen=None)
    _numpy_kernels(monkeypatch)
    ref = search_node(*args, np.random.default_rng(0), 0.02, screen=None)
    assert fast.sse == pytest.approx(ref.sse, rel=1e-9)
    np.testing.assert_allclose(fast.coef, ref.coef, rtol=1e-9, atol=1e-12)
    for a, b in zip(fast.best, ref.best):
        assert (a.feature, a.threshold, a.n_left, a.n_right) == (b.feature, b.threshold, b.n_left, b.n_right)
        assert a.improvement == pytest.approx(b.improvement, rel=1e-8)


def test_screen_scores_equal_two_parameter_refits():
    X, Y = _data(2, n=900)
    reg = feats = np.arange(X.shape[1])
    mu, sd, const, ym, G0, C0, lo, hi = sk.node_stats(X, Y, reg, feats)
    beta0 = np.linalg.solve(G0, C0)
    span = hi - lo
    grids = np.array([8, 4])
    rng = np.random.default_rng(0)
    tpad = np.concatenate([np.concatenate([lo[:, None] + (np.arange(N + 1) + rng.uniform(-0.02, 0.02, (5, N + 1)))
                                           * (span / N)[:, None], np.full((5, 1), np.inf)], axis=1)
                           for N in grids], axis=1)
    goff = np.array([0, 10])
    for step in (1, 4):
        got = sk.screen_scores(X, Y, ym, beta0, mu, sd, const, reg, feats, lo, span, grids, tpad, goff, 14, step, 20)
        want = ref_screen_scores(X, Y, ym, beta0, mu, sd, const, reg, feats, lo, span, grids, tpad, goff, 14, step,
                                 20)
        np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
        np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=1e-8, atol=1e-10)


def test_node_stats_of_a_constant_column():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(1000, 3)) * [1.0, 0.0, 1e3] + [0.0, 123.456, 5e5]  # column 1 constant, 2 far from 0
    Y = rng.normal(size=(1000, 2))
    got = sk.node_stats(X, Y, np.arange(3), np.array([0, 2]))
    want = ref_node_stats(X, Y, np.arange(3), np.array([0, 2]))
    assert got[2].tolist() == [False, True, False] and got[0][1] == 123.456  # exactly: sums relative to row 0
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("ridge", [0.0, 1e-6, 1e-2])
def test_cholesky_refit_equals_lapack(ridge):
    rng = np.random.default_rng(6)
    p, O = 6, 3
    A, Wt, Bt, dg = np.empty((p, p)), np.empty((p, O)), np.empty((p, O)), np.empty(p)
    for n in (8, 50, 400):
        Z = np.column_stack([rng.normal(size=(n, p - 1)), np.ones(n)])
        if n == 50:
            Z[:, 2] = 2 * Z[:, 1]  # collinear: singular without the ridge
        R = rng.normal(size=(n, O))
        G = Z.T @ Z
        st = np.concatenate([G[np.triu_indices(p)], (Z.T @ R).ravel()])
        got = sk._explained(st, float(n), p, O, ridge, A, Wt, Bt, dg)
        assert got == pytest.approx(_child_expl(Z, R, ridge), rel=1e-9)


def test_partition_matches_the_reference():
    rng = np.random.default_rng(7)
    X, Y = rng.normal(size=(300, 4)), rng.normal(size=(300, 2))
    X[::3, 2] = 0.25  # ties on the threshold go left
    X2, Y2 = X.copy(), Y.copy()
    assert sk.partition(X, Y, 17, 260, 2, 0.25) == ref_partition(X2, Y2, 17, 260, 2, 0.25)
    np.testing.assert_array_equal(X, X2)
    np.testing.assert_array_equal(Y, Y2)


def test_recovers_a_piecewise_linear_function_exactly():
    rng = np.random.default_rng(8)
    X = rng.uniform(-1, 1, (30000, 9))
    # every node's grid runs from exactly -1 to 1 (eq. 8 spans the node's range), so with no jitter 0.25 and
    # -0.5 are thresholds in the root and in either child
    X[:4] = -1.0
    X[:4, [2, 7]] = [[-1, -1], [-1, 1], [1, -1], [1, 1]]
    X[4:8] = 1.0
    Y = np.column_stack([np.where(X[:, 2] > 0.25, 2 * X[:, 0] - X[:, 5], X[:, 1] + 3),
                         np.where(X[:, 7] > -0.5, 2 * X[:, 7], -X[:, 7] - 1.5) + X[:, 3] - X[:, 8],
                         X @ np.arange(9.0)])
    est = LinearModelTree(max_leaves=4, jitter=0.0, random_state=0).fit(X, Y)  # default: 4 of 9 screened in
    assert np.abs(est.predict(X) - Y).max() < 1e-6
    t = est.tree_
    inner = t.feature >= 0
    assert sorted(t.feature[inner]) in ([2, 2, 7], [2, 7, 7])
    assert set(zip(t.feature[inner], t.threshold[inner])) == {(2, 0.25), (7, -0.5)}


def test_importing_the_builder_does_not_load_numba():
    code = ("import sys, xaiframe_lmt.tree, xaiframe_lmt.splitting, xaiframe_lmt.plugin; "
            "assert 'numba' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
