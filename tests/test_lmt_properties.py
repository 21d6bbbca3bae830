"""Hypothesis properties of the LMT: shapes, and predict = the leaf function along the reported path."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from xaiframe_lmt.attributions import CompiledTree, explain_arrays
from xaiframe_lmt.tree import LinearModelTree


@st.composite
def problems(draw):
    n_features = draw(st.integers(1, 4))
    n_outputs = draw(st.integers(1, 3))
    n = draw(st.integers(60, 400))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, (n, n_features))
    W = rng.normal(size=(n_features, n_outputs))
    Y = np.abs(X @ W) + np.sin(X[:, :1] * 2) + 0.01 * rng.normal(size=(n, n_outputs))
    params = {"max_leaves": draw(st.integers(1, 12)), "min_samples_leaf": draw(st.integers(1, 30)),
              "multi_output": draw(st.sampled_from(["joint", "separate"])), "random_state": seed,
              "jitter": draw(st.sampled_from([0.0, 0.02]))}
    return X, Y, params


@settings(max_examples=25, deadline=None)
@given(problems())
def test_shapes_and_leaf_accounting(problem):
    X, Y, params = problem
    est = LinearModelTree(**params).fit(X, Y)
    n, O = Y.shape
    assert est.predict(X).shape == (n, O)
    s = est.structure()
    n_trees = 1 if params["multi_output"] == "joint" else O
    assert s["leaves"] <= params["max_leaves"] * n_trees
    for t in est.trees_:
        leaves = t.leaves
        assert t.n_nodes == 2 * leaves.size - 1
        assert t.n_samples[leaves].sum() == n
        assert leaves.size == 1 or t.n_samples[leaves].min() >= params["min_samples_leaf"]
    out = explain_arrays(est.trees_, X)
    assert out["attributions"].shape == (n, O, X.shape[1])
    assert np.all(np.isfinite(out["attributions"]))
    sums = np.abs(out["attributions"]).sum(axis=2)
    assert np.allclose(sums[~out["zero_attribution"]], 1.0)
    assert np.all(sums[out["zero_attribution"]] == 0.0)


@settings(max_examples=25, deadline=None)
@given(problems(), st.integers(0, 10_000))
def test_predict_equals_leaf_function_along_reported_path(problem, pick):
    X, Y, params = problem
    est = LinearModelTree(**params).fit(X, Y)
    x = X[pick % len(X)]
    pred = est.predict(x)[0]
    col = 0
    for t in est.trees_:
        ct = CompiledTree(t, [f"x{i}" for i in range(X.shape[1])])
        leaf = ct.leaf(x.tolist())
        assert leaf == t.apply(x[None])[0] and t.feature[leaf] == -1
        for step in ct.path(leaf):  # every decision on the path holds for x
            assert (x[step["feature_index"]] <= step["threshold"]) == step["went_left"]
        lo, hi = t.region(leaf)
        assert np.all(x >= lo) and np.all(x <= hi)
        manual = t.coef[leaf] @ x + t.intercept[leaf]
        np.testing.assert_allclose(pred[col:col + t.n_outputs], manual, rtol=1e-12, atol=1e-12)
        col += t.n_outputs
