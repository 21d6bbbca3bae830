"""The native Kernel SHAP backend: shap's exact attributions to 1e-9, efficiency, sampled mode, fallbacks."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe.plugins import get_environment, load_agent
from xaiframe_shap.explainer import KernelShapExplainer
from xaiframe_shap.sampled import ExactKernelShap, exact_map, kernel_weight, shap_order_coalitions, varying_features

RTOL = 1e-9


def _mlp(n_in: int, n_out: int, seed: int):
    """A random two-hidden-layer tanh/relu MLP in float64 (its outputs do not depend on the batch)."""
    rng = np.random.default_rng(seed)
    W1, b1 = rng.normal(size=(n_in, 16)), rng.normal(size=16)
    W2, b2 = rng.normal(size=(16, 16)) / 4, rng.normal(size=16)
    W3, b3 = rng.normal(size=(16, n_out)), rng.normal(size=n_out)

    def f(X: np.ndarray) -> np.ndarray:
        return np.maximum(np.tanh(X @ W1 + b1) @ W2 + b2, 0.0) @ W3 + b3

    return f


def _problem(n_in: int, n_out: int, seed: int):
    feats = tuple(f"f{i}" for i in range(n_in))
    outs = tuple(f"o{i}" for i in range(n_out))
    bb = BlackBox.from_callable(_mlp(n_in, n_out, seed), feats, outs)
    dom = BoxDomain(feats, outs, [-1.0] * n_in, [1.0] * n_in, [-50.0] * n_out, [50.0] * n_out)
    return bb, FitData(dom)


def _assert_same(native, ref) -> None:
    """Attributions within 1e-9 of the largest one; the same prediction and base values; both exact."""
    scale = max(float(np.abs(ref.attributions).max()), 1e-300)
    np.testing.assert_allclose(native.attributions, ref.attributions, rtol=RTOL, atol=RTOL * scale)
    np.testing.assert_array_equal(native.prediction, ref.prediction)
    np.testing.assert_allclose(native.base_values, ref.base_values, rtol=1e-12, atol=1e-12)
    assert native.extras["exact_enumeration"] and ref.extras["exact_enumeration"]
    assert native.extras["nsamples"] == ref.extras["nsamples"]
    assert native.extras["n_varying_features"] == ref.extras["n_varying_features"]
    assert native.extras["backend"] == "native" and ref.extras["backend"] == "shap"


def _assert_efficient(e) -> None:
    delta = e.prediction - e.base_values
    np.testing.assert_allclose(e.attributions.sum(axis=1), delta, rtol=0, atol=1e-12 * max(1.0, np.abs(delta).max()))


@pytest.mark.parametrize("n_in,n_out,seed", [(2, 1, 0), (3, 2, 1), (5, 3, 2), (8, 4, 3), (10, 2, 4)])
def test_exact_native_equals_shap_on_random_mlps(n_in, n_out, seed):
    bb, data = _problem(n_in, n_out, seed)
    kw = dict(n_background=15, n_background_states=300, random_state=seed)
    native = KernelShapExplainer(**kw).fit(bb, data)
    ref = KernelShapExplainer(backend="shap", **kw).fit(bb, data)
    assert native.backend_ == "native" and not hasattr(native, "explainer_")
    np.testing.assert_array_equal(native.background_.data, ref.background_.data)
    for x in data.domain.sample_states(4, np.random.default_rng(100 + seed)):
        a, b = native.explain(x), ref.explain(x)
        _assert_same(a, b)
        _assert_efficient(a)


@pytest.mark.parametrize("env_name", ["pendulum", "docking"])
def test_exact_native_equals_shap_on_the_shipped_agents_with_the_default_background(env_name):
    env = get_environment(env_name).make_env()
    bb = load_agent(env_name)
    data = FitData(domain=env, env_name=env_name)
    native = KernelShapExplainer(random_state=0).fit(bb, data)
    ref = KernelShapExplainer(random_state=0, backend="shap").fit(bb, data)
    np.testing.assert_allclose(native.expected_value_, ref.expected_value_, rtol=1e-12, atol=1e-12)
    for x in env.sample_states(4, np.random.default_rng(7)):
        a, b = native.explain(x), ref.explain(x)
        _assert_same(a, b)
        _assert_efficient(a)
        np.testing.assert_array_equal(a.prediction, bb(x)[0])


def test_one_batched_call_per_exact_explanation_and_the_map_is_built_at_fit():
    bb, data = _problem(4, 2, 5)
    est = KernelShapExplainer(n_background=10, n_background_states=100, random_state=0).fit(bb, data)
    assert len(est.exact_._plans) == 1  # built by fit
    calls, rows = bb.n_calls, bb.n_evaluations
    est.explain(np.array([0.1, -0.2, 0.3, 0.4]))
    assert bb.n_calls - calls == 2  # f(x) (one row, as shap) and every coalition row at once
    assert bb.n_evaluations - rows == 1 + (2 ** 4 - 2) * 10
    assert len(est.exact_._plans) == 1  # reused


def test_a_feature_equal_to_every_background_value_gets_zero_like_shap():
    feats, outs = ("a", "b", "c", "d"), ("o",)
    bb = BlackBox.from_callable(_mlp(4, 1, 9), feats, outs)
    dom = BoxDomain(feats, outs, [-1, -1, 0.25, -1], [1, 1, 0.25, 1], [-50], [50])  # c is always 0.25
    kw = dict(n_background=8, n_background_states=80, random_state=1)
    native = KernelShapExplainer(**kw).fit(bb, FitData(dom))
    ref = KernelShapExplainer(backend="shap", **kw).fit(bb, FitData(dom))
    x = np.array([0.3, -0.6, 0.25, 0.8])
    a, b = native.explain(x), ref.explain(x)
    assert a.extras["n_varying_features"] == 3
    _assert_same(a, b)
    assert a.attributions[0, 2] == 0.0
    a, b = native.explain(np.array([0.3, -0.6, 0.7, 0.8])), ref.explain(np.array([0.3, -0.6, 0.7, 0.8]))
    assert a.extras["n_varying_features"] == 4  # c off its only background value: all four vary
    _assert_same(a, b)


def test_sampled_mode_is_paired_seeded_per_state_efficient_and_close_to_exact():
    bb, data = _problem(7, 2, 6)
    kw = dict(n_background=10, n_background_states=200, random_state=0)
    exact = KernelShapExplainer(**kw).fit(bb, data)
    a = KernelShapExplainer(nsamples=60, **kw).fit(bb, data)
    b = KernelShapExplainer(nsamples=60, **kw).fit(bb, data)
    X = data.domain.sample_states(4, np.random.default_rng(11))
    np.random.seed(5)
    before = np.random.get_state()[1].copy()
    first = [a.explain(x) for x in X]
    assert np.array_equal(np.random.get_state()[1], before)
    for e in first:
        assert not e.extras["exact_enumeration"] and e.extras["nsamples"] <= 60 and e.extras["backend"] == "native"
        _assert_efficient(e)
    for i, e in zip(range(len(X))[::-1], b.explain_batch(X[::-1])):  # order does not matter: seeded per state
        np.testing.assert_array_equal(e.attributions, first[i].attributions)
    err = np.mean([np.abs(e.attributions - exact.explain(x).attributions).mean() for x, e in zip(X, first)])
    size = np.mean([np.abs(exact.explain(x).attributions).mean() for x in X])
    assert err < 0.25 * size


def test_l1_reg_runs_shap_even_with_the_native_backend():
    bb, data = _problem(4, 1, 7)
    kw = dict(n_background=10, n_background_states=100, random_state=0, l1_reg="num_features(2)")
    native = KernelShapExplainer(**kw).fit(bb, data)
    ref = KernelShapExplainer(backend="shap", **kw).fit(bb, data)
    assert native.backend_ == "shap" and native.summary_extras()["backend"] == "shap"
    x = np.array([0.5, -0.5, 0.2, 0.9])
    a, b = native.explain(x), ref.explain(x)
    assert a.extras["backend"] == "shap"
    np.testing.assert_array_equal(a.attributions, b.attributions)


@pytest.mark.parametrize("bad", ["fast", "Native", 1, None, True, ["shap"]])
def test_bad_backend_is_a_clear_value_error(bad):
    with pytest.raises(ValueError, match=r"^shap_kernel: backend must be one of 'native', 'shap'"):
        KernelShapExplainer(backend=bad).validate_params()


@pytest.mark.parametrize("m", [2, 3, 4, 6, 9])
def test_the_exact_map_is_the_constrained_least_squares_solution(m):
    Z, L, a = exact_map(m)
    assert len(Z) == 2 ** m - 2 and len({z.tobytes() for z in Z}) == len(Z)
    np.testing.assert_array_equal(Z, shap_order_coalitions(m))
    np.testing.assert_allclose(L.sum(axis=0), 0.0, atol=1e-12)  # efficiency: 1ᵀL = 0, 1ᵀa = 1
    assert a.sum() == pytest.approx(1.0, abs=1e-12)
    rng = np.random.default_rng(m)
    y, delta = rng.normal(size=(len(Z), 2)), rng.normal(size=2)
    phi = L @ y + np.outer(a, delta)
    # the KKT conditions of min Σ k(S)(y - Zφ)² s.t. Σφ = δ: the weighted residual is orthogonal to 1-free moves
    w = kernel_weight(m, Z.sum(axis=1))
    grad = Z.T.astype(float) @ (w[:, None] * (y - Z @ phi))
    np.testing.assert_allclose(grad - grad.mean(axis=0), 0.0, atol=1e-10)
    np.testing.assert_allclose(phi.sum(axis=0), delta, atol=1e-12)


def test_the_precomputed_varying_test_is_shaps():
    rng = np.random.default_rng(0)
    bg = rng.normal(size=(20, 5)) * np.array([1.0, 1e-3, 1e3, 0.0, 1.0])
    bg[:, 4] = 0.7
    game = ExactKernelShap(bg, np.ones(20), np.zeros(1))
    for x in [rng.normal(size=5), bg[3].copy(), np.array([0.0, 0.0, 0.0, 1e-9, 0.7 + 1e-6]),
              np.array([0.0, 0.0, 0.0, 1e-7, 0.7 + 1e-5])]:
        np.testing.assert_array_equal(game.varying(x), varying_features(x, bg))


def test_n_jobs_splits_the_exact_evaluation_across_threads_with_the_same_attributions():
    """n_jobs=2 evaluates the coalition rows in two blocks on two threads and gives n_jobs=1's answer."""
    import copy
    import threading

    bb, data = _problem(10, 3, 5)  # 1022 coalitions x 15 centres: enough rows to split
    seen: set[str] = set()
    base = bb._fn

    def f(X):
        seen.add(threading.current_thread().name)
        return base(X)

    bb2 = BlackBox.from_callable(f, bb.feature_names, bb.output_names)
    kw = dict(n_background=15, n_background_states=300, random_state=0)
    one = KernelShapExplainer(**kw).fit(bb, data)
    two = KernelShapExplainer(n_jobs=2, **kw).fit(bb2, data)
    X = data.domain.sample_states(3, np.random.default_rng(7))
    for x in X:
        a, b = one.explain(x), two.explain(x)
        _assert_efficient(b)
        # a float64 black box: splitting the rows changes nothing
        np.testing.assert_allclose(b.attributions, a.attributions, rtol=1e-12, atol=1e-12)
    assert sum(name.startswith("shap_kernel") for name in seen) == 2, seen
    calls = bb2.n_calls
    two.explain(X[0])
    assert bb2.n_calls - calls == 3  # f(x) and the two blocks
    clone = copy.deepcopy(two)  # pickling's path (__getstate__): the thread pool does not travel
    assert "_pools" not in clone.__dict__
    np.testing.assert_allclose(clone.explain(X[0]).attributions, one.explain(X[0]).attributions, rtol=1e-12,
                               atol=1e-12)


