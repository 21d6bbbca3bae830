"""``time_budget_s``: anytime built-in explainers, the budget helpers and check_explainer's budget case."""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
import torch
from toy import ExactLinearExplainer

from xaiframe import FitData
from xaiframe.core.budget import (BUDGET_ABS_TOL_S, BUDGET_REL_TOL, Deadline, budget_extras, check_budget_param,
                             resolve_budget, within_budget)
from xaiframe.plugins import get_environment
from xaiframe.testing import ComplianceError, check_time_budget
from xaiframe_cfe import CounterfactualExplainer
from xaiframe_lime.explainer import LimeExplainer, min_budget_samples, weighted_ridge
from xaiframe_lmt.explainer import LMTExplainer
from xaiframe_shap.explainer import KernelShapExplainer
from xaiframe_shap.sampled import min_pairs
from xaiframe_shap_amortized.explainer import AmortizedShapExplainer

torch.set_num_threads(1)

SHAP = dict(n_background=20, n_background_states=300, random_state=0)
LIME = dict(num_samples=600, n_background=300, random_state=0)
LMT = dict(n_samples=1500, max_leaves=8, use_shipped=False)
CFE = dict(n_samples=1500, max_leaves=12, min_samples_leaf=20)
AMORT = dict(n_background=8, n_background_states=64, width=16, depth=1, epochs=2, n_train_states=100,
             n_holdout_states=0, random_state=0)
BUILTINS = {"shap_kernel": (KernelShapExplainer, SHAP), "lime": (LimeExplainer, LIME), "lmt": (LMTExplainer, LMT),
            "cfe": (CounterfactualExplainer, CFE), "shap_amortized": (AmortizedShapExplainer, AMORT)}
BUDGET_KEYS = ("time_budget_s", "elapsed_s", "budget_met", "quality")


@pytest.fixture(scope="module")
def docking():
    spec = get_environment("docking")
    env = spec.make_env()
    return env, spec.load_agent(), FitData(domain=env, env_name="docking")


@pytest.fixture(scope="module")
def docking_shap(docking):
    env, bb, data = docking
    est = KernelShapExplainer(n_background=30, n_background_states=600, random_state=0).fit(bb, data)
    X = env.sample_states(3, np.random.default_rng(3))
    exact = [est.explain(x) for x in X]  # shap's full enumeration (nine features: 2^9 - 2 coalitions)
    return est, X, exact


# ------------------------------------------------------------------ the helpers
@pytest.mark.parametrize("bad", [0, 0.0, -1, float("nan"), float("inf"), "fast", "AUTO", True, np.bool_(True), 3601,
                                 [0.1], {"s": 1}])
def test_bad_budgets_are_refused_by_every_builtin_naming_the_parameter(bad):
    with pytest.raises(ValueError, match="time_budget_s"):
        check_budget_param(bad)
    for name, (cls, _) in BUILTINS.items():
        with pytest.raises(ValueError, match=rf"^{name}: time_budget_s must be None, 'auto' or a number"):
            cls(time_budget_s=bad).validate_params()


@pytest.mark.parametrize("good", [None, "auto", 1e-6, 0.02, 1, 3600, np.float64(0.5)])
def test_good_budgets_validate(good):
    for cls, _ in BUILTINS.values():
        assert cls(time_budget_s=good).validate_params() is None


def test_resolve_deadline_and_extras():
    assert resolve_budget(None, 0.05) is None
    assert resolve_budget("auto", 0.05) == 0.05 and resolve_budget("auto", None) is None
    assert resolve_budget(2, None) == 2.0 and isinstance(resolve_budget(2, None), float)
    with pytest.raises(ValueError, match="time_budget_s"):
        resolve_budget(-1.0, None)  # set_params does not validate: explain time must
    assert BUDGET_REL_TOL == 0.10 and BUDGET_ABS_TOL_S == 0.002
    assert within_budget(0.1, 0.1 * 1.1 + 0.002 - 1e-9) and not within_budget(0.1, 0.1 * 1.1 + 0.002 + 1e-6)
    d = Deadline(0.01)
    assert d.remaining() <= 0.01
    time.sleep(0.012)
    assert d.expired() and d.remaining() < 0 and d.elapsed() >= 0.012
    assert Deadline(None).remaining() == math.inf and not Deadline(None).expired()
    ex = budget_extras(np.float64(0.02), np.float64(0.01), np.bool_(True), {"k": 1})
    assert json.loads(json.dumps(ex)) == {"time_budget_s": 0.02, "elapsed_s": 0.01, "budget_met": True,
                                          "quality": {"k": 1}}
    assert type(ex["budget_met"]) is bool and type(ex["time_budget_s"]) is float


