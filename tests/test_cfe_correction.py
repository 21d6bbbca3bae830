"""cfe when the tree is wrong about the black box: the local correction, honest counts, "none found", wide states.

The trees here are built by hand over known black-box functions, so what the
tree predicts, what the black box does and where a valid counterfactual lies
are all known.
"""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe.core.budget import Deadline
from xaiframe_cfe import CounterfactualExplainer
from xaiframe_cfe.correction import correct
from xaiframe_cfe.search import Evaluation, LeafIndex
from xaiframe_cfe.solver import Objective
from xaiframe_lmt.serialize import save_tree
from xaiframe_lmt.structure import TreeArrays
from xaiframe_lmt.tree import LinearModelTree

NAMES, OUT = ("p", "q"), ("u",)


def two_leaf_tree(W_left, b_left, W_right, b_right) -> TreeArrays:
    """Root ``p <= 0.5``; leaf 1 left, leaf 2 right; one output."""
    coef = np.zeros((3, 1, 2))
    intercept = np.zeros((3, 1))
    coef[1, 0], intercept[1, 0] = W_left, b_left
    coef[2, 0], intercept[2, 0] = W_right, b_right
    return TreeArrays(np.array([0, -1, -1]), np.array([0.5, np.nan, np.nan]), np.array([1, -1, -1]),
                      np.array([2, -1, -1]), np.array([-1, 0, 0]), np.array([0, 1, 1]), coef, intercept,
                      np.full(3, 100))


#: the tree believes u follows p; the black box's u follows q (a leaf wrong in its slopes, not only its level)
WRONG_TREE = two_leaf_tree([4.0, 0.0], -1.2, [4.0, 0.0], -1.2)


def black_box_q(X: np.ndarray) -> np.ndarray:
    return 2.0 * np.tanh(3.0 * (X[:, 1:2] - 0.5))


class Counting:
    """A black box that counts the states it is asked about."""

    def __init__(self, fn):
        self.fn, self.rows = fn, 0

    def __call__(self, X):
        self.rows += len(X)
        return self.fn(X)


def objective(tau: float = 0.1) -> Objective:
    return Objective(1.0, 1.0, 0.05, "l1", np.ones(2), np.array([4.0]), output_change_fraction=tau)


def _evaluate(fn, z, y, obj):
    def evaluate(Z):
        A = fn(Z)
        ch = obj.change(A, y, y)
        return Evaluation(Z, A, obj.valid(A, y, y), obj.cost(Z - z, A, y, y), ch)
    return evaluate


def test_a_wrong_leaf_fails_on_the_black_box_and_the_correction_finds_one_it_confirms():
    idx = LeafIndex(WRONG_TREE, [0, 0], [1, 1], [-2], [2])
    obj = objective()
    z = np.array([0.3, 0.5])
    bb = Counting(black_box_q)
    y = bb(z[None])[0]
    bb.rows = 0
    evaluate = _evaluate(bb, z, y, obj)
    res = idx.search(z, y, y, obj, evaluate, num_exp=1, max_leaves=64, max_changed=1, candidates_per_leaf=3)
    # the tree's candidates all move p; the black box does not follow p: nothing the tree proposes holds
    assert res.leaf and not any(res.valid) and res.ranked(1) == []
    assert max(res.change) < 1e-12
    tree_states = res.black_box_states
    correct(idx, res, z, y, y, obj, evaluate, num_exp=1, max_changed=1, candidates_per_leaf=3, rounds=2,
            max_leaves=8)
    best = res.ranked(1)
    assert best, "the correction should find a counterfactual the black box confirms"
    i = best[0]
    assert res.stage[i] == "correction" and res.valid[i]
    a = black_box_q(res.state[i][None])[0]
    np.testing.assert_allclose(res.action[i], a)
    assert abs(a[0] - y[0]) >= 0.1 * 4.0  # the black box's own action changed by the threshold
    d = res.state[i] - z
    assert d[0] == 0.0 and d[1] != 0.0  # it changed q, the feature the black box follows
    lo, hi = idx.lo[res.leaf[i]], idx.hi[res.leaf[i]]
    assert np.all(res.state[i] >= lo) and np.all(res.state[i] <= hi)  # inside the leaf's box
    # the tree's own prediction is what is reported as the surrogate's (it is still wrong there)
    np.testing.assert_allclose(res.surrogate_action[i], WRONG_TREE.coef[res.leaf[i], 0] @ res.state[i] - 1.2)
    # every state the black box was asked about is counted, and split by stage
    assert res.black_box_states == bb.rows
    assert res.correction_states == bb.rows - tree_states > 0


