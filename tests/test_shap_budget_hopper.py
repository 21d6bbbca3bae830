"""shap_kernel's budgeted path at Hopper's size (11 features, 100 centres, 8 ms period) on a fake clock (issue 26).

The black box here *advances a fake clock* by a known cost per call and per row instead of taking time, and
``xaiframe.core.budget``'s clock is that fake one, so every decision of the anytime estimator is
deterministic and nothing here depends on how fast or loaded the machine is (no wall-clock assertion).
The costs are Hopper's PPO policy as measured on a 2-core machine (about 150 µs per call and 1.2 µs per
row idle; twice that loaded). Before this change the minimum work alone (22 coalitions and 8 pairs over
100 centres, 3 800 rows) took 9.1 ms of the loaded cost, over the 8 ms period, and ``"auto"`` aimed at the
whole period.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

import xaiframe.core.budget as budget_mod
from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe.core.budget import AUTO_BUDGET_FRACTION, Deadline, aim_budget, resolve_budget, within_budget
from xaiframe_shap.explainer import KernelShapExplainer
from xaiframe_shap.sampled import COST_MARGIN, MIN_BATCH_PAIRS, min_pairs

N_FEATURES, PERIOD = 11, 0.008
FEATURES = tuple(f"obs{i}" for i in range(N_FEATURES))
OUTPUTS = ("a0", "a1", "a2")


class FakeClock:
    """A clock that only moves when the black box says it spent time."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@dataclass
class PeriodDomain(BoxDomain):
    control_period_s: float = PERIOD


