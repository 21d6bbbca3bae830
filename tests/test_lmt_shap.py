"""``lmt_shap``: exact interventional SHAP of the linear model tree, against brute force (all 2^d coalitions)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from xaiframe import BlackBox, BoxDomain, FitData
from xaiframe.plugins import get_explainer
from xaiframe.testing import check_explainer
from xaiframe_lmt import LMTExplainer, TreeArrays
from xaiframe_lmt_shap import LMTShapExplainer, TreeShapModel

# ------------------------------------------------------------------ reference: the game by brute force


def random_tree(rng, F, O, n_leaves, const_prob=0.3, zero_prob=0.3, thresholds=None):
    """A random binary tree over ``F`` features with ``O`` linear (some constant, some sparse) leaf functions."""
    feature, thr, left, right, parent, depth = [-1], [np.nan], [-1], [-1], [-1], [0]
    leaves = [0]
    while len(leaves) < n_leaves:
        node = leaves.pop(int(rng.integers(len(leaves))))
        feature[node] = int(rng.integers(F))
        thr[node] = float(rng.normal()) if thresholds is None else float(rng.choice(thresholds))
        for side in (0, 1):
            k = len(feature)
            feature.append(-1), thr.append(np.nan), left.append(-1), right.append(-1)
            parent.append(node), depth.append(depth[node] + 1), leaves.append(k)
            (left if side == 0 else right)[node] = k
    n = len(feature)
    coef = rng.normal(size=(n, O, F)) * (rng.random((n, O, F)) > zero_prob)
    coef[rng.random((n, O)) < const_prob] = 0.0
    return TreeArrays(np.array(feature), np.array(thr), np.array(left), np.array(right), np.array(parent),
                      np.array(depth), coef, rng.normal(size=(n, O)), np.ones(n, dtype=np.int64))


def reference_predict(trees, bounds, Z):
    """The trees' clipped outputs, routed by ``TreeArrays.apply`` (NaN goes right), terms with ``w = 0`` skipped."""
    out = []
    for t in trees:
        leaf = t.apply(Z)
        W, c = t.coef[leaf], t.intercept[leaf]  # (n, O_t, F), (n, O_t)
        terms = np.where(W != 0.0, W * Z[:, None, :], 0.0)
        out.append(terms.sum(axis=2) + c)
    Y = np.concatenate(out, axis=1)
    return Y if bounds is None else np.minimum(np.maximum(Y, bounds[0]), bounds[1])


def brute_force(trees, bounds, bg, w, x, predict=None):
    """Shapley values (O, F), interaction values (O, F, F) and the game v(S) of every coalition, enumerated."""
    F = len(x)
    w = w / w.sum()
    masks = ((np.arange(1 << F)[:, None] >> np.arange(F)) & 1).astype(bool)  # (2^F, F)
    Z = np.where(masks[:, None, :], x[None, None, :], bg[None, :, :]).reshape(-1, F)
    Y = (predict or (lambda Z: reference_predict(trees, bounds, Z)))(Z)
    v = np.einsum("skO,k->sO", Y.reshape(1 << F, len(bg), -1), w)
    size = masks.sum(axis=1)
    fact = [math.factorial(k) for k in range(F + 1)]
    phi = np.zeros((v.shape[1], F))
    inter = np.zeros((v.shape[1], F, F))
    for i in range(F):
        out = ~masks[:, i]
        S = np.flatnonzero(out)
        wt = np.array([fact[s] * fact[F - s - 1] / fact[F] for s in size[S]])
        phi[:, i] = wt @ (v[S | (1 << i)] - v[S])
        for j in range(i + 1, F):
            S2 = np.flatnonzero(out & ~masks[:, j])
            wt2 = np.array([fact[s] * fact[F - s - 2] / fact[F - 1] for s in size[S2]])
            d = v[S2 | (1 << i) | (1 << j)] - v[S2 | (1 << i)] - v[S2 | (1 << j)] + v[S2]
            inter[:, i, j] = inter[:, j, i] = 0.5 * (wt2 @ d)
    for i in range(F):
        inter[:, i, i] = phi[:, i] - inter[:, i, :].sum(axis=1) + inter[:, i, i]
    return phi, inter, v


