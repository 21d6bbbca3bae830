"""Short real runs of the pendulum and the docking vessel for the figure tests (tests/test_viz*.py).

The runs use the real environments and real black boxes (the shipped pendulum PPO agent; a PD docking
controller, since the figures do not depend on how well the vessel docks) with small explainers defined here
that produce the same record formats as the plugins: exact occlusion attributions, a two-level linear model
tree (leaf path and linear functions in ``extras``, as the LMT plugin records them) and a one-feature
counterfactual search.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from xaiframe import (AttributionExplanation, BlackBox, Counterfactual, CounterfactualExplanation, Explainer,
                      ExplainerTags)
from xaiframe.run.runner import run_explained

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


def attr_row(rv, method, step):
    row = rv.row(method, 0, step)
    return np.array([[row[f"attr.{o}.{f}"] for f in rv.feature_names] for o in rv.action_names])


def assert_image(fig, width_in=None, height_in=None):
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
