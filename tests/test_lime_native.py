"""The native LIME backend: LIME's estimator in numpy, one neighbourhood for all outputs, agreeing with lime in
distribution (over seeds) rather than per seed."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe import AttributionExplanation, BlackBox, BoxDomain, FitData
from xaiframe_envs.pendulum import PendulumEnv
from xaiframe_envs.plugin import PENDULUM_SPEC
from xaiframe_lime.explainer import LimeExplainer, _NativeNeighbourhood

FEATURES = ("a", "b", "c")
N_SEEDS = 40


def _bumpy(X: np.ndarray) -> np.ndarray:
    """Non-linear in every feature, so the shape of the undiscretized distribution matters, not only its mean."""
    return np.stack([np.sin(2 * X[:, 0]) + X[:, 1] ** 2, np.tanh(3 * X[:, 2]) - X[:, 0] * X[:, 1]], axis=1)


@pytest.fixture(scope="module")
def toy():
    bb = BlackBox.from_callable(_bumpy, FEATURES, ("o1", "o2"))
    dom = BoxDomain(FEATURES, ("o1", "o2"), [-1, -1, -1], [1, 1, 1], [-5, -5], [5, 5])
    return bb, FitData(dom)


@pytest.fixture(scope="module")
def pendulum():
    return PENDULUM_SPEC.load_agent(), FitData(PendulumEnv())


def _over_seeds(bb, data, x, **params):
    out = {}
    for backend in ("native", "lime"):
        out[backend] = np.stack([LimeExplainer(backend=backend, random_state=s, **params).fit(bb, data)
                                 .explain(x).attributions for s in range(N_SEEDS)])
    return out["native"], out["lime"]


@pytest.mark.parametrize("params", [
    {},  # LIME's default: quartile bins
    {"discretizer": "decile"},
    {"discretize_continuous": False},
    {"discretize_continuous": False, "sample_around_instance": True, "kernel_width": 1.0},
], ids=["quartile", "decile", "continuous", "around-instance"])
def test_native_and_lime_agree_in_mean_over_seeds(toy, params):
    """Per seed the two differ (other random streams); over 40 seeds the mean coefficients agree within a few
    standard errors of the mean of the paired differences (each seed shares the background of both)."""
    bb, data = toy
    for x in (np.array([0.6, -0.4, 0.9]), np.array([-0.2, 0.7, -0.8])):
        nat, ref = _over_seeds(bb, data, x, num_samples=800, n_background=400, **params)
        d = nat - ref
        sem = d.std(axis=0, ddof=1) / np.sqrt(N_SEEDS)
        z = np.abs(d.mean(axis=0)) / np.maximum(sem, 1e-12)
        assert np.all(z < 4.5), (z, nat.mean(0), ref.mean(0))
        assert np.abs(nat.mean(0) - ref.mean(0)).max() < 0.05 * np.abs(ref.mean(0)).max() + 0.01


def test_native_and_lime_agree_in_mean_on_the_agent(pendulum):
    bb, data = pendulum
    x = data.domain.sample_states(1, np.random.default_rng(3))[0]
    nat, ref = _over_seeds(bb, data, x, num_samples=800, n_background=400)
    d = nat - ref
    sem = d.std(axis=0, ddof=1) / np.sqrt(N_SEEDS)
    assert np.all(np.abs(d.mean(axis=0)) < 4.5 * np.maximum(sem, 1e-12))


def test_undiscretize_reproduces_limes_truncated_normal_in_distribution():
    from lime.discretize import QuartileDiscretizer
    from scipy.stats import ks_2samp

    rng = np.random.default_rng(0)
    X = np.c_[rng.normal(size=2000), rng.exponential(size=2000), rng.uniform(-1, 1, 2000)]
    native = _NativeNeighbourhood(X, None, "quartile", False)
    ref = QuartileDiscretizer(X, [], ["a", "b", "c"], random_state=np.random.RandomState(0))
    for f in range(3):
        np.testing.assert_allclose(native.qts[f], np.unique(np.percentile(X[:, f], [25, 50, 75])))
    for v in range(4):
        bins = np.full((4000, 3), v)
        mine = native.undiscretize(rng, bins)
        theirs = ref.undiscretize(bins.astype(float))
        for f in range(3):
            assert ks_2samp(mine[:, f], theirs[:, f]).pvalue > 1e-3, (v, f)
            lo = -np.inf if v == 0 else native.qts[f][v - 1]
            hi = np.inf if v == 3 else native.qts[f][v]
            assert np.all(mine[:, f] >= min(lo, X[:, f].min())) and np.all(mine[:, f] <= max(hi, X[:, f].max()))
    np.testing.assert_array_equal(native.bins_of(X), ref.discretize(X).astype(int))


def test_shapes_names_r2_and_additive_reading(toy):
    bb, data = toy
    est = LimeExplainer(random_state=0).fit(bb, data)
    assert est.backend == "native" and est.summary_extras()["backend"] == "native"
    x = np.array([0.3, -0.5, 0.1])
    e = est.explain(x)
    assert isinstance(e, AttributionExplanation) and e.attributions.shape == (2, 3) and e.base_values.shape == (2,)
    assert tuple(e.feature_names) == FEATURES and tuple(e.output_names) == ("o1", "o2")
    r2 = e.extras["score"]
    assert len(r2) == 2 and all(0.0 < r <= 1.0 for r in r2)
    assert e.extras["num_samples"] == 5000
    np.testing.assert_allclose(e.base_values + e.attributions.sum(1), e.extras["local_prediction"], atol=1e-9)
    np.testing.assert_allclose(e.prediction, bb(x)[0])


def test_not_efficient_local_prediction_is_not_the_output(toy):
    bb, data = toy
    assert not LimeExplainer.tags.efficiency
    e = LimeExplainer(random_state=0).fit(bb, data).explain(np.array([0.9, 0.9, 0.9]))
    assert np.max(np.abs(np.asarray(e.extras["local_prediction"]) - e.prediction)) > 1e-3


def test_deterministic_per_seed_and_seed_matters(toy):
    bb, data = toy
    X = data.domain.sample_states(3, np.random.default_rng(0))
    a = LimeExplainer(num_samples=500, random_state=7).fit(bb, data)
    b = LimeExplainer(num_samples=500, random_state=7).fit(bb, data)
    fwd = [a.explain(x) for x in X]
    bwd = [b.explain(x) for x in X[::-1]][::-1]
    for e, f in zip(fwd, bwd):
        np.testing.assert_array_equal(e.attributions, f.attributions)
        np.testing.assert_array_equal(e.base_values, f.base_values)
    other = LimeExplainer(num_samples=500, random_state=8).fit(bb, data).explain(X[0])
    assert not np.allclose(other.attributions, fwd[0].attributions)


def test_one_forward_for_all_outputs(toy):
    bb, data = toy
    est = LimeExplainer(num_samples=500, random_state=0).fit(bb, data)
    calls, evals = bb.n_calls, bb.n_evaluations
    est.explain(np.array([0.1, 0.2, 0.3]))
    assert bb.n_calls - calls == 1 and bb.n_evaluations - evals == 500


def test_native_budget_path_uses_the_native_sampler(toy):
    bb, data = toy
    est = LimeExplainer(num_samples=600, random_state=0, time_budget_s=30.0).fit(bb, data)
    ref = LimeExplainer(num_samples=600, random_state=0).fit(bb, data)
    x = np.array([0.2, -0.3, 0.4])
    e, r = est.explain(x), ref.explain(x)
    assert e.extras["quality"]["n_samples"] == 600 and e.extras["budget_met"]
    # batches of the same sampler (other draws than one batch of 600): close to the no-budget answer
    assert np.max(np.abs(e.attributions - r.attributions)) < 0.25 * np.max(np.abs(r.attributions)) + 0.05
    assert np.shape(e.extras["quality"]["coef_std_error"]) == (2, 3)


def test_zero_variance_background_feature_is_finite():
    bb = BlackBox.from_callable(_bumpy, FEATURES, ("o1", "o2"))
    dom = BoxDomain(FEATURES, ("o1", "o2"), [-1, -1, 0.5], [1, 1, 0.5], [-5, -5], [5, 5])
    for params in ({}, {"discretize_continuous": False}):
        e = LimeExplainer(num_samples=300, n_background=100, random_state=0, **params).fit(bb, FitData(dom)).explain(
            np.array([0.1, 0.2, 0.5]))
        assert np.all(np.isfinite(e.attributions))