def _explainer(tmp_path, tree: TreeArrays, fn, low=(0.0, 0.0), high=(1.0, 1.0), **params):
    path = save_tree(tmp_path / "hand.json", LinearModelTree.from_arrays(tree, feature_names=NAMES,
                                                                           output_names=OUT))
    counting = Counting(fn)
    bb = BlackBox.from_callable(counting, NAMES, OUT, name="known black box")
    dom = BoxDomain(NAMES, OUT, np.array(low), np.array(high), np.array([-2.0]), np.array([2.0]))
    est = CounterfactualExplainer(tree_path=str(path), **params).fit(bb, FitData(dom))
    return est, bb, counting


def test_the_explainer_returns_only_what_the_black_box_confirms(tmp_path):
    est, bb, counting = _explainer(tmp_path, WRONG_TREE, black_box_q, max_features_changed=1)
    x = np.array([0.3, 0.5])
    counting.rows = 0
    ex = est.explain(x)
    assert ex.found and len(ex.counterfactuals) == 1
    c = ex.best
    assert c.valid
    np.testing.assert_allclose(c.cf_action, bb(c.cf_state)[0])
    assert np.max(np.abs(c.delta_action)) / 4.0 >= 0.1
    assert ex.extras["details"][0]["stage"] == "correction"
    st = ex.extras["stage_black_box_states"]
    # the factual action is one call; everything else is counted in black_box_states, per stage
    assert counting.rows == 1 + ex.extras["black_box_states"] + 1  # + the check above
    assert st["tree"] + st["correction"] == ex.extras["black_box_states"] and st["correction"] > 0
    assert ex.extras["corrected_leaves"] >= 1
    assert "correcting the leaf" in est.format_explanation(ex)

    # the requested contrast too: "why this action and not u = 1.5?" (closer to it by the threshold)
    ext = est.explain(x, target=[1.5])
    assert ext.found and ext.extras["details"][0]["stage"] == "correction"
    a_cf = bb(ext.best.cf_state)[0][0]
    assert abs(a_cf - 1.5) <= abs(ext.action[0] - 1.5) - 0.1 * 4.0 + 1e-9

    # without the correction the tree's answer fails on the black box, and the explainer says so
    est.set_params(correction_rounds=0)
    ex0 = est.explain(x)
    assert not ex0.found and ex0.counterfactuals == [] and ex0.best is None
    assert "confirmed none" in ex0.message and ex0.extras["corrected_leaves"] == 0


def test_none_found_is_said_plainly_when_the_black_box_cannot_change(tmp_path):
    est, _, _ = _explainer(tmp_path, WRONG_TREE, lambda X: np.full((len(X), 1), 0.7), max_features_changed=2)
    ex = est.explain(np.array([0.3, 0.5]))
    assert not ex.found and ex.counterfactuals == []
    assert ex.extras["corrected_leaves"] >= 1 and ex.extras["stage_black_box_states"]["correction"] > 0
    assert "local correction" in ex.message and "found none" in ex.message
    assert ex.extras["closest_miss"]["change"] == pytest.approx(0.0, abs=1e-12)


def test_an_ended_budget_stops_the_correction_and_says_so():
    idx = LeafIndex(WRONG_TREE, [0, 0], [1, 1], [-2], [2])
    obj = objective()
    z = np.array([0.3, 0.5])
    y = black_box_q(z[None])[0]
    evaluate = _evaluate(black_box_q, z, y, obj)
    res = idx.search(z, y, y, obj, evaluate, num_exp=1, max_leaves=64, max_changed=1, candidates_per_leaf=3)
    states = res.black_box_states
    correct(idx, res, z, y, y, obj, evaluate, num_exp=1, max_changed=1, candidates_per_leaf=3, rounds=2,
            max_leaves=8, deadline=Deadline(1e-9, start=0.0))  # long over
    assert not res.complete and res.ranked(1) == [] and res.black_box_states == states
    assert res.correction_states == 0


def test_a_factual_state_outside_the_domain_box_keeps_its_own_values(tmp_path):
    # u = 4 p - 2 on both sides, and so is the black box: only q lies outside the domain's box
    tree = two_leaf_tree([4.0, 0.0], -2.0, [4.0, 0.0], -2.0)
    est, _, _ = _explainer(tmp_path, tree, lambda X: np.clip(4.0 * X[:, :1] - 2.0, -2, 2),
                            max_features_changed=1, correction_rounds=0)
    x = np.array([0.3, 1.7])  # q = 1.7 > 1: pulling it into [0, 1] would be a second, unasked-for change
    ex = est.explain(x)
    assert ex.found and ex.best.valid
    assert ex.best.delta_state[1] == 0.0 and ex.best.delta_state[0] != 0.0
    assert ex.extras["details"][0]["stage"] == "tree"


def test_correction_params_are_checked():
    with pytest.raises(ValueError, match="correction_rounds"):
        CounterfactualExplainer(correction_rounds=-1).validate_params()
    with pytest.raises(ValueError, match="correction_leaves"):
        CounterfactualExplainer(correction_leaves=1.5).validate_params()
