"""shap_amortized: FastSHAP's objective, efficiency, closed-form recovery, shipped weights, files, compliance."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from xaiframe_shap_amortized.explainer import (
    SHIPPED_WEIGHTS_DIR,
    AmortizedShapExplainer,
)
from xaiframe_shap_amortized.game import (
    ShapleyGame,
    efficient_normalisation,
    fastshap_loss,
)
from xaiframe_shap_amortized.weights import load_weights, weights_paths

from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe.core.artifacts import ArtifactError
from xaiframe.testing import check_explainer, toy_black_box, toy_domain

#: a recipe small enough for a test (seconds), on a background small enough for exact values to be cheap
SMALL = {"n_background": 8, "n_background_states": 64, "width": 32, "depth": 2, "epochs": 4,
         "n_train_states": 200, "n_holdout_states": 0, "random_state": 0}


def _toy_data(n_traj: int = 20) -> FitData:
    dom = toy_domain()
    return FitData(domain=dom, trajectory_states=dom.sample_states(n_traj, np.random.default_rng(1)), env_name="toy")


# ------------------------------------------------------------------ the objective
def test_fastshap_loss_is_the_kernel_weighted_least_squares_less_its_minimum():
    """``fastshap_loss`` = Σ_S k(S)(v(S) - v(∅) - 1_S·φ)² - (the same at exact φ*), for efficient φ, any game."""
    rng = np.random.default_rng(0)
    d, o, k = 5, 2, 6
    W = rng.normal(size=(d, o))

    def f(X):  # interactions, so the kernel weights matter
        return np.tanh(X @ W) + (X[:, :1] * X[:, 1:2])

    bg = rng.normal(size=(k, d))
    w = rng.uniform(0.5, 2.0, size=k)
    ev = (w[:, None] * f(bg)).sum(0) / w.sum()
    game = ShapleyGame(f, bg, w, ev, np.arange(d))
    X = rng.normal(size=(4, d))
    V = game.values(X)
    delta = f(X) - ev
    phi_star = game.exact(V, delta)
    phi = efficient_normalisation(phi_star + rng.normal(size=phi_star.shape), delta)
    Z = game.Z.astype(float)
    literal = lambda p: np.mean([(game.kernel[:, None] * (V[i] - Z @ p[i]) ** 2).sum() for i in range(len(X))])
    assert literal(phi) - literal(phi_star) == pytest.approx(float(fastshap_loss(phi, phi_star, game.A, np.ones(o))),
                                                              rel=1e-9)
    assert literal(phi) > literal(phi_star)  # φ* is the minimiser
    # φ* is shap_kernel's exact answer: Shapley values sum to f(x) - E[f]
    np.testing.assert_allclose(phi_star.sum(1), delta, atol=1e-12)


# ------------------------------------------------------------------ efficiency and the closed form
def _additive_box():
    """4 features, 2 outputs: an additive one and one with an x0·x1 interaction (the kernel weights matter)."""
    names = ("a", "b", "c", "e")

    def fn(X):
        add = np.sin(2 * X[:, 0]) + X[:, 1] ** 2 + 0.5 * X[:, 2] ** 3 - X[:, 3]
        return np.column_stack([add, add + 2.0 * X[:, 0] * X[:, 1]])

    dom = BoxDomain(names, ("y1", "y2"), np.full(4, -1.0), np.ones(4), np.array([-10.0, -10.0]), np.array([10., 10.]))
    return BlackBox.from_callable(fn, names, ("y1", "y2"), name="additive"), dom


def _closed_form(X, bg, w):
    """Shapley values of the box above over the weighted background (features independent of each other)."""
    w = w / w.sum()
    g = [lambda v: np.sin(2 * v), lambda v: v ** 2, lambda v: 0.5 * v ** 3, lambda v: -v]
    add = np.stack([g[i](X[:, i]) - w @ g[i](bg[:, i]) for i in range(4)], axis=1)  # (n, 4)
    mu0, mu1, m01 = w @ bg[:, 0], w @ bg[:, 1], w @ (bg[:, 0] * bg[:, 1])
    # x0·x1 with a weighted background: v({0}) = x0 μ1, v({1}) = μ0 x1, v(∅) = E[b0 b1], v({0,1}) = x0 x1
    i0 = 0.5 * ((X[:, 0] * mu1 - m01) + (X[:, 0] * X[:, 1] - mu0 * X[:, 1]))
    i1 = 0.5 * ((mu0 * X[:, 1] - m01) + (X[:, 0] * X[:, 1] - X[:, 0] * mu1))
    inter = np.zeros_like(add)
    inter[:, 0], inter[:, 1] = 2 * i0, 2 * i1
    return np.stack([add, add + inter], axis=1)  # (n, outputs, features)


def test_efficiency_is_exact_and_batch_agrees():
    bb, dom = _additive_box()
    est = AmortizedShapExplainer(**SMALL).fit(bb, FitData(dom, None, "additive"))
    X = dom.sample_states(20, np.random.default_rng(3))
    for x in X:
        e = est.explain(x)
        np.testing.assert_array_equal(e.prediction, bb(x[None])[0])
        np.testing.assert_allclose(e.attributions.sum(1), e.prediction - e.base_values, atol=1e-12, rtol=0)
    batch = est.explain_batch(X)
    for x, b in zip(X, batch):
        np.testing.assert_array_equal(b.attributions, est.explain(x).attributions)  # one kernel, row by row
        np.testing.assert_allclose(b.attributions.sum(1), b.prediction - b.base_values, atol=1e-12, rtol=0)


def test_compiled_head_is_the_network_with_fastshaps_normalisation():
    """The per-step head (hidden layers in float32, compiled) computes FastSHAP's efficient normalisation of the
    float64 network's output, to float32 rounding; a head without the normalisation would be far off."""
    bb, dom = _additive_box()
    est = AmortizedShapExplainer(**SMALL).fit(bb, FitData(dom, None, "additive"))
    X = dom.sample_states(50, np.random.default_rng(5))
    delta = bb(X) - est.expected_value_
    want = est.game_.full(efficient_normalisation(est.network_.forward(X), delta))  # (n, o, d)
    got = np.stack([est.explain(x).attributions for x in X])
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * scale)
    raw = est.game_.full(est.network_.forward(X))
    assert np.abs(raw - want).max() > 1e-3 * scale


