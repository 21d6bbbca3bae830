"""Kernel SHAP plugin: exact Shapley values and efficiency, seeding, configuration errors, compliance."""
from __future__ import annotations

from itertools import combinations
from math import factorial

import numpy as np
import pytest

from xaiframe import AttributionExplanation, BlackBox, BoxDomain, FitData, plugins
from xaiframe.testing import check_explainer
from xaiframe_envs.pendulum import PendulumEnv
from xaiframe_envs.plugin import PENDULUM_SPEC
from xaiframe_shap.explainer import KernelShapExplainer

FEATURES = ("a", "b", "c")


def _f(X: np.ndarray) -> np.ndarray:
    """Nonlinear, with interactions; output 1 ignores c entirely."""
    return np.column_stack([np.sin(2 * X[:, 0]) * X[:, 1] + X[:, 2] ** 2 + X[:, 0] * X[:, 1] * X[:, 2],
                            np.tanh(X[:, 0] - 2 * X[:, 1])])


@pytest.fixture(scope="module")
def toy():
    bb = BlackBox.from_callable(_f, FEATURES, ("o1", "o2"))
    dom = BoxDomain(FEATURES, ("o1", "o2"), [-1, -1, -1], [1, 1, 1], [-2, -2], [2, 2])
    return bb, FitData(dom)


@pytest.fixture(scope="module")
def pendulum():
    return PENDULUM_SPEC.load_agent(), FitData(PendulumEnv())


