"""LIME plugin: seeded reproducibility, additive reading of the local model, configuration errors, compliance."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe import AttributionExplanation, BlackBox, BoxDomain, FitData, plugins
from xaiframe.testing import check_explainer
from xaiframe_envs.pendulum import PendulumEnv
from xaiframe_envs.plugin import PENDULUM_SPEC
from xaiframe_lime.explainer import LimeExplainer

FEATURES = ("a", "b", "c")
W = np.array([[2.0, -1.0, 0.0], [0.5, 0.0, 3.0]])


def _linear(X: np.ndarray) -> np.ndarray:
    return X @ W.T + np.array([0.3, -0.2])


@pytest.fixture(scope="module")
def toy():
    bb = BlackBox.from_callable(_linear, FEATURES, ("o1", "o2"))
    dom = BoxDomain(FEATURES, ("o1", "o2"), [-1, -1, -1], [1, 1, 1], [-5, -5], [5, 5])
    return bb, FitData(dom)


@pytest.fixture(scope="module")
def pendulum():
    return PENDULUM_SPEC.load_agent(), FitData(PendulumEnv())


def test_same_seed_same_attributions_regardless_of_call_order(pendulum):
    bb, data = pendulum
    X = data.domain.sample_states(3, np.random.default_rng(0))
    a = LimeExplainer(num_samples=1000, random_state=7).fit(bb, data)
    b = LimeExplainer(num_samples=1000, random_state=7).fit(bb, data)
    forward = [a.explain(x) for x in X]
    backward = [b.explain(x) for x in X[::-1]][::-1]
    for e, f in zip(forward, backward):
        np.testing.assert_array_equal(e.attributions, f.attributions)
        np.testing.assert_array_equal(e.base_values, f.base_values)
    np.testing.assert_array_equal(a.explain(X[0]).attributions, forward[0].attributions)
    other = LimeExplainer(num_samples=1000, random_state=8).fit(bb, data).explain(X[0])
    assert not np.allclose(other.attributions, forward[0].attributions)  # the seed really drives the sampling


def test_attributions_add_up_to_limes_local_prediction(pendulum):
    bb, data = pendulum
    est = LimeExplainer(num_samples=2000, random_state=0).fit(bb, data)
    for x in data.domain.sample_states(3, np.random.default_rng(1)):
        e = est.explain(x)
        assert isinstance(e, AttributionExplanation) and e.attributions.shape == (1, 3)
        np.testing.assert_allclose(e.base_values + e.attributions.sum(1), e.extras["local_prediction"], atol=1e-9)
        np.testing.assert_allclose(e.prediction, bb(x)[0], atol=1e-6)
        assert len(e.extras["score"]) == 1 and e.extras["score"][0] <= 1.0


def test_recovers_a_linear_model_without_discretization(toy):
    """On f(x) = W x + c, LIME's ridge fit on standardised features gives W_f (x_f - mean_f) per feature."""
    bb, data = toy
    est = LimeExplainer(discretize_continuous=False, random_state=0).fit(bb, data)
    x = np.array([0.6, -0.4, 0.9])
    e = est.explain(x)
    mean = est.background_.mean(axis=0)
    np.testing.assert_allclose(e.attributions, W * (x - mean), atol=0.02)
    assert min(e.extras["score"]) > 0.999
    np.testing.assert_allclose(e.base_values, _linear(mean[None])[0], atol=0.02)


def test_discretized_attributions_follow_the_bins(toy):
    bb, data = toy
    e = LimeExplainer(random_state=0).fit(bb, data).explain(np.array([0.9, -0.9, 0.0]))
    # o1 = 2a - b: a in its top quartile and b in its bottom quartile both push o1 up; c does nothing
    assert e.attributions[0, 0] > 0.5 and e.attributions[0, 1] > 0.3
    assert abs(e.attributions[0, 2]) < 0.1 * abs(e.attributions[0, 0])
    # o2 = 0.5a + 3c: b does nothing
    assert abs(e.attributions[1, 1]) < 0.1 * np.abs(e.attributions[1]).max()


