"""The ``cfe`` explainer: compliance, black-box confirmation, contrast mode, feasibility, bad input, words, CLI."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from xaiframe import BlackBox, Counterfactual, CounterfactualExplanation, FitData
from xaiframe.plugins import get_environment, get_explainer
from xaiframe.core.rollout import rollout_states
from xaiframe.testing import check_explainer
from xaiframe_cfe import CircleConstraint, CounterfactualExplainer, describe, format_explanation

torch.set_num_threads(1)

SMALL = dict(n_samples=1500, max_leaves=12, min_samples_leaf=20)


def test_check_explainer_passes(toy_bb, toy_data):
    check_explainer(CounterfactualExplainer(**SMALL), toy_bb, toy_data)


def test_registered_as_cfe():
    assert get_explainer("cfe") is CounterfactualExplainer
    assert CounterfactualExplainer.tags.kind == "counterfactual" and CounterfactualExplainer.tags.surrogate


def _leaf_box(est, leaf):
    return est.index_.lo[leaf], est.index_.hi[leaf]


def test_counterfactuals_are_the_black_boxs_and_lie_in_their_leaf(toy_env, toy_bb, toy_data):
    est = CounterfactualExplainer(num_exp=3, **SMALL).fit(toy_bb, toy_data)
    rng = np.random.default_rng(0)
    n_found = 0
    for x in toy_env.sample_states(30, rng):
        ex = est.explain(x)
        np.testing.assert_allclose(ex.action, toy_bb(x)[0])
        assert len({c.leaf for c in ex.counterfactuals}) == len(ex.counterfactuals)  # one per leaf
        for c in ex.counterfactuals:
            np.testing.assert_allclose(c.cf_action, toy_bb(c.cf_state)[0])
            lo, hi = _leaf_box(est, c.leaf)
            assert est.tree_.apply(c.cf_state[None])[0] == c.leaf
            assert np.all(c.cf_state >= lo) and np.all(c.cf_state <= hi)
            assert np.all(c.cf_state >= toy_env.state_low) and np.all(c.cf_state <= toy_env.state_high)
            assert np.all(np.abs(c.surrogate_action) <= 2.0 + 1e-9)  # action bounds on the tree's prediction
            assert c.valid == (np.max(np.abs(c.delta_action)) / 4.0 >= 0.1)
        costs = [c.cost for c in ex.counterfactuals if c.valid]
        assert costs == sorted(costs)
        n_found += ex.found
    assert n_found >= 28


def test_black_box_action_is_reported_when_the_tree_disagrees(tmp_path, toy_env, toy_bb, toy_data):
    from xaiframe_lmt.serialize import save_tree
    from xaiframe_lmt.tree import LinearModelTree

    # a tree fitted to the toy policy, explaining a different black box: the tree only locates states
    X = toy_env.sample_states(2000, np.random.default_rng(1))
    tree = LinearModelTree(max_leaves=12, feature_names=("p", "v"), output_names=("force",),
                           random_state=0).fit(X, toy_bb(X))
    path = save_tree(tmp_path / "tree.json", tree)
    other = BlackBox.from_callable(lambda A: 2.0 * np.tanh(3.0 * A[:, :1] - 2.0 * A[:, 1:2]), ("p", "v"),
                                   ("force",), name="other policy")
    est = CounterfactualExplainer(tree_path=str(path), num_exp=2).fit(other, toy_data)
    disagree = 0
    for x in toy_env.sample_states(20, np.random.default_rng(2)):
        ex = est.explain(x)
        np.testing.assert_allclose(ex.action, other(x)[0])
        for c in ex.counterfactuals:
            np.testing.assert_allclose(c.cf_action, other(c.cf_state)[0])
            np.testing.assert_allclose(c.surrogate_action, tree.predict(c.cf_state[None])[0], atol=1e-9)
            disagree += bool(np.abs(c.surrogate_action - c.cf_action).max() > 0.5)
    assert disagree > 0


def test_tree_path_must_match_the_search_space(tmp_path, toy_env, toy_bb, toy_data):
    from xaiframe_lmt.serialize import save_tree
    from xaiframe_lmt.tree import LinearModelTree

    X = toy_env.sample_states(500, np.random.default_rng(1))
    tree = LinearModelTree(max_leaves=4, feature_names=("a", "b"), output_names=("force",)).fit(X, toy_bb(X))
    path = save_tree(tmp_path / "tree.json", tree)
    with pytest.raises(ValueError, match="search runs on"):
        CounterfactualExplainer(tree_path=str(path)).fit(toy_bb, toy_data)


def test_contrast_mode_moves_the_action_towards_the_target(toy_env, toy_bb, toy_data):
    est = CounterfactualExplainer(**SMALL).fit(toy_bb, toy_data)
    target = np.array([1.5])
    hits = 0
    for x in toy_env.sample_states(30, np.random.default_rng(3)):
        ex = est.explain(x, target=target)
        assert ex.extras["mode"] == "contrast"
        if not ex.found:
            continue
        hits += 1
        a, a_cf = ex.action, ex.best.cf_action
        assert abs(a_cf[0] - 1.5) <= abs(a[0] - 1.5) - 0.1 * 4.0 + 1e-9  # closer by the threshold
    assert hits >= 20
    # the parameter form gives the same result as the keyword
    est2 = CounterfactualExplainer(target=[1.5], **SMALL).fit(toy_bb, toy_data)
    x = np.array([0.5, 0.3])
    np.testing.assert_allclose(est2.explain(x).best.cf_state, est.explain(x, target=target).best.cf_state)


def test_contrast_with_the_current_action_says_so(toy_bb, toy_data):
    est = CounterfactualExplainer(**SMALL).fit(toy_bb, toy_data)
    x = np.array([0.2, -0.1])
    ex = est.explain(x, target=toy_bb(x)[0])
    assert not ex.found and "already within" in ex.message


def test_no_valid_counterfactual_is_said_explicitly(toy_bb, toy_data):
    # a full-range change of the force cannot happen from force 0: nothing is valid
    est = CounterfactualExplainer(validity_threshold=1.0, max_leaves_searched=3, **SMALL).fit(toy_bb, toy_data)
    ex = est.explain(np.zeros(2))
    assert not ex.found
    assert "no valid counterfactual" in ex.message and "3 leaves" in ex.message
    assert ex.extras["leaves_searched"] == 3
    # only counterfactuals the black box confirms are reported; the closest miss is described, not returned
    assert ex.counterfactuals == [] and ex.best is None
    miss = ex.extras["closest_miss"]
    assert 0.0 <= miss["change"] < 1.0 and f"{miss['change']:.1%}" in ex.message
    assert ex.extras["corrected_leaves"] >= 1 and "local correction" in ex.message
    assert est.summary_extras()["validity_rate"] == 0.0


def test_summary_extras_count_the_explanations_since_fit(toy_env, toy_bb, toy_data):
    est = CounterfactualExplainer(**SMALL).fit(toy_bb, toy_data)
    exs = [est.explain(x) for x in toy_env.sample_states(10, np.random.default_rng(4))]
    extra = est.summary_extras()
    assert extra["validity_rate"] == pytest.approx(np.mean([e.found for e in exs]))
    assert extra["leaves_searched"] == pytest.approx(np.mean([e.extras["leaves_searched"] for e in exs]))
    assert extra["feasibility_rate"] == 1.0  # no constraints: nothing known to be violated
    est.fit(toy_bb, toy_data)
    assert np.isnan(est.summary_extras()["validity_rate"])


@pytest.mark.parametrize("params,match", [
    (dict(norm="l3"), "norm"),
    (dict(validity_threshold=0.0), "validity_threshold"),
    (dict(validity_threshold=1.5), "validity_threshold"),
    (dict(num_exp=0), "num_exp"),
    (dict(max_features_changed=0), "max_features_changed"),
    (dict(sparsity_weight=-1.0), "sparsity_weight"),
    (dict(output_weight=0.0), "output_weight"),
    (dict(target=[5.0]), "impossible target"),
    (dict(target=[0.0, 1.0]), "target must have 1"),
    (dict(constraints="no_such_constraint"), "unknown constraint"),
    (dict(feature_map="no_such_map"), "unknown feature_map"),
    (dict(constraints=[CircleConstraint("p", "v", 1.0), CircleConstraint("p", "v", 0.5)]), "contradict"),
    (dict(constraints=[CircleConstraint("p", "q", 1.0)]), "does not have"),
])
def test_bad_parameters_fail_in_fit(params, match, toy_bb, toy_data):
    est = CounterfactualExplainer(**{**SMALL, **params})
    with pytest.raises(ValueError, match=match):
        est.fit(toy_bb, toy_data)


def test_bad_input_to_explain(toy_bb, toy_data):
    est = CounterfactualExplainer(**SMALL).fit(toy_bb, toy_data)
    for bad, match in ((np.zeros(3), "2 features"), (np.array([np.nan, 0.0]), "non-finite"),
                       (np.zeros((2, 2)), "one state")):
        with pytest.raises(ValueError, match=match):
            est.explain(bad)
    for target, match in (([3.0], "impossible target"), ([np.nan], "finite"), ([1.0, 1.0], "1 entries"),
                          ("fast", "action vector")):
        with pytest.raises(ValueError, match=match):
            est.explain(np.zeros(2), target=target)


# ------------------------------------------------------------------- pendulum
@pytest.fixture(scope="module")
def pendulum():
    spec = get_environment("pendulum")
    env = spec.make_env()
    bb = spec.load_agent()
    traj = rollout_states(env, bb, 2, seed=100)
    test = rollout_states(env, bb, 1, seed=7)[::5]
    return env, bb, FitData(env, traj, "pendulum"), test


def circle_residual(X):
    X = np.atleast_2d(X)
    return np.abs(X[:, 0] ** 2 + X[:, 1] ** 2 - 1.0)


@pytest.mark.parametrize("params", [dict(feature_map="pendulum_angle", check_constraints="pendulum_circle"),
                                    dict(constraints="pendulum_circle")])
def test_pendulum_counterfactuals_are_feasible_with_the_map_or_the_constraint(pendulum, params):
    env, bb, data, test = pendulum
    est = CounterfactualExplainer(n_samples=3000, max_leaves=48, **params).fit(bb, data)
    found = 0
    for x in test:
        ex = est.explain(x)
        found += ex.found
        for c in ex.counterfactuals:
            assert circle_residual(c.cf_state)[0] <= 1e-6
            assert c.feasible
            # the float32 network differs by ~1e-7 between batched and single calls
            np.testing.assert_allclose(c.cf_action, bb(c.cf_state)[0], atol=1e-5)
    assert found >= 0.9 * len(test)
    assert est.summary_extras()["feasibility_rate"] == 1.0


def test_pendulum_feasibility_flag_without_map_or_constraint(pendulum):
    env, bb, data, test = pendulum
    est = CounterfactualExplainer(n_samples=3000, max_leaves=48, check_constraints="pendulum_circle").fit(bb, data)
    flags = []
    for x in test:
        for c in est.explain(x).counterfactuals:
            assert c.feasible == (circle_residual(c.cf_state)[0] <= 1e-6)
            flags.append(c.feasible)
    assert not all(flags)  # sparse changes of x or y leave the circle (Paper E §4)


def test_engineered_deltas_and_sentence(pendulum):
    env, bb, data, test = pendulum
    est = CounterfactualExplainer(n_samples=3000, max_leaves=48, feature_map="pendulum_angle").fit(bb, data)
    ex = est.explain(test[3])
    d = ex.extras["details"][0]
    z = np.array(ex.extras["engineered_factual"])
    theta = np.arctan2(ex.best.cf_state[1], ex.best.cf_state[0])
    np.testing.assert_allclose(z + np.array(d["engineered_delta"]), [theta, ex.best.cf_state[2]], atol=1e-9)
    text = describe(ex, env.feature_units, env.action_units)
    assert text.startswith("if ") and "torque would have been" in text and "N·m" in text
    assert "theta" in text and " x " not in text  # the engineered features, not the tip coordinates


# ------------------------------------------------------------------- words
def _explanation(delta_state, delta_action, valid=True, feasible=True):
    x, a = np.array([1.0, 0.0, 0.5]), np.array([1.0])
    cf = Counterfactual(x + delta_state, a + delta_action, np.asarray(delta_state, float),
                        np.asarray(delta_action, float), valid=valid, feasible=feasible, leaf=3)
    return CounterfactualExplanation("cfe", x, a, [cf], ("x", "y", "theta_dot"), ("torque",), found=valid,
                                     extras={"leaves_searched": 2, "black_box_states": 6})


def test_describe_reads_like_the_issue():
    units = ("m", "m", "rad/s")
    ex = _explanation([0.0, 0.0, 0.8], [-1.1])
    assert describe(ex, units, ("N·m",)) == "if theta_dot had been 0.8 rad/s higher, torque would have been 1.1 N·m lower"
    ex = _explanation([-0.25, 0.0, 0.8], [0.3])
    assert describe(ex, units, ("N·m",)) == ("if x had been 0.25 m lower and theta_dot 0.8 rad/s higher, "
                                             "torque would have been 0.3 N·m higher")
    ex = _explanation([0.0, 0.5, 0.0], [0.3], valid=False, feasible=False)
    text = describe(ex, units, ("N·m",))
    assert "not a valid counterfactual" in text and "infeasible" in text
    with pytest.raises(ValueError, match="units"):
        describe(ex, ("m",), ("N·m",))


def test_format_explanation_for_the_cli(pendulum):
    env = pendulum[0]
    text = format_explanation(_explanation([0.0, 0.0, 0.8], [-1.1]), env)
    assert "theta_dot had been 0.8 rad/s higher" in text and "leaf 3" in text and "searched 2 leaves" in text
    assert CounterfactualExplainer.format_explanation(_explanation([0.0, 0.0, 0.8], [-1.1]), env) == text
    empty = CounterfactualExplanation("cfe", np.zeros(3), np.zeros(1), [], ("x", "y", "theta_dot"), ("torque",),
                                      found=False, message="nothing within 64 leaves")
    assert "no valid counterfactual: nothing within 64 leaves" in format_explanation(empty, env)


def test_cli_explain_prints_the_counterfactual(capsys):
    from xaiframe.cli.main import main

    code = main(["explain", "--env", "pendulum", "--method", "cfe", "--state", "0.8,0.6,-1.0",
                 "--set", "cfe.n_samples=2000", "--set", "cfe.max_leaves=32", "--set", "cfe.feature_map=pendulum_angle"])
    out = capsys.readouterr().out
    assert code == 0
    assert "counterfactual 1" in out and "would have been" in out and "(black box)" in out


def test_on_docking_cfe_searches_the_tree_lmt_uses_and_the_agent_confirms_it():
    """compare --env docking gives cfe the shipped on-policy tree (the lmt's, 1 000 leaves), not a 64-leaf tree of
    sampled states that was off the agent at 41 % of its factual states; a tree parameter, a feature map or
    use_shipped=False asks for a tree of its own."""
    from xaiframe.cli.common import make_explainer
    from xaiframe_lmt import load_tree, shipped_tree
    from xaiframe_lmt import explainer as lmt_explainer

    spec = get_environment("docking")
    env = spec.make_env()
    bb = spec.load_agent()
    data = FitData(env, None, env_name="docking")
    e = make_explainer(spec, "cfe", {}, seed=1_000_000, domain=env).fit(bb, data)
    extras = e.summary_extras()
    assert extras["tree_source"] == "shipped" and extras["tree_leaves"] == 1000
    shipped = load_tree(lmt_explainer.SHIPPED_TREE_DIR / "docking.json")
    np.testing.assert_array_equal(e.tree_.threshold, shipped.tree_.threshold)
    assert shipped_tree("docking", bb)[0] is not None
    X = rollout_states(env, bb, 1, seed=2_000_000)[::40][:6]
    n_valid = 0
    for x in X:
        ex = e.explain(x)
        n_valid += sum(cf.valid for cf in ex.counterfactuals)
        for cf in ex.counterfactuals:
            np.testing.assert_allclose(cf.cf_action, bb(cf.cf_state[None])[0], atol=1e-3)  # float32, batched
            if cf.valid:
                gap = np.abs(cf.cf_action - bb(x[None])[0]) / (env.action_high - env.action_low)
                assert gap.max() >= e.validity_threshold
    assert n_valid >= len(X) - 1
    own = make_explainer(spec, "cfe", {"max_leaves": 16, "n_samples": 2000}, seed=0, domain=env).fit(bb, data)
    assert own.summary_extras()["tree_source"] == "fitted" and own.summary_extras()["tree_leaves"] <= 16
    off = make_explainer(spec, "cfe", {"use_shipped": False}, seed=0, domain=env).fit(bb, data)
    assert off.summary_extras()["tree_source"] == "fitted" and off.summary_extras()["tree_leaves"] == 64
    # another agent: the shipped tree does not fit, cfe says why and builds its own
    other = BlackBox.from_callable(lambda S: bb(S) * 0.5, bb.feature_names, bb.output_names)
    mine = make_explainer(spec, "cfe", {}, seed=0, domain=env).fit(other, data)
    assert mine.summary_extras()["tree_source"] == "fitted"
    assert "built for another agent" in mine.summary_extras()["shipped_skipped"]


def test_a_feature_map_keeps_cfe_on_its_own_tree(pendulum):
    env, bb, data, _ = pendulum
    e = CounterfactualExplainer(feature_map="pendulum_angle", n_samples=2000, max_leaves=16)
    e.fit(bb, FitData(env, data.trajectory_states, env_name="pendulum"))
    assert e.summary_extras()["tree_source"] == "fitted" and e.summary_extras()["feature_map"] is not None
