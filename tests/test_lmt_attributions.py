"""LMT attributions: Paper A eq. 8 on hand-computed leaves, constant leaves, eq. 12, groups, rules text."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe_lmt.attributions import (CompiledTree, FeatureGroups, combined_attributions, explain_arrays,
                                       leaf_attributions)
from xaiframe_lmt.rules import export_text
from xaiframe_lmt.structure import TreeArrays
from xaiframe_lmt.tree import LinearModelTree


def hand_tree() -> TreeArrays:
    """Root splits x0 <= 0.5; left leaf: y0 = 2 x0 - 1 x1 + 3, y1 = 4 (constant); right leaf: y0 = x1, y1 = -x0 + x1."""
    nan = np.nan
    coef = np.array([
        [[1.0, 1.0], [1.0, 1.0]],
        [[2.0, -1.0], [0.0, 0.0]],
        [[0.0, 1.0], [-1.0, 1.0]],
    ])
    intercept = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 0.5]])
    return TreeArrays(np.array([0, -1, -1]), np.array([0.5, nan, nan]), np.array([1, -1, -1]),
                      np.array([2, -1, -1]), np.array([-1, 0, 0]), np.array([0, 1, 1]), coef, intercept,
                      np.array([10, 6, 4]))


def test_eq8_on_a_hand_computed_leaf():
    t = hand_tree()
    x = np.array([0.25, 2.0])
    I, zero = leaf_attributions(t.coef[1], x)
    # y0: terms 2*0.25 = 0.5 and -1*2 = -2 -> denominator 2.5
    np.testing.assert_allclose(I[0], [0.5 / 2.5, -2 / 2.5])
    np.testing.assert_array_equal(I[1], [0.0, 0.0])
    assert zero.tolist() == [False, True]
    assert np.abs(I[0]).sum() == pytest.approx(1.0)
    np.testing.assert_allclose(combined_attributions(I), np.abs(I).sum(axis=0))


def test_constant_leaf_and_vanishing_terms_give_zeros_not_nan():
    t = hand_tree()
    out = explain_arrays([t], np.array([[0.1, 3.0], [0.9, 0.0], [0.0, 0.0]]))
    assert np.all(np.isfinite(out["attributions"]))
    assert out["constant_leaf"].tolist() == [[False, True], [False, False], [False, True]]
    # at x = (0.9, 0) the right leaf's y0 = x1 has no non-zero term: zeros, flagged, but not constant
    assert out["zero_attribution"][1].tolist() == [True, False]
    np.testing.assert_array_equal(out["attributions"][1, 0], [0.0, 0.0])
    np.testing.assert_allclose(out["attributions"][1, 1], [-1.0, 0.0])
    np.testing.assert_array_equal(out["attributions"][2], np.zeros((2, 2)))


def test_explain_arrays_predictions_and_leaves():
    t = hand_tree()
    X = np.array([[0.5, 1.0], [0.6, 1.0]])
    out = explain_arrays([t], X)
    assert out["leaf"][:, 0].tolist() == [1, 2]  # x0 <= 0.5 goes left, the boundary included
    np.testing.assert_allclose(out["prediction"], [[2 * 0.5 - 1 + 3, 4.0], [1.0, -0.6 + 1 + 0.5]])
    np.testing.assert_allclose(out["prediction"], t.predict(X))
    np.testing.assert_allclose(out["base_values"], [[3.0, 4.0], [0.0, 0.5]])


def test_compiled_tree_leaf_and_path():
    t = hand_tree()
    ct = CompiledTree(t, ["a", "b"])
    assert ct.leaf([0.5, 0.0]) == 1 and ct.leaf([0.51, 0.0]) == 2
    path = ct.path(2)
    assert path == [{"node": 0, "feature": "a", "feature_index": 0, "threshold": 0.5, "went_left": False}]
    path[0]["feature"] = "changed"
    assert ct.path(2)[0]["feature"] == "a"  # callers get a fresh copy
    assert ct.constant[1].tolist() == [False, True]


def test_feature_groups_sum_members():
    I = np.array([[0.2, -0.3, 0.5], [0.1, 0.1, -0.8]])
    g = FeatureGroups({"AB": ["a", "b"], "C": ["c"]}, ["a", "b", "c"])
    np.testing.assert_allclose(g.apply(I), [[-0.1, 0.5], [0.2, -0.8]])
    np.testing.assert_allclose(g.apply_combined(combined_attributions(I)), [0.3 + 0.4, 1.3])
    with pytest.raises(ValueError, match="unknown feature 'z'"):
        FeatureGroups({"Z": ["z"]}, ["a", "b", "c"])
    with pytest.raises(ValueError, match="at least one feature"):
        FeatureGroups({"Z": []}, ["a"])


def test_separate_trees_attributions_per_output():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (2000, 2))
    Y = np.stack([np.abs(X[:, 0]), 3 * X[:, 1]], axis=1)
    est = LinearModelTree(max_leaves=4, multi_output="separate", random_state=0).fit(X, Y)
    out = explain_arrays(est.trees_, X[:5])
    assert out["leaf"].shape == (5, 2) and out["attributions"].shape == (5, 2, 2)
    np.testing.assert_allclose(out["prediction"], est.predict(X[:5]))
    np.testing.assert_allclose(out["attributions"][:, 1], np.tile([0.0, 1.0], (5, 1)) * np.sign(X[:5, 1:2]), atol=1e-6)


def test_rules_text_lists_splits_and_leaf_functions():
    t = hand_tree()
    est = LinearModelTree.from_arrays(t, feature_names=["a", "b"], output_names=["u", "v"])
    text = export_text(est)
    assert "|--- a <= 0.5" in text and "|--- a >  0.5" in text
    assert "u = +2 a -1 b +3" in text and "v = +4" in text
    assert text.count("leaf ") == 2
