"""``save_fitted``: lmt and cfe write their tree and return parameters that reload an equivalent explainer.

The reload gets no trajectory states, builds nothing (``LinearModelTree.fit``
is made to fail) and explains 50 states exactly like the original: bitwise
equal attributions for the LMT, the same counterfactual states for cfe.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from xaiframe import Explainer, FitData, NotFittedError
from xaiframe.plugins import get_environment
from xaiframe.core.rollout import rollout_states
from xaiframe_cfe import CounterfactualExplainer
from xaiframe_cfe.feature_maps import PendulumAngleMap
from xaiframe_lmt.explainer import LMTExplainer
from xaiframe_lmt.serialize import load_tree
from xaiframe_lmt.tree import LinearModelTree

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def pendulum():
    spec = get_environment("pendulum")
    env = spec.make_env()
    agent = spec.load_agent()
    traj = rollout_states(env, agent, 2, seed=100_000)
    states = env.sample_states(50, np.random.default_rng(123))
    return spec, env, agent, FitData(env, traj, env_name="pendulum"), states


@pytest.fixture
def no_building(monkeypatch):
    """Fitting from a saved tree must not build one."""
    def fail(*a, **k):
        raise AssertionError("LinearModelTree.fit called while reloading a saved tree")

    monkeypatch.setattr(LinearModelTree, "fit", fail)


def _reload(est: Explainer, params: dict, agent, env, overrides: dict | None = None) -> tuple[Explainer, float]:
    json.dumps(params, allow_nan=False)  # run.json stores it
    again = type(est)(**{**est.get_params(), **params, **(overrides or {})})
    t0 = time.perf_counter()
    again.fit(agent, FitData(env, None, env_name="pendulum"))
    return again, time.perf_counter() - t0


def _same_attributions(a: Explainer, b: Explainer, states: np.ndarray) -> None:
    for x in states:
        ea, eb = a.explain(x), b.explain(x)
        assert np.array_equal(ea.attributions, eb.attributions)
        assert np.array_equal(ea.base_values, eb.base_values) and np.array_equal(ea.prediction, eb.prediction)
        assert ea.extras["leaf"] == eb.extras["leaf"] and ea.extras["saturated"] == eb.extras["saturated"]
    for ra, rb in zip(a.explain_batch(states), b.explain_batch(states)):
        assert np.array_equal(ra.attributions, rb.attributions)


def test_base_class_default_is_refit(toy_bb, toy_data, tmp_path):
    from toy import ExactLinearExplainer

    assert ExactLinearExplainer().fit(toy_bb, toy_data).save_fitted(tmp_path / "x") is None
    assert not any(tmp_path.iterdir())


def test_lmt_built_tree_round_trip(pendulum, tmp_path, monkeypatch):
    spec, env, agent, data, states = pendulum
    est = LMTExplainer(max_leaves=24, n_samples=4000, use_shipped=False,
                       feature_groups={"Angle": ["x", "y"], "Velocity": ["theta_dot"]}).fit(agent, data)
    assert est.source_ == "fitted"
    params = est.save_fitted(tmp_path / "run" / "fitted" / "lmt")
    path = tmp_path / "run" / "fitted" / "lmt.tree.json"
    assert params["tree_path"] == str(path) and path.is_file()
    assert params["clip_to_action_range"] is True and params["feature_groups"]["Angle"] == ["x", "y"]
    meta = load_tree(path, with_metadata=True)[1]
    assert meta["source"] == "fitted" and meta["fidelity"] == json.loads(json.dumps(est.fidelity_))

    monkeypatch.setattr(LinearModelTree, "fit", lambda *a, **k: pytest.fail("built a tree while reloading"))
    again, seconds = _reload(est, params, agent, env)
    assert again.source_ == "loaded"  # fit monkeypatched to fail: nothing was rebuilt
    _same_attributions(est, again, states)
    # the CLI reloads over the environment's defaults only, not the run's parameters: the returned dict suffices
    alone = LMTExplainer(**params).fit(agent, FitData(env, None, env_name="pendulum"))
    _same_attributions(est, alone, states)


def test_lmt_separate_unclipped_round_trip(pendulum, tmp_path):
    spec, env, agent, data, states = pendulum
    est = LMTExplainer(max_leaves=8, n_samples=3000, use_shipped=False, multi_output="separate",
                       clip_to_action_range=False).fit(agent, data)
    params = est.save_fitted(tmp_path / "lmt")
    assert params == {"tree_path": str(tmp_path / "lmt.tree.json"), "clip_to_action_range": False}
    again = LMTExplainer(**params).fit(agent, FitData(env, None, env_name="pendulum"))
    assert not again._joint
    _same_attributions(est, again, states)


def test_lmt_shipped_tree_round_trip(pendulum, tmp_path, no_building):
    spec, env, agent, data, states = pendulum
    est = LMTExplainer(**spec.explainer_defaults["lmt"]).fit(agent, FitData(env, None, env_name="pendulum"))
    assert est.source_ == "shipped"
    params = est.save_fitted(tmp_path / "fitted" / "lmt")
    again, seconds = _reload(est, params, agent, env)
    assert again.source_ == "loaded"  # fit monkeypatched to fail: nothing was rebuilt
    _same_attributions(est, again, states)
    meta = load_tree(params["tree_path"], with_metadata=True)[1]
    assert meta["source"] == "shipped" and meta["original_metadata"]["env"] == "pendulum"


def _same_counterfactuals(a: CounterfactualExplainer, b: CounterfactualExplainer, states: np.ndarray) -> int:
    found = 0
    for x in states:
        ea, eb = a.explain(x), b.explain(x)
        assert ea.found == eb.found and len(ea.counterfactuals) == len(eb.counterfactuals)
        for ca, cb in zip(ea.counterfactuals, eb.counterfactuals):
            assert np.array_equal(ca.cf_state, cb.cf_state) and np.array_equal(ca.cf_action, cb.cf_action)
            assert ca.leaf == cb.leaf and ca.feasible == cb.feasible
        found += ea.found
    return found


@pytest.mark.parametrize("engineered", [True, False])
def test_cfe_round_trip(pendulum, tmp_path, engineered, monkeypatch):
    spec, env, agent, data, states = pendulum
    defaults = dict(spec.explainer_defaults["cfe"])
    if not engineered:
        defaults["feature_map"] = None
    est = CounterfactualExplainer(**{**defaults, "max_leaves": 32, "n_samples": 4000}).fit(agent, data)
    params = est.save_fitted(tmp_path / "fitted" / "cfe")
    assert params == {"tree_path": str(tmp_path / "fitted" / "cfe.tree.json"),
                      "feature_map": "pendulum_angle" if engineered else None}
    saved = load_tree(params["tree_path"])
    assert saved.feature_names_ == (("theta", "theta_dot") if engineered else ("x", "y", "theta_dot"))
    monkeypatch.setattr(LinearModelTree, "fit", lambda *a, **k: pytest.fail("built a tree while reloading"))
    again, seconds = _reload(est, params, agent, env)
    assert again.summary_extras()["feature_map"] == est.summary_extras()["feature_map"]
    assert _same_counterfactuals(est, again, states) >= 40


def test_cfe_custom_map_object_cannot_be_saved(toy_bb, toy_data, tmp_path):
    est = CounterfactualExplainer(n_samples=1500, max_leaves=8, feature_map=PendulumAngleMap("p", "v", "ang"))
    est.fit(toy_bb, toy_data)
    assert est.save_fitted(tmp_path / "cfe") is None
    assert not (tmp_path / "cfe.tree.json").exists()


@pytest.mark.parametrize("cls", [LMTExplainer, CounterfactualExplainer])
def test_save_fitted_needs_a_fitted_explainer(cls, tmp_path):
    with pytest.raises(NotFittedError):
        cls().save_fitted(tmp_path / "x")
