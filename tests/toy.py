"""A tiny xaiframe environment and explainers for testing the core without the real plugins."""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

import xaiframe
from xaiframe import AttributionExplanation, BlackBox, Explainer, ExplainerTags, FitData, XaiEnv


class ToyCartEnv(XaiEnv):
    """A unit mass on a line, pushed by a force: state (position, velocity), 20 steps of 0.1 s."""

    feature_names = ("p", "v")
    feature_units = ("m", "m/s")
    action_names = ("force",)
    action_units = ("N",)
    action_low = np.array([-2.0])
    action_high = np.array([2.0])
    state_low = np.array([-1.0, -1.0])
    state_high = np.array([1.0, 1.0])
    control_period_s = 0.1

    def __init__(self, horizon: int = 20) -> None:
        self.horizon = horizon
        self.observation_space = spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._s = np.zeros(2)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._s = self.np_random.uniform(-1, 1, 2)
        self._t = 0
        return self._s.astype(np.float32), {}

    def step(self, action):
        f = float(self.scale_action(np.asarray(action))[0])
        p, v = self._s
        v = v + self.control_period_s * f
        p = p + self.control_period_s * v
        self._s = np.clip([p, v], -10, 10)
        self._t += 1
        return self._s.astype(np.float32), -float(p * p), False, self._t >= self.horizon, {}

    def sample_states(self, n, rng):
        return rng.uniform(self.state_low, self.state_high, size=(n, 2))

    def current_state(self):
        return self._s.copy()


def toy_policy() -> BlackBox:
    """A PD controller squashed to the force bounds: force = 2 tanh(-1.5 p - v)."""
    return BlackBox.from_callable(lambda X: 2.0 * np.tanh(-1.5 * X[:, :1] - X[:, 1:2]), ("p", "v"), ("force",),
                                  name="toy PD policy")


class ExactLinearExplainer(Explainer):
    """For a black box probed at two points per feature: phi_f = b(x) - b(x with x_f = reference_f)."""

    name = "toy_exact"
    tags = ExplainerTags(kind="attribution", deterministic=True)

    def __init__(self, n_background: int = 50, random_state: int | None = 0) -> None:
        self.n_background = n_background
        self.random_state = random_state

    def _validate_params(self) -> None:
        if self.n_background < 1:
            raise ValueError(f"n_background must be >= 1, got {self.n_background}")

    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        rng = np.random.default_rng(self.random_state)
        self.reference_ = data.domain.sample_states(self.n_background, rng).mean(axis=0)

    def _explain(self, x):
        pts = np.repeat(x[None], len(x) + 1, axis=0)
        pts[np.arange(len(x)) + 1, np.arange(len(x))] = self.reference_[np.arange(len(x))]
        out = self.black_box_(pts)
        return AttributionExplanation(self.name, x, (out[0] - out[1:]).T, np.zeros(out.shape[1]),
                                      self.feature_names_, self.output_names_, prediction=out[0])


class FlakyExplainer(ExactLinearExplainer):
    """Raises on every third call: the runner must record the error and go on."""

    name = "toy_flaky"

    def _fit(self, black_box, data):
        super()._fit(black_box, data)
        self.calls_ = 0

    def _explain(self, x):
        self.calls_ += 1
        if self.calls_ % 3 == 0:
            raise RuntimeError("flaky explainer failed on purpose")
        return super()._explain(x)


class BrokenFitExplainer(ExactLinearExplainer):
    name = "toy_broken_fit"

    def _fit(self, black_box, data):
        raise RuntimeError("cannot fit on purpose")


@xaiframe.hookimpl
def register_explainers(register):
    register(ExactLinearExplainer)
    register(FlakyExplainer)


@xaiframe.hookimpl
def register_environments(register):
    register(xaiframe.EnvSpec(name="toycart", make_env=ToyCartEnv, load_agent=toy_policy,
                              description="unit mass on a line (tests)", agent_description="toy PD policy"))
