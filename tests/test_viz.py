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
from pathlib import Path

import numpy as np
import pytest

from xaiframe import (AttributionExplanation, BlackBox, Counterfactual, CounterfactualExplanation, Explainer,
                      ExplainerTags)
from xaiframe.runner import run_explained

matplotlib = pytest.importorskip("matplotlib")


# --------------------------------------------------------------------------- small real explainers
class OcclusionExplainer(Explainer):
    """phi_f = b(x) - b(x with x_f replaced by the background mean): a model-agnostic attribution."""

    name = "occlusion"
    tags = ExplainerTags(kind="attribution", deterministic=True)

    def __init__(self, n_background: int = 64, random_state: int | None = 0) -> None:
        self.n_background = n_background
        self.random_state = random_state

    def _fit(self, black_box, data):
        self.reference_ = data.domain.sample_states(self.n_background, np.random.default_rng(self.random_state)).mean(0)

    def _explain(self, x):
        pts = np.repeat(x[None], len(x) + 1, axis=0)
        idx = np.arange(len(x))
        pts[idx + 1, idx] = self.reference_
        out = self.black_box_(pts)
        return AttributionExplanation(self.name, x, (out[0] - out[1:]).T, out[0] * 0, self.feature_names_,
                                      self.output_names_, prediction=out[0])


class TinyTreeExplainer(Explainer):
    """A depth-2 linear model tree (median splits on two features, OLS leaves) explained like the LMT (eq. 8)."""

    name = "tinytree"
    tags = ExplainerTags(kind="attribution", deterministic=True, surrogate=True)

    def __init__(self, split_features: tuple[int, int] = (0, 1), n_samples: int = 600,
                 random_state: int | None = 0) -> None:
        self.split_features = split_features
        self.n_samples = n_samples
        self.random_state = random_state

    def _fit(self, black_box, data):
        X = data.domain.sample_states(self.n_samples, np.random.default_rng(self.random_state))
        if data.trajectory_states is not None:
            X = np.vstack([X, data.trajectory_states])
        Y = black_box(X)
        f0, f1 = self.split_features
        t0 = float(np.median(X[:, f0]))
        left = X[:, f0] <= t0
        t1 = (float(np.median(X[left, f1])), float(np.median(X[~left, f1])))
        self.thresholds_ = (t0, t1)
        self.leaves_ = {}
        for side, mask0 in ((0, left), (1, ~left)):
            for side1 in (0, 1):
                m = mask0 & ((X[:, f1] <= t1[side]) if side1 == 0 else (X[:, f1] > t1[side]))
                A = np.hstack([X[m], np.ones((m.sum(), 1))])
                w, *_ = np.linalg.lstsq(A, Y[m], rcond=None)
                self.leaves_[(side, side1)] = (w[:-1].T, w[-1])  # coef (n_out, n_feat), intercept (n_out,)
        res = np.abs(self._predict(X) - Y).mean(axis=0)
        rng_ = data.domain.action_high - data.domain.action_low
        self.fidelity_ = {"outputs": {o: {"mae": float(r), "mae_pct": float(100 * r / s), "std": 0.0, "std_pct": 0.0}
                                      for o, r, s in zip(self.output_names_, res, rng_)},
                          "leaves": 4, "min_depth": 2, "max_depth": 2}

    def _route(self, x):
        f0, f1 = self.split_features
        t0, t1 = self.thresholds_
        a = 0 if x[f0] <= t0 else 1
        b = 0 if x[f1] <= t1[a] else 1
        path = [{"node": 0, "feature": self.feature_names_[f0], "threshold": t0, "went_left": a == 0},
                {"node": 1 + a, "feature": self.feature_names_[f1], "threshold": t1[a], "went_left": b == 0}]
        return (a, b), 3 + 2 * a + b, path

    def _predict(self, X):
        return np.array([self.leaves_[self._route(x)[0]][0] @ x + self.leaves_[self._route(x)[0]][1] for x in X])

    def _explain(self, x):
        key, leaf, path = self._route(x)
        coef, icpt = self.leaves_[key]
        contrib = coef * x[None, :]
        norm = np.abs(contrib).sum(axis=1, keepdims=True)
        attr = np.divide(contrib, norm, out=np.zeros_like(contrib), where=norm > 0)
        return AttributionExplanation(self.name, x, attr, icpt, self.feature_names_, self.output_names_,
                                      prediction=coef @ x + icpt,
                                      extras={"leaf": leaf, "path": path, "coef": coef, "intercept": icpt,
                                              "combined": np.abs(attr).sum(axis=0)})

    def summary_extras(self):
        return {"fidelity": self.fidelity_}