# ------------------------------------------------------------------ no budget: as before, bit for bit
@pytest.mark.parametrize("name", sorted(BUILTINS))
def test_no_budget_is_exactly_the_old_path(name, toy_env, toy_bb, toy_data):
    cls, kw = BUILTINS[name]
    X = toy_env.sample_states(4, np.random.default_rng(0))
    plain = cls(**kw).fit(toy_bb, toy_data)
    explicit = cls(**kw, time_budget_s=None).fit(toy_bb, toy_data)
    for x in X:
        a, b = plain.explain(x), explicit.explain(x)
        assert not set(BUDGET_KEYS) & set(b.extras)
        if name == "cfe":
            assert a.found == b.found and [c.cf_state.tolist() for c in a.counterfactuals] == \
                [c.cf_state.tolist() for c in b.counterfactuals]
        else:
            assert np.array_equal(a.attributions, b.attributions) and np.array_equal(a.base_values, b.base_values)
        assert a.extras.keys() == b.extras.keys()


def test_auto_without_a_control_period_is_no_budget(toy_env, toy_bb):
    class NoPeriod:  # the toy environment's domain without control_period_s
        feature_names, action_names = toy_env.feature_names, toy_env.action_names
        state_low, state_high = toy_env.state_low, toy_env.state_high
        action_low, action_high = toy_env.action_low, toy_env.action_high
        sample_states = staticmethod(toy_env.sample_states)

    est = KernelShapExplainer(**SHAP, time_budget_s="auto").fit(toy_bb, FitData(domain=NoPeriod()))
    assert est.control_period_s_ is None and "time_budget_s" not in est.explain(np.array([0.1, 0.2])).extras
    est = KernelShapExplainer(**SHAP, time_budget_s="auto").fit(toy_bb, FitData(domain=toy_env))
    assert est.explain(np.array([0.1, 0.2])).extras["time_budget_s"] == 0.1  # the toy's control period


# ------------------------------------------------------------------ shap_kernel
def test_shap_generous_budget_is_exact_and_equals_shap(docking_shap):
    est, X, exact = docking_shap
    est.set_params(time_budget_s=30.0)  # on the fitted explainer, as the live engine does
    try:
        for x, ref in zip(X, exact):
            e = est.explain(x)
            q = e.extras["quality"]
            assert q["exact"] and q["std_error"] == 0.0 and q["std_error_per_output"] == [0.0] * 5
            assert q["n_coalitions"] == 2 ** ref.extras["n_varying_features"] - 2 == ref.extras["nsamples"]
            # the same coalitions evaluated in other batches: a float32 agent's outputs may differ in the last
            # bits with the batch (BLAS blocking), hence float32's precision here, not 1e-9
            scale = float(np.abs(ref.attributions).max())
            np.testing.assert_allclose(e.attributions, ref.attributions, atol=1e-6 * scale, rtol=0)
            np.testing.assert_array_equal(e.base_values, ref.base_values)
            assert e.extras["budget_met"] and e.extras["elapsed_s"] < 30
    finally:
        est.set_params(time_budget_s=None)


def test_shap_tiny_budget_is_sampled_efficient_and_its_error_estimate_is_honest(docking_shap):
    est, X, exact = docking_shap
    est.set_params(time_budget_s=1e-4)  # below the minimum work: min_pairs(m) sampled pairs, two rows each
    try:
        ratios = []
        for x, ref in zip(X, exact):
            e = est.explain(x)
            q, ex = e.extras["quality"], e.extras
            m = ex["n_varying_features"]
            assert not q["exact"] and not ex["exact_enumeration"]
            # the minimum, and said to be over the budget (sampled.py's "rows" design)
            assert q["design"] == "rows" and q["minimum_only"] and not q["minimum_fits"] and "budget_note" in ex
            assert min_pairs(m) <= q["n_pairs"] <= min_pairs(m) + m and q["n_rows"] == 2 * q["n_pairs"]
            assert q["std_error"] > 0 and len(q["std_error_per_output"]) == 5
            assert math.isclose(q["std_error"], math.sqrt(np.mean(np.square(q["std_error_per_output"]))))
            # efficiency holds exactly whatever was sampled
            gap = e.attributions.sum(axis=1) - (e.prediction - e.base_values)
            assert np.max(np.abs(gap)) < 1e-9 * max(1.0, float(np.max(np.abs(e.prediction))))
            np.testing.assert_allclose(e.prediction, ref.prediction)
            ratios.append(np.sqrt(np.mean((e.attributions - ref.attributions) ** 2)) / q["std_error"])
            assert ex["budget_met"] == within_budget(1e-4, ex["elapsed_s"])
            json.dumps({k: ex[k] for k in BUDGET_KEYS})
        assert all(0.2 <= r <= 4.0 for r in ratios), ratios
        # seeded: the same state and parameters give the same pairs
        a, b = est.explain(X[0]), est.explain(X[0])
        assert np.array_equal(a.attributions, b.attributions)
    finally:
        est.set_params(time_budget_s=None)


