"""Figures of explanations, drawn from short real runs of the pendulum and the docking vessel.

The runs use the real environments and real black boxes (the shipped
pendulum PPO agent; a PD docking controller, since the figures do not depend
on how well the vessel docks) with small explainers defined here that produce
the same record formats as the plugins: exact occlusion attributions, a
two-level linear model tree (leaf path and linear functions in ``extras``, as
the LMT plugin records them) and a one-feature counterfactual search.
Every figure is checked for its size and for drawing exactly the recorded
numbers.
"""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest


matplotlib = pytest.importorskip("matplotlib")
from viz_runs import (  # noqa: F401  (module fixtures and helpers: tests/viz_runs.py)
    NudgeCounterfactual, OcclusionExplainer, TinyTreeExplainer, assert_image, attr_row, dock, dock_dir,
    docking_controller, make_docking_run, make_pendulum_run, pend, pend_dir, run,
)


# --------------------------------------------------------------------------- attribution bars
def test_bars_heights_equal_recorded_attributions(run):
    from xaiframe.viz import attribution_bars
    from xaiframe.viz.style import NEGATIVE, POSITIVE

    fig = attribution_bars(run, "occlusion", 5, dpi=50)
    assert_image(fig)
    expected = attr_row(run, "occlusion", 5)
    axes = [ax for ax in fig.axes if ax.get_visible() and ax.patches]
    assert len(axes) == len(run.action_names)
    for ax, want in zip(axes, expected):
        bars = sorted(ax.patches, key=lambda p: -p.get_y())  # first feature on top
        assert np.allclose([b.get_width() for b in bars], want)
        for b, v in zip(bars, want):
            assert matplotlib.colors.to_hex(b.get_facecolor()) == (POSITIVE if v >= 0 else NEGATIVE).lower()
    # feature names carry the state value and unit
    labels = [t.get_text() for t in axes[0].get_yticklabels()]
    assert labels[0].startswith(run.feature_names[0] + " = ") and run.feature_units[0] in labels[0]


def test_bars_one_output(pend):
    from xaiframe.viz import attribution_bars

    fig = attribution_bars(pend, "tinytree", 3, output="torque", dpi=50)
    axes = [ax for ax in fig.axes if ax.patches]
    assert len(axes) == 1
    with pytest.raises(ValueError, match="not an action"):
        attribution_bars(pend, "tinytree", 3, output="thrust")


# --------------------------------------------------------------------------- developer view
def test_developer_view_draws_the_records(run):
    from xaiframe.viz import developer_view, normalise_attributions

    fig = developer_view(run, ["occlusion", "tinytree"], dpi=40)
    assert_image(fig)
    n_out, n_f = len(run.action_names), len(run.feature_names)
    # the grid: rows = outputs (+ states), columns = methods + action
    panels = fig.axes[: 2 * n_out]
    ylims = {tuple(np.round(ax.get_ylim(), 9)) for ax in panels}
    assert len(ylims) == 1, "attribution panels must share their y axis"
    for j, m in enumerate(["occlusion", "tinytree"]):
        steps, attr = run.attributions(m)
        want = normalise_attributions(attr)
        for i in range(n_out):
            ax = panels[j * n_out + i]
            lines = [ln for ln in ax.lines if ln.get_label() in run.feature_names]
            assert [ln.get_label() for ln in lines] == run.feature_names
            for k, ln in enumerate(lines):
                assert np.allclose(ln.get_xdata(), steps * run.control_period_s)
                assert np.allclose(ln.get_ydata(), want[:, i, k])
    # action column: the agent's action and the surrogate's prediction, with the gap shaded
    act_axes = fig.axes[2 * n_out: 3 * n_out]
    _, _, actions = run.episode(0)
    _, pred = run.predictions("tinytree")
    for i, ax in enumerate(act_axes):
        agent = [ln for ln in ax.lines if ln.get_label() == "agent"][0]
        sur = [ln for ln in ax.lines if ln.get_label().startswith("tinytree")][0]
        assert np.allclose(agent.get_ydata(), actions[:, i])
        assert np.allclose(sur.get_ydata(), pred[:, i])
        assert len(ax.collections) == 1  # the shaded gap