class NudgeCounterfactual(Explainer):
    """Change one feature at a time by growing steps until the black box's action moves by ``threshold``."""

    name = "nudge"
    tags = ExplainerTags(kind="counterfactual", deterministic=True)

    def __init__(self, threshold: float = 0.15, features: tuple[int, ...] | None = None) -> None:
        self.threshold = threshold
        self.features = features

    def _fit(self, black_box, data):
        self.low_, self.high_ = data.domain.state_low, data.domain.state_high
        self.arange_ = data.domain.action_high - data.domain.action_low

    def _explain(self, x):
        y = self.black_box_(x[None])[0]
        feats = self.features if self.features is not None else range(len(x))
        for frac in np.linspace(0.02, 0.5, 25):
            for f in feats:
                for sign in (1.0, -1.0):
                    xc = x.copy()
                    xc[f] = np.clip(x[f] + sign * frac * (self.high_[f] - self.low_[f]), self.low_[f], self.high_[f])
                    yc = self.black_box_(xc[None])[0]
                    if np.max(np.abs(yc - y) / self.arange_) >= self.threshold:
                        cf = Counterfactual(xc, yc, xc - x, yc - y, valid=True, feasible=True, cost=float(frac))
                        return CounterfactualExplanation(self.name, x, y, [cf], self.feature_names_,
                                                         self.output_names_, True, extras={"leaves_searched": 0})
        return CounterfactualExplanation(self.name, x, y, [], self.feature_names_, self.output_names_, False,
                                         message="no single-feature change up to half the range moves the action",
                                         extras={"leaves_searched": 0})


# --------------------------------------------------------------------------- runs
def docking_controller() -> BlackBox:
    """A PD controller towards the berth in physical units [f1, f2, f3 kN, a1, a2 deg]."""
    def act(X):
        xt, yt, psi, u, v, r = (X[:, i] for i in range(6))
        fx = np.clip(0.4 * xt - 150.0 * u, -140, 200)
        fy = 0.25 * yt - 400.0 * v
        ang = np.degrees(np.arctan2(fy, np.abs(fx) + 20.0)) * np.sign(fx + 1e-9)
        f12 = np.clip(fx / 2.0, -70, 100)
        a = np.clip(ang, -90, 90)
        f3 = np.clip(-150.0 * psi - 3000.0 * r + 0.05 * yt, -50, 50)
        return np.stack([f12, f12, f3, a, a], axis=1)

    names = ("x~", "y~", "psi~", "u", "v", "r", "l", "d_obs", "psi~_obs")
    return BlackBox.from_callable(act, names, ("f1", "f2", "f3", "a1", "a2"), name="docking PD controller")


def make_pendulum_run(out: Path, steps: int = 24) -> Path:
    from xaiframe_envs.plugin import PENDULUM_SPEC

    env = PENDULUM_SPEC.make_env()
    agent = PENDULUM_SPEC.load_agent()
    explainers = {"occlusion": OcclusionExplainer(), "tinytree": TinyTreeExplainer(split_features=(0, 2)),
                  "nudge": NudgeCounterfactual(threshold=0.15, features=(2,))}
    run_explained(env, agent, explainers, out, max_steps=steps, seed=3, fit_episodes=1, env_name="pendulum",
                  progress=False, log=lambda m: None)
    return out


def make_docking_run(out: Path, steps: int = 30) -> Path:
    from xaiframe_envs.docking import DockingEnv

    env = DockingEnv(max_steps=steps)
    explainers = {"occlusion": OcclusionExplainer(), "tinytree": TinyTreeExplainer(split_features=(0, 1)),
                  "nudge": NudgeCounterfactual(threshold=0.1, features=(0, 1, 2))}
    run_explained(env, docking_controller(), explainers, out, max_steps=steps, seed=1, fit_episodes=1,
                  env_name="docking", progress=False, log=lambda m: None)
    return out


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def pend_dir(tmp_path_factory):
    return make_pendulum_run(tmp_path_factory.mktemp("viz") / "pend")


@pytest.fixture(scope="module")
def dock_dir(tmp_path_factory):
    return make_docking_run(tmp_path_factory.mktemp("viz") / "dock")