def test_one_neighbourhood_per_state_shared_by_all_outputs(toy):
    bb, data = toy
    est = LimeExplainer(num_samples=500, random_state=0).fit(bb, data)
    calls, evals = bb.n_calls, bb.n_evaluations
    est.explain(np.array([0.1, 0.2, 0.3]))
    assert bb.n_calls - calls == 1 and bb.n_evaluations - evals == 500


@pytest.mark.parametrize("params, match", [
    ({"num_samples": 5000.0}, "num_samples"),
    ({"num_samples": "5000"}, "num_samples"),
    ({"num_samples": 0}, "num_samples"),
    ({"n_background": 0}, "n_background"),
    ({"kernel_width": -1.0}, "kernel_width"),
    ({"kernel_width": float("nan")}, "kernel_width"),
    ({"discretizer": "bogus"}, "discretizer"),
    ({"discretize_continuous": "yes"}, "discretize_continuous"),
    ({"random_state": -2}, "random_state"),
    ({"random_state": 1.5}, "random_state"),
    ({"discretizer": "entropy"}, "needs class labels"),
    ({"kernel_width": 1e-9}, "kernel_width"),
])
def test_bad_configuration_is_a_clear_value_error(toy, params, match):
    bb, data = toy
    with pytest.raises(ValueError, match=f"^lime: .*{match}"):
        LimeExplainer(**params).fit(bb, data)


def test_entropy_discretizer_is_fine_without_discretization(toy):
    bb, data = toy
    est = LimeExplainer(num_samples=300, n_background=200, discretizer="entropy", discretize_continuous=False,
                        random_state=0).fit(bb, data)
    assert np.all(np.isfinite(est.explain(np.zeros(3)).attributions))


def test_check_explainer_on_toy_and_agent(toy, pendulum):
    for bb, data in (toy, pendulum):
        check_explainer(LimeExplainer(num_samples=500, n_background=300, random_state=0), bb, data)
    check_explainer(LimeExplainer(num_samples=500, n_background=300, discretize_continuous=False,
                                  random_state=0), *pendulum)


def test_plugin_discovered_through_entry_points():
    plugins.reset_plugin_manager()
    info = plugins.explainers()["lime"]
    assert info.obj is LimeExplainer and info.plugin == "lime" and info.kind == "attribution"
    assert not LimeExplainer.tags.efficiency


def test_lime_backend_is_bit_identical_to_the_lime_package(toy, pendulum):
    """``backend="lime"`` is lime's ``explain_instance`` itself, reseeded per state, each output replaying one stream."""
    from lime.lime_tabular import LimeTabularExplainer

    from xaiframe.core.seeding import state_seed

    for (bb, data), params in ((toy, {}), (pendulum, {}), (toy, {"discretize_continuous": False})):
        est = LimeExplainer(num_samples=700, n_background=300, random_state=5, backend="lime", **params).fit(bb, data)
        rs = np.random.RandomState(0)
        ref = LimeTabularExplainer(est.background_, mode="regression", feature_names=list(bb.feature_names),
                                   discretize_continuous=params.get("discretize_continuous", True),
                                   feature_selection="none", random_state=rs)
        for x in data.domain.sample_states(2, np.random.default_rng(4)):
            e = est.explain(x)
            rs.seed(state_seed(5, x))
            state = rs.get_state()
            for k in range(len(bb.output_names)):
                rs.set_state(state)
                exp = ref.explain_instance(x, lambda X, k=k: bb(X)[:, k], num_features=len(bb.feature_names),
                                           num_samples=700)
                z = np.asarray(exp.domain_mapper.scaled_row, dtype=np.float64)
                want = np.zeros(len(z))
                for f, c in exp.local_exp[1]:
                    want[f] = c * z[f]
                np.testing.assert_array_equal(e.attributions[k], want)
                assert e.base_values[k] == exp.intercept[1] and e.extras["score"][k] == exp.score


def test_check_explainer_on_the_lime_backend(pendulum):
    check_explainer(LimeExplainer(num_samples=500, n_background=300, random_state=0, backend="lime"), *pendulum)