class Policy:
    """A fixed tanh MLP (Hopper's shape) whose every call costs ``per_call + per_row · rows`` fake seconds."""

    def __init__(self, clock: FakeClock, per_call: float, per_row: float) -> None:
        r = np.random.default_rng(7)
        self.W1, self.W2 = r.normal(size=(N_FEATURES, 32)) / 2, r.normal(size=(32, 3)) / 3
        self.clock, self.per_call, self.per_row = clock, per_call, per_row
        self.calls: list[int] = []

    def __call__(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        self.clock.now += self.per_call + self.per_row * len(X)
        self.calls.append(len(X))
        return np.tanh(np.tanh(X @ self.W1) @ self.W2)


@pytest.fixture()
def clock(monkeypatch):
    c = FakeClock()
    monkeypatch.setattr(budget_mod, "_clock", c)
    return c


def fitted(clock: FakeClock, per_call: float, per_row: float, **kw) -> tuple[KernelShapExplainer, Policy, np.ndarray]:
    pol = Policy(clock, per_call, per_row)
    dom = PeriodDomain(FEATURES, OUTPUTS, [-1.0] * N_FEATURES, [1.0] * N_FEATURES, [-1.0] * 3, [1.0] * 3)
    bb = BlackBox.from_callable(pol, FEATURES, OUTPUTS)
    est = KernelShapExplainer(n_background=100, n_background_states=400, random_state=0, **kw).fit(bb, FitData(dom))
    X = dom.sample_states(6, np.random.default_rng(11))
    return est, pol, X


def check_estimate(e, period: float = PERIOD) -> dict:
    q = e.extras["quality"]
    gap = e.attributions.sum(axis=1) - (e.prediction - e.base_values)
    assert np.max(np.abs(gap)) < 1e-9  # efficiency, exactly, whatever was sampled
    assert not q["exact"] and q["std_error"] > 0 and math.isfinite(q["std_error"])
    assert len(q["std_error_per_output"]) == 3 and all(math.isfinite(v) and v > 0 for v in q["std_error_per_output"])
    assert e.extras["budget_met"] == within_budget(e.extras["time_budget_s"], e.extras["elapsed_s"])
    json.dumps(e.extras, allow_nan=False)
    return q


# ------------------------------------------------------------------------------ "auto" aims at 80 % of the period
def test_auto_aims_at_the_documented_fraction_of_the_period():
    assert AUTO_BUDGET_FRACTION == 0.8
    assert aim_budget("auto", PERIOD) == pytest.approx(0.8 * PERIOD, rel=1e-12)
    assert aim_budget("auto", PERIOD, fraction=0.5) == pytest.approx(0.004)
    assert aim_budget(0.005, PERIOD) == 0.005  # a number (a live engine's) is kept as given
    assert aim_budget(None, PERIOD) is None and aim_budget("auto", None) is None
    assert resolve_budget("auto", PERIOD) == PERIOD  # the deadline itself is still the period
    with pytest.raises(ValueError, match="fraction"):
        aim_budget("auto", PERIOD, fraction=1.5)
    with pytest.raises(ValueError, match="time_budget_s"):
        aim_budget(-1.0, PERIOD)


def test_auto_explanations_report_the_period_and_the_time_aimed_at(clock):
    est, _, X = fitted(clock, 150e-6, 1.2e-6, time_budget_s="auto")
    for x in X:
        e = est.explain(x)
        ex = e.extras
        assert ex["time_budget_s"] == PERIOD  # the deadline: check_time_budget's contract
        assert ex["budget_target_s"] == pytest.approx(AUTO_BUDGET_FRACTION * PERIOD)
        assert ex["budget_auto_fraction"] == AUTO_BUDGET_FRACTION
        # on the fake clock the work never runs past the time aimed at (the solve takes no fake time)
        assert ex["elapsed_s"] <= ex["budget_target_s"]
    est.set_params(time_budget_s=0.005)
    e = est.explain(X[0])
    assert e.extras["time_budget_s"] == e.extras["budget_target_s"] == 0.005
    assert e.extras["budget_auto_fraction"] == 1.0 and e.extras["elapsed_s"] <= 0.005


# ------------------------------------------------------------------------------ the budget is kept at Hopper's cost
@pytest.mark.parametrize("per_call, per_row", [(150e-6, 1.2e-6), (300e-6, 2.4e-6)], ids=["idle", "loaded"])
def test_hopper_sized_budget_is_kept_with_an_error_estimate(clock, per_call, per_row):
    est, pol, X = fitted(clock, per_call, per_row, time_budget_s="auto")
    target = AUTO_BUDGET_FRACTION * PERIOD
    for x in X:
        pol.calls.clear()
        e = est.explain(x)
        q = check_estimate(e)
        ex = e.extras
        assert ex["elapsed_s"] <= target and ex["budget_met"]
        assert q["minimum_fits"] and not q["minimum_only"] and "budget_note" not in ex
        assert q["n_rows"] == sum(pol.calls) - 1  # every row but f(x)'s is counted
        assert q["n_pairs"] > min_pairs(N_FEATURES)  # more than the minimum: the time was used
        # it stopped because no further batch was predicted to fit, not earlier: what is left of the time
        # aimed at is below the predicted cost of the smallest batch (with the margin, and the solve's share)
        smallest = COST_MARGIN * (per_call + 2 * MIN_BATCH_PAIRS * per_row)
        assert target - ex["elapsed_s"] < 2 * smallest + per_call


def test_the_estimator_stops_once_the_next_batch_is_predicted_not_to_fit(clock):
    # 1 ms per call: after the minimum (one call) the cost model knows each call's fixed cost, so with a
    # budget just above the minimum no further batch may start
    est, pol, X = fitted(clock, 1e-3, 1e-6, time_budget_s=0.0025)
    est.explain(X[0])  # the first call measures the cost; later calls start from it
    for x in X[1:]:
        pol.calls.clear()
        e = est.explain(x)
        q = check_estimate(e)
        assert e.extras["elapsed_s"] <= 0.0025
        assert len(pol.calls) <= 2  # f(x), the minimum, and no batch that would have overrun
        if len(pol.calls) == 2:
            assert q["minimum_only"] and q["n_pairs"] >= min_pairs(N_FEATURES)


def test_a_budget_below_the_minimum_says_so(clock):
    # 0.2 ms per row: the minimum (66 rows) alone takes 13 ms, over 6.4 ms aimed at and the 8 ms period
    est, pol, X = fitted(clock, 150e-6, 2e-4, time_budget_s="auto")
    for x in X[:3]:
        e = est.explain(x)
        q = check_estimate(e)
        ex = e.extras
        assert q["minimum_only"] and not q["minimum_fits"] and q["design"] == "rows"
        assert not ex["budget_met"] and ex["elapsed_s"] > PERIOD
        assert "cannot hold the minimum estimate" in ex["budget_note"]


def test_the_budgeted_answer_is_deterministic_on_the_same_clock(clock):
    est, _, X = fitted(clock, 150e-6, 1.2e-6, time_budget_s="auto")
    est.explain(X[0])  # the cost model is learnt on the first call; from then on the decisions repeat
    a, b = est.explain(X[1]), est.explain(X[1])
    assert np.array_equal(a.attributions, b.attributions)
    assert a.extras["quality"] == b.extras["quality"]


def test_a_generous_budget_is_exact(clock):
    est, _, X = fitted(clock, 150e-6, 1.2e-7, time_budget_s=30.0)
    ref = KernelShapExplainer(n_background=100, n_background_states=400, random_state=0)
    ref.fit(est.black_box_, FitData(est_domain(est)))
    for x in X[:2]:
        e = est.explain(x)
        q = e.extras["quality"]
        assert q["exact"] and q["std_error"] == 0.0 and q["n_coalitions"] == 2 ** N_FEATURES - 2
        np.testing.assert_allclose(e.attributions, ref.explain(x).attributions, rtol=0, atol=1e-9)


def est_domain(est: KernelShapExplainer) -> PeriodDomain:
    return PeriodDomain(FEATURES, OUTPUTS, [-1.0] * N_FEATURES, [1.0] * N_FEATURES, [-1.0] * 3, [1.0] * 3)


def test_the_error_estimate_is_honest_at_hopper_size(clock):
    """Over repeated draws the reported standard error matches the spread of the estimate (fake clock)."""
    est, _, X = fitted(clock, 150e-6, 1.2e-6, time_budget_s="auto")
    ref = KernelShapExplainer(n_background=100, n_background_states=400, random_state=0).fit(est.black_box_,
                                                                                          FitData(est_domain(est)))
    ratios = []
    for i, x in enumerate(X):
        exact = ref.explain(x).attributions
        est.set_params(random_state=i)  # another draw per state
        e = est.explain(x)
        ratios.append(np.sqrt(np.mean((e.attributions - exact) ** 2)) / e.extras["quality"]["std_error"])
    assert 0.3 <= np.median(ratios) <= 2.0, ratios
    assert all(r < 4.0 for r in ratios), ratios


def test_deadline_none_is_unchanged_full_background_design():
    """No clock to keep (the closed form's and the old comparisons' path): the full-background design."""
    pol = Policy(FakeClock(), 0.0, 0.0)
    dom = est_domain(None)
    est = KernelShapExplainer(n_background=20, n_background_states=200, random_state=0).fit(
        BlackBox.from_callable(pol, FEATURES, OUTPUTS), FitData(dom))
    x = dom.sample_states(1, np.random.default_rng(3))[0]
    fx = est.black_box_(x[None])[0]
    r = est.anytime_.explain(x, fx, Deadline(None), np.random.default_rng(0), max_coalitions=200)
    assert r.design == "full" and r.n_coalitions == 200 - (200 - 2 * N_FEATURES) % 2
    np.testing.assert_allclose(r.attributions.sum(axis=1), fx - est.expected_value_, atol=1e-10)