def test_a_small_training_run_recovers_closed_form_shapley_values():
    bb, dom = _additive_box()
    est = AmortizedShapExplainer(n_background=20, n_background_states=200, width=64, depth=2, epochs=40, batch_size=32,
                                 learning_rate=1e-2, n_train_states=1000, n_holdout_states=0,
                                 random_state=0).fit(bb, FitData(dom))
    bg, w = est.game_.background, est.game_.weights
    X = dom.sample_states(200, np.random.default_rng(7))
    want = _closed_form(X, bg, w)
    got = np.stack([e.attributions for e in est.explain_batch(X)])
    l1 = np.abs(want).sum(2).mean()
    err = np.abs(got - want).sum(2).mean() / l1
    assert err < 0.05, f"L1 error {100 * err:.2f} % of the closed form's L1 norm"
    # the tolerance separates right from wrong (measured: 2.4 % against 16 % and more): the interaction given to
    # x0 alone, or every term relative to 0 instead of the background, miss by far more
    to_x0 = want.copy()
    to_x0[:, 1, 0] += to_x0[:, 1, 1] - want[:, 0, 1]
    to_x0[:, 1, 1] = want[:, 0, 1]
    at_zero = _closed_form(X, np.zeros((1, 4)), np.ones(1))
    for wrong in (to_x0, at_zero):
        assert np.abs(wrong - want).sum(2).mean() / l1 > 0.12
    # the game's own exact values are the closed form (the objective's minimiser is the truth)
    exact = est.game_.full(est.game_.exact(est.game_.values(X), bb(X) - est.expected_value_))
    np.testing.assert_allclose(exact, want, atol=1e-9)


# ------------------------------------------------------------------ shipped weights
@pytest.fixture(scope="module")
def docking():
    from xaiframe.plugins import get_environment
    from xaiframe.core.rollout import rollout_states

    spec = get_environment("docking")
    env = spec.make_env()
    agent = spec.load_agent()
    states = rollout_states(env, agent, 2, seed=900_777)
    return env, agent, states[np.random.default_rng(0).choice(len(states), 4, replace=False)]


def test_shipped_docking_weights_load_and_match_exact_kernel_shap(docking):
    from xaiframe_shap.explainer import KernelShapExplainer

    env, agent, X = docking
    est = AmortizedShapExplainer(random_state=0).fit(agent, FitData(env, None, "docking"))
    assert est.source_ == "shipped"
    acc = est.summary_extras()["accuracy"]
    assert acc["mae_pct_of_mean_l1"] <= 5.0  # the target, as measured when training
    kernel = KernelShapExplainer(random_state=0).fit(agent, FitData(env))
    np.testing.assert_array_equal(kernel.background_.data, est.game_.background)  # the same game
    want = np.stack([kernel.explain(x).attributions for x in X])
    got = np.stack([est.explain(x).attributions for x in X])
    mae_pct = 100 * np.abs(got - want).mean() / np.abs(want).sum(2).mean()
    # a handful of states scatter around the held-out figure; twice it (+ 1 point) is far below a wrong model's
    assert mae_pct <= 2 * acc["mae_pct_of_mean_l1"] + 1.0, (mae_pct, acc)