def exact_shapley(f, x: np.ndarray, background: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Brute-force Shapley values (outputs, features) of v(S) = E_b[f(x_S, b_rest)] over a weighted background."""
    w = weights / weights.sum()
    m = len(x)

    def v(subset: tuple[int, ...]) -> np.ndarray:
        Z = background.copy()
        Z[:, list(subset)] = x[list(subset)]
        return (w[:, None] * f(Z)).sum(axis=0)

    phi = np.zeros((len(v(())), m))
    for i in range(m):
        others = [j for j in range(m) if j != i]
        for r in range(m):
            for s in combinations(others, r):
                phi[:, i] += factorial(r) * factorial(m - r - 1) / factorial(m) * (v(s + (i,)) - v(s))
    return phi


def test_exact_enumeration_gives_shapley_values_and_efficiency(toy):
    bb, data = toy
    est = KernelShapExplainer(n_background=30, n_background_states=500, random_state=0).fit(bb, data)
    bg, w = est.background_.data, est.background_.weights
    np.testing.assert_allclose(est.expected_value_, (w[:, None] * _f(bg)).sum(0) / w.sum(), atol=1e-12)
    for x in data.domain.sample_states(5, np.random.default_rng(1)):
        e = est.explain(x)
        assert isinstance(e, AttributionExplanation) and e.extras["exact_enumeration"]
        assert e.attributions.shape == (2, 3)
        np.testing.assert_allclose(e.prediction, _f(x[None])[0], atol=0)
        np.testing.assert_allclose(e.attributions.sum(axis=1), e.prediction - e.base_values, atol=1e-6)
        np.testing.assert_allclose(e.attributions, exact_shapley(_f, x, bg, w), atol=1e-6)
        assert e.attributions[1, 2] == pytest.approx(0.0, abs=1e-9)  # dummy feature: o2 ignores c


def test_exact_on_the_pendulum_agent(pendulum):
    bb, data = pendulum
    est = KernelShapExplainer(n_background=25, n_background_states=500, random_state=0).fit(bb, data)
    bg, w = est.background_.data, est.background_.weights
    for x in data.domain.sample_states(4, np.random.default_rng(2)):
        e = est.explain(x)
        np.testing.assert_allclose(e.prediction, bb(x)[0], atol=0)
        np.testing.assert_allclose(e.attributions.sum(axis=1), e.prediction - e.base_values, atol=1e-6)
        np.testing.assert_allclose(e.attributions, exact_shapley(bb, x, bg, w), atol=1e-5)


def test_all_outputs_in_one_call_match_single_output_explanations(toy):
    bb, data = toy
    both = KernelShapExplainer(n_background=20, n_background_states=300, random_state=3).fit(bb, data)
    x = np.array([0.4, -0.7, 0.2])
    e = both.explain(x)
    for k, name in enumerate(bb.output_names):
        single = BlackBox.from_callable(lambda X, k=k: _f(X)[:, k], FEATURES, (name,))
        one = KernelShapExplainer(n_background=20, n_background_states=300, random_state=3).fit(single, data)
        np.testing.assert_allclose(one.explain(x).attributions[0], e.attributions[k], atol=1e-10)


def test_sampled_coalitions_are_seeded_and_leave_global_rng_alone(toy):
    bb, data = toy
    kw = dict(n_background=20, n_background_states=300, nsamples=4, backend="shap")  # shap's sampling
    a = KernelShapExplainer(random_state=0, **kw).fit(bb, data)
    b = KernelShapExplainer(random_state=0, **kw).fit(bb, data)
    X = data.domain.sample_states(4, np.random.default_rng(5))
    np.random.seed(99)
    before = np.random.get_state()[1].copy()
    first = [a.explain(x) for x in X]
    assert np.array_equal(np.random.get_state()[1], before)
    assert not first[0].extras["exact_enumeration"] and first[0].extras["nsamples"] == 4
    # same seed, reversed order: same explanations (they depend on the state, not on call history)
    for x, e in zip(X[::-1], b.explain_batch(X[::-1])):
        np.testing.assert_array_equal(e.attributions, first[int(np.where((X == x).all(1))[0][0])].attributions)
    # efficiency holds even when sampling
    for e in first:
        np.testing.assert_allclose(e.attributions.sum(1), e.prediction - e.base_values, atol=1e-6)


@pytest.mark.parametrize("params, match", [
    ({"n_background": 0}, "n_background"),
    ({"n_background": 2.5}, "n_background"),
    ({"n_background_states": -1}, "n_background_states"),
    ({"n_background": 50, "n_background_states": 10}, "n_background=50"),
    ({"nsamples": -3}, "nsamples"),
    ({"nsamples": "many"}, "nsamples"),
    ({"nsamples": True}, "nsamples"),
    ({"l1_reg": "bogus"}, "l1_reg"),
    ({"l1_reg": -0.1}, "l1_reg"),
    ({"random_state": -1}, "random_state"),
    ({"random_state": "zero"}, "random_state"),
    ({"use_trajectory_states": "yes"}, "use_trajectory_states"),
])
def test_bad_configuration_is_a_clear_value_error(toy, params, match):
    bb, data = toy
    est = KernelShapExplainer(**params)
    assert est.get_params()[next(iter(params))] == params[next(iter(params))]  # stored untouched
    with pytest.raises(ValueError, match=f"^shap_kernel: .*{match}"):
        est.fit(bb, data)


def test_l1_num_features_beyond_the_black_box_fails_in_fit(toy):
    bb, data = toy
    est = KernelShapExplainer(n_background=5, n_background_states=50, l1_reg=f"num_features({bb.n_features + 1})")
    assert est.validate_params() is None  # the feature count needs the black box
    with pytest.raises(ValueError, match="selects more features than the black box has"):
        est.fit(bb, data)


def test_trajectory_states_only_when_asked(toy):
    bb, data = toy
    traj = np.full((50, 3), 0.9)
    with_traj = FitData(data.domain, trajectory_states=traj)
    off = KernelShapExplainer(n_background=10, n_background_states=100, random_state=0).fit(bb, with_traj)
    on = KernelShapExplainer(n_background=10, n_background_states=100, use_trajectory_states=True,
                             random_state=0).fit(bb, with_traj)
    assert len(off.background_states_) == 100 and len(on.background_states_) == 150


def test_check_explainer_on_toy_and_agent(toy, pendulum):
    for bb, data in (toy, pendulum):
        check_explainer(KernelShapExplainer(n_background=20, n_background_states=300, random_state=0), bb, data)
        check_explainer(KernelShapExplainer(n_background=20, n_background_states=300, nsamples=4,
                                            random_state=1), bb, data)


def test_plugin_discovered_through_entry_points():
    plugins.reset_plugin_manager()
    info = plugins.explainers()["shap_kernel"]
    assert info.obj is KernelShapExplainer and info.plugin == "shap_kernel" and info.kind == "attribution"
    assert KernelShapExplainer.tags.efficiency and KernelShapExplainer.tags.model_agnostic
