"""The compiled LMT kernels against NumPy references: traversal, predictions, eq. 8/12, flags, edge cases.

Bitwise where the definition is (see xaiframe_lmt.attribution_kernels): the per-state explanation, the
batch arrays, ``leaf_attributions``/``combined_attributions``, ``TreeArrays.predict`` and the tree as a
driver must give the same bits.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe_lmt.attribution_kernels import pack_trees
from xaiframe_lmt.attributions import combined_attributions, explain_arrays, explain_packed, leaf_attributions
from xaiframe_lmt.explainer import LMTExplainer
from xaiframe_lmt.structure import TreeArrays
from xaiframe_lmt.tree import LinearModelTree


def bits(a: np.ndarray) -> np.ndarray:
    """The float64 bit patterns (so -0.0 != 0.0 and NaN == NaN of the same payload)."""
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def descend(t: TreeArrays, x: np.ndarray) -> int:
    node = 0
    while t.feature[node] >= 0:
        node = t.left[node] if x[t.feature[node]] <= t.threshold[node] else t.right[node]
    return node


def seq_pred(w: np.ndarray, x: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``w . x`` per output summed left to right, then the intercept: the kernels' order."""
    c = w * x
    s = c[..., 0].copy()
    for f in range(1, c.shape[-1]):
        s += c[..., f]
    return s + b


def split(t: TreeArrays) -> list[TreeArrays]:
    """The same tree stored as one tree per output (the separate mode's layout)."""
    return [TreeArrays(t.feature, t.threshold, t.left, t.right, t.parent, t.depth, t.coef[:, o:o + 1].copy(),
                       t.intercept[:, o:o + 1].copy(), t.n_samples) for o in range(t.n_outputs)]


