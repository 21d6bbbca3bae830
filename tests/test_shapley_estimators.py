"""The Shapley estimators of ``xaiframe_shap.estimators``: unbiased/consistent, efficient, seeded, honest errors."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe.core.budget import Deadline
from xaiframe_shap.estimators import ESTIMATORS, default_estimator, estimate, per_background, stratified_kernel_shap
from xaiframe_shap.explainer import KernelShapExplainer
from xaiframe_shap.sampled import exact_map

M = 9
K = 4


def _net(seed: int = 0):
    """A small tanh network with real interactions between its 9 inputs, 2 outputs."""
    r = np.random.default_rng(seed)
    W1, W2 = r.normal(size=(M, 24)), r.normal(size=(24, 2)) * 0.6
    return lambda X: np.tanh(np.tanh(X @ W1) @ W2)


def _games(f, x, bg):
    """The background-averaged game, its delta, each row's game and deltas."""
    fb = f(bg)

    def game(masks):
        X = np.where(masks[:, None, :], x, bg[None])
        return f(X.reshape(-1, M)).reshape(len(masks), len(bg), -1).mean(axis=1) - fb.mean(axis=0)

    def row_game(masks, rows):
        return f(np.where(masks, x, bg[rows])) - fb[rows]

    fx = f(x[None])[0]
    return game, fx - fb.mean(axis=0), row_game, fx - fb


def _exact(game, delta):
    Z, L, a = exact_map(M)
    return (L @ game(Z) + np.outer(a, delta)).T


@pytest.fixture(scope="module")
def setup():
    r = np.random.default_rng(1)
    f = _net()
    x, bg = r.normal(size=M), r.normal(size=(K, M))
    game, delta, row_game, deltas = _games(f, x, bg)
    return game, delta, row_game, deltas, _exact(game, delta)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_linear_model_exact_at_any_budget(name):
    r = np.random.default_rng(3)
    w = r.normal(size=(M, 2))
    x, bg = r.normal(size=M), r.normal(size=(K, M))
    game, delta, row_game, deltas = _games(lambda X: X @ w, x, bg)
    truth = (w * (x - bg.mean(axis=0))[:, None]).T  # SHAP of a linear model: w_i (x_i - E x_i)
    res = estimate(name, game, M, delta, 60, np.random.default_rng(0))
    np.testing.assert_allclose(res.phi, truth, atol=1e-9)
    res = per_background(name, row_game, M, np.ones(K), deltas, 60, np.random.default_rng(0))
    np.testing.assert_allclose(res.phi, truth, atol=1e-9)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_error_shrinks_with_rows_and_is_efficient(setup, name):
    game, delta, _, _, exact = setup
    errs = {}
    for n in (80, 320):
        e = []
        for seed in range(12):
            res = estimate(name, game, M, delta, n, np.random.default_rng(seed))
            np.testing.assert_allclose(res.phi.sum(axis=1), delta, rtol=0, atol=1e-12)  # efficiency, exactly
            assert res.n_coalitions <= n
            e.append(np.linalg.norm(res.phi - exact))
        errs[n] = np.mean(e)
    assert errs[320] < 0.75 * errs[80], errs


@pytest.mark.parametrize("allocation", ["kernel", "leverage", "neyman"])
def test_full_budget_enumerates_and_is_exact(setup, allocation):
    game, delta, _, _, exact = setup
    res = stratified_kernel_shap(game, M, delta, 2 ** M - 2, np.random.default_rng(0), allocation)
    assert res.exact and res.n_coalitions == 2 ** M - 2
    np.testing.assert_allclose(res.phi, exact, rtol=1e-9, atol=1e-12)
    assert np.all(res.std_errors == 0.0)  # enumerated strata add no variance


def test_small_strata_are_enumerated_first(setup):
    """With a budget covering sizes 1 and 8 and some of 2 and 7 (leverage shares), no coalition repeats."""
    game, delta, _, _, _ = setup

    def counting(masks):
        rows = [np.packbits(row).tobytes() for row in masks]
        counting.rows.extend(rows)
        return game(masks)

    counting.rows = []
    stratified_kernel_shap(counting, M, delta, 200, np.random.default_rng(0), "leverage")
    assert len(counting.rows) == len(set(counting.rows)) == 200


@pytest.mark.parametrize("name", ESTIMATORS)
def test_standard_error_covers_the_error(setup, name):
    """Over seeds, |error| ≤ 2 SE for most attributions and ≤ 1 SE for about two thirds (a normal's 95 / 68 %)."""
    game, delta, _, _, exact = setup
    z = []
    for seed in range(30):
        res = estimate(name, game, M, delta, 150, np.random.default_rng(100 + seed))
        z.extend((np.abs(res.phi - exact) / res.std_errors).ravel())
    z = np.asarray(z)
    assert 0.88 <= np.mean(z <= 2) <= 1.0 and 0.5 <= np.mean(z <= 1) <= 0.85, (np.mean(z <= 1), np.mean(z <= 2))