def _copy_shipped(tmp_path, env="pendulum"):
    npz, js = weights_paths(SHIPPED_WEIGHTS_DIR / env)
    shutil.copy(npz, tmp_path / npz.name)
    shutil.copy(js, tmp_path / js.name)
    return tmp_path / npz.name, tmp_path / js.name


def test_corrupt_or_edited_weights_files_are_refused(tmp_path):
    npz, js = _copy_shipped(tmp_path)
    load_weights(js)  # the copy is fine
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="npz_sha256"):
        load_weights(js)
    npz, js = _copy_shipped(tmp_path)
    doc = json.loads(js.read_text())
    doc["expected_value"][0] += 1e-3
    js.write_text(json.dumps(doc))
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        load_weights(js)
    doc["format_version"] = 2
    js.write_text(json.dumps(doc))
    with pytest.raises(ArtifactError, match="format version 2"):
        load_weights(js)
    js.write_text(js.read_text()[:50])
    with pytest.raises(ArtifactError, match=str(js.name)):
        load_weights(js)
    npz.unlink()
    _, js = _copy_shipped(tmp_path)
    npz.unlink()
    with pytest.raises(ArtifactError, match="not found|does not exist|missing"):
        load_weights(js)


class _WouldTrain(Exception):
    """Raised instead of computing training targets: ``fit`` decided to train."""


def test_weights_of_another_agent_are_refused_and_the_shipped_ones_not_used(monkeypatch):
    import xaiframe_shap_amortized.explainer as mod

    from xaiframe.plugins import get_environment

    spec = get_environment("pendulum")
    env, agent = spec.make_env(), spec.load_agent()
    other = BlackBox.from_callable(lambda X: 0.5 * agent(X), agent.feature_names, agent.output_names, name="half")
    with pytest.raises(ValueError, match="another agent"):
        AmortizedShapExplainer(random_state=0, weights_path=str(SHIPPED_WEIGHTS_DIR / "pendulum.json")).fit(
            other, FitData(env, None, "pendulum"))
    same = AmortizedShapExplainer(random_state=0).fit(agent, FitData(env, None, "pendulum"))
    assert same.source_ == "shipped"

    def refuse(*args, **kwargs):
        raise _WouldTrain

    monkeypatch.setattr(mod, "coalition_targets", refuse)
    for est, bb in ((AmortizedShapExplainer(random_state=0), other),  # another agent
                    (AmortizedShapExplainer(random_state=1), agent),  # another background
                    (AmortizedShapExplainer(random_state=0, epochs=99), agent),  # another recipe
                    (AmortizedShapExplainer(random_state=0, use_shipped=False), agent)):
        with pytest.raises(_WouldTrain):
            est.fit(bb, FitData(env, None, "pendulum"))
    monkeypatch.undo()
    small = AmortizedShapExplainer(random_state=0, n_train_states=300, epochs=3).fit(other, FitData(env, None, "pendulum"))
    assert small.source_ == "trained"
    x = env.sample_states(1, np.random.default_rng(0))[0]
    e = small.explain(x)
    np.testing.assert_allclose(e.attributions.sum(1), other(x[None])[0] - e.base_values, atol=1e-12)


# ------------------------------------------------------------------ compliance and the runner
def test_check_explainer_passes():
    check_explainer(AmortizedShapExplainer(**SMALL), toy_black_box(), _toy_data())


def test_save_fitted_round_trips_exactly(tmp_path):
    bb = toy_black_box()
    est = AmortizedShapExplainer(**SMALL).fit(bb, _toy_data())
    params = est.save_fitted(tmp_path / "fitted" / "shap_amortized")
    again = AmortizedShapExplainer(**{**SMALL, **params}).fit(bb, FitData(toy_domain()))
    assert again.source_ == "loaded"
    X = toy_domain().sample_states(5, np.random.default_rng(2))
    for x in X:
        np.testing.assert_array_equal(again.explain(x).attributions, est.explain(x).attributions)


