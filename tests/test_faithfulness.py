"""Known answers of xaiframe.run.faithfulness: linear black boxes with exact (hand-computed) Kernel SHAP."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe import BlackBox
from xaiframe.run.faithfulness import (FaithfulnessConfig, action_smoothness, aggregate, draw_perturbations,
                                   evaluate_state, step_seed)

N = 6
RNG = np.random.default_rng(7)
W = RNG.normal(size=(2, N)) * np.array([1.0, 3.0])[:, None]  # two outputs
LOW, HIGH = -np.ones(N) * 2, np.ones(N) * 2
RANGE = HIGH - LOW
BACKGROUND = RNG.uniform(LOW, HIGH, size=(500, N))
MEAN = BACKGROUND.mean(axis=0)
X = np.array([1.3, -0.7, 0.4, -1.6, 0.9, 1.1])


def linear_bb(w=W, intercept=0.5):
    w = np.atleast_2d(w)
    return BlackBox.from_callable(lambda S: S @ w.T + intercept, [f"f{i}" for i in range(N)],
                                  [f"a{o}" for o in range(w.shape[0])])


def exact_shap(x, w=W):
    """Kernel SHAP of a linear model under the background mean: w_i (x_i - E[x_i])."""
    return np.atleast_2d(w) * (x - MEAN)[None, :]


def run(attr, bb=None, level="fast", seed=123, **kw):
    cfg = FaithfulnessConfig(level=level, **{k: kw.pop(k) for k in list(kw) if k in FaithfulnessConfig.__dataclass_fields__})
    return evaluate_state(bb or linear_bb(), X, attr, MEAN, RANGE, output_range=[4.0, 4.0], config=cfg, seed=seed,
                          **kw)


@pytest.mark.parametrize("perturbation", ["gaussian", "removal"])
def test_exact_shap_of_linear_model_is_perfectly_faithful(perturbation):
    res = run({"shap": exact_shap(X)}, infidelity_perturbation=perturbation).methods["shap"]
    assert res["correlation"]["per_output"] == pytest.approx([1.0, 1.0], abs=1e-12)
    assert max(res["infidelity"]["per_output"]) < 1e-24
    assert max(res["infidelity_scaled"]["per_output"]) < 1e-24


def test_random_attributions_have_correlation_about_zero():
    cfg = FaithfulnessConfig()
    draws = draw_perturbations(5, N, cfg)
    rng = np.random.default_rng(11)
    attrs = {f"r{k}": rng.normal(size=(2, N)) for k in range(300)}
    res = evaluate_state(linear_bb(), X, attrs, MEAN, RANGE, draws=draws)
    corr = np.array([res.methods[k]["correlation"]["combined"] for k in attrs])
    assert abs(corr.mean()) < 0.06  # seeded; 300 random vectors: the mean is within 3 standard errors of 0
    assert corr.std() > 0.2  # and they are not all the same


def test_sign_flipped_attributions_rank_worse_on_every_faithfulness_metric():
    phi = exact_shap(X)
    for perturbation in ("gaussian", "removal"):
        res = run({"good": phi, "flipped": -phi}, infidelity_perturbation=perturbation).methods
        g, f = res["good"], res["flipped"]
        assert f["correlation"]["combined"] == pytest.approx(-1.0)
        assert f["infidelity"]["combined"] > g["infidelity"]["combined"] + 1e-6
        assert f["infidelity_scaled"]["combined"] == pytest.approx(1.0)
        assert f["deletion"]["combined"] < 0 < g["deletion"]["combined"]
        assert f["deletion"]["combined"] == pytest.approx(-g["deletion"]["combined"])


def test_deletion_correct_order_beats_reversed_and_random():
    phi = exact_shap(X)
    rev = np.empty_like(phi)
    for o in range(2):  # same signs, magnitudes ranked the other way round
        order = np.argsort(-np.abs(phi[o]))
        rev[o, order] = np.sign(phi[o, order]) * np.sort(np.abs(phi[o]))
    rng = np.random.default_rng(3)
    shuffled = {f"s{k}": np.sign(phi) * rng.permuted(np.abs(phi), axis=1) for k in range(50)}
    res = run({"good": phi, "reversed": rev, **shuffled}).methods
    good = res["good"]["deletion"]["combined"]
    assert good > res["reversed"]["deletion"]["combined"]
    assert good >= max(res[k]["deletion"]["combined"] for k in shuffled) - 1e-12
    assert good > np.mean([res[k]["deletion"]["combined"] for k in shuffled])
    # one feature carries everything: 1
    w1 = np.zeros((1, N)); w1[0, 2] = 2.0
    r1 = evaluate_state(linear_bb(w1), X, {"m": exact_shap(X, w1)}, MEAN, RANGE).methods["m"]
    assert r1["deletion"]["combined"] == pytest.approx(1.0)


def test_same_seed_identical_draws_for_every_method():
    cfg = FaithfulnessConfig(level="full")
    a, b = draw_perturbations(42, N, cfg), draw_perturbations(42, N, cfg)
    for k in ("subsets", "noise", "sensitivity"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    assert not np.array_equal(draw_perturbations(43, N, cfg).noise, a.noise)
    assert step_seed(0, X) == step_seed(0, X.copy()) != step_seed(1, X)
    # one call with two methods == two separate calls with the same seed (shared draws, method-independent)
    phi = exact_shap(X)
    other = phi + RNG.normal(size=phi.shape)
    both = run({"a": phi, "b": other}, seed=9).methods
    alone = run({"b": other}, seed=9).methods
    assert both["b"] == alone["b"]
    # default seed: step_seed(random_state, x)
    r = evaluate_state(linear_bb(), X, {"b": other}, MEAN, RANGE, output_range=[4.0, 4.0], random_state=5)
    assert r.seed == step_seed(5, X)


def test_one_batched_call_and_evaluation_count():
    bb = linear_bb()
    cfg = FaithfulnessConfig(n_subsets=30, n_perturbations=20)
    res = evaluate_state(bb, X, {"a": exact_shap(X), "b": -exact_shap(X)}, MEAN, RANGE, config=cfg, seed=1)
    assert bb.n_calls == 1 == res.n_calls
    assert res.n_evaluations == bb.n_evaluations == 1 + 30 + 20 + 2 * 2 * N
    # few features: every proper subset, exactly once
    d = draw_perturbations(0, 3, FaithfulnessConfig())
    assert d.subsets.shape == (6, 3) and len({tuple(r) for r in d.subsets}) == 6


def test_multi_output_combined_is_mean_of_per_output_and_outputs_are_independent():
    phi = exact_shap(X) + np.random.default_rng(1).normal(scale=0.3, size=(2, N))
    both = run({"m": phi}, seed=4, level="full", explainers={"m": lambda s: exact_shap(s) * 1.0}).methods["m"]
    for metric in ("correlation", "infidelity", "infidelity_scaled", "deletion"):
        assert both[metric]["combined"] == pytest.approx(np.mean(both[metric]["per_output"]))
        for o in range(2):  # the same output evaluated alone, as a one-output black box, same draws
            single = evaluate_state(linear_bb(W[o]), X, {"m": phi[o:o + 1]}, MEAN, RANGE, output_range=[4.0],
                                    config=FaithfulnessConfig(level="full"), seed=4,
                                    explainers={"m": lambda s, o=o: exact_shap(s)[o:o + 1]}).methods["m"]
            assert single[metric]["per_output"][0] == pytest.approx(both[metric]["per_output"][o], rel=1e-9,
                                                                    abs=1e-15)
    ms = both["max_sensitivity"]
    assert max(ms["per_output"]) >= ms["combined"] >= min(ms["per_output"])


def test_max_sensitivity_constant_and_proportional_explainers():
    cfg = FaithfulnessConfig(level="full", n_sensitivity=12, sensitivity_radius=0.05)
    phi = exact_shap(X)
    const = run({"c": phi}, level="full", seed=8, n_sensitivity=12, explainers={"c": lambda s: phi}).methods
    assert const["c"]["max_sensitivity"]["combined"] == 0.0
    assert const["c"]["max_sensitivity"]["per_output"] == [0.0, 0.0]
    # phi(x) = c * x (one row per output): max_j ||d_j||_2 / ||x||_2, d_j = draws.sensitivity * rho * r
    lin = lambda s: np.vstack([2.0 * s, -0.5 * s])  # noqa: E731
    res = evaluate_state(linear_bb(), X, {"p": lin(X)}, MEAN, RANGE, config=cfg, seed=8, explainers={"p": lin})
    d = draw_perturbations(8, N, cfg).sensitivity * 0.05 * RANGE
    expected = np.max(np.linalg.norm(d, axis=1)) / np.linalg.norm(X)
    assert res.methods["p"]["max_sensitivity"]["per_output"] == pytest.approx([expected, expected])
    assert res.methods["p"]["max_sensitivity"]["combined"] == pytest.approx(expected)
    assert res.n_explanations == 12
    # full without an explainer for a method: NaN, not an error
    res = run({"x": phi}, level="full", explainers={})
    assert np.isnan(res.methods["x"]["max_sensitivity"]["combined"])


def test_action_smoothness_faithful_follower_of_chattering_action_scores_well():
    T = 200
    rng = np.random.default_rng(0)
    # a chattering torque: alternates between about 0.7 and -0.05 N m, with noise (12 %+ of the range per step)
    a = np.where(np.arange(T) % 2 == 0, 0.7, -0.05) + rng.normal(scale=0.15, size=T)
    contrib = np.stack([np.full(T, 0.3), a, 0.2 * np.ones(T)], axis=1)  # SHAP-like: attributions follow the action
    follower = contrib[:, None, :]
    calm = (np.array([0.3, 0.35, 0.2]) + rng.normal(scale=1e-3, size=(T, 3)))[:, None, :]
    noisy = rng.normal(size=(T, 1, 3))  # moves a lot, for no reason
    ep = np.zeros(T, dtype=int)
    res = {k: action_smoothness(ep, v, a[:, None], [-2.0], [2.0])
           for k, v in {"follower": follower, "calm": calm, "noisy": noisy}.items()}
    assert res["follower"]["tracking"]["combined"] > 0.8
    assert abs(res["calm"]["tracking"]["combined"]) < 0.25
    assert abs(res["noisy"]["tracking"]["combined"]) < 0.25
    assert res["follower"]["tracking"]["combined"] > res["calm"]["tracking"]["combined"]
    assert res["follower"]["steps"] == T - 1
    # a still action: the follower is still too, the noisy one is not
    a2 = np.r_[a[:100], np.full(100, 0.3)]
    f2 = np.stack([np.full(T, 0.3), a2, 0.2 * np.ones(T)], axis=1)[:, None, :]
    s_f = action_smoothness(ep, f2, a2[:, None], [-2.0], [2.0])["still_change"]["combined"]
    s_n = action_smoothness(ep, noisy, a2[:, None], [-2.0], [2.0])["still_change"]["combined"]
    assert s_f == pytest.approx(0.0, abs=1e-12) and s_n > 0.5
    # episode boundaries are not steps
    two = action_smoothness(np.r_[np.zeros(100), np.ones(100)], follower, a[:, None], [-2.0], [2.0])
    assert two["steps"] == T - 2


def test_aggregate_means_over_states():
    phi = exact_shap(X)
    rs = [run({"m": phi, "z": np.zeros_like(phi)}, seed=s) for s in range(3)]
    agg = aggregate(rs)
    assert agg["states"] == 3 and agg["cost"]["evaluations_per_state"] == rs[0].n_evaluations
    assert agg["methods"]["m"]["correlation"]["combined"] == pytest.approx(1.0)
    assert np.isnan(agg["methods"]["z"]["correlation"]["combined"])  # zero attributions: no correlation
    assert agg["methods"]["z"]["infidelity_scaled"]["combined"] == pytest.approx(1.0)
    import json
    json.dumps(rs[0].as_dict())


def test_config_is_checked():
    with pytest.raises(ValueError, match="level"):
        FaithfulnessConfig(level="medium")
    with pytest.raises(ValueError, match="n_subsets"):
        FaithfulnessConfig(n_subsets=1)
    with pytest.raises(ValueError, match="attributions"):
        evaluate_state(linear_bb(), X, {"m": np.zeros((2, N - 1))}, MEAN, RANGE)
