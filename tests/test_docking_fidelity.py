"""Docking fidelity helpers: forces/moment MAE (eq. 13–15) and the path comparison (issue 5)."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe_envs.docking import DockingEnv
from xaiframe_envs.docking.evaluate import episode_metrics, evaluate_controller
from xaiframe_envs.docking.fidelity import force_moment_errors, path_comparison, path_comparison_figure, path_distance


def _ahead(X: np.ndarray) -> np.ndarray:
    """Both azimuths push ahead with 50 kN, tunnel off: a simple deterministic controller."""
    out = np.zeros((len(X), 5))
    out[:, :2] = 50.0
    return out


def _turning(X: np.ndarray) -> np.ndarray:
    out = _ahead(X)
    out[:, 2] = 40.0  # tunnel thruster on: the bow swings to starboard
    return out


def test_force_moment_errors_by_hand():
    X = DockingEnv().sample_states(30, np.random.default_rng(0))
    same = force_moment_errors(_ahead, _ahead, X)
    assert same["Fx"]["mae"] == 0.0 and same["Fy"]["mae"] == 0.0 and same["T"]["mae"] == 0.0
    diff = force_moment_errors(_ahead, _turning, X)
    # 40 kN of tunnel force at l_x = 30 m: Fx unchanged, Fy off by 40 kN, T by 1200 kN m
    assert diff["Fx"]["mae"] == pytest.approx(0.0)
    assert diff["Fy"]["mae"] == pytest.approx(40.0)
    assert diff["T"]["mae"] == pytest.approx(1200.0)
    assert diff["n_states"] == 30 and diff["T"]["unit"] == "kN m"
    with pytest.raises(ValueError, match="states"):
        force_moment_errors(_ahead, _ahead, np.zeros((0, 9)))


def test_path_distance_by_hand():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    b = a + [0.0, 3.0]
    d = path_distance(a, b)
    assert d["mean_closest_m"] == pytest.approx(3.0) and d["mean_timewise_m"] == pytest.approx(3.0)
    assert path_distance(a, a[:2])["mean_timewise_m"] == 0.0
    assert path_distance(a, a[:2])["final_m"] == pytest.approx(1.0)


def test_path_comparison_same_controller_gives_identical_paths():
    env = DockingEnv(max_steps=60)
    res = path_comparison(_ahead, _ahead, episodes=3, seed=5, env=env)
    assert res["episodes"] == 3 and res["mean_path_distance_m"] == 0.0 and res["mean_timewise_distance_m"] == 0.0
    assert res["agent_mean_return"] == res["tree_mean_return"]
    res2 = path_comparison(_ahead, _turning, episodes=3, seed=5, env=env)
    assert res2["mean_path_distance_m"] > 1.0  # the turning vessel leaves the straight path
    assert len(res2["per_episode"]) == 3


def test_path_comparison_figure_draws_every_pair_and_marks_tree_failures():
    env = DockingEnv(max_steps=40)
    res = path_comparison(_ahead, _turning, episodes=3, seed=5, env=env, keep_paths=True)
    assert len(res["paths"]) == 3
    for pa, pt in res["paths"]:  # world states (x, y, psi, u, v, r) from the start to the last step
        assert pa.shape[1] == 6 and 2 <= len(pa) <= 41 and 2 <= len(pt) <= 41
        np.testing.assert_array_equal(pa[0], pt[0])  # the same start
    fig = path_comparison_figure(res, max_episodes=2)
    overview, close = fig.axes[:2]
    # per drawn episode: agent path (solid), tree path (dashed), start marker; no controller docks in 40 steps,
    # so both drawn tree paths are failures and end in a cross
    dashed = [ln for ln in overview.lines if ln.get_linestyle() == "--"]
    crosses = [ln for ln in overview.lines if ln.get_marker() == "x"]
    assert len(dashed) == 2 and len(crosses) == 2
    np.testing.assert_allclose(dashed[0].get_xydata(), res["paths"][0][1][:, [1, 0]])
    assert "tree 0 %" in fig._suptitle.get_text()
    with pytest.raises(ValueError, match="keep_paths"):
        path_comparison_figure(path_comparison(_ahead, _ahead, episodes=1, seed=5, env=env))


def test_evaluate_controller_counts_outcomes():
    env = DockingEnv(max_steps=30)
    ev = evaluate_controller(_ahead, episodes=4, seed=0, env=env)
    assert ev["episodes"] == 4 and ev["success_rate"] == 0.0
    assert ev["timeout_rate"] + ev["contact_rate"] + ev["out_of_area_rate"] == pytest.approx(1.0)
    m = episode_metrics(env, {"success": True, "contact": False, "distance": 2.0}, True, False)
    assert m["success"] and not m["contact"] and not m["timeout"] and m["final_distance_m"] == 2.0


def test_spec_is_registered_and_its_explainer_defaults_are_valid():
    from xaiframe.plugins import get_environment, get_explainer
    from xaiframe_envs.docking.spec import DOCKING_OFS, DOCKING_SPEC
    from xaiframe_lmt.ofs import parse_ofs

    spec = get_environment("docking")
    assert spec is DOCKING_SPEC and spec.gym_id == "xaiframe/Docking-v0"
    env = spec.make_env()
    names = env.feature_names
    # OFS: pose first, obstacle features from depth 2, velocities from depth 4; the contact flag never
    groups = parse_ofs(DOCKING_OFS, names, excluded=[names.index("l")])
    assert [d for d, _ in groups] == [0, 2, 4]
    assert [names[i] for i in groups[0][1]] == ["x~", "y~", "psi~"]
    assert DOCKING_OFS[0] == ["x~", "y~", "psi~"]
    assert set(DOCKING_OFS[2]) - set(DOCKING_OFS[0]) == {"d_obs", "psi~_obs"}
    assert set(DOCKING_OFS[4]) - set(DOCKING_OFS[2]) == {"u", "v", "r"}
    assert all("l" not in g for g in DOCKING_OFS.values()) and spec.explainer_defaults["lmt"]["exclude_features"] == ["l"]
    for method, params in spec.explainer_defaults.items():
        get_explainer(method)(**params)  # the parameters exist (construction only stores them)
    m = spec.episode_metrics(env, {"success": False, "contact": True}, True, False)
    assert m["contact"] is True and m["success"] is False


def test_docking_lmt_defaults_fit_the_shipped_agent_weighted_and_clipped():
    from xaiframe.core.explainer import FitData
    from xaiframe.plugins import get_explainer
    from xaiframe.core.rollout import rollout_states
    from xaiframe_envs.docking.spec import DOCKING_SPEC

    env = DOCKING_SPEC.make_env()
    agent = DOCKING_SPEC.load_agent()
    traj = rollout_states(env, agent, 1, seed=5, max_steps=150)
    # without the on-policy rollouts (1 200 episodes; tests/test_lmt_on_policy.py covers them): weights and clipping
    params = {**DOCKING_SPEC.explainer_defaults["lmt"], "n_samples": 3000, "max_leaves": 16, "on_policy": None}
    lmt = get_explainer("lmt")(**params).fit(agent, FitData(env, trajectory_states=traj, env_name="docking"))
    tree = lmt.tree_model_
    assert tree.output_weights == [1.0, 1.0, 1.0, 4.0, 8.0]  # the azimuth angles a1, a2 weigh more
    low, high = tree.bounds()
    np.testing.assert_array_equal(low, env.action_low)
    np.testing.assert_array_equal(high, env.action_high)
    far = env.sample_states(500, np.random.default_rng(0)) * 3.0  # far outside the training ranges
    pred = tree.predict(far)
    assert np.all(pred >= env.action_low) and np.all(pred <= env.action_high)
    assert lmt.n_train_ == 3000 + len(traj) - round(0.2 * len(traj))  # traj short of a third: all train ones used