@pytest.mark.parametrize("name", ESTIMATORS)
def test_same_seed_same_answer(setup, name):
    game, delta, row_game, deltas, _ = setup
    a = estimate(name, game, M, delta, 120, np.random.default_rng(5))
    b = estimate(name, game, M, delta, 120, np.random.default_rng(5))
    c = estimate(name, game, M, delta, 120, np.random.default_rng(6))
    assert np.array_equal(a.phi, b.phi) and np.array_equal(a.std_errors, b.std_errors)
    assert not np.array_equal(a.phi, c.phi)
    p = per_background(name, row_game, M, np.ones(K), deltas, 120, np.random.default_rng(5))
    q = per_background(name, row_game, M, np.ones(K), deltas, 120, np.random.default_rng(5))
    assert np.array_equal(p.phi, q.phi)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_per_background_is_consistent(setup, name):
    game, delta, row_game, deltas, exact = setup
    e = {}
    for n in (80, 320):
        runs = [per_background(name, row_game, M, np.ones(K), deltas, n, np.random.default_rng(s)) for s in range(8)]
        for r in runs:
            np.testing.assert_allclose(r.phi.sum(axis=1), delta, atol=1e-12)
            assert r.n_coalitions <= n
        e[n] = np.mean([np.linalg.norm(r.phi - exact) for r in runs])
    assert e[320] < 0.75 * e[80], e


def test_bad_input_is_named():
    g = lambda masks: np.zeros((len(masks), 1))
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate("nope", g, 3, np.zeros(1), 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="players"):
        estimate("kernel", g, 1, np.zeros(1), 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="n_coalitions"):
        estimate("leverage", g, 3, np.zeros(1), 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="finite"):
        estimate("permutation", g, 3, np.array([np.nan]), 10, np.random.default_rng(0))


class _FakeDeadline(Deadline):
    """A deadline whose remaining time is set by the test (no clock in the assertions)."""

    def __init__(self, remaining: float) -> None:
        super().__init__(1.0)
        self.left = remaining

    def remaining(self) -> float:
        return self.left


@pytest.mark.parametrize("allocation", ["kernel", "leverage", "neyman"])
def test_deadline_cuts_the_second_phase_only(setup, allocation):
    """No time left after the first phase: only it is evaluated, flagged; with time to spare: the full count."""
    _, delta, row_game, deltas, exact = setup
    calls = []

    def counting(masks, rows):
        calls.append(len(masks))
        return row_game(masks, rows)

    cut = per_background(allocation, counting, M, np.ones(K), deltas, 200, np.random.default_rng(0),
                         deadline=_FakeDeadline(0.0))
    assert cut.budget_limited and len(calls) == 1 and cut.n_coalitions < 200
    np.testing.assert_allclose(cut.phi.sum(axis=1), delta, atol=1e-12)
    assert np.all(np.isfinite(cut.std_errors))
    calls.clear()
    full = per_background(allocation, counting, M, np.ones(K), deltas, 200, np.random.default_rng(0),
                          deadline=_FakeDeadline(1e9))
    assert not full.budget_limited and len(calls) == 2 and full.n_coalitions == 200
    with pytest.raises(ValueError, match="deadline"):
        per_background("permutation", counting, M, np.ones(K), deltas, 200, np.random.default_rng(0),
                       deadline=_FakeDeadline(1.0))


def test_shap_kernel_sampled_mode_beats_the_previous_estimator_per_row():
    """``shap_kernel``'s native sampled mode (the default estimator) against sampled.py's paired sampler at equal rows."""
    r = np.random.default_rng(2)
    W1, W2 = r.normal(size=(10, 16)), r.normal(size=(16, 2)) / 2
    feats, outs = tuple(f"f{i}" for i in range(10)), ("a", "b")
    bb = BlackBox.from_callable(lambda X: np.tanh(np.tanh(X @ W1) @ W2), feats, outs)
    data = FitData(BoxDomain(feats, outs, [-1.0] * 10, [1.0] * 10, [-5.0] * 2, [5.0] * 2))
    kw = dict(n_background=6, n_background_states=200, random_state=0)
    exact = KernelShapExplainer(**kw).fit(bb, data)
    sampled = KernelShapExplainer(nsamples=200, **kw).fit(bb, data)
    assert default_estimator(10) == "cubic"
    X = data.domain.sample_states(8, np.random.default_rng(4))
    new, old = [], []
    for x in X:
        ref = exact.explain(x).attributions
        e = sampled.explain(x)
        assert e.extras["nsamples"] <= 200 and not e.extras["exact_enumeration"]
        np.testing.assert_allclose(e.attributions.sum(axis=1), e.prediction - e.base_values, atol=1e-10)
        new.append(np.linalg.norm(e.attributions - ref))
        prev = sampled.anytime_.explain(x, e.prediction, Deadline(None), np.random.default_rng(0), max_coalitions=200)
        old.append(np.linalg.norm(prev.attributions - ref))
    assert np.mean(new) < 0.8 * np.mean(old), (np.mean(new), np.mean(old))
