"""The LMT builder: exact recovery of piecewise-linear functions, OFS, modes, determinism, validation."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe.core.explainer import NotFittedError
from xaiframe_lmt.structure import TreeArrays
from xaiframe_lmt.tree import LinearModelTree


def target(X: np.ndarray) -> np.ndarray:
    return np.abs(X[:, 0]) + 2 * np.maximum(X[:, 1], 0) - X[:, 2]


def lattice(k: int = 21) -> np.ndarray:
    g = np.linspace(-1, 1, k)
    return np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T


def split_set(tree: TreeArrays) -> set[tuple[int, float]]:
    inner = np.flatnonzero(tree.feature >= 0)
    return {(int(tree.feature[i]), round(float(tree.threshold[i]), 6)) for i in inner}


def test_exact_recovery_on_lattice_with_jitter_off():
    X = lattice()
    y = target(X)
    est = LinearModelTree(max_leaves=4, jitter=0.0, random_state=0).fit(X, y)
    assert est.structure()["leaves"] == 4
    assert np.max(np.abs(est.predict(X)[:, 0] - y)) < 1e-6
    t = est.tree_
    # both kinks (x0 = 0 and x1 = 0) explain the same variance, so either may come first
    r = int(t.feature[0])
    # on the lattice (spacing 0.1) any threshold in [-0.1, 0] separates the pieces exactly
    assert r in (0, 1) and -0.1 <= t.threshold[0] <= 1e-12
    # both children split the other feature
    for c in (t.left[0], t.right[0]):
        assert t.feature[c] == 1 - r and -0.1 <= t.threshold[c] <= 1e-12


def test_recovery_on_random_data_thresholds_within_grid_resolution():
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (20000, 3))
    y = target(X)
    est = LinearModelTree(max_leaves=4, n_thresholds=64, random_state=3).fit(X, y)
    err = np.abs(est.predict(X)[:, 0] - y)
    assert err.mean() < 1e-3
    resolution = 2.0 / 64 * 1.05
    t = est.tree_
    inner = np.flatnonzero(t.feature >= 0)
    r = int(t.feature[0])
    assert r in (0, 1) and t.feature[t.left[0]] == t.feature[t.right[0]] == 1 - r
    assert np.all(np.abs(t.threshold[inner]) <= resolution)


def test_leaf_functions_are_the_true_pieces():
    X = lattice()
    est = LinearModelTree(max_leaves=4, jitter=0.0).fit(X, target(X))
    t = est.tree_
    for leaf in t.leaves:
        lo, hi = t.region(leaf)
        # pick a point strictly inside the region and compare the leaf function's gradient with the truth
        x = np.clip((np.maximum(lo, -1) + np.minimum(hi, 1)) / 2, -0.9, 0.9)
        grad = np.array([np.sign(x[0]), 2.0 if x[1] > 0 else 0.0, -1.0])
        np.testing.assert_allclose(t.coef[leaf, 0], grad, atol=1e-5)


def test_max_leaves_and_min_samples_leaf_respected():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 2))
    y = np.sin(3 * X[:, 0]) * np.cos(2 * X[:, 1])
    est = LinearModelTree(max_leaves=13, min_samples_leaf=50, random_state=0).fit(X, y)
    t = est.tree_
    assert t.leaves.size == 13
    assert t.n_samples[t.leaves].min() >= 50
    assert t.n_samples[0] == 3000 and t.n_samples[t.leaves].sum() == 3000
    s = est.structure()
    assert s["min_depth"] == t.depth[t.leaves].min() and s["max_depth"] == t.depth[t.leaves].max()
    assert s["prediction_functions"] == 13


def test_stops_when_no_split_improves():
    X = np.random.default_rng(0).uniform(-1, 1, (500, 2))
    est = LinearModelTree(max_leaves=50).fit(X, 3 * X[:, 0] - X[:, 1] + 2)
    assert est.structure()["leaves"] == 1
    np.testing.assert_allclose(est.tree_.coef[0, 0], [3, -1], atol=1e-6)


def test_min_loss_decrease_limits_growth():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (4000, 2))
    y = np.sin(4 * X[:, 0])
    small = LinearModelTree(max_leaves=40, min_loss_decrease=1e-2, random_state=0).fit(X, y)
    big = LinearModelTree(max_leaves=40, random_state=0).fit(X, y)
    assert small.structure()["leaves"] < big.structure()["leaves"] == 40


def test_ofs_restricts_features_by_depth():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (6000, 4))
    y = np.abs(X[:, 0]) + np.abs(X[:, 1]) + np.abs(X[:, 2]) + np.abs(X[:, 3])
    names = ["a", "b", "c", "d"]
    est = LinearModelTree(max_leaves=30, ofs={0: ["c"], 1: ["a", "b"], 3: ["d"]}, feature_names=names,
                          random_state=0).fit(X, y)
    t = est.tree_
    allowed = {0: {2}, 1: {0, 1}, 2: {0, 1}}
    inner = np.flatnonzero(t.feature >= 0)
    assert inner.size > 5
    for i in inner:
        assert t.feature[i] in allowed.get(int(t.depth[i]), {3}), (i, t.depth[i], t.feature[i])
    # the string and list forms mean the same
    s = LinearModelTree(max_leaves=30, ofs="0:c;1:a,b;3:d", feature_names=names, random_state=0).fit(X, y)
    np.testing.assert_array_equal(s.tree_.feature, t.feature)


def test_ofs_stops_when_allowed_features_give_no_split():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (2000, 2))
    y = np.abs(X[:, 0])
    est = LinearModelTree(max_leaves=20, ofs=[[1]], random_state=0).fit(X, y)  # only the useless x1
    assert np.all(est.tree_.feature[est.tree_.feature >= 0] == 1) or est.structure()["leaves"] == 1


def test_excluded_features_unused_in_splits_and_leaves():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 3))
    X[:, 2] = (rng.uniform(size=3000) < 0.05).astype(float)  # a contact-like flag
    y = np.abs(X[:, 0]) + X[:, 1] + 5 * X[:, 2]
    est = LinearModelTree(max_leaves=8, exclude_features=["l"], feature_names=["x", "y", "l"],
                          random_state=0).fit(X, y)
    t = est.tree_
    assert not np.any(t.feature == 2)
    assert np.all(t.coef[:, :, 2] == 0.0)


def test_separate_mode_equals_each_output_alone():
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (3000, 3))
    Y = np.stack([target(X), np.sin(3 * X[:, 1]), X[:, 2] ** 2], axis=1)
    sep = LinearModelTree(max_leaves=10, multi_output="separate", random_state=7).fit(X, Y)
    assert sep.tree_ is None and len(sep.trees_) == 3
    for o in range(3):
        alone = LinearModelTree(max_leaves=10, random_state=7).fit(X, Y[:, o])
        np.testing.assert_array_equal(sep.trees_[o].feature, alone.tree_.feature)
        np.testing.assert_allclose(sep.trees_[o].threshold, alone.tree_.threshold)
        np.testing.assert_allclose(sep.predict(X)[:, o], alone.predict(X)[:, 0])


def test_joint_mode_one_tree_many_outputs():
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (3000, 3))
    Y = np.stack([target(X), 100 * np.sin(3 * X[:, 1])], axis=1)  # very different scales: normalised inside
    est = LinearModelTree(max_leaves=16, random_state=0).fit(X, Y)
    assert est.tree_.n_outputs == 2 and est.trees_ == [est.tree_]
    err = np.abs(est.predict(X) - Y).mean(axis=0) / (Y.max(axis=0) - Y.min(axis=0))
    assert np.all(err < 0.05)  # the small-scale output is not ignored


def test_deterministic_with_seed_and_jitter_changes_tree():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 3))
    y = np.sin(3 * X[:, 0]) + X[:, 1] * X[:, 2]
    a = LinearModelTree(max_leaves=12, random_state=5).fit(X, y)
    b = LinearModelTree(max_leaves=12, random_state=5).fit(X, y)
    np.testing.assert_array_equal(a.tree_.threshold, b.tree_.threshold)
    others = [LinearModelTree(max_leaves=12, random_state=s).fit(X, y).tree_.threshold[0] for s in range(6, 10)]
    assert len({a.tree_.threshold[0], *others}) > 1  # eq. 8 jitter moves the thresholds
    c = LinearModelTree(max_leaves=12, jitter=0.0, random_state=1).fit(X, y)
    d = LinearModelTree(max_leaves=12, jitter=0.0, random_state=2).fit(X, y)
    np.testing.assert_array_equal(c.tree_.threshold, d.tree_.threshold)  # no jitter: seed irrelevant


def test_several_trees_best_on_validation_kept():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 2))
    y = np.sin(4 * X[:, 0]) + np.abs(X[:, 1])
    Xv = rng.uniform(-1, 1, (1000, 2))
    yv = np.sin(4 * Xv[:, 0]) + np.abs(Xv[:, 1])
    est = LinearModelTree(max_leaves=10, n_trees=4, random_state=0).fit(X, y, Xv, yv)
    scores = est.validation_scores_[0]
    assert len(scores) == 4
    got = float(np.mean((est.predict(Xv)[:, 0] - yv) ** 2) / np.var(y))
    assert got == pytest.approx(min(scores), rel=1e-9)


def test_parallel_jobs_give_the_same_trees():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (2000, 2))
    y = np.sin(4 * X[:, 0])
    a = LinearModelTree(max_leaves=6, n_trees=2, n_jobs=1, random_state=0).fit(X, y)
    b = LinearModelTree(max_leaves=6, n_trees=2, n_jobs=2, random_state=0).fit(X, y)
    np.testing.assert_array_equal(a.tree_.threshold, b.tree_.threshold)


def test_constant_and_collinear_features_are_survived():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, 2000)
    X = np.stack([x, 2 * x, np.full(2000, 3.0), x], axis=1)  # duplicated, collinear and constant columns
    y = np.abs(x)
    est = LinearModelTree(max_leaves=4, random_state=0).fit(X, y)
    pred = est.predict(X)[:, 0]
    assert np.all(np.isfinite(est.tree_.coef)) and np.abs(pred - y).mean() < 0.01
    assert np.all(est.tree_.coef[:, 0, 2] == 0.0)  # the constant column gets no weight


def test_constant_output_gives_constant_leaf():
    X = np.random.default_rng(0).uniform(-1, 1, (500, 2))
    est = LinearModelTree(max_leaves=4).fit(X, np.full(500, 7.0))
    assert est.structure()["leaves"] == 1
    assert np.all(est.tree_.coef == 0.0) and est.tree_.intercept[0, 0] == pytest.approx(7.0)


@pytest.mark.parametrize("params, match", [
    ({"max_leaves": 0}, "max_leaves"), ({"min_samples_leaf": 0}, "min_samples_leaf"),
    ({"n_thresholds": 1}, "n_thresholds"), ({"jitter": -0.1}, "jitter"), ({"multi_output": "both"}, "multi_output"),
    ({"ofs": {0: ["nope"]}}, "unknown feature 'nope'"), ({"exclude_features": [9]}, "out of range"),
    ({"ofs": "0 x"}, "DEPTH:feature"), ({"random_state": "x"}, "random_state"), ({"n_jobs": 0}, "n_jobs"),
])
def test_bad_parameters_raise_clear_value_errors(params, match):
    X = np.zeros((10, 2))
    with pytest.raises(ValueError, match=match):
        LinearModelTree(**params).fit(X, np.zeros(10))


def test_bad_data_raises_value_errors():
    with pytest.raises(ValueError, match="rows"):
        LinearModelTree().fit(np.zeros((10, 2)), np.zeros(9))
    X = np.zeros((10, 2))
    X[3, 1] = np.nan
    with pytest.raises(ValueError, match="row 3, column 1"):
        LinearModelTree().fit(X, np.zeros(10))
    est = LinearModelTree(max_leaves=2).fit(np.random.default_rng(0).normal(size=(50, 2)), np.arange(50.0))
    with pytest.raises(ValueError, match="shape"):
        est.predict(np.zeros((3, 5)))
    with pytest.raises(NotFittedError):
        LinearModelTree().predict(np.zeros((1, 2)))


def test_init_stores_parameters_untouched_and_from_arrays():
    ofs = {0: ["a"]}
    est = LinearModelTree(ofs=ofs, exclude_features=("b",))
    assert est.ofs is ofs and est.get_params()["exclude_features"] == ("b",)
    assert not [a for a in vars(est) if a.endswith("_")]
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (1000, 2))
    fitted = LinearModelTree(max_leaves=5, random_state=0).fit(X, np.abs(X[:, 0]))
    rebuilt = LinearModelTree.from_arrays(fitted.tree_, feature_names=["p", "q"], output_names=["r"])
    np.testing.assert_array_equal(rebuilt.predict(X), fitted.predict(X))
    assert rebuilt.feature_names_ == ("p", "q") and rebuilt.structure() == fitted.structure()
    with pytest.raises(ValueError, match="names"):
        LinearModelTree.from_arrays(fitted.tree_, feature_names=["p"])


def test_output_weights_decide_which_output_gets_the_splits():
    # output 0 bends only along x0, output 1 only along x1; 3 leaves cannot serve both: the weight decides
    g = np.linspace(-1, 1, 41)
    X = np.array(np.meshgrid(g, g, indexing="ij")).reshape(2, -1).T
    Y = np.stack([np.abs(X[:, 0]) + np.abs(X[:, 0] - 0.5), np.abs(X[:, 1]) + np.abs(X[:, 1] + 0.5)], axis=1)

    def split_features(w):
        est = LinearModelTree(max_leaves=3, jitter=0.0, output_weights=w).fit(X, Y)
        return set(est.tree_.feature[est.tree_.feature >= 0].tolist()), np.abs(est.predict(X) - Y).mean(axis=0)

    f0, err0 = split_features([50.0, 1.0])
    f1, err1 = split_features([1.0, 50.0])
    assert f0 == {0} and f1 == {1}
    assert err0[0] < 0.2 * err1[0] and err1[1] < 0.2 * err0[1]


@pytest.mark.parametrize("w", [[1.0], [1.0, -1.0], [1.0, np.nan], "ab"])
def test_bad_output_weights_are_named(w):
    with pytest.raises(ValueError, match="output_weights"):
        LinearModelTree(output_weights=w).fit(np.zeros((10, 2)), np.zeros((10, 2)))


def test_output_bounds_clip_predictions_outside_the_range_only():
    # y = 10 x on [0, 1]; bounded to [0, 5] the tree predicts min(10 x, 5), also when extrapolating to x = 3
    X = np.linspace(0, 1, 101)[:, None]
    est = LinearModelTree(max_leaves=1, output_bounds=([0.0], [5.0])).fit(X, 10 * X[:, 0])
    np.testing.assert_allclose(est.predict([[0.2], [0.5], [0.9], [3.0], [-1.0]])[:, 0], [2.0, 5.0, 5.0, 5.0, 0.0],
                               atol=1e-9)
    free = LinearModelTree(max_leaves=1).fit(X, 10 * X[:, 0])
    np.testing.assert_allclose(free.predict([[3.0]])[:, 0], [30.0], atol=1e-9)
    with pytest.raises(ValueError, match="output_bounds"):
        LinearModelTree(output_bounds=([0.0, 1.0], [5.0, 0.0])).fit(np.zeros((10, 1)), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="output_bounds"):
        LinearModelTree(output_bounds=([0.0], [5.0])).fit(np.zeros((10, 1)), np.zeros((10, 2)))
