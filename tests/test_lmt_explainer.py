"""The ``lmt`` explainer plugin: compliance, fidelity in the summary, saved and shipped trees, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe.cli.main import main as cli_main
from xaiframe.core.fingerprint import fingerprint_mismatch
from xaiframe.plugins import get_explainer
from xaiframe.testing import check_explainer
from xaiframe_lmt import explainer as lmt_explainer
from xaiframe_lmt.explainer import LMTExplainer, agent_fingerprint, fingerprint_matches
from xaiframe_lmt.serialize import load_tree, save_tree
from xaiframe_lmt.tree import LinearModelTree

FEATURES = ("a", "b", "c")


def _f(X: np.ndarray) -> np.ndarray:
    return np.stack([np.abs(X[:, 0]) + 2 * np.maximum(X[:, 1], 0) - X[:, 2], np.full(len(X), 3.0)], axis=1)


@pytest.fixture(scope="module")
def bb():
    return BlackBox.from_callable(_f, FEATURES, ("y", "k"), name="pl")


@pytest.fixture(scope="module")
def data():
    dom = BoxDomain(FEATURES, ("y", "k"), [-1.0] * 3, [1.0] * 3, [-3.0, 0.0], [4.0, 5.0])
    traj = np.random.default_rng(9).uniform(-0.2, 0.2, (500, 3))
    return FitData(dom, trajectory_states=traj)


def small(**kw):
    return LMTExplainer(n_samples=3000, max_leaves=8, **kw)


def test_registered_through_entry_point():
    assert get_explainer("lmt") is LMTExplainer
    tags = LMTExplainer.tags
    assert tags.kind == "attribution" and tags.surrogate and tags.model_agnostic and tags.deterministic


def test_check_explainer_passes(bb, data):
    check_explainer(small(feature_groups={"AB": ["a", "b"], "C": ["c"]}), bb, data)
    check_explainer(small(multi_output="separate"), bb, data)


def test_explanation_content(bb, data):
    e = small(feature_groups={"AB": ["a", "b"], "C": ["c"]}).fit(bb, data)
    x = np.array([0.5, -0.3, 0.2])
    ex = e.explain(x)
    # leaf function of the region a > 0, b <= 0 is y = a - c: eq. 8 gives 0.5/0.7 and -0.2/0.7
    np.testing.assert_allclose(ex.attributions[0], [0.5 / 0.7, 0.0, -0.2 / 0.7], atol=1e-5)
    np.testing.assert_array_equal(ex.attributions[1], [0.0, 0.0, 0.0])
    assert ex.extras["constant_leaf"] == [False, True]
    np.testing.assert_allclose(ex.prediction, _f(x[None])[0], atol=1e-5)
    np.testing.assert_allclose(ex.base_values, ex.extras["intercept"])
    np.testing.assert_allclose(ex.extras["combined"], np.abs(ex.attributions).sum(axis=0))
    np.testing.assert_allclose(ex.extras["groups"]["attributions"][0], [0.5 / 0.7, -0.2 / 0.7], atol=1e-5)
    path = ex.extras["path"]
    assert path and set(path[0]) >= {"node", "feature", "threshold", "went_left"}
    for step in path:  # the state really satisfies every decision on its path
        v = x[FEATURES.index(step["feature"])]
        assert (v <= step["threshold"]) == step["went_left"]
    assert path[-1]["node"] == e.trees_[0].parent[ex.extras["leaf"]]
    json.dumps(ex.as_dict())  # records are JSON-serialisable
    assert "constant leaf function" in LMTExplainer.format_explanation(ex)


def test_explain_batch_and_arrays_agree_with_explain(bb, data):
    e = small().fit(bb, data)
    X = data.domain.sample_states(50, np.random.default_rng(3))
    batch = e.explain_batch(X)
    arr = e.explain_arrays(X)
    for i in (0, 17, 49):
        one = e.explain(X[i])
        np.testing.assert_allclose(batch[i].attributions, one.attributions)
        np.testing.assert_allclose(arr["attributions"][i], one.attributions)
        assert batch[i].extras["leaf"] == one.extras["leaf"] == arr["leaf"][i, 0]
        assert batch[i].extras["path"] == one.extras["path"]


def test_summary_has_fidelity_and_structure(bb, data):
    e = small().fit(bb, data)
    s = e.summary_extras()
    fid = s["fidelity"]
    assert set(fid["outputs"]) == {"y", "k"}
    for v in fid["outputs"].values():
        assert set(v) >= {"mae", "mae_pct", "std", "std_pct"}
    y = fid["outputs"]["y"]
    assert y["mae"] < 0.01 and y["mae_pct"] == pytest.approx(100 * y["mae"] / 7.0)
    assert fid["leaves"] == e.tree_model_.structure()["leaves"] and fid["min_depth"] <= fid["max_depth"]
    assert s["tree"]["source"] == "fitted"
    # training data: 3000 random states plus trajectory states up to the 80/20 mix
    assert e.n_train_ == 3000 + 400


def test_fidelity_is_measured_not_assumed(bb, data):
    bad = LMTExplainer(n_samples=3000, max_leaves=1).fit(bb, data)  # one linear function cannot fit |a|
    good = small().fit(bb, data)
    assert bad.fidelity_["outputs"]["y"]["mae"] > 10 * good.fidelity_["outputs"]["y"]["mae"]


def test_tree_path_loads_saved_tree(tmp_path, bb, data):
    fitted = small().fit(bb, data)
    p = save_tree(tmp_path / "t.json", fitted.tree_model_)
    loaded = LMTExplainer(tree_path=str(p)).fit(bb, data)
    assert loaded.summary_extras()["tree"]["source"] == "loaded"
    x = np.array([0.1, 0.2, -0.3])
    np.testing.assert_array_equal(loaded.explain(x).attributions, fitted.explain(x).attributions)
    other = BlackBox.from_callable(lambda X: X[:, :2], ("p", "q", "r"), ("y", "k"))
    dom = BoxDomain(("p", "q", "r"), ("y", "k"), [-1] * 3, [1] * 3, [-1, -1], [1, 1])
    with pytest.raises(ValueError, match="features"):
        LMTExplainer(tree_path=str(p)).fit(other, FitData(dom))


def test_shipped_tree_used_only_for_matching_agent_and_defaults(tmp_path, monkeypatch, bb, data):
    monkeypatch.setattr(lmt_explainer, "SHIPPED_TREE_DIR", tmp_path)
    data_named = FitData(data.domain, data.trajectory_states, env_name="toy")
    fitted = LMTExplainer(n_samples=3000).fit(bb, data_named)
    params = {k: v for k, v in LMTExplainer().get_params().items()}
    save_tree(tmp_path / "toy.json", fitted.tree_model_,
              metadata={"agent_fingerprint": agent_fingerprint(bb, data.domain), "explainer_params": params})
    e = LMTExplainer().fit(bb, data_named)
    assert e.source_ == "shipped"
    assert LMTExplainer(max_leaves=7).fit(bb, data_named).source_ == "fitted"  # other parameters: rebuild
    assert LMTExplainer(use_shipped=False).fit(bb, data_named).source_ == "fitted"
    other = BlackBox.from_callable(lambda X: _f(X) * 2, FEATURES, ("y", "k"))
    assert not fingerprint_matches(agent_fingerprint(bb, data.domain), other)
    with pytest.warns(UserWarning, match="built for another agent: on its probe state .* differs by"):  # said, not silent
        rebuilt = LMTExplainer().fit(other, data_named)  # default parameters, other agent: rebuild
    assert rebuilt.source_ == "fitted"
    assert "built for another agent" in rebuilt.summary_extras()["tree"]["shipped_skipped"]
    assert "shipped_skipped" not in e.summary_extras()["tree"]


def test_a_fingerprint_allows_float32_rounding_of_each_outputs_scale_and_no_more():
    """Actions of up to 100 that move by 1e-6 of that (a float32 network on two BLAS threads: docking's moved
    8.4e-5 kN) are the same agent; 1 % of the scale on one output is another, and the reason names it."""
    X = np.random.default_rng(0).uniform(-1, 1, (64, 2))
    A = np.column_stack([100 * X[:, 0], 0.01 * X[:, 1]])  # outputs of very different scales
    fp = {"states": X.tolist(), "actions": A.tolist()}

    def agent(scale0: float, shift1: float) -> BlackBox:
        return BlackBox.from_callable(lambda Z: np.column_stack([100 * Z[:, 0] * scale0, 0.01 * Z[:, 1] + shift1]),
                                      ("p", "q"), ("big", "small"))

    assert fingerprint_mismatch(fp, agent(1 + 1e-6, 0.0)) is None
    assert fingerprint_mismatch(fp, agent(1.0, 1e-8)) is None  # 1e-6 of the small output's scale
    why = fingerprint_mismatch(fp, agent(1.01, 0.0))
    assert why is not None and "'big' differs by" in why
    why = fingerprint_mismatch(fp, agent(1.0, 1e-4))  # 1 % of the small output: an absolute 1e-5 would pass it
    assert why is not None and "'small' differs by" in why
    assert "no readable fingerprint" in fingerprint_mismatch({"states": X.tolist()}, agent(1.0, 0.0))
    assert "takes 2 features" in fingerprint_mismatch({"states": [[0.0]], "actions": [[0.0, 0.0]]}, agent(1.0, 0.0))


@pytest.mark.parametrize("params, match", [({"n_samples": 0}, "n_samples"), ({"iterations": 0}, "iterations"),
                                           ({"ofs": {0: ["zz"]}}, "unknown feature 'zz'"),
                                           ({"feature_groups": {"G": ["zz"]}}, "unknown feature 'zz'"),
                                           ({"test_fraction": 1.5}, "test_fraction")])
def test_bad_parameters(bb, data, params, match):
    with pytest.raises(ValueError, match=match):
        LMTExplainer(**{"n_samples": 500, **params}).fit(bb, data)


def test_iterative_building_keeps_best_on_validation(bb, data):
    e = LMTExplainer(n_samples=1500, max_leaves=6, iterations=3).fit(bb, data)
    hist = e.history_
    assert len(hist) == 3 and e.best_iteration_ == int(np.argmin([h["score"] for h in hist]))
    assert hist[1]["n_train"] == hist[0]["n_train"] + hist[0]["added_disagreement"] + hist[0]["added_rollout"]
    assert hist[0]["added_disagreement"] > 0
    assert e.summary_extras()["tree"]["iterations"] == hist


def test_surrogate_black_box_is_the_tree(bb, data):
    e = small().fit(bb, data)
    sb = e.surrogate_black_box()
    X = data.domain.sample_states(20, np.random.default_rng(0))
    np.testing.assert_array_equal(sb(X), e.tree_model_.predict(X))


@pytest.mark.slow
def test_build_tree_cli_on_pendulum(tmp_path, capsys):
    out = tmp_path / "p.json"
    code = cli_main(["build-tree", "--env", "pendulum", "--leaves", "12", "--samples", "2000", "--episodes", "1",
                     "--iterations", "2", "--seeds", "2", "--ofs", "0:theta_dot;1:x,y,theta_dot", "--out", str(out),
                     "--no-progress", "--no-on-policy"])
    assert code == 0
    text = capsys.readouterr().out
    assert "torque" in text and "12 leaves" in text and "saved" in text
    # without --no-on-policy the environment's on-policy default and --iterations clash: the error says how out
    assert cli_main(["build-tree", "--env", "pendulum", "--iterations", "2", "--out", str(tmp_path / "q.json")]) == 2
    assert "--no-on-policy" in capsys.readouterr().err
    est, meta = load_tree(out, with_metadata=True)
    assert est.structure()["leaves"] == 12 and meta["env"] == "pendulum"
    assert meta["explainer_params"]["max_leaves"] == 12 and "agent_fingerprint" in meta
    assert len(meta["history"]) == 2 and meta["explainer_params"]["n_trees"] == 2
    assert est.tree_.feature[0] == 2  # OFS: only theta_dot at the root


def test_build_tree_cli_bad_input(capsys):
    assert cli_main(["build-tree", "--env", "nope"]) == 2
    assert "unknown environment" in capsys.readouterr().err
    assert cli_main(["build-tree", "--leaves", "0"]) == 2
    assert cli_main(["build-tree", "--ofs", "0:nope", "--samples", "100", "--episodes", "1", "--no-progress"]) == 2
    assert "unknown feature 'nope'" in capsys.readouterr().err


def test_shipped_pendulum_tree_matches_the_shipped_agent():
    """If this fails, the pendulum agent changed: rebuild the tree with
    ``xaiframe build-tree --env pendulum --out plugins/lmt/trees/pendulum.json --force``."""
    from xaiframe.plugins import get_environment

    spec = get_environment("pendulum")
    env = spec.make_env()
    e = LMTExplainer(**spec.explainer_defaults["lmt"]).fit(spec.load_agent(), FitData(env, None, env_name="pendulum"))
    assert e.source_ == "shipped", "the shipped pendulum tree is stale (agent fingerprint or defaults changed)"
    assert e.fidelity_["outputs"]["torque"]["mae_pct"] < 2.0


def test_shipped_docking_tree_is_what_compare_uses_for_the_docking_defaults():
    """If this fails, the docking agent or its LMT defaults changed: rebuild the tree with the command in its
    metadata (``xaiframe build-tree --env docking --out plugins/lmt/trees/docking.json --force``)."""
    from xaiframe.cli.common import make_explainer
    from xaiframe.plugins import get_environment
    from xaiframe_lmt.serialize import read_metadata

    spec = get_environment("docking")
    env = spec.make_env()
    e = make_explainer(spec, "lmt", {}, seed=0, domain=env)  # as compare --env docking builds it
    e.fit(spec.load_agent(), FitData(env, None, env_name="docking"))
    assert e.source_ == "shipped", "the shipped docking tree is stale (agent fingerprint or defaults changed)"
    meta = read_metadata(lmt_explainer.SHIPPED_TREE_DIR / "docking.json")
    assert meta["explainer_params"]["on_policy"] == spec.explainer_defaults["lmt"]["on_policy"]
    assert meta["command"].startswith("xaiframe build-tree --env docking")
    assert meta["on_policy"]["rows"]["agent"]["episodes"] == spec.explainer_defaults["lmt"]["on_policy"]["episodes"]
    assert e.tree_model_.structure()["leaves"] == spec.explainer_defaults["lmt"]["max_leaves"]
    # a run at another seed uses it too (the tree has its own build seed); other parameters are another build
    other = make_explainer(spec, "lmt", {}, seed=1_000_000, domain=env)
    other.fit(spec.load_agent(), FitData(env, None, env_name="docking"))
    assert other.source_ == "shipped"
    assert not make_explainer(spec, "lmt", {"max_leaves": 999}, seed=0, domain=env)._default_params("docking")


def test_the_shipped_docking_tree_is_found_with_torch_on_two_threads():
    """torch on two threads moves the docking agent's actions in their last bits (8.4e-5 kN on this machine,
    where the tree was built on one); the shipped tree must still be used, not rebuilt for 12 minutes. A fresh
    process without the suite's OMP_NUM_THREADS=1, which pins torch's pool whatever set_num_threads says."""
    import os
    import subprocess
    import sys

    code = (
        "import json, numpy as np, torch\n"
        "torch.set_num_threads(2)\n"
        "from xaiframe import FitData\n"
        "from xaiframe.cli.common import make_explainer\n"
        "from xaiframe.plugins import get_environment\n"
        "from xaiframe_lmt import explainer as m\n"
        "spec = get_environment('docking'); env = spec.make_env(); bb = spec.load_agent()\n"
        "fp = json.load(open(m.SHIPPED_TREE_DIR / 'docking.json'))['metadata']['agent_fingerprint']\n"
        "diff = float(np.abs(bb(np.array(fp['states'])) - np.array(fp['actions'])).max())\n"
        "e = make_explainer(spec, 'lmt', {}, seed=0, domain=env)\n"
        "e.fit(bb, FitData(env, None, env_name='docking'))\n"
        "print(e.source_, diff)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    source, diff = res.stdout.split()
    assert source == "shipped", (diff, res.stderr[-2000:])
    assert float(diff) < 1e-3  # float32 rounding, not another agent

def test_predictions_are_clipped_to_the_action_range_and_flagged(bb, data):
    narrow = BoxDomain(FEATURES, ("y", "k"), [-1.0] * 3, [1.0] * 3, [-3.0, 0.0], [2.0, 5.0])
    fd = FitData(narrow, trajectory_states=data.trajectory_states)
    x = np.array([0.9, 0.9, -0.5])  # y = 3.2, above the range's 2
    e = small().fit(bb, fd)
    ex = e.explain(x)
    assert ex.prediction[0] == 2.0 and ex.extras["saturated"] == [True, False]
    assert "clipped to the action range" in LMTExplainer.format_explanation(ex)
    # the attributions still describe the leaf function that pushed y past the limit
    np.testing.assert_allclose(ex.attributions[0], np.asarray(ex.extras["coef"])[0] * x
                               / np.abs(np.asarray(ex.extras["coef"])[0] * x).sum())
    assert e.explain_batch(x[None])[0].extras["saturated"] == [True, False]
    arr = e.explain_arrays(x[None])
    assert arr["prediction"][0, 0] == 2.0 and arr["saturated"][0].tolist() == [True, False]
    np.testing.assert_array_equal(e.surrogate_black_box()(x[None]), arr["prediction"])
    free = small(clip_to_action_range=False).fit(bb, fd).explain(x)
    assert free.prediction[0] == pytest.approx(3.2, abs=1e-4) and free.extras["saturated"] == [False, False]


def test_output_weights_by_name(bb, data):
    e = small(output_weights={"y": 3.0}).fit(bb, data)
    assert e.tree_model_.output_weights == [3.0, 1.0]
    with pytest.raises(ValueError, match=r"output_weights names unknown outputs \['z'\]"):
        small(output_weights={"z": 2.0}).fit(bb, data)


@pytest.mark.parametrize("share", [0.2, 0.5])
def test_training_mix_follows_trajectory_fraction_test_mix_stays_80_20(bb, data, share):
    traj = np.random.default_rng(4).uniform(-0.3, 0.3, (5000, 3))
    e = small(trajectory_fraction=share).fit(bb, FitData(data.domain, trajectory_states=traj))
    assert e.n_train_ == 3000 + round(3000 * share / (1 - share))
    assert e.fidelity_["n_test"] == 600 + 150  # 600 random test states and a quarter of that from trajectories


def test_build_tree_cli_weights_share_and_clip_flags(tmp_path, capsys):
    out = tmp_path / "w.json"
    code = cli_main(["build-tree", "--env", "pendulum", "--leaves", "4", "--samples", "1000", "--episodes", "1",
                     "--traj-share", "0.5", "--weights", "torque=2", "--no-clip", "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    est, meta = load_tree(out, with_metadata=True)
    assert meta["explainer_params"]["output_weights"] == {"torque": 2.0}
    assert meta["explainer_params"]["trajectory_fraction"] == 0.5 and est.output_bounds is None
    for bad, msg in ((["--weights", "torque"], "OUTPUT=POSITIVE_NUMBER"), (["--weights", "torque=-1"], "POSITIVE"),
                     (["--weights", "nope=2"], "unknown outputs"), (["--traj-share", "1.5"], "--traj-share")):
        assert cli_main(["build-tree", "--samples", "200", "--episodes", "1", "--no-progress", *bad]) == 2
        assert msg in capsys.readouterr().err


def test_huge_finite_states_give_a_clear_error_not_nan(bb, data):
    """A finite state of +-1e308 overflows the leaf function: explain must say so instead of returning NaN."""
    e = small().fit(bb, data)
    x = np.array([1e308, -1e308, 1e308])
    # here w x stays finite but sum |w x| overflows: the attributions would silently be zeros
    with np.errstate(all="ignore"), pytest.raises(ValueError, match="^lmt: the leaf function overflows"):
        e.explain(x)
    with np.errstate(all="ignore"), pytest.raises(ValueError, match="^lmt: the leaf function overflows"):
        e.explain_batch(np.stack([np.zeros(3), x]))
    assert np.all(np.isfinite(e.explain(np.array([1e6, -1e6, 1e6])).attributions))


def test_bad_parameters_fail_before_any_work(bb, data, monkeypatch):
    monkeypatch.setattr(LMTExplainer, "_datasets", lambda *a, **k: pytest.fail("work started"))
    for params in ({"max_leaves": 0}, {"max_leaves": "abc"}, {"max_leaves": float("nan")}, {"max_leaves": [1]},
                   {"multi_output": "both"}, {"ofs": {0: "a"}}, {"output_weights": {"y": -1}}):
        with pytest.raises(ValueError, match=f"^lmt: {next(iter(params))}"):
            LMTExplainer(**params).fit(bb, data)


def test_huge_states_on_the_shipped_pendulum_tree():
    """The issue's case: +-1e308 on the pendulum (w x itself overflows to inf, the attributions would be NaN)."""
    import torch

    from xaiframe.plugins import get_environment

    torch.set_num_threads(1)
    spec = get_environment("pendulum")
    env = spec.make_env()
    e = LMTExplainer(**spec.explainer_defaults["lmt"]).fit(spec.load_agent(), FitData(env, None, env_name="pendulum"))
    assert e.source_ == "shipped"
    raised = 0
    for x in ([1e308, -1e308, 1e308], [1e308, 0.0, 0.0], [-1e308, 1e308, -1e308], [-1e308, -1e308, -1e308]):
        # where the terms w_f x_f stay finite the explanation is finite; where they overflow, the error names it
        try:
            with np.errstate(all="ignore"):
                expl = e.explain(np.array(x))
        except ValueError as exc:
            assert str(exc).startswith("lmt: the leaf function overflows")
            raised += 1
        else:
            assert np.isfinite(expl.attributions).all() and np.isfinite(expl.prediction).all()
    assert raised >= 1