def test_takes_part_in_compare(tmp_path):
    from xaiframe.run.runner import compare

    summary, run_dir = compare("pendulum", explainers=["shap_amortized", "lmt"], episodes=1, max_steps=5,
                               out_dir=tmp_path / "run", progress=False, fit_episodes=1)
    methods = summary["methods"]
    assert "shap_amortized" in methods and "lmt" in methods
    entry = methods["shap_amortized"]
    assert entry["n"] == 5 and entry["errors"] == 0
    assert entry["source"] == "shipped" and entry["accuracy"]["mae_pct_of_mean_l1"] <= 5.0
    assert (run_dir / "records" / "shap_amortized.csv").is_file()


# ------------------------------------------------------------------ more players than can be enumerated
def _wide_additive_box(d: int = 13):
    names = tuple(f"x{i}" for i in range(d))
    c = np.linspace(-1.0, 1.0, d)

    def fn(X):
        return (np.sin(2 * X) * c + X ** 2 * (1 - c)).sum(axis=1, keepdims=True)

    dom = BoxDomain(names, ("y",), np.full(d, -1.0), np.ones(d), np.array([-50.0]), np.array([50.0]))
    return BlackBox.from_callable(fn, names, ("y",), name="wide additive"), dom, c


def test_kernel_samples_are_paired_and_follow_the_shapley_kernel():
    bb, dom, _ = _wide_additive_box()
    game = ShapleyGame(bb, dom.sample_states(5, np.random.default_rng(0)), np.ones(5), np.zeros(1), np.arange(13))
    assert not game.enumerable
    with pytest.raises(ValueError, match="too many to enumerate"):
        game.values(dom.sample_states(1, np.random.default_rng(1)))
    Z = game.sample_coalitions(400, 50, np.random.default_rng(2))
    assert Z.shape == (400, 100, 13)
    np.testing.assert_array_equal(Z[:, 50:], ~Z[:, :50])  # each coalition with its complement
    sizes = Z[:, :50].sum(2).ravel()
    s = np.arange(1, 13)
    want = (12 / (s * (13 - s))) / (12 / (s * (13 - s))).sum()
    got = np.bincount(sizes, minlength=13)[1:] / sizes.size
    np.testing.assert_allclose(got, want, atol=0.01)  # 20 000 draws: ~0.003 standard error per size


def test_sampled_coalitions_recover_an_additive_game_of_13_features():
    bb, dom, c = _wide_additive_box()
    est = AmortizedShapExplainer(n_background=10, n_background_states=100, width=128, depth=2, epochs=30,
                                 batch_size=64, learning_rate=1e-2, n_train_states=2000, n_holdout_states=0,
                                 random_state=0).fit(bb, FitData(dom))
    assert "64 paired kernel-sampled coalitions" in est.training_["loss"]
    with pytest.raises(ValueError, match="coalitions='all' with 13 players"):
        AmortizedShapExplainer(**{**SMALL, "coalitions": "all"}).fit(bb, FitData(dom))
    bg, w = est.game_.background, est.game_.weights / est.game_.weights.sum()
    X = dom.sample_states(200, np.random.default_rng(7))
    g = lambda V: np.sin(2 * V) * c + V ** 2 * (1 - c)
    want = g(X) - w @ g(bg)  # (n, 13): g_i(x_i) - E_w[g_i(b_i)]
    got = np.stack([e.attributions[0] for e in est.explain_batch(X)])
    l1 = np.abs(want).sum(1).mean()
    err = np.abs(got - want).sum(1).mean() / l1
    assert err < 0.15, f"L1 error {100 * err:.2f} %"  # measured 11 %
    # wrong answers miss by more: an equal split of f(x) - E[f] (97 %), every term relative to 0 (25 %)
    for wrong in (np.repeat(want.sum(1, keepdims=True) / 13, 13, axis=1), g(X) - g(np.zeros((1, 13)))):
        assert np.abs(wrong - want).sum(1).mean() / l1 > 0.2
    np.testing.assert_allclose(got.sum(1), bb(X)[:, 0] - est.expected_value_[0], atol=1e-9)


def test_train_amortized_refuses_the_package_folder_without_force(capsys):
    from xaiframe.cli.main import main

    before = {p.name: p.read_bytes() for p in SHIPPED_WEIGHTS_DIR.iterdir()}
    assert main(["train-amortized", "--env", "pendulum", "--out", str(SHIPPED_WEIGHTS_DIR), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "inside the installed package" in err and "--force" in err
    assert {p.name: p.read_bytes() for p in SHIPPED_WEIGHTS_DIR.iterdir()} == before