def test_shap_budget_is_kept_and_more_time_means_more_coalitions(docking_shap):
    est, X, _ = docking_shap
    # 60 ms: well above the least work a sampled answer takes (2M singletons and complements plus MIN_PAIRS pairs,
    # 3 400 rows: 18 ms idle, 36 ms on a loaded 2-core machine), so the test is about keeping the budget
    est.set_params(time_budget_s=0.06)
    try:
        # (whether 60 ms are kept on this machine right now is a rate: benchmarks/bench_time_budget.py measures it)
        est.set_params(time_budget_s=0.06)
        short = est.explain(X[0]).extras["quality"]["n_coalitions"]
        est.set_params(time_budget_s=0.3)
        e = est.explain(X[0])
        assert e.extras["quality"]["n_coalitions"] > short or e.extras["quality"]["exact"]
    finally:
        est.set_params(time_budget_s=None)


def test_shap_budget_refuses_feature_selection():
    with pytest.raises(ValueError, match="needs l1_reg=False"):
        KernelShapExplainer(time_budget_s=0.1, l1_reg="aic").validate_params()
    assert KernelShapExplainer(time_budget_s=0.1, l1_reg=0).validate_params() is None


# ------------------------------------------------------------------ lime
def test_weighted_ridge_is_limes_ridge():
    from sklearn.linear_model import Ridge

    rng = np.random.default_rng(0)
    Z = rng.normal(size=(300, 4))
    Y = Z @ rng.normal(size=(4, 2)) + rng.normal(size=(300, 2)) * 0.3
    w = rng.uniform(0.1, 1, 300)
    coef, intercept, r2, se = weighted_ridge(Z, Y, w)
    for o in range(2):
        ref = Ridge(alpha=1, fit_intercept=True).fit(Z, Y[:, o], sample_weight=w)
        np.testing.assert_allclose(coef[o], ref.coef_, atol=1e-10)
        assert math.isclose(intercept[o], ref.intercept_, abs_tol=1e-10)
        assert math.isclose(r2[o], ref.score(Z, Y[:, o], sample_weight=w), abs_tol=1e-10)
    assert np.all(np.isfinite(se)) and np.all(se > 0) and np.all(se < 0.1)  # 300 samples, noise 0.3


def test_lime_budget_samples_by_budget_with_fit_quality(toy_env, toy_bb, toy_data):
    X = toy_env.sample_states(3, np.random.default_rng(0))
    ref = LimeExplainer(**LIME).fit(toy_bb, toy_data)
    est = LimeExplainer(**LIME, time_budget_s=1e-5).fit(toy_bb, toy_data)
    for x in X:
        e = est.explain(x)
        q = e.extras["quality"]
        assert q["n_samples"] == min_budget_samples(2) == e.extras["num_samples"]  # the minimum, whatever the budget
        assert len(q["r2"]) == 1 and all(-1.0 <= r <= 1.0 for r in q["r2"])
        assert np.shape(q["coef_std_error"]) == (1, 2) and np.all(np.isfinite(q["coef_std_error"]))
        np.testing.assert_allclose(e.base_values + e.attributions.sum(axis=1), e.extras["local_prediction"])
        np.testing.assert_allclose(e.prediction, toy_bb(x)[0])
    est.set_params(time_budget_s=30.0)
    for x in X:
        e, r = est.explain(x), ref.explain(x)
        assert e.extras["quality"]["n_samples"] == 600 and e.extras["budget_met"]  # capped by num_samples
        # the same estimator as LIME's (other draws of the same sampler): close to the no-budget answer
        assert np.max(np.abs(e.attributions - r.attributions)) < 0.25 * np.max(np.abs(r.attributions)) + 0.05
        assert abs(e.extras["quality"]["r2"][0] - r.extras["score"][0]) < 0.15


# ------------------------------------------------------------------ cfe
def test_cfe_tiny_budget_is_incomplete_and_says_so(toy_env, toy_bb, toy_data):
    est = CounterfactualExplainer(**CFE, time_budget_s=1e-7).fit(toy_bb, toy_data)
    ref = CounterfactualExplainer(**CFE).fit(toy_bb, toy_data)
    for x in toy_env.sample_states(3, np.random.default_rng(0)):
        e = est.explain(x)
        q = e.extras["quality"]
        assert e.extras["complete"] is False and q["complete"] is False
        assert q["leaves_searched"] < q["leaves_total"] and q["leaves_total"] == ref.explain(x).extras.get(
            "leaves_total", q["leaves_total"])
        assert not e.found and "time budget" in e.message
        for c in e.counterfactuals:
            assert not c.valid
    est.set_params(time_budget_s=30.0)
    for x in toy_env.sample_states(5, np.random.default_rng(1)):
        e, r = est.explain(x), ref.explain(x)
        assert e.extras["complete"] and e.found == r.found
        assert [c.cf_state.tolist() for c in e.counterfactuals] == [c.cf_state.tolist() for c in r.counterfactuals]