def _case(seed):
    """A random model: 2-10 features, joint or separate trees, bounds from none to tight, thresholds on a grid
    (so background and state values tie with them) or continuous."""
    rng = np.random.default_rng(seed)
    F = int(rng.integers(2, 11))
    O = int(rng.integers(1, 4))
    grid = np.array([-0.5, 0.0, 0.5]) if seed % 2 else None
    if seed % 3 == 0:
        trees = [random_tree(rng, F, 1, int(rng.integers(1, 12)), thresholds=grid) for _ in range(O)]
    else:
        trees = [random_tree(rng, F, O, int(rng.integers(1, 24)), thresholds=grid)]
    K = int(rng.integers(1, 9))
    bg = np.round(rng.normal(size=(K, F)), 1) if grid is not None else rng.normal(size=(K, F))
    w = rng.random(K) + 0.05
    bounds = None
    if seed % 4:
        half = float(rng.uniform(0.2, 2.0))
        bounds = (np.full(O, -half), np.full(O, half * float(rng.uniform(0.1, 1.0))))
    X = np.round(rng.normal(size=(2, F)), 1) if grid is not None else rng.normal(size=(2, F))
    return trees, bounds, bg, w, X


# ------------------------------------------------------------------ the model against brute force

@pytest.mark.parametrize("seed", range(36))
def test_equals_brute_force_shapley_values(seed):
    trees, bounds, bg, w, X = _case(seed)
    model = TreeShapModel(trees, bg, w, bounds)
    fast = model.explain(X)
    full = model.explain(X, interactions=True)
    assert (fast["counts"][:, 4] == 0).all()  # every point exact
    for r, x in enumerate(X):
        phi, inter, v = brute_force(trees, bounds, bg, w, x)
        np.testing.assert_allclose(fast["attributions"][r], phi, atol=1e-10, rtol=0)
        np.testing.assert_allclose(full["attributions"][r], phi, atol=1e-10, rtol=0)
        np.testing.assert_allclose(full["interactions"][r], inter, atol=1e-10, rtol=0)
        # base value = v(empty), prediction = v(all): efficiency
        np.testing.assert_allclose(fast["base_values"][r], v[0], atol=1e-12, rtol=0)
        np.testing.assert_allclose(fast["prediction"][r], v[-1], atol=1e-12, rtol=0)
        eff = fast["attributions"][r].sum(axis=1) - (fast["prediction"][r] - fast["base_values"][r])
        assert np.abs(eff).max() <= 1e-12


def test_saturated_cases_take_every_path():
    """The seeds above reach the closed form, the constant bound games and the enumerated clipped games."""
    counts = np.zeros(5, dtype=np.int64)
    for seed in range(36):
        trees, bounds, bg, w, X = _case(seed)
        counts += TreeShapModel(trees, bg, w, bounds).explain(X)["counts"].sum(axis=0)
    assert counts[0] > 0 and counts[1] > 0 and counts[2] > 0 and counts[3] > counts[2]


@pytest.mark.parametrize("seed", [1, 2, 5, 9, 14, 21])
def test_dense_and_sparse_enumeration_agree_with_brute_force(seed):
    """Every clipped game enumerated in full (``dense_max`` 20) or by the sparse search only (0): the same values."""
    from xaiframe_lmt_shap.kernels import DENSE_MAX

    trees, bounds, bg, w, X = _case(seed)
    assert TreeShapModel(trees, bg, w, bounds).dense_max == DENSE_MAX
    phi = [brute_force(trees, bounds, bg, w, x)[0] for x in X]
    for dense_max in (0, 20):
        out = TreeShapModel(trees, bg, w, bounds, dense_max=dense_max).explain(X)["attributions"]
        np.testing.assert_allclose(out, np.stack(phi), atol=1e-10, rtol=0)


def test_matches_the_trees_own_predict_on_finite_states():
    """Brute force through ``TreeArrays.predict`` itself (the tree's arithmetic) gives the same values."""
    trees, bounds, bg, w, X = _case(5)
    model = TreeShapModel(trees, bg, w, bounds)
    phi, _, _ = brute_force(trees, bounds, bg, w, X[0], predict=model.predict)
    np.testing.assert_allclose(model.explain(X[:1])["attributions"][0], phi, atol=1e-10, rtol=0)
    np.testing.assert_array_equal(model.explain(X)["prediction"], model.predict(X))


