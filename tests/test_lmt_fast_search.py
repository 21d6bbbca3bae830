"""The fast LMT search: residual-refit improvements, screening, in-place partitioning, blocked traversal and
explanations - each against a slow reference that computes the same thing the obvious way."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe_lmt.attributions import explain_arrays, leaf_attributions
from xaiframe_lmt.splitting import auto_screen, search_node
from xaiframe_lmt.structure import TreeArrays
from xaiframe_lmt.tree import LinearModelTree, _partition


def _sse(X: np.ndarray, Y: np.ndarray) -> float:
    """Least-squares SSE of ``Y`` on ``[X, 1]`` (the reference: a plain refit)."""
    A = np.column_stack([X, np.ones(len(X))])
    beta, *_ = np.linalg.lstsq(A, Y, rcond=None)
    return float(np.sum((Y - A @ beta) ** 2))


def test_best_split_is_the_brute_force_best_refit():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (400, 3))
    Y = np.column_stack([np.abs(X[:, 0] - 0.3) + X[:, 1], np.maximum(X[:, 2], 0) - X[:, 0]])
    N, M = 8, 15
    res = search_node(X, Y, np.arange(3), np.arange(3), [N], M, 0.0, None, 0.0, screen=None)
    best, ref = res.best[0], (-np.inf, None)
    sse0 = _sse(X, Y)
    assert res.sse == pytest.approx(sse0, rel=1e-9)
    for f in range(3):
        lo, hi = X[:, f].min(), X[:, f].max()
        for k in range(N + 1):
            t = lo + k * (hi - lo) / N
            go = X[:, f] <= t
            if go.sum() < M or (~go).sum() < M:
                continue
            imp = sse0 - _sse(X[go], Y[go]) - _sse(X[~go], Y[~go])
            if imp > ref[0]:
                ref = (imp, (f, t))
    assert (best.feature, best.threshold) == ref[1]
    assert best.improvement == pytest.approx(ref[0], rel=1e-8)
    assert best.n_left == int(np.sum(X[:, best.feature] <= best.threshold))


def test_no_improvement_on_a_linear_function():
    X = np.random.default_rng(1).uniform(-1, 1, (2000, 4))
    Y = (X @ [1.0, -2.0, 0.5, 3.0] + 1.0)[:, None]
    res = search_node(X, Y, np.arange(4), np.arange(4), [64, 16], 20, 1e-8, None)
    # only the 1e-8 ridge's shrinkage is left to recover: far below the builder's 1e-10 x n split floor
    assert res.sse < 1e-9
    # the children explain (up to rounding) all of the shrinkage's residual, which is linear in x
    assert all(b is not None and 0.0 <= b.improvement <= res.sse * (1 + 1e-12) for b in res.best)


def _kink_problem(n_features: int, kink: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (6000, n_features))
    w = rng.normal(size=n_features)
    Y = np.column_stack([X @ w + 3 * np.abs(X[:, kink] - 0.2), X @ w[::-1] - 2 * np.maximum(X[:, kink] - 0.2, 0)])
    return X, Y


@pytest.mark.parametrize("seed", range(4))
def test_screened_search_finds_the_exhaustive_best_split(seed):
    F = 16
    kink = int(np.random.default_rng(100 + seed).integers(F))
    X, Y = _kink_problem(F, kink, seed)
    args = (X, Y, np.arange(F), np.arange(F), [64, 16], 20, 1e-8)
    full = search_node(*args, np.random.default_rng(seed), 0.02, screen=None)
    screened = search_node(*args, np.random.default_rng(seed), 0.02, screen=2)  # same draws -> same thresholds
    assert full.best[0].feature == kink
    for a, b in zip(full.best, screened.best):
        assert (a.feature, a.threshold, a.n_left) == (b.feature, b.threshold, b.n_left)
        assert a.improvement == pytest.approx(b.improvement, rel=1e-12)
    np.testing.assert_allclose(full.coef, screened.coef)


def test_screening_that_picked_the_wrong_features_would_be_caught():
    """The proxy's ranking matters: keeping the proxy's *worst* features loses the kink."""
    F, kink = 16, 5
    X, Y = _kink_problem(F, kink, 0)
    res = search_node(X, Y, np.arange(F), np.array([f for f in range(F) if f != kink]), [64, 16], 20, 1e-8,
                      np.random.default_rng(0), 0.02, screen=2)
    full = search_node(X, Y, np.arange(F), np.arange(F), [64, 16], 20, 1e-8, np.random.default_rng(0), 0.02)
    assert res.best[0].improvement < 0.5 * full.best[0].improvement


def test_auto_screens_to_four_then_two_features():
    assert auto_screen(3) == auto_screen(9) == auto_screen(12) == 4
    assert auto_screen(13) == 2 and auto_screen(30) == 2
    X, Y = _kink_problem(4, 2, 3)
    a = LinearModelTree(max_leaves=12, random_state=0).fit(X, Y)  # default "auto": 4 candidates, all searched
    b = LinearModelTree(max_leaves=12, random_state=0, screen_features=None).fit(X, Y)
    for name in ("feature", "threshold", "n_samples"):
        np.testing.assert_array_equal(getattr(a.tree_, name), getattr(b.tree_, name))
    np.testing.assert_array_equal(a.tree_.coef, b.tree_.coef)


def test_screened_tree_keeps_exact_recovery():
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (20000, 16))
    y = np.abs(X[:, 3]) + 2 * np.maximum(X[:, 11], 0) - X[:, 0]
    est = LinearModelTree(max_leaves=4, random_state=0, screen_features=2).fit(X, y)
    assert np.abs(est.predict(X)[:, 0] - y).mean() < 1e-3
    assert set(est.tree_.feature[est.tree_.feature >= 0]) == {3, 11}


@pytest.mark.parametrize("bad", [0, -1, 1.5, "all", True])
def test_bad_screen_features_raise(bad):
    with pytest.raises(ValueError, match="screen_features"):
        LinearModelTree(screen_features=bad).fit(np.zeros((50, 2)) + np.arange(50)[:, None], np.arange(50.0))


def test_partition_is_stable_and_in_place():
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (50, 3))
    Y = np.arange(50.0)[:, None] * [1.0, -1.0]
    X0, Y0 = X.copy(), Y.copy()
    nl = _partition(X, Y, 10, 40, 1, 0.1)
    go = X0[10:40, 1] <= 0.1
    assert nl == go.sum()
    order = np.concatenate([np.flatnonzero(go), np.flatnonzero(~go)]) + 10
    np.testing.assert_array_equal(X[10:40], X0[order])
    np.testing.assert_array_equal(Y[10:40], Y0[order])
    np.testing.assert_array_equal(X[:10], X0[:10])
    np.testing.assert_array_equal(X[40:], X0[40:])


def test_fit_does_not_touch_the_callers_arrays():
    X, Y = _kink_problem(4, 1, 0)
    X0, Y0 = X.copy(), Y.copy()
    LinearModelTree(max_leaves=8, random_state=0).fit(X, Y)
    np.testing.assert_array_equal(X, X0)
    np.testing.assert_array_equal(Y, Y0)


def _tree_with_constant_leaves(seed: int = 0, n_outputs: int = 3) -> tuple[TreeArrays, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (3000, 4))
    Y = np.column_stack([np.where(X[:, 0] > 0, 1.0, 2 * X[:, 1]) for _ in range(n_outputs)])
    Y[:, -1] = np.where(X[:, 2] > 0.3, -1.0, X[:, 3])
    t = LinearModelTree(max_leaves=10, random_state=seed).fit(X, Y).tree_
    Xe = rng.uniform(-1, 1, (8315, 4))  # enough rows to reach every leaf of both kinds
    Xe[:50, 1] = 0.0  # w x = 0 term by term in the constant-free leaves of output 0
    return t, Xe


def test_blocked_apply_equals_a_plain_descent():
    t, Xe = _tree_with_constant_leaves()
    Xe = np.concatenate([Xe] * 5)  # more than one apply block
    Xe[::97, 0] = np.nan  # NaN fails every "x <= t", so it goes right, as the plain descent does
    ref = np.empty(len(Xe), dtype=np.int64)
    for i, x in enumerate(Xe):
        node = 0
        while t.feature[node] >= 0:
            node = t.left[node] if x[t.feature[node]] <= t.threshold[node] else t.right[node]
        ref[i] = node
    np.testing.assert_array_equal(t.apply(Xe), ref)


@pytest.mark.parametrize("separate", [False, True])
def test_explain_arrays_equals_the_row_by_row_reference(separate):
    t, Xe = _tree_with_constant_leaves()
    trees = [t]
    if separate:  # one tree per output, as the separate mode stores them
        trees = [TreeArrays(t.feature, t.threshold, t.left, t.right, t.parent, t.depth, t.coef[:, o:o + 1],
                            t.intercept[:, o:o + 1], t.n_samples) for o in range(t.n_outputs)]
    low, high = np.full(t.n_outputs, -0.5), np.full(t.n_outputs, 1.5)
    out = explain_arrays(trees, Xe, bounds=(low, high))
    leaf = t.apply(Xe)
    const = ~np.any(t.coef != 0.0, axis=2)
    assert const[t.leaves].any() and not const[t.leaves].all()  # both paths are exercised
    for i in range(len(Xe)):
        x, lf = Xe[i], leaf[i]
        I, zero = leaf_attributions(t.coef[lf], x)
        raw = t.coef[lf] @ x + t.intercept[lf]
        np.testing.assert_array_equal(out["leaf"][i], [lf] * len(trees))
        np.testing.assert_allclose(out["attributions"][i], I, rtol=1e-12, atol=0)
        np.testing.assert_allclose(out["combined"][i], np.abs(I).sum(axis=0), rtol=1e-12, atol=0)
        np.testing.assert_array_equal(out["zero_attribution"][i], zero)
        np.testing.assert_array_equal(out["constant_leaf"][i], const[lf])
        np.testing.assert_allclose(out["prediction"][i], np.clip(raw, low, high), rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(out["saturated"][i], np.clip(raw, low, high) != raw)
        np.testing.assert_array_equal(out["coef"][i], t.coef[lf])
        np.testing.assert_array_equal(out["base_values"][i], t.intercept[lf])
    assert out["zero_attribution"].any() and np.all(out["attributions"][out["zero_attribution"]] == 0.0)


def test_leaf_attributions_of_a_constant_and_a_vanishing_row():
    coef = np.array([[0.0, 0.0, 0.0], [2.0, -1.0, 0.0], [0.0, 3.0, 0.0]])
    I, zero = leaf_attributions(coef, np.array([1.0, 2.0, 5.0]))
    np.testing.assert_array_equal(zero, [True, False, False])
    np.testing.assert_array_equal(I, [[0, 0, 0], [0.5, -0.5, 0], [0, 1, 0]])
    I, zero = leaf_attributions(coef, np.array([0.0, 0.0, 5.0]))  # every term w x vanishes
    np.testing.assert_array_equal(zero, [True, True, True])
    assert np.all(I == 0.0) and np.all(np.isfinite(I))



def test_a_singular_system_falls_back_to_the_pseudo_inverse():
    from xaiframe_lmt import splitting

    G = np.ones((2, 3, 3))  # rank one, no ridge: LAPACK refuses, the pseudo-inverse answers
    C = np.ones((2, 3, 1))
    np.testing.assert_allclose(splitting._explained(G, C, np.full(2, 5.0), 0.0), [1.0, 1.0])


@pytest.mark.parametrize("seed", range(3))
def test_kept_thresholds_score_the_same_binned_and_from_sorted_segments(seed, monkeypatch):
    from xaiframe_lmt import splitting

    F = 10
    X, Y = _kink_problem(F, seed + 1, seed)
    args = (X, Y, np.arange(F), np.arange(F), [64, 16], 20, 1e-8)
    monkeypatch.setattr(splitting, "_KEPT_DIRECT_MIN_P", 10**6)  # binned moments, restricted to the kept
    binned = search_node(*args, np.random.default_rng(seed), 0.02, screen=3)
    monkeypatch.setattr(splitting, "_KEPT_DIRECT_MIN_P", 0)  # sorted segments
    direct = search_node(*args, np.random.default_rng(seed), 0.02, screen=3)
    monkeypatch.setattr(splitting, "_SORTED_DESIGN_MAX", 0)  # sorted segments gathered one by one
    gathered = search_node(*args, np.random.default_rng(seed), 0.02, screen=3)
    for a, b, c in zip(binned.best, direct.best, gathered.best):
        assert (a.feature, a.threshold, a.n_left, a.n_right) == (b.feature, b.threshold, b.n_left, b.n_right)
        assert (c.feature, c.threshold) == (b.feature, b.threshold)
        assert a.improvement == pytest.approx(b.improvement, rel=1e-9)
        assert c.improvement == pytest.approx(b.improvement, rel=1e-12)