@pytest.fixture(scope="module")
def tree_and_states() -> tuple[TreeArrays, np.ndarray]:
    """A 3-output tree with constant leaf functions (outputs 0, 1 left of x0 = 0; output 2 right of x2 = 0.3)."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 4))
    Y = np.column_stack([np.where(X[:, 0] > 0, 1.0, 2 * X[:, 1] - X[:, 3]), np.where(X[:, 0] > 0, -3.0, X[:, 2]),
                         np.where(X[:, 2] > 0.3, -1.0, X[:, 3] + 0.5 * X[:, 0])])
    t = LinearModelTree(max_leaves=12, random_state=0).fit(X, Y).tree_
    Xe = rng.uniform(-1.2, 1.2, (4000, 4))
    Xe[:60, 1] = Xe[:60, 3] = 0.0  # w x = 0 term by term in leaves whose function uses only x1, x3
    Xe[60:120] = 0.0  # every term vanishes everywhere
    Xe[120:140, 0] = 0.0  # exactly at a likely threshold neighbourhood: ties go left
    const = ~np.any(t.coef != 0.0, axis=2)
    assert const[t.leaves].any() and not const[t.leaves].all()
    return t, Xe


def test_explain_arrays_equals_the_numpy_reference_bit_for_bit(tree_and_states):
    t, X = tree_and_states
    low, high = np.array([-0.5, -2.0, -0.8]), np.array([1.5, 0.5, 0.8])
    out = explain_arrays([t], X, bounds=(low, high))
    leaf = np.array([descend(t, x) for x in X])
    np.testing.assert_array_equal(out["leaf"][:, 0], leaf)
    W, b = t.coef[leaf], t.intercept[leaf]
    I, zero = leaf_attributions(W, X[:, None, :])
    np.testing.assert_array_equal(bits(out["attributions"]), bits(I))
    np.testing.assert_array_equal(out["zero_attribution"], zero)
    np.testing.assert_array_equal(bits(out["combined"]), bits(combined_attributions(I)))
    raw = seq_pred(W, X[:, None, :], b)
    clipped = np.minimum(np.maximum(raw, low), high)
    np.testing.assert_array_equal(bits(out["prediction"]), bits(clipped))
    np.testing.assert_array_equal(out["saturated"], clipped != raw)
    assert out["saturated"].any() and not out["saturated"].all()
    np.testing.assert_array_equal(bits(out["coef"]), bits(W))
    np.testing.assert_array_equal(bits(out["base_values"]), bits(b))
    np.testing.assert_array_equal(out["constant_leaf"], ~np.any(W != 0.0, axis=2))
    # the flags are exercised, and flagged rows are zeros, never NaN
    assert out["constant_leaf"].any() and out["zero_attribution"][~out["constant_leaf"]].any()
    assert np.all(out["attributions"][out["zero_attribution"]] == 0.0)
    for k in ("attributions", "combined", "prediction", "coef", "base_values"):
        assert np.all(np.isfinite(out[k])), k
    # the values, not only the order: eq. 8 sums to 1 per non-zero row, eq. 12 is sum over outputs of |I|
    s = np.abs(out["attributions"]).sum(axis=2)
    np.testing.assert_allclose(s[~out["zero_attribution"]], 1.0, rtol=1e-12)
    np.testing.assert_allclose(out["prediction"], np.clip(np.einsum("nof,nf->no", W, X) + b, low, high), rtol=1e-12,
                               atol=1e-14)


def test_without_bounds_nothing_is_saturated_and_predict_agrees(tree_and_states):
    t, X = tree_and_states
    out = explain_arrays([t], X)
    assert not out["saturated"].any()
    np.testing.assert_array_equal(bits(out["prediction"]), bits(t.predict(X)))
    np.testing.assert_array_equal(t.apply(X), out["leaf"][:, 0])


def test_one_tree_per_output_equals_one_multi_output_tree(tree_and_states):
    t, X = tree_and_states
    bounds = (np.array([-0.5, -2.0, -0.8]), np.array([1.5, 0.5, 0.8]))
    joint = explain_arrays([t], X, bounds)
    sep = explain_arrays(split(t), X, bounds)
    assert sep["leaf"].shape == (len(X), 3)
    np.testing.assert_array_equal(sep["leaf"], np.repeat(joint["leaf"], 3, axis=1))
    for k in ("coef", "prediction", "base_values", "attributions", "combined"):
        np.testing.assert_array_equal(bits(sep[k]), bits(joint[k]), err_msg=k)
    for k in ("zero_attribution", "constant_leaf", "saturated"):
        np.testing.assert_array_equal(sep[k], joint[k], err_msg=k)


def test_trees_of_different_shapes_per_output():
    """Separate trees need not share a structure: each is descended on its own, outputs in tree order."""
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (2000, 3))
    Y = np.column_stack([np.abs(X[:, 0]) + X[:, 1], np.where(X[:, 2] > 0, X[:, 0], -X[:, 1])])
    trees = [LinearModelTree(max_leaves=n, random_state=0).fit(X, Y[:, [o]]).tree_ for o, n in ((0, 6), (1, 3))]
    assert trees[0].n_nodes != trees[1].n_nodes
    out = explain_arrays(trees, X)
    for o, t in enumerate(trees):
        leaf = t.apply(X)
        np.testing.assert_array_equal(out["leaf"][:, o], leaf)
        I, zero = leaf_attributions(t.coef[leaf][:, 0], X)
        np.testing.assert_array_equal(bits(out["attributions"][:, o]), bits(I))
        np.testing.assert_array_equal(bits(out["prediction"][:, o]), bits(t.predict(X)[:, 0]))


def single_node_tree(coef: list[list[float]], intercept: list[float]) -> TreeArrays:
    c = np.array([coef], dtype=np.float64)
    return TreeArrays(np.array([-1]), np.array([np.nan]), np.array([-1]), np.array([-1]), np.array([-1]),
                      np.array([0]), c, np.array([intercept], dtype=np.float64), np.array([10]))


def test_single_node_tree_root_is_the_leaf():
    t = single_node_tree([[1.0, -2.0], [0.0, 0.0]], [0.5, 3.0])
    X = np.array([[1.0, 1.0], [0.0, 0.0], [-2.0, 0.25]])
    out = explain_arrays([t], X, bounds=(np.array([-0.5, 0.0]), np.array([1.0, 2.0])))
    np.testing.assert_array_equal(out["leaf"], np.zeros((3, 1)))
    np.testing.assert_array_equal(t.apply(X), [0, 0, 0])
    np.testing.assert_array_equal(out["attributions"][0], [[1 / 3, -2 / 3], [0.0, 0.0]])
    np.testing.assert_array_equal(out["attributions"][1], np.zeros((2, 2)))
    np.testing.assert_array_equal(out["zero_attribution"], [[False, True], [True, True], [False, True]])
    np.testing.assert_array_equal(out["constant_leaf"], [[False, True]] * 3)
    # y0 = -0.5, 0.5, -2.0 -> clipped to [-0.5, 1]; y1 = 3 -> 2 (a constant leaf saturates too)
    np.testing.assert_array_equal(out["prediction"], [[-0.5, 2.0], [0.5, 2.0], [-0.5, 2.0]])
    np.testing.assert_array_equal(out["saturated"], [[False, True], [False, True], [True, True]])
    np.testing.assert_array_equal(out["combined"], [[1 / 3, 2 / 3], [0.0, 0.0], [2 / 2.5, 0.5 / 2.5]])
    np.testing.assert_array_equal(t.predict(X), [[-0.5, 3.0], [0.5, 3.0], [-2.0, 3.0]])


def test_empty_X_gives_empty_arrays_of_the_right_shapes(tree_and_states):
    t, _ = tree_and_states
    out = explain_arrays([t], np.empty((0, 4)), bounds=(np.full(3, -1.0), np.full(3, 1.0)))
    shapes = {"leaf": (0, 1), "coef": (0, 3, 4), "prediction": (0, 3), "base_values": (0, 3),
              "attributions": (0, 3, 4), "combined": (0, 4), "zero_attribution": (0, 3), "constant_leaf": (0, 3),
              "saturated": (0, 3)}
    assert {k: v.shape for k, v in out.items()} == shapes
    assert out["zero_attribution"].dtype == bool and out["leaf"].dtype == np.int64
    assert t.apply(np.empty((0, 4))).shape == (0,) and t.predict(np.empty((0, 4))).shape == (0, 3)
    assert explain_arrays(split(t), np.empty((0, 4)))["leaf"].shape == (0, 3)


def test_nan_state_goes_right_and_wrong_width_is_refused(tree_and_states):
    t, X = tree_and_states
    Xn = X[:200].copy()
    Xn[::7, 0] = np.nan  # NaN fails every "x <= t"
    np.testing.assert_array_equal(t.apply(Xn), [descend(t, x) for x in Xn])
    with pytest.raises(ValueError, match="features"):
        explain_arrays([t], X[:, :3])


def test_denominators_flag_overflow_and_the_rest_stays_finite(tree_and_states):
    t, X = tree_and_states
    Xo = X[:10].copy()
    Xo[3] = [1e308, -1e308, 1e308, -1e308]
    out = explain_packed(pack_trees([t]), Xo, None, denominators=True)
    leaf = t.apply(Xo)
    ref = np.abs(t.coef[leaf] * Xo[:, None, :]).sum(axis=2)
    ok = np.arange(10) != 3
    np.testing.assert_allclose(out["denominator"][ok], ref[ok], rtol=1e-12)
    assert not np.isfinite(out["denominator"][3]).all() or np.all(t.coef[leaf[3]] == 0.0)
    assert "denominator" not in explain_packed(pack_trees([t]), Xo, None)


def test_pack_trees_refuses_mismatched_trees(tree_and_states):
    t, _ = tree_and_states
    with pytest.raises(ValueError, match="at least one"):
        pack_trees([])
    with pytest.raises(ValueError, match="number of features"):
        pack_trees([t, single_node_tree([[1.0, 2.0]], [0.0])])


# ------------------------------------------------------------------ the explainer's paths agree to the bit
def _explainer(separate: bool) -> tuple[LMTExplainer, np.ndarray]:
    names, outs = ("a", "b", "c"), ("y", "k")

    def f(X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(X)
        return np.column_stack([np.where(X[:, 0] > 0, 2 * X[:, 0] - X[:, 1], 0.5), np.abs(X[:, 2]) * 3 - 1.0])

    bb = BlackBox.from_callable(f, names, outs, name="kinks")
    dom = BoxDomain(names, outs, [-1.0] * 3, [1.0] * 3, [-1.0, -0.8], [1.2, 1.5])
    params = {"max_leaves": 8, "n_samples": 3000, "random_state": 0,
              "feature_groups": {"ab": ["a", "b"], "c": ["c"], "ca": ["c", "a"]}}
    if separate:
        params["multi_output"] = "separate"
    e = LMTExplainer(**params).fit(bb, FitData(dom))
    assert len(e.trees_) == (2 if separate else 1)
    X = np.random.default_rng(2).uniform(-1.1, 1.1, (300, 3))
    X[:20, :2] = 0.0
    return e, X


@pytest.mark.parametrize("separate", [False, True])
def test_explain_explain_batch_and_explain_arrays_agree_bit_for_bit(separate):
    e, X = _explainer(separate)
    arr = e.explain_arrays(X)
    batch = e.explain_batch(X)
    drive = e.surrogate_black_box()(X)
    np.testing.assert_array_equal(bits(drive), bits(arr["prediction"]))
    assert arr["saturated"].any() and arr["constant_leaf"].any()
    for i, x in enumerate(X):
        one = e.explain(x)
        for ex in (one, batch[i]):
            np.testing.assert_array_equal(bits(ex.attributions), bits(arr["attributions"][i]))
            np.testing.assert_array_equal(bits(ex.prediction), bits(arr["prediction"][i]))
            np.testing.assert_array_equal(bits(ex.base_values), bits(arr["base_values"][i]))
            np.testing.assert_array_equal(bits(ex.extras["combined"]), bits(arr["combined"][i]))
            np.testing.assert_array_equal(bits(np.asarray(ex.extras["coef"])), bits(arr["coef"][i]))
            assert ex.extras["saturated"] == arr["saturated"][i].tolist()
            assert ex.extras["zero_attribution"] == arr["zero_attribution"][i].tolist()
            assert ex.extras["constant_leaf"] == arr["constant_leaf"][i].tolist()
            groups = ex.extras["groups"]
            assert groups["names"] == ["ab", "c", "ca"]
            np.testing.assert_array_equal(bits(groups["attributions"]), bits(arr["group_attributions"][i]))
            np.testing.assert_array_equal(bits(groups["combined"]), bits(arr["group_combined"][i]))
        leaf = arr["leaf"][i].tolist()
        assert one.extras["leaf"] == (leaf if len(leaf) > 1 else leaf[0])
    # the groups' sums are their members' attributions summed in feature order (a, b, c), from 0.0
    I = arr["attributions"]
    ref = np.stack([(0.0 + I[..., 0]) + I[..., 1], 0.0 + I[..., 2], (0.0 + I[..., 0]) + I[..., 2]], axis=-1)
    np.testing.assert_array_equal(bits(arr["group_attributions"]), bits(ref))


def test_importing_the_lmt_plugin_does_not_load_numba():
    code = ("import sys; import xaiframe_lmt.plugin, xaiframe_lmt.explainer, xaiframe_lmt.attributions, "
            "xaiframe_lmt.structure; print('numba' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "False"