def test_nan_routes_right_like_the_tree():
    """A NaN in a feature no leaf function uses routes right at every split (``x <= t`` is false)."""
    rng = np.random.default_rng(3)
    tree = random_tree(rng, 4, 2, 14, zero_prob=0.2)
    tree.coef[:, :, 1] = 0.0  # feature 1 only splits
    assert (tree.feature == 1).any()
    bg, w = rng.normal(size=(6, 4)), rng.random(6) + 0.1
    bounds = (np.array([-1.0, -0.3]), np.array([1.0, 0.8]))
    model = TreeShapModel([tree], bg, w, bounds)
    x = rng.normal(size=4)
    x[1] = np.nan
    out = model.explain(x[None], interactions=True)
    phi, inter, v = brute_force([tree], bounds, bg, w, x)
    assert np.isfinite(out["attributions"]).all()
    np.testing.assert_allclose(out["attributions"][0], phi, atol=1e-10, rtol=0)
    np.testing.assert_allclose(out["interactions"][0], inter, atol=1e-10, rtol=0)
    np.testing.assert_allclose(out["prediction"][0], v[-1], atol=1e-12, rtol=0)
    # the same as any value above every threshold on feature 1
    x_big = x.copy()
    x_big[1] = 1e9
    np.testing.assert_allclose(model.explain(x_big[None])["attributions"], out["attributions"], atol=1e-12)


def test_one_leaf_is_the_linear_models_exact_shap():
    rng = np.random.default_rng(1)
    F = 5
    w_lin = rng.normal(size=(2, F))
    tree = TreeArrays(np.array([-1]), np.array([np.nan]), np.array([-1]), np.array([-1]), np.array([-1]),
                      np.array([0]), w_lin[None], np.array([[0.3, -2.0]]), np.array([1]))
    bg, w = rng.normal(size=(20, F)), rng.random(20) + 0.1
    x = rng.normal(size=F)
    phi = TreeShapModel([tree], bg, w).explain(x[None])["attributions"][0]
    mean = (w / w.sum()) @ bg
    np.testing.assert_allclose(phi, w_lin * (x - mean)[None, :], atol=1e-12, rtol=0)


def test_interaction_values_sum_to_shapley_values_and_are_symmetric():
    trees, bounds, bg, w, X = _case(7)
    out = TreeShapModel(trees, bg, w, bounds).explain(X, interactions=True)
    I = out["interactions"]
    np.testing.assert_allclose(I, np.swapaxes(I, 2, 3), atol=1e-14)
    np.testing.assert_allclose(I.sum(axis=3), out["attributions"], atol=1e-12, rtol=0)


def test_separate_trees_equal_the_joint_tree_they_split():
    """One tree per output gives each output's values of the joint tree with the same structure."""
    rng = np.random.default_rng(11)
    joint = random_tree(rng, 6, 3, 16)
    parts = [TreeArrays(joint.feature, joint.threshold, joint.left, joint.right, joint.parent, joint.depth,
                        joint.coef[:, o:o + 1], joint.intercept[:, o:o + 1], joint.n_samples) for o in range(3)]
    bg, w, X = rng.normal(size=(7, 6)), rng.random(7) + 0.1, rng.normal(size=(3, 6))
    bounds = (np.full(3, -0.8), np.full(3, 0.5))
    a = TreeShapModel([joint], bg, w, bounds).explain(X, interactions=True)
    b = TreeShapModel(parts, bg, w, bounds).explain(X, interactions=True)
    for k in ("attributions", "prediction", "base_values", "interactions"):
        np.testing.assert_allclose(a[k], b[k], atol=1e-12, rtol=0)