def test_developer_view_without_surrogate_has_no_gap(pend):
    from xaiframe.viz import developer_view

    fig = developer_view(pend, ["occlusion"], dpi=40)
    act_ax = fig.axes[1]
    assert [ln.get_label() for ln in act_ax.lines] == ["agent"] and not act_ax.collections


# --------------------------------------------------------------------------- operator view
def test_compress_attributions_by_hand():
    from xaiframe.viz import compress_attributions

    attr = np.array([[1.0, -1.0, 2.0], [0.0, 0.0, 0.0], [3.0, 0.0, -1.0]])  # 3 outputs, 3 features
    got = compress_attributions(attr, ["a", "b", "c"], {"ab": ["a", "b"], "c": ["c"]})
    # normalised |I|: [.25 .25 .5], [0 0 0], [.75 0 .25]; eq. 12 sum / 3 outputs
    assert np.allclose(got, [(0.25 + 0.25 + 0.75) / 3, (0.5 + 0.25) / 3])
    with pytest.raises(ValueError, match="unknown features"):
        compress_attributions(attr, ["a", "b", "c"], {"x": ["z"]})


def test_operator_view_bars_are_the_compressed_attributions(run):
    from xaiframe.viz import compress_attributions, operator_view

    fig = operator_view(run, "tinytree", 7, dpi=50)
    assert_image(fig, 10.0, 5.0)
    sax, bax = fig.axes
    want = 100 * compress_attributions(attr_row(run, "tinytree", 7), run.feature_names, run.groups())
    bars = sorted(bax.patches, key=lambda p: -p.get_y())
    assert np.allclose([b.get_width() for b in bars], want)
    assert sum(want) == pytest.approx(100.0)  # every output has attributions here
    assert [t.get_text() for t in bax.get_yticklabels()] == list(run.groups())


def test_docking_groups_are_table_4(dock):
    assert dock.groups() == {"Distance": ["x~", "y~"], "Heading": ["psi~"], "Obstacle": ["d_obs", "psi~_obs"],
                             "Velocity": ["u", "v", "r"]}


