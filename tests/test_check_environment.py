"""check_environment accepts the shipped environments and names what a broken one gets wrong; shipped fixtures."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from toy import ToyCartEnv, toy_policy

from xaiframe import BlackBox, EnvSpec
from xaiframe.plugins import get_environment
from xaiframe.testing import ComplianceError, check_environment


@pytest.mark.parametrize("name", ["pendulum", "docking"])
def test_shipped_environments_comply(name):
    check_environment(get_environment(name))


def test_toy_environment_complies():
    check_environment(EnvSpec(name="toycart", make_env=ToyCartEnv, load_agent=toy_policy))


class OutsideBounds(ToyCartEnv):
    def sample_states(self, n, rng):
        return rng.uniform(-2, 2, size=(n, 2))


class Unseeded(ToyCartEnv):
    def sample_states(self, n, rng):
        return np.random.default_rng().uniform(-1, 1, size=(n, 2))


class NoPeriod(ToyCartEnv):
    control_period_s = 0.0


class WrongNames(ToyCartEnv):
    feature_names = ("p",)


class BadScaling(ToyCartEnv):
    def scale_action(self, policy_action):
        return np.asarray(policy_action, dtype=np.float64)  # forgets the physical bounds


def policy_units_agent():
    """Reports policy units in [-1, 1] clipped wrongly: 3x the physical bound."""
    return BlackBox.from_callable(lambda X: 6.0 * np.tanh(-1.5 * X[:, :1] - X[:, 1:2]), ("p", "v"), ("force",))


@pytest.mark.parametrize("env_cls,agent,check", [
    (OutsideBounds, None, "sample_states.*outside"),
    (Unseeded, None, "same seed gave different states"),
    (NoPeriod, None, "control_period_s must be a positive"),
    (WrongNames, None, "names|check_env"),
    (BadScaling, None, "action scaling"),
    (ToyCartEnv, policy_units_agent, "agent actions.*outside"),
])
def test_broken_environments_are_named(env_cls, agent, check):
    with pytest.raises(ComplianceError, match=check):
        check_environment(EnvSpec(name="broken", make_env=env_cls, load_agent=agent))


def test_shipped_fixtures_let_a_plugin_run_check_explainer(tmp_path):
    """A plugin's own test suite: ``pytest_plugins = ["xaiframe.testing"]`` gives a black box and fit data."""
    (tmp_path / "conftest.py").write_text('pytest_plugins = ["xaiframe.testing"]\n')
    (tmp_path / "test_mine.py").write_text(textwrap.dedent('''
        import numpy as np
        from xaiframe import AttributionExplanation, Explainer, ExplainerTags
        from xaiframe.testing import check_explainer

        class Occlusion(Explainer):
            name = "occlusion"
            tags = ExplainerTags(kind="attribution")

            def __init__(self, n_background=50, random_state=0):
                self.n_background = n_background
                self.random_state = random_state

            def _fit(self, black_box, data):
                rng = np.random.default_rng(self.random_state)
                self.reference_ = data.sample_background(self.n_background, rng).mean(axis=0)

            def _explain(self, x):
                pts = np.repeat(x[None], len(x) + 1, axis=0)
                pts[np.arange(1, len(x) + 1), np.arange(len(x))] = self.reference_
                out = self.black_box_(pts)
                return AttributionExplanation(self.name, x, (out[0] - out[1:]).T, np.zeros(out.shape[1]),
                                              self.feature_names_, self.output_names_, prediction=out[0])

        def test_complies(xaiframe_black_box, xaiframe_fit_data):
            assert xaiframe_black_box.n_outputs == 2
            check_explainer(Occlusion(), xaiframe_black_box, xaiframe_fit_data)
    '''))
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 passed" in proc.stdout