def test_beyond_max_enumerated_is_flagged_and_keeps_efficiency():
    trees, bounds, bg, w, X = _case(1)
    exact = TreeShapModel(trees, bg, w, bounds).explain(X)
    cut = TreeShapModel(trees, bg, w, bounds, max_enumerated=0).explain(X)
    assert cut["counts"][:, 4].sum() > 0 and exact["counts"][:, 4].sum() == 0
    eff = cut["attributions"].sum(axis=2) - (cut["prediction"] - cut["base_values"])
    assert np.abs(eff).max() <= 1e-12


@pytest.mark.parametrize("kwargs, match", [
    ({"background": np.zeros((0, 3))}, "background must have shape"),
    ({"background": np.full((2, 3), np.nan)}, "NaN or inf"),
    ({"weights": np.array([1.0, -1.0])}, "positive finite"),
    ({"weights": np.array([1.0])}, "positive finite"),
    ({"bounds": (np.array([1.0]), np.array([0.0]))}, "low <= high"),
    ({"max_enumerated": 99}, "max_enumerated"),
])
def test_model_bad_input(kwargs, match):
    tree = random_tree(np.random.default_rng(0), 3, 1, 3)
    args = {"background": np.zeros((2, 3)), "weights": np.ones(2), "bounds": None, **kwargs}
    with pytest.raises(ValueError, match=match):
        TreeShapModel([tree], args["background"], args["weights"], args["bounds"], **(
            {"max_enumerated": kwargs["max_enumerated"]} if "max_enumerated" in kwargs else {}))
    with pytest.raises(ValueError, match="shape"):
        TreeShapModel([tree], np.zeros((2, 3)), np.ones(2)).explain(np.zeros((1, 4)))


# ------------------------------------------------------------------ the explainer

FEATURES = ("a", "b", "c")


def _f(X):
    return np.stack([np.abs(X[:, 0]) + 2 * np.maximum(X[:, 1], 0) - X[:, 2], np.tanh(3 * X[:, 0] * X[:, 2])], axis=1)


@pytest.fixture(scope="module")
def bb():
    return BlackBox.from_callable(_f, FEATURES, ("y", "k"), name="pl")


@pytest.fixture(scope="module")
def data():
    dom = BoxDomain(FEATURES, ("y", "k"), [-1.0] * 3, [1.0] * 3, [-2.0, -0.5], [3.0, 0.5])
    return FitData(dom, trajectory_states=np.random.default_rng(9).uniform(-0.2, 0.2, (300, 3)))


def small(cls=LMTShapExplainer, **kw):
    return cls(n_samples=2000, max_leaves=8, random_state=3, **kw)