@pytest.fixture(scope="module")
def pend(pend_dir):
    from xaiframe.viz import load_run
    from xaiframe_envs import scenes

    return load_run(pend_dir, draw_scene=scenes.draw_pendulum, feature_groups=scenes.PENDULUM_GROUPS)


@pytest.fixture(scope="module")
def dock(dock_dir):
    from xaiframe.viz import load_run
    from xaiframe_envs import scenes

    return load_run(dock_dir, draw_scene=scenes.draw_docking, feature_groups=scenes.DOCKING_GROUPS)


@pytest.fixture(params=["pend", "dock"])
def run(request):
    return request.getfixturevalue(request.param)


def _attr_row(rv, method, step):
    row = rv.row(method, 0, step)
    return np.array([[row[f"attr.{o}.{f}"] for f in rv.feature_names] for o in rv.action_names])


def _assert_image(fig, width_in=None, height_in=None):
    """The figure renders to a non-blank image of exactly its size in pixels."""
    from xaiframe.viz import figure_rgba

    img = figure_rgba(fig)
    w, h = fig.get_size_inches() * fig.dpi
    assert img.shape == (round(h), round(w), 4)
    if width_in is not None:
        assert fig.get_size_inches()[0] == pytest.approx(width_in)
    if height_in is not None:
        assert fig.get_size_inches()[1] == pytest.approx(height_in)
    rgb = img[..., :3].reshape(-1, 3)
    assert rgb.std() > 10, "blank image"
    assert len(np.unique(rgb[:: max(1, len(rgb) // 20000)], axis=0)) > 20
    return img


# --------------------------------------------------------------------------- attribution bars
def test_bars_heights_equal_recorded_attributions(run):
    from xaiframe.viz import attribution_bars
    from xaiframe.viz.style import NEGATIVE, POSITIVE

    fig = attribution_bars(run, "occlusion", 5, dpi=50)
    _assert_image(fig)
    expected = _attr_row(run, "occlusion", 5)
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
    _assert_image(fig)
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
    _assert_image(fig, 10.0, 5.0)
    sax, bax = fig.axes
    want = 100 * compress_attributions(_attr_row(run, "tinytree", 7), run.feature_names, run.groups())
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
    _assert_image(fig)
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
    _assert_image(fig, 12.0, 5.6)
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
    _assert_image(fig, 8.0)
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


# --------------------------------------------------------------------------- comparison figures
def test_latency_figure_medians_and_control_period(run):
    from xaiframe.viz import latency_figure

    fig = latency_figure(run, dpi=50)
    _assert_image(fig)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    assert any(np.allclose(ln.get_xdata(), run.control_period_s) for ln in ax.lines)
    from xaiframe.viz.style import POSITIVE

    medians = sorted(ln.get_xdata()[0] for ln in ax.lines
                     if matplotlib.colors.to_hex(ln.get_color()) == POSITIVE.lower() and ln.get_linewidth() == 2)
    want = sorted(float(np.median(run.records[m]["latency_s"])) for m in run.methods())
    assert np.allclose(medians, want)
    assert sum("p50" in t.get_text() for t in ax.texts) == len(run.methods())


def test_smoothness_means_equal_summary(run):
    from xaiframe.viz import smoothness_figure

    fig = smoothness_figure(run, dpi=50)
    _assert_image(fig)
    for m, mean in fig.xai_means.items():
        assert mean == pytest.approx(run.summary["methods"][m]["smoothness"]["mean_abs_change"], rel=1e-9)


def test_fidelity_figure_bars(run):
    from xaiframe.viz import fidelity_figure

    fig = fidelity_figure(run, dpi=50)
    _assert_image(fig)
    ax = fig.axes[0]
    df = run.method_rows("tinytree")
    act = df[[f"action.{a}" for a in run.action_names]].to_numpy()
    pred = df[[f"pred.{a}" for a in run.action_names]].to_numpy()
    want = 100 * np.abs(act - pred).mean(axis=0) / (run.action_high - run.action_low)
    n = len(run.action_names)
    assert np.allclose([p.get_height() for p in ax.patches[:n]], want)
    held = run.meta["methods"]["tinytree"]["extras"]["fidelity"]["outputs"]
    assert np.allclose([p.get_height() for p in ax.patches[n:2 * n]], [held[a]["mae_pct"] for a in run.action_names])


def test_fidelity_needs_a_surrogate(pend_dir, tmp_path):
    from xaiframe.viz import fidelity_figure, load_run

    rv = load_run(pend_dir)
    rv.records = {"occlusion": rv.records["occlusion"]}
    with pytest.raises(ValueError, match="no surrogate"):
        fidelity_figure(rv)


# --------------------------------------------------------------------------- animation
@pytest.mark.parametrize("view", ["operator", "developer"])
def test_animation_frames(pend, tmp_path, view):
    from PIL import Image

    from xaiframe.viz import animate_episode

    out = animate_episode(pend, "tinytree", tmp_path / f"{view}.gif", view=view, every=6, dpi=30, progress=False)
    n_steps = len(pend.method_rows("tinytree"))
    with Image.open(out) as im:
        assert im.n_frames == math.ceil(n_steps / 6)
        assert im.size[0] > 100 and im.size[1] > 50
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), dtype=np.int16))
    assert any(np.abs(frames[0] - f).sum() > 0 for f in frames[1:]), "the explanation must move"


def test_animation_bad_input(pend, tmp_path):
    from xaiframe.viz import animate_episode

    with pytest.raises(ValueError, match="view must be"):
        animate_episode(pend, "tinytree", tmp_path / "a.gif", view="captain")
    with pytest.raises(ValueError, match=".gif"):
        animate_episode(pend, "tinytree", tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="no records"):
        animate_episode(pend, "lmt_missing", tmp_path / "a.gif")


# --------------------------------------------------------------------------- report and commands
def test_report_is_self_contained(dock, tmp_path):
    import base64
    import io
    import re

    from PIL import Image

    from xaiframe.viz import write_report

    path = write_report(dock, tmp_path / "r.html", dpi=40, progress=False)
    text = path.read_text()
    srcs = re.findall(r"<img src='([^']*)'", text)
    assert len(srcs) >= 8
    gifs = 0
    for s in srcs:
        assert s.startswith(("data:image/png;base64,", "data:image/gif;base64,"))
        with Image.open(io.BytesIO(base64.b64decode(s.split(",", 1)[1]))) as im:
            assert im.size[0] > 0 and im.size[1] > 0
            gifs += im.format == "GIF" and im.n_frames > 1
    assert gifs == 1  # the episode's animation
    assert not re.search(r"(src|href)=['\"]https?:", text)
    assert "tinytree" in text and "Decision path" in text and "Counterfactual · nudge" in text
    assert f"seed {dock.meta['seed']}" in text
    moved = dock.summary["action_change"]["mean_abs_change"]
    assert f"The agent's own action moved {100 * moved:.1f} % of its range per step" in text


def test_cli_report_and_animate(pend_dir, tmp_path, capsys):
    from xaiframe.cli import main

    run = tmp_path / "copy"
    shutil.copytree(pend_dir, run)
    assert main(["report", str(run), "--dpi", "30", "--no-animation", "--no-progress"]) == 0  # RUN_DIR/report.html
    assert (run / "report.html").stat().st_size > 10_000
    assert main(["animate", str(run), "--method", "tinytree", "--every", "8", "--dpi", "30",
                 "--out", str(tmp_path / "e.gif"), "--no-progress"]) == 0
    assert (tmp_path / "e.gif").is_file()
    capsys.readouterr()
    assert main(["animate", str(run), "--method", "nope", "--out", str(tmp_path / "e.gif")]) == 2
    assert "method 'nope' has no records" in capsys.readouterr().err


def test_compare_report_writes_the_report(tmp_path, capsys):
    from xaiframe.cli import main

    out = tmp_path / "run"
    assert main(["compare", "--explainers", "shap_kernel", "--steps", "4", "--set", "shap_kernel.n_background=10",
                 "--out", str(out), "--report", "--no-progress"]) == 0
    text = (out / "report.html").read_text()
    assert "shap_kernel" in text and text.count("<img ") >= 4


def test_interrupted_run_is_reported(pend_dir, tmp_path):
    from xaiframe.viz import load_run, report_html

    run = tmp_path / "cut"
    shutil.copytree(pend_dir, run)
    (run / "summary.json").unlink()
    meta = json.loads((run / "run.json").read_text())
    meta["finished"] = False
    (run / "run.json").write_text(json.dumps(meta))
    rv = load_run(run)
    assert rv.summary["methods"]["occlusion"]["n"] == len(rv.records["occlusion"])  # summarised from the records
    assert "interrupted run" in report_html(rv, dpi=20, animation=False)


def test_report_with_failed_steps_and_failed_fit(tmp_path):
    from toy import BrokenFitExplainer, FlakyExplainer, ToyCartEnv, toy_policy

    from xaiframe.viz import developer_view, report_html

    run = tmp_path / "toy"
    run_explained(ToyCartEnv(horizon=22), toy_policy(), {"flaky": FlakyExplainer(), "broken": BrokenFitExplainer()},
                  run, progress=False, log=lambda m: None)
    html = report_html(run, dpi=30, animation=False)
    # step 11 (the middle) failed for 'flaky': the views use the nearest explained step instead
    assert "Operator view · flaky · step 10" in html and "step 11" not in html
    assert "failed: RuntimeError: cannot fit on purpose" in html
    fig = developer_view(run, dpi=30)
    line = [ln for ln in fig.axes[0].lines if ln.get_label() == "p"][0]
    assert 11 * 0.1 not in np.round(line.get_xdata(), 9)  # error rows are not drawn


def test_views_read_the_real_plugins_records(tmp_path):
    """The contract with the LMT and counterfactual plugins: their recorded extras draw as the views expect."""
    from xaiframe.plugins import explainers, get_explainer
    from xaiframe.viz import counterfactual_view, load_run, operator_view, tree_path_view
    from xaiframe_envs.plugin import PENDULUM_SPEC

    missing = {"lmt", "cfe"} - set(explainers())
    if missing:
        pytest.skip(f"plugins not installed: {sorted(missing)}")
    made = {n: get_explainer(n)(**PENDULUM_SPEC.explainer_defaults.get(n, {})) for n in ("lmt", "cfe")}
    run_explained(PENDULUM_SPEC.make_env(), PENDULUM_SPEC.load_agent(), made, tmp_path / "run", max_steps=6, seed=2,
                  fit_episodes=1, env_name="pendulum", progress=False, log=lambda m: None)
    rv = load_run(tmp_path / "run")
    ex = rv.extras("lmt", 0, 3)
    fig = tree_path_view(rv, "lmt", 3, dpi=30)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert sum(t.startswith("node ") for t in texts) == len(ex["path"]) > 0
    assert any(t.startswith(f"leaf {ex['leaf']}") for t in texts)
    _assert_image(operator_view(rv, "lmt", 3, dpi=30))
    df = rv.method_rows("cfe")
    assert (df["found"].astype(float) > 0).any()
    fig = counterfactual_view(rv, "cfe", dpi=30)  # the first step with a counterfactual
    assert fig.xai_sentence.startswith("If ")
    assert [ln for ln in fig.axes[0].lines if ln.get_label() == "counterfactual"]


# --------------------------------------------------------------------------- broken run folders
def _broken(src: Path, tmp: Path, how: str) -> Path:
    dst = tmp / how
    shutil.copytree(src, dst)
    if how == "no_trajectory":
        (dst / "trajectory.csv").unlink()
    elif how == "no_records":
        (dst / "records" / "occlusion.csv").unlink()
    elif how == "version":
        meta = json.loads((dst / "run.json").read_text())
        meta["format_version"] = 99
        (dst / "run.json").write_text(json.dumps(meta))
    elif how == "no_run_json":
        (dst / "run.json").unlink()
    elif how == "bad_trajectory":
        (dst / "trajectory.csv").write_text("episode,step\n0,0\n")
    return dst


@pytest.mark.parametrize("how, message", [
    ("no_trajectory", "trajectory.csv is missing"),
    ("no_records", "records/occlusion.csv is missing"),
    ("version", "format version 99"),
    ("no_run_json", "run.json is missing"),
    ("bad_trajectory", "trajectory.csv: lacks columns"),
])
def test_broken_run_folders_fail_clearly(pend_dir, tmp_path, capsys, how, message):
    from xaiframe.cli import main
    from xaiframe.viz import RunFolderError, developer_view

    bad = _broken(pend_dir, tmp_path, how)
    with pytest.raises(RunFolderError, match=message):
        developer_view(bad)
    assert main(["report", str(bad)]) == 2
    assert message in capsys.readouterr().err


def test_bad_steps_and_methods(pend):
    from xaiframe.viz import attribution_bars, operator_view

    with pytest.raises(ValueError, match="step 999 is not in episode 0"):
        operator_view(pend, "occlusion", 999)
    with pytest.raises(ValueError, match="episode 5 is not in"):
        operator_view(pend, "occlusion", 1, episode=5)
    with pytest.raises(ValueError, match="gives counterfactual explanations"):
        attribution_bars(pend, "nudge", 1)