@pytest.mark.parametrize("bad", [0, -1, 65, 1.5, "2", True])
def test_bad_n_jobs_is_a_clear_value_error(bad):
    with pytest.raises(ValueError, match="n_jobs"):
        KernelShapExplainer(n_jobs=bad).validate_params()


@pytest.mark.parametrize("n,d,k,seed", [(300, 3, 20, 0), (2000, 9, 100, 1), (50, 4, 50, 2)])
def test_the_native_background_is_shaps_kmeans_bit_for_bit(n, d, k, seed):
    import shap

    from xaiframe_shap.background import kmeans_background

    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    X[:, 0] = np.round(X[:, 0])  # a discrete feature: centres must land on its values
    ref = shap.kmeans(X, k)
    got = kmeans_background(X, k)
    np.testing.assert_array_equal(got.data, ref.data)
    np.testing.assert_array_equal(got.weights, ref.weights)
    assert set(np.unique(got.data[:, 0])) <= set(np.unique(X[:, 0]))


def test_the_native_backend_does_not_import_shap():
    import subprocess
    import sys

    code = ("import sys\n"
            "from xaiframe import FitData\n"
            "from xaiframe.plugins import get_environment, load_agent\n"
            "from xaiframe_shap.explainer import KernelShapExplainer\n"
            "env = get_environment('pendulum').make_env()\n"
            "est = KernelShapExplainer(random_state=0, n_background=10, n_background_states=100)\n"
            "est.fit(load_agent('pendulum'), FitData(domain=env)).explain(env.sample_states(1, __import__('numpy')"
            ".random.default_rng(0))[0])\n"
            "print('shap' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