def test_registered_and_listed(capsys):
    from xaiframe.cli.main import main as cli_main

    assert get_explainer("lmt_shap") is LMTShapExplainer
    assert cli_main(["plugins", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["lmt_shap"]["kind"] == "attribution" and rows["lmt_shap"]["plugin"] == "lmt_shap"
    assert LMTShapExplainer.tags.surrogate and LMTShapExplainer.tags.efficiency
    assert set(LMTExplainer.param_names()) < set(LMTShapExplainer.param_names())  # every lmt parameter


def test_check_explainer_passes(bb, data):
    # check_explainer holds a surrogate's prediction to its own model (surrogate_black_box()): on a nonlinear black
    # box the tree is not exact, and efficiency is still checked tightly against the tree it explains
    check_explainer(small(n_background=10, n_background_states=200), bb, data, efficiency_atol=1e-9)


def test_check_explainer_catches_a_surrogate_that_misreports_its_prediction(bb, data):
    from xaiframe.testing import ComplianceError

    class Lying(LMTShapExplainer):
        def _explain(self, x):
            expl = super()._explain(x)
            expl.prediction = expl.prediction + 0.5  # not the tree's (nor the black box's) prediction
            expl.base_values = expl.base_values + 0.5  # keeps sum(phi) = prediction - base: only the source is wrong
            return expl

    with pytest.raises(ComplianceError, match="surrogate's"):
        check_explainer(Lying(n_samples=2000, max_leaves=8, random_state=3, n_background=10, n_background_states=200),
                        bb, data, efficiency_atol=1e-9)


def test_same_tree_as_lmt_and_same_background_as_shap_kernel(bb, data):
    e = small(n_background=12, n_background_states=300, use_trajectory_states=True).fit(bb, data)
    lmt = small(LMTExplainer).fit(bb, data)
    X = data.domain.sample_states(40, np.random.default_rng(4))
    np.testing.assert_array_equal(e.tree_model_.predict(X), lmt.tree_model_.predict(X))
    sk = get_explainer("shap_kernel")(n_background=12, n_background_states=300, use_trajectory_states=True,
                                      random_state=3).fit(bb, data)
    np.testing.assert_array_equal(e.background_.data, sk.background_.data)
    np.testing.assert_array_equal(e.background_.weights, sk.background_.weights)
    # the values are the brute-force Shapley values of lmt's own tree over that background
    tm = lmt.tree_model_
    for x in X[:3]:
        expl = e.explain(x)
        phi, _, v = brute_force(tm.trees_, tm.bounds(), sk.background_.data, sk.background_.weights, x,
                                predict=tm.predict)
        np.testing.assert_allclose(expl.attributions, phi, atol=1e-10, rtol=0)
        np.testing.assert_array_equal(expl.prediction, tm.predict(x[None])[0])  # what the trust monitor checks
        np.testing.assert_allclose(expl.base_values, v[0], atol=1e-12)


def test_batch_arrays_and_single_agree_and_interactions(bb, data):
    e = small(n_background=10, n_background_states=200, interactions=True,
              feature_groups={"AB": ["a", "b"], "C": ["c"]}).fit(bb, data)
    X = data.domain.sample_states(5, np.random.default_rng(2))
    one = [e.explain(x) for x in X]
    batch = e.explain_batch(X)
    arr = e.explain_arrays(X)
    for i in range(len(X)):
        np.testing.assert_array_equal(one[i].attributions, batch[i].attributions)
        np.testing.assert_array_equal(one[i].attributions, arr["attributions"][i])
        I = one[i].extras["interactions"]
        np.testing.assert_allclose(I.sum(axis=2), one[i].attributions, atol=1e-12)
        g = one[i].extras["groups"]
        np.testing.assert_allclose(np.asarray(g["attributions"])[:, 0], one[i].attributions[:, :2].sum(axis=1))
        assert one[i].extras["exact"] is True


def test_separate_mode_explainer(bb, data):
    e = small(n_background=8, n_background_states=100, multi_output="separate").fit(bb, data)
    assert e.tree_model_.tree_ is None and len(e.tree_model_.trees_) == 2
    x = np.array([0.3, -0.2, 0.5])
    expl = e.explain(x)
    tm = e.tree_model_
    phi, _, _ = brute_force(tm.trees_, tm.bounds(), e.background_.data, e.background_.weights, x,
                            predict=tm.predict)
    np.testing.assert_allclose(expl.attributions, phi, atol=1e-10, rtol=0)


def test_save_fitted_reloads_without_refitting(tmp_path, bb, data):
    e = small(n_background=10, n_background_states=200, use_trajectory_states=True).fit(bb, data)
    reload = e.save_fitted(tmp_path / "m")
    again = LMTShapExplainer(**{**e.get_params(), **reload}).fit(bb, FitData(data.domain))  # no trajectories
    assert again.source_ == "loaded" and again.background_source_ == "loaded"
    x = np.array([0.1, 0.7, -0.4])
    np.testing.assert_array_equal(again.explain(x).attributions, e.explain(x).attributions)


@pytest.mark.parametrize("params, match", [
    ({"n_background": 0}, "n_background"),
    ({"n_background": 50, "n_background_states": 10}, "must not exceed"),
    ({"interactions": 1}, "interactions"),
    ({"max_enumerated": -1}, "max_enumerated"),
    ({"background_path": "/no/such/file.npz"}, "background_path"),
    ({"max_leaves": 0}, "max_leaves"),
])
def test_bad_parameters(bb, data, params, match):
    with pytest.raises(ValueError, match=match):
        LMTShapExplainer(**params).validate_params()
    with pytest.raises(TypeError):
        LMTShapExplainer(no_such_parameter=1)


def test_bad_background_file_and_bad_state(tmp_path, bb, data):
    p = tmp_path / "bg.npz"
    np.savez(p, data=np.zeros((2, 2)), weights=np.ones(2), format=np.array("xaiframe-lmt-shap-background-v1"))
    with pytest.raises(ValueError, match="do not fit 3 features"):
        small(background_path=str(p)).fit(bb, data)
    e = small(n_background=5, n_background_states=50).fit(bb, data)
    with pytest.raises(ValueError, match="non-finite"):
        e.explain(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="3 features"):
        e.explain_batch(np.zeros((2, 4)))


def test_the_coefficient_tables_hold_for_a_hundred_features_and_more():
    """The factorials behind them are exact integers: as floats, 171! overflows (a 105-feature agent's tables)."""
    import math

    from xaiframe_lmt_shap.model import _tables

    t = _tables(120)
    assert all(np.isfinite(v).all() for v in t.values())
    p, q = 60, 61
    assert t["Atab"][p, q] == pytest.approx(math.factorial(p - 1) * math.factorial(q) / math.factorial(p + q), rel=1e-12)
    # the Shapley weights of one player over m players sum to 1 over the coalition sizes, times C(m-1, s)
    m = 110
    assert sum(math.comb(m - 1, s) * t["wtab"][s, m] for s in range(m)) == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize("env", ["docking", "pendulum"])
def test_an_environment_gives_lmt_shap_lmts_tree_and_shap_kernels_background(env):
    # compare --explainers lmt_shap on docking used to build a default 128-leaf tree (untrusted on 59 % of the
    # steps) instead of the shipped 1000-leaf one lmt loads, because only an "lmt" section held the tree's defaults
    from xaiframe.cli.common import make_explainer
    from xaiframe.plugins import get_environment
    from xaiframe.run.runner import build_explainers
    from xaiframe_lmt.explainer import SHIPPED_MATCH_PARAMS

    spec = get_environment(env)
    built = build_explainers(spec, ["lmt", "lmt_shap", "shap_kernel"], None, seed=7)
    cli = make_explainer(spec, "lmt_shap", {}, seed=7)
    lmt, sk = built["lmt"].get_params(), built["shap_kernel"].get_params()
    own = spec.explainer_defaults.get("lmt_shap", {})  # docking: a tree of its own (hybrids, 5 000 leaves)
    for e in (built["lmt_shap"], cli):
        mine = e.get_params()
        assert all(mine[k] == own.get(k, lmt[k]) for k in SHIPPED_MATCH_PARAMS)
        assert all(mine[k] == sk[k] for k in ("n_background", "n_background_states", "use_trajectory_states"))
    if spec.explainer_defaults.get("lmt"):
        assert mine["max_leaves"] == own.get("max_leaves", spec.explainer_defaults["lmt"].get("max_leaves",
                                                                                              mine["max_leaves"]))
    # a parameter given for lmt_shap still wins over the shared sections
    assert build_explainers(spec, ["lmt_shap"], {"lmt_shap": {"max_leaves": 9}}, seed=7)["lmt_shap"].max_leaves == 9


def test_on_docking_lmt_shap_loads_its_shipped_hybrid_tree_and_lmt_its_own():
    """docking.lmt_shap.json (hybrid rows from the rollouts, 5 000 leaves) is what lmt_shap's docking defaults build;
    lmt keeps docking.json. If this fails, rebuild with the command in the tree's metadata."""
    from xaiframe.cli.common import make_explainer
    from xaiframe.plugins import get_environment
    from xaiframe_lmt.serialize import read_metadata

    spec = get_environment("docking")
    env = spec.make_env()
    bb = spec.load_agent()
    data = FitData(env, None, env_name="docking")
    # a small background: it does not choose the tree, and k-means over 2 000 states costs 10 s
    e = make_explainer(spec, "lmt_shap", {"n_background_states": 200, "n_background": 10}, seed=0, domain=env)
    e.fit(bb, data)
    assert e.source_ == "shipped" and e.shipped_path_.endswith("docking.lmt_shap.json")
    assert e.tree_model_.structure()["leaves"] == spec.explainer_defaults["lmt_shap"]["max_leaves"]
    meta = read_metadata(e.shipped_path_)
    assert meta["explainer_params"]["on_policy"]["hybrid_donors"] == "rollouts"
    assert meta["on_policy"]["rows"]["hybrid"]["rows"] == spec.explainer_defaults["lmt_shap"]["on_policy"]["hybrid_rows"]
    assert meta["command"].startswith("xaiframe build-tree --env docking")
    x = e.fidelity_  # the held-out fidelity of the loaded tree is measured, as for lmt
    assert x["outputs"]["a2"]["mae_pct"] < 2.8
    lmt = make_explainer(spec, "lmt", {}, seed=0, domain=env).fit(bb, data)
    assert lmt.source_ == "shipped" and lmt.shipped_path_.endswith("docking.json")


# ------------------------------------------------------------------ the walk pass against the scan pass and brute force

@pytest.mark.parametrize("seed", range(36))
@pytest.mark.parametrize("dense_max", [0, 7, 20])
def test_walk_equals_scan_and_brute_force(seed, dense_max):
    """The default pass without interactions (``path="walk"``) against the scan it replaced and brute force: the same
    values to 1e-10 and the same counts, with every clipped game folded (``dense_max`` 20) or searched (0)."""
    trees, bounds, bg, w, X = _case(seed)
    model = TreeShapModel(trees, bg, w, bounds, dense_max=dense_max)
    assert model.path == "walk"
    walk = model.explain(X)
    model.path = "scan"
    scan = model.explain(X)
    np.testing.assert_array_equal(walk["counts"], scan["counts"])
    np.testing.assert_array_equal(walk["prediction"], scan["prediction"])
    np.testing.assert_allclose(walk["attributions"], scan["attributions"], atol=1e-10, rtol=0)
    for r, x in enumerate(X):
        phi, _, _ = brute_force(trees, bounds, bg, w, x)
        np.testing.assert_allclose(walk["attributions"][r], phi, atol=1e-10, rtol=0)
        eff = walk["attributions"][r].sum(axis=1) - (walk["prediction"][r] - walk["base_values"][r])
        assert np.abs(eff).max() <= 1e-12


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_walk_with_saturating_bounds_nan_and_more_than_64_background_points(seed):
    """Tight bounds (most games clipped), a NaN a leaf function ignores, 130 background points (a bit set of three
    words) and features tied with the thresholds: the walk against brute force."""
    rng = np.random.default_rng(100 + seed)
    F, O = 6, 2
    grid = np.array([-0.5, 0.0, 0.5])
    tree = random_tree(rng, F, O, 20, const_prob=0.1, zero_prob=0.2, thresholds=grid)
    tree.coef[:, :, 2] = 0.0  # feature 2 only splits
    bg = np.round(rng.normal(size=(130, F)), 1)
    w = rng.random(130) + 0.05
    bounds = (np.array([-0.4, -1.0]), np.array([0.3, -0.2]))
    X = np.round(rng.normal(size=(3, F)), 1)
    X[0, 2] = np.nan
    X[1, 2] = 0.0  # on a threshold
    model = TreeShapModel(trees := [tree], bg, w, bounds)
    walk = model.explain(X)
    model.path = "scan"
    scan = model.explain(X)
    assert walk["counts"][:, 2].sum() > 0  # clipped games enumerated
    np.testing.assert_array_equal(walk["counts"], scan["counts"])
    for r, x in enumerate(X):
        phi, _, v = brute_force(trees, bounds, bg, w, x)
        np.testing.assert_allclose(walk["attributions"][r], phi, atol=1e-10, rtol=0)
        np.testing.assert_allclose(walk["prediction"][r], v[-1], atol=1e-12, rtol=0)


def test_walk_beyond_max_enumerated_matches_the_scan():
    """The inexact points (rescaled closed form) are the same in both passes."""
    trees, bounds, bg, w, X = _case(1)
    model = TreeShapModel(trees, bg, w, bounds, max_enumerated=0)
    walk = model.explain(X)
    model.path = "scan"
    scan = model.explain(X)
    assert walk["counts"][:, 4].sum() > 0
    np.testing.assert_array_equal(walk["counts"], scan["counts"])
    np.testing.assert_allclose(walk["attributions"], scan["attributions"], atol=1e-12, rtol=0)