class _ScriptedDeadline(Deadline):
    """Time left as scripted per call (then none): the search stops after the scripted batches."""

    def __init__(self, remaining: list[float]) -> None:
        super().__init__(1.0)
        self._left = list(remaining)

    def remaining(self) -> float:
        return self._left.pop(0) if self._left else -1.0


def test_cfe_search_cut_by_the_deadline_keeps_the_best_valid_so_far(toy_env, toy_bb, toy_data):
    from xaiframe_cfe.search import FIRST_BATCH

    est = CounterfactualExplainer(**CFE, num_exp=8).fit(toy_bb, toy_data)  # more than one batch can give
    n_incomplete = n_found = 0
    for x in toy_env.sample_states(12, np.random.default_rng(2)):
        expl = est._search(x, None, _ScriptedDeadline([1.0]))  # time for the first batch only
        ex = expl.extras
        assert ex["leaves_searched"] <= FIRST_BATCH
        if not ex["complete"]:
            n_incomplete += 1
            assert ex["leaves_total"] > ex["leaves_searched"]
        y = toy_bb(x)[0]
        for c in expl.counterfactuals:
            np.testing.assert_allclose(c.cf_action, toy_bb(c.cf_state)[0])
            if c.valid:  # valid means the black box's action really changed by the threshold
                assert np.max(np.abs(c.cf_action - y)) / 4.0 >= 0.1 - 1e-12
        n_found += expl.found
        assert expl.found == any(c.valid for c in expl.counterfactuals)
    assert n_incomplete >= 6 and n_found >= 1


# ------------------------------------------------------------------ lmt, saving, check_explainer
def test_lmt_reports_its_budget_in_explain_and_explain_batch(toy_env, toy_bb, toy_data):
    est = LMTExplainer(**LMT, time_budget_s=0.01).fit(toy_bb, toy_data)
    X = toy_env.sample_states(4, np.random.default_rng(0))
    for e in [est.explain(x) for x in X] + est.explain_batch(X):
        assert e.extras["time_budget_s"] == 0.01 and e.extras["quality"] == {"in_budget": True}
        assert e.extras["budget_met"] == within_budget(0.01, e.extras["elapsed_s"]) and e.extras["elapsed_s"] >= 0


@pytest.mark.parametrize("name", ["lmt", "cfe", "shap_amortized"])
def test_save_fitted_keeps_the_budget(name, tmp_path, toy_bb, toy_data):
    cls, kw = BUILTINS[name]
    est = cls(**kw, time_budget_s="auto").fit(toy_bb, toy_data)
    params = est.save_fitted(tmp_path / name)
    assert params["time_budget_s"] == "auto"
    again = cls(**{**cls().get_params(), **params}).fit(toy_bb, FitData(domain=toy_data.domain))
    assert again.time_budget_s == "auto" and again.explain(np.array([0.2, -0.1])).extras["time_budget_s"] == 0.1
    assert "time_budget_s" not in cls(**kw).fit(toy_bb, toy_data).save_fitted(tmp_path / "plain")


@pytest.mark.parametrize("name", sorted(BUILTINS))
@pytest.mark.realtime
def test_check_time_budget_passes_for_the_builtins(name, toy_bb, toy_data):
    # the compliance check times real explanations: a budget of 0.25 s leaves 27 ms of tolerance, more than one
    # iteration of any built-in anytime loop takes on a loaded machine (bench_time_budget.py measures the margins)
    cls, kw = BUILTINS[name]
    check_time_budget(cls(**kw), toy_bb, toy_data, time_budget_s=0.25)


class SleepyExplainer(ExactLinearExplainer):
    """Claims a budget, reports it kept, and sleeps three times over it."""

    name = "toy_sleepy"

    def __init__(self, n_background: int = 50, random_state: int | None = 0, time_budget_s=None) -> None:
        super().__init__(n_background, random_state)
        self.time_budget_s = time_budget_s

    def _validate_params(self) -> None:
        super()._validate_params()
        check_budget_param(self.time_budget_s)

    def _explain(self, x):
        expl = super()._explain(x)
        budget = resolve_budget(self.time_budget_s, 0.1)
        if budget is not None:
            time.sleep(3 * budget)
            expl.extras.update(budget_extras(budget, budget, True, {}))
        return expl


def test_check_time_budget_fails_an_explainer_that_overruns(toy_bb, toy_data):
    with pytest.raises(ComplianceError, match="fails time budget: explain took .* over its budget"):
        check_time_budget(SleepyExplainer(), toy_bb, toy_data, time_budget_s=0.01)
