"""One ``--tree`` for lmt and cfe: cfe uses a tree over the black box's own features even when a feature map is set.

The everyday flow: ``xaiframe build-tree --env pendulum --leaves 64 --out t.json``
then ``xaiframe compare --tree t.json --explainers lmt,cfe``. The tree is over
``(x, y, theta_dot)``; the pendulum's cfe defaults set
``feature_map="pendulum_angle"`` (a search over ``(theta, theta_dot)``). cfe
searches the raw features with the tree instead of failing, and its summary
says so.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from xaiframe import FitData
from xaiframe.plugins import get_environment
from xaiframe.core.rollout import rollout_states
from xaiframe_cfe import CounterfactualExplainer
from xaiframe_lmt.serialize import save_tree
from xaiframe_lmt.tree import LinearModelTree

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def pendulum():
    spec = get_environment("pendulum")
    return spec, spec.make_env(), spec.load_agent()


@pytest.fixture(scope="module")
def built_tree(pendulum, tmp_path_factory):
    """A real 64-leaf pendulum tree, built the way ``xaiframe build-tree --leaves 64`` builds it (fewer states)."""
    from xaiframe_lmt.build_command import build_tree

    explainer, env, spec, agent = build_tree("pendulum", {"max_leaves": 64, "n_samples": 8000, "random_state": 0},
                                             episodes=2, seed=0, progress=False)
    path = tmp_path_factory.mktemp("tree") / "t.json"
    save_tree(path, explainer.tree_model_, metadata={"env": "pendulum"})
    assert explainer.tree_model_.feature_names_ == ("x", "y", "theta_dot")
    assert explainer.tree_model_.structure()["leaves"] == 64
    return path


def test_raw_tree_with_the_environments_feature_map_is_used_without_the_map(pendulum, built_tree):
    spec, env, agent = pendulum
    params = {**spec.explainer_defaults["cfe"], "tree_path": str(built_tree)}
    assert params["feature_map"] == "pendulum_angle"
    est = CounterfactualExplainer(**params).fit(agent, FitData(env, None, env_name="pendulum"))
    assert est.map_ is None and est.tree_.n_features == 3 and est.index_.n_leaves == 64
    extras = est.summary_extras()
    assert extras["feature_map"] is None and "feature map (pendulum angle map" in extras["note"]
    assert "own features" in extras["note"] and str(built_tree) in extras["note"]
    found = 0
    for x in env.sample_states(20, np.random.default_rng(5)):
        ex = est.explain(x)
        assert "engineered_names" not in ex.extras
        for c in ex.counterfactuals:
            np.testing.assert_allclose(c.cf_action, agent(c.cf_state)[0], atol=1e-5)  # the black box's own action
            assert c.feasible == (abs(c.cf_state[0] ** 2 + c.cf_state[1] ** 2 - 1) <= est.constraint_tol)
        found += ex.found
    assert found >= 15
    json.dumps(est.summary_extras())


@pytest.mark.parametrize("fmap", [None, "none", "None"])
def test_feature_map_none_means_the_raw_space(pendulum, built_tree, fmap):
    spec, env, agent = pendulum
    est = CounterfactualExplainer(**{**spec.explainer_defaults["cfe"], "feature_map": fmap,
                                     "tree_path": str(built_tree)}).fit(agent, FitData(env, None))
    assert est.map_ is None and est.summary_extras()["feature_map"] is None
    assert "note" not in est.summary_extras()


def test_engineered_tree_keeps_the_map(pendulum, tmp_path):
    spec, env, agent = pendulum
    X = env.sample_states(3000, np.random.default_rng(0))
    Z = np.column_stack([np.arctan2(X[:, 1], X[:, 0]), X[:, 2]])
    tree = LinearModelTree(max_leaves=16, feature_names=("theta", "theta_dot"), output_names=("torque",),
                           random_state=0).fit(Z, agent(X))
    path = save_tree(tmp_path / "eng.json", tree)
    est = CounterfactualExplainer(**{**spec.explainer_defaults["cfe"], "tree_path": str(path)}).fit(
        agent, FitData(env, None))
    assert est.map_ is not None and "note" not in est.summary_extras()
    assert est.summary_extras()["feature_map"].startswith("pendulum angle map")
    assert "engineered_names" in est.explain(np.array([1.0, 0.0, 0.5])).extras
    # the engineered tree needs the map: without it the names do not match
    with pytest.raises(ValueError, match="search runs on"):
        CounterfactualExplainer(tree_path=str(path)).fit(agent, FitData(env, None))


def test_a_tree_of_other_features_still_fails_clearly(pendulum, tmp_path):
    spec, env, agent = pendulum
    X = np.random.default_rng(0).uniform(-1, 1, (500, 2))
    tree = LinearModelTree(max_leaves=4, feature_names=("a", "b"), output_names=("torque",)).fit(X, X[:, :1])
    path = save_tree(tmp_path / "other.json", tree)
    with pytest.raises(ValueError, match=r"search runs on \('theta', 'theta_dot'\).*used without the map"):
        CounterfactualExplainer(**{**spec.explainer_defaults["cfe"], "tree_path": str(path)}).fit(
            agent, FitData(env, None))


def test_compare_with_one_tree_for_lmt_and_cfe(pendulum, built_tree, tmp_path):
    """``xaiframe compare --tree t.json --explainers lmt,cfe`` through the library: both fit, both explain."""
    from xaiframe.run.runner import compare

    p = str(built_tree)
    summary, run_dir = compare("pendulum", ["lmt", "cfe"], params={"lmt": {"tree_path": p}, "cfe": {"tree_path": p}},
                               episodes=1, max_steps=15, out_dir=tmp_path / "run", fit_episodes=1, progress=False)
    meta = json.loads((run_dir / "run.json").read_text())
    for m in ("lmt", "cfe"):
        assert "fit_error" not in meta["methods"][m], meta["methods"][m].get("fit_error")
        assert summary["methods"][m]["n"] == 15 and summary["methods"][m]["errors"] == 0
    assert meta["methods"]["cfe"]["extras"]["feature_map"] is None
    assert "own features" in meta["methods"]["cfe"]["extras"]["note"]


def test_the_cli_flow(tmp_path, monkeypatch, capsys):
    """build-tree --leaves 64, compare --tree for lmt and cfe, then explain --run reusing the saved trees."""
    from xaiframe.cli.main import main

    monkeypatch.chdir(tmp_path)
    assert main(["build-tree", "--env", "pendulum", "--leaves", "64", "--samples", "8000", "--episodes", "2",
                 "--out", "t.json", "--no-progress"]) == 0
    assert main(["compare", "--tree", "t.json", "--explainers", "lmt,cfe", "--steps", "10", "--out", "run"]) == 0
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert all("fit_error" not in meta["methods"][m] for m in ("lmt", "cfe"))
    assert meta["methods"]["cfe"]["extras"]["feature_map"] is None
    capsys.readouterr()
    assert main(["explain", "--run", "run", "--episode", "0", "--step", "3", "--method", "cfe"]) == 0
    assert "counterfactual" in capsys.readouterr().out