def test_docking_pose_inverts_the_observation():
    from xaiframe_envs.docking import DockingEnv
    from xaiframe_envs.scenes import docking_pose

    env = DockingEnv()
    for pose in ([700.0, 400.0, 0.3], [850.0, 480.0, -0.7], [600.0, 300.0, 2.0]):
        obs, _ = env.reset(options={"state": pose + [0.0, 0.0, 0.0]})
        got = docking_pose(env.current_state())
        assert np.allclose(got[:2], pose[:2], atol=1e-6)
        assert math.remainder(got[2] - pose[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_docking_scene_draws_hull_at_the_recorded_pose(dock):
    from matplotlib.patches import Polygon

    from xaiframe.viz import operator_view
    from xaiframe_envs.docking.harbour import default_harbour
    from xaiframe_envs.scenes import docking_pose

    fig = operator_view(dock, "occlusion", 12, dpi=40)
    sax = fig.axes[0]
    _, states, _ = dock.episode(0)
    x, y, psi = docking_pose(states[12])
    hull = default_harbour().hull_world(x, y, psi)[:, ::-1]  # plotted as (east, north)
    polys = [p.get_xy()[:-1] for p in sax.patches if isinstance(p, Polygon) and len(p.get_xy()) == len(hull) + 1]
    assert any(np.allclose(p, hull) for p in polys)
    path = sax.lines[0]
    assert len(path.get_xdata()) == 13  # the path so far: steps 0..12
    # one arrow per thruster, from its position on the hull along its thrust direction, in the close-up
    from matplotlib.text import Annotation

    from xaiframe_envs.docking.dynamics import THRUSTER_POSITIONS

    _, _, actions = dock.episode(0)
    a = actions[12]
    assert not [t for t in sax.texts if isinstance(t, Annotation)]  # drawn in the close-up, where they are readable
    (close_up,) = sax.child_axes
    arrows = [t for t in close_up.texts if isinstance(t, Annotation)]
    assert len(arrows) == int(np.sum(np.abs(a[:3]) > 0))
    c, s = math.cos(psi), math.sin(psi)
    starts = [(y + s * lx + c * ly, x + c * lx - s * ly) for lx, ly in THRUSTER_POSITIONS]
    for ann, (sx, sy), f, ang in zip(arrows, starts, a[:3], np.radians([a[3], a[4], 90.0])):
        assert np.allclose(ann.xyann, (sx, sy))
        dx, dy = np.subtract(ann.xy, ann.xyann)  # east, north
        bx, by = f * math.cos(ang), f * math.sin(ang)  # body frame thrust
        want = np.array([s * bx + c * by, c * bx - s * by])
        assert np.allclose(np.array([dx, dy]) / np.hypot(dx, dy), want / np.hypot(*want))


def test_spec_hooks_are_found_through_the_plugin(pend_dir):
    from xaiframe.viz import load_run
    from xaiframe_envs import scenes

    rv = load_run(pend_dir)  # no explicit hooks: the pendulum EnvSpec supplies them
    assert rv.draw_scene is scenes.draw_pendulum and rv.groups() == scenes.PENDULUM_GROUPS


def test_docking_spec_hooks(dock_dir):
    from xaiframe.viz import load_run
    from xaiframe_envs import scenes

    rv = load_run(dock_dir)
    assert rv.draw_scene is scenes.draw_docking and rv.groups() == scenes.DOCKING_GROUPS


def test_pendulum_scene_rod_matches_state(pend):
    from xaiframe.viz import operator_view

    fig = operator_view(pend, "occlusion", 4, dpi=40)
    _, states, _ = pend.episode(0)
    rod = [ln for ln in fig.axes[0].lines if ln.get_label() == "actual"][0]
    assert np.allclose(rod.get_xdata(), [0, -states[4, 1]]) and np.allclose(rod.get_ydata(), [0, states[4, 0]])


def test_operator_view_falls_back_without_a_scene(pend_dir):
    from xaiframe.viz import load_run, operator_view

    rv = load_run(pend_dir, draw_scene=None, feature_groups={})
    rv.draw_scene = None  # as for an environment without a drawing hook
    fig = operator_view(rv, "occlusion", 2, dpi=40)
    assert "valid range" in fig.axes[0].get_title()
    assert len(fig.axes[1].patches) == len(rv.feature_names)  # one group per feature


# --------------------------------------------------------------------------- counterfactuals
def test_counterfactual_sentence_by_hand():
    from xaiframe.viz import counterfactual_sentence

    s = counterfactual_sentence(["x", "v"], ["m", "m/s"], np.array([0.0, -0.5]), np.array([2.0, 2.0]),
                                ["f", "g"], ["N", ""], np.array([1.5, 0.0]), np.array([4.0, 4.0]))
    assert s == "If v had been 0.5 m/s lower, f would have been 1.5 N higher."


def test_counterfactual_view_pendulum_overlay(pend):
    from xaiframe.viz import counterfactual_view
    from xaiframe.viz.style import OVERLAY

    fig = counterfactual_view(pend, "nudge", dpi=50)
    assert_image(fig)
    df = pend.method_rows("nudge")
    first = int(df.loc[df["found"].astype(float) > 0, "step"].iloc[0])
    assert f"step {first} " in fig._suptitle.get_text()
    row = pend.row("nudge", 0, first)
    overlay = [ln for ln in fig.axes[0].lines if ln.get_label() == "counterfactual"][0]
    assert matplotlib.colors.to_hex(overlay.get_color()) == OVERLAY.lower()
    assert np.allclose(overlay.get_ydata(), [0, row["cf_state.x"]])
    assert np.allclose(overlay.get_xdata(), [0, -row["cf_state.y"]])
    assert "theta_dot had been" in fig.xai_sentence and "torque would have been" in fig.xai_sentence


def test_counterfactual_sentence_in_engineered_features(pend_dir, tmp_path):
    import pandas as pd

    from xaiframe.viz import counterfactual_view, load_run

    run = tmp_path / "eng"
    shutil.copytree(pend_dir, run)
    csv = run / "records" / "nudge.csv"
    df = pd.read_csv(csv, keep_default_na=False)

    def engineered(text):  # as the cfe plugin records a search in (theta, theta_dot)
        ex = json.loads(text) if text else {}
        ex.update({"engineered_names": ["theta", "theta_dot"], "engineered_units": ["rad", "rad/s"],
                   "engineered_factual": [0.5, 1.0], "details": [{"engineered_delta": [-0.25, 0.0]}]})
        return json.dumps(ex)

    df["extras"] = df["extras"].map(engineered)
    df.to_csv(csv, index=False)
    fig = counterfactual_view(load_run(run), "nudge", dpi=30)
    assert fig.xai_engineered_sentence.startswith("If theta had been 0.25 rad lower, torque would have been")
    assert "theta_dot" not in fig.xai_engineered_sentence


def test_counterfactual_view_docking_table(dock):
    from xaiframe.viz import counterfactual_view

    fig = counterfactual_view(dock, "nudge", 3, dpi=50)
    assert_image(fig, 12.0, 5.6)
    row = dock.row("nudge", 0, 3)
    table = fig.axes[1].tables[0]
    cells = table.get_celld()
    n = len(dock.feature_names) + len(dock.action_names)
    texts = [[cells[r, c].get_text().get_text() for c in range(4)] for r in range(1, n + 1)]
    assert [t[0].split(" [")[0] for t in texts] == dock.feature_names + dock.action_names
    for t, f in zip(texts, dock.feature_names):
        assert float(t[2]) == pytest.approx(row[f"cf_state.{f}"], rel=1e-3, abs=1e-9)
    changed = [t[0].split(" [")[0] for t in texts if t[3] != "·"]
    assert changed and set(changed) <= set(dock.feature_names + dock.action_names)
    assert fig.xai_sentence.startswith("If ")


def test_counterfactual_view_rejects_attribution_methods(pend):
    from xaiframe.viz import counterfactual_view

    with pytest.raises(ValueError, match="not counterfactual"):
        counterfactual_view(pend, "occlusion")


# --------------------------------------------------------------------------- tree path
def test_tree_path_view_shows_path_and_leaf_function(run):
    from xaiframe.viz import tree_path_view

    fig = tree_path_view(run, "tinytree", 6, dpi=50)
    assert_image(fig, 8.0)
    ex = run.extras("tinytree", 0, 6)
    texts = [t.get_text() for t in fig.axes[0].texts]
    for p in ex["path"]:
        assert any(f"{p['feature']} ≤ {p['threshold']:.4g}" in t for t in texts)
        side = "yes, left" if p["went_left"] else "no, right"
        assert any(t.startswith(f"{p['feature']} = ") and t.endswith(side) for t in texts)
    assert any(t.startswith(f"leaf {ex['leaf']}") for t in texts)
    for o, icpt in zip(run.action_names, ex["intercept"]):
        assert any(t.startswith(f"{o} = {icpt:.3g}") for t in texts)


def test_tree_path_view_one_tree_per_output(dock_dir, tmp_path):
    import pandas as pd

    from xaiframe.viz import load_run, tree_path_view

    run = tmp_path / "sep"
    shutil.copytree(dock_dir, run)
    csv = run / "records" / "tinytree.csv"
    df = pd.read_csv(csv, keep_default_na=False)

    def separate(text):  # the LMT's separate-trees form: one path and one leaf per output
        ex = json.loads(text)
        ex["path"] = [ex["path"][: 1 + k % 2] for k in range(5)]
        ex["leaf"] = [ex["leaf"] + k for k in range(5)]
        return json.dumps(ex)

    df["extras"] = df["extras"].map(separate)
    df.to_csv(csv, index=False)
    rv = load_run(run)
    fig = tree_path_view(rv, "tinytree", 4, dpi=40)
    texts = [t.get_text() for t in fig.axes[0].texts]
    leaf0 = rv.extras("tinytree", 0, 4)["leaf"][0]
    for k, o in enumerate(rv.action_names):
        assert f"leaf {leaf0 + k} ({o}'s tree)" in texts
        assert sum(t.startswith(f"{o} = ") for t in texts) == 1
    assert sum(t.startswith("node ") for t in texts) == sum(1 + k % 2 for k in range(5))


def test_leaf_function_text_orders_terms_by_contribution():
    from xaiframe.viz.tree import leaf_function_text

    s = leaf_function_text("y", np.array([1.0, -3.0, 0.0, 0.5]), 2.0, ["a", "b", "c", "d"],
                           np.array([1.0, 1.0, 5.0, 10.0]), max_terms=2)
    assert s == "y = 2 + 0.5·d − 3·b  (+1 more)"


def test_tree_path_view_needs_a_path(pend):
    from xaiframe.viz import tree_path_view

    with pytest.raises(ValueError, match="no decision path"):
        tree_path_view(pend, "occlusion", 2)
