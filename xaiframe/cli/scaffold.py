"""``xaiframe new-plugin``: write a small installable plugin distribution that already works.

:func:`scaffold_plugin` writes, into ``out_dir/NAME``::

    pyproject.toml              setuptools, entry point NAME = "xaiframe_NAME.plugin" in the group "xaiframe"
    README.md                   what is where, how to install, test and rename
    conftest.py                 pytest_plugins = ["xaiframe.testing"] (the shipped fixtures)
    xaiframe_NAME/__init__.py
    xaiframe_NAME/plugin.py     the @xaiframe.hookimpl functions
    xaiframe_NAME/explainer.py  (explainer) an occlusion explainer: phi = f(x) - f(x with x_j := background mean_j)
    xaiframe_NAME/env.py        (environment) a cart on a line, an XaiEnv subclass, its EnvSpec and a PD agent
    tests/test_NAME.py          check_explainer / check_environment with the shipped fixtures

The explainer and the environment are both registered under ``NAME`` (explainers and environments
have separate name spaces): ``xaiframe compare --env NAME --explainers NAME`` runs right after
``pip install``. The templates are plain Python string constants filled in with
:class:`string.Template` (``$name``, ``$pkg``, ``$dist``, ``$camel``); a ``$`` meant literally is ``$$``.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from string import Template

__all__ = ["PLUGIN_NAME_PATTERN", "check_plugin_name", "plugin_files", "scaffold_plugin"]

#: what NAME may be: it is the entry-point name, the explainer's and environment's name and part of the import name
PLUGIN_NAME_PATTERN = r"[a-z][a-z0-9_]{0,63}"
_NAME_RE = re.compile(PLUGIN_NAME_PATTERN)


def check_plugin_name(name: str) -> str:
    """``name`` if it matches :data:`PLUGIN_NAME_PATTERN`, else ``ValueError`` saying why."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ValueError(f"plugin name {name!r} must match {PLUGIN_NAME_PATTERN} (lower-case letters, digits and "
                         f"'_', starting with a letter, at most 64 characters): it becomes the entry-point, "
                         f"explainer and environment name and part of the import name xaiframe_NAME")
    return name


# ------------------------------------------------------------------------------------------- templates
PYPROJECT = '''\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"

[project]
name = "$dist"
version = "0.1.0"
description = "$what for xaiframe (scaffolded by xaiframe new-plugin)"
readme = "README.md"
requires-python = ">=3.10"
dependencies = ["xaiframe", "numpy"$gym_dep]

[project.optional-dependencies]
test = ["pytest"]

# This is all it takes for xaiframe to find the plugin: an entry point in the group "xaiframe"
# whose value is the module holding the @xaiframe.hookimpl functions.
[project.entry-points.xaiframe]
$name = "$pkg.plugin"

[tool.setuptools]
packages = ["$pkg"]

[tool.pytest.ini_options]
testpaths = ["tests"]
'''

INIT = '''\
"""$dist: $what for xaiframe."""

__version__ = "0.1.0"
'''

PLUGIN_HEAD = '''\
"""The entry-point module: what this distribution provides to xaiframe (pyproject.toml names it)."""
import xaiframe

'''

PLUGIN_EXPLAINER_IMPORT = "from .explainer import ${camel}Explainer\n"
PLUGIN_ENVIRONMENT_IMPORT = "from .env import SPEC\n"

PLUGIN_EXPLAINER = '''

@xaiframe.hookimpl
def register_explainers(register):
    register(${camel}Explainer)
'''

PLUGIN_ENVIRONMENT = '''

@xaiframe.hookimpl
def register_environments(register):
    register(SPEC)
'''

EXPLAINER = '''\
"""The $name explainer: occlusion attributions.

``attributions[o, j] = f(x)[o] - f(x with feature j set to its background mean)[o]``; the base value is
``f(background mean)``. One black-box call of ``n_features + 1`` rows per explanation. Replace
``_fit``/``_explain`` with your own method; keep the conventions (xaiframe docs, "Writing a plugin"):

* ``__init__`` stores its parameters untouched (scikit-learn style: no checks, no conversions);
* ``_validate_params`` rejects bad values with a ``ValueError`` naming the parameter (the CLI calls
  ``validate_params()`` on ``--set`` values before any work);
* learned attributes end in ``_`` and are set in ``_fit`` only;
* the same ``random_state`` gives the same explanations (the tag ``deterministic=True`` says so and
  ``check_explainer`` checks it).
"""
from __future__ import annotations

import numpy as np

from xaiframe import AttributionExplanation, BlackBox, Explainer, ExplainerTags, FitData
from xaiframe.core.explainer import check_bool_param, check_int_param, check_seed_param


class ${camel}Explainer(Explainer):
    """Occlusion: how much each output changes when one feature is replaced by its background mean."""

    name = "$name"
    tags = ExplainerTags(kind="attribution", needs_background=True, deterministic=True, model_agnostic=True,
                         efficiency=False)

    def __init__(self, n_background: int = 200, use_trajectory_states: bool = True,
                 random_state: int | None = 0) -> None:
        self.n_background = n_background
        self.use_trajectory_states = use_trajectory_states
        self.random_state = random_state

    def _validate_params(self) -> None:
        check_int_param(self.n_background, "n_background", 1, 1_000_000)
        check_bool_param(self.use_trajectory_states, "use_trajectory_states")
        check_seed_param(self.random_state)

    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        rng = np.random.default_rng(self.random_state)  # a Generator made here, not in __init__
        background = data.sample_background(self.n_background, rng,
                                            include_trajectories=self.use_trajectory_states)
        self.reference_ = background.mean(axis=0)
        self.base_values_ = np.asarray(black_box(self.reference_[None, :]), dtype=np.float64)[0]

    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        n = len(x)
        rows = np.repeat(x[None, :], n + 1, axis=0)  # row 0: x itself; row j + 1: x with feature j occluded
        rows[np.arange(n) + 1, np.arange(n)] = self.reference_
        out = np.asarray(self.black_box_(rows), dtype=np.float64)
        attributions = (out[0][None, :] - out[1:]).T  # (n_outputs, n_features)
        return AttributionExplanation(self.name, x, attributions, self.base_values_, self.feature_names_,
                                      self.output_names_, prediction=out[0])


__all__ = ["${camel}Explainer"]
'''

ENV = '''\
"""The $name environment: a cart on a line pushed by a force, and a PD controller as its agent.

Every attribute xaiframe reads is set on the class (the xaiframe docs' "Writing a plugin" page has the table):

* ``feature_names``/``feature_units``: the observation's entries, in order; ``action_names``/``action_units``;
* ``action_low``/``action_high``: physical action bounds, what a policy output of -1 / +1 means;
* ``state_low``/``state_high``: valid state ranges: ``sample_states`` draws inside them and
  counterfactual searches stay inside them;
* ``control_period_s``: simulated seconds per ``step``, > 0 (explanations are timed against it).

``step`` receives the *policy's* action in [-1, 1] (the action space) and scales it with
``scale_action``; the agent (a :class:`xaiframe.BlackBox`) reports *physical* units, clipped to the bounds.
``current_state`` returns what the agent sees, as float64.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

import xaiframe
from xaiframe import BlackBox, XaiEnv


class ${camel}Env(XaiEnv):
    """A 1 kg cart on a line with a little friction; reward -(position^2 + 0.1 velocity^2)."""

    feature_names = ("position", "velocity")
    feature_units = ("m", "m/s")
    action_names = ("force",)
    action_units = ("N",)
    action_low = np.array([-2.0])
    action_high = np.array([2.0])
    state_low = np.array([-1.0, -1.0])
    state_high = np.array([1.0, 1.0])
    control_period_s = 0.05
    friction = 0.1  # 1/s

    def __init__(self, horizon: int = 200) -> None:
        self.horizon = int(horizon)
        self.observation_space = spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)  # policy units
        self._state = np.zeros(2)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)  # seeds self.np_random
        self._state = self.np_random.uniform(self.state_low, self.state_high)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        force = float(self.scale_action(np.asarray(action, dtype=np.float64).reshape(-1))[0])
        p, v = self._state
        dt = self.control_period_s
        v = v + dt * (force - self.friction * v)
        p = p + dt * v
        self._state = np.clip([p, v], -10.0, 10.0)
        self._t += 1
        reward = -float(p * p + 0.1 * v * v)
        terminated = False
        truncated = self._t >= self.horizon
        return self._obs(), reward, terminated, truncated, {}

    def sample_states(self, n, rng):
        """``n`` states inside ``[state_low, state_high]``, drawn with the generator given (seeded by the caller)."""
        return rng.uniform(self.state_low, self.state_high, size=(int(n), len(self.feature_names)))

    def current_state(self):
        return self._state.astype(np.float64).copy()

    def _obs(self):
        return self._state.astype(np.float32)


def load_agent() -> BlackBox:
    """The shipped agent: a PD controller, force = 2 tanh(-1.5 position - velocity) N (physical units)."""

    def policy(X: np.ndarray) -> np.ndarray:
        return 2.0 * np.tanh(-1.5 * X[:, :1] - X[:, 1:2])

    return BlackBox.from_callable(policy, ${camel}Env.feature_names, ${camel}Env.action_names,
                                  name="$name PD controller")


SPEC = xaiframe.EnvSpec(
    name="$name",
    make_env=${camel}Env,
    load_agent=load_agent,
    description="a cart on a line pushed by a force (scaffolded by xaiframe new-plugin)",
    agent_description="PD controller, force = 2 tanh(-1.5 position - velocity)",
    fit_episodes=2,
)

__all__ = ["${camel}Env", "SPEC", "load_agent"]
'''

CONFTEST = '''\
# The fixtures xaiframe ships for plugin tests: xaiframe_black_box (3 features, 2 outputs),
# xaiframe_domain (its StateDomain) and xaiframe_fit_data (FitData on that domain).
pytest_plugins = ["xaiframe.testing"]
'''

TEST_HEAD = '''\
"""Tests of the $name plugin: xaiframe's compliance suites and a few checks of its own."""
import numpy as np
import pytest
$fitdata
from xaiframe.testing import $checks$imports'''

TEST_EXPLAINER = '''

def test_explainer_complies(xaiframe_black_box, xaiframe_fit_data):
    check_explainer(${camel}Explainer(n_background=50), xaiframe_black_box, xaiframe_fit_data)


def test_explainer_computes_occlusion_differences(xaiframe_black_box, xaiframe_fit_data):
    est = ${camel}Explainer(n_background=50).fit(xaiframe_black_box, xaiframe_fit_data)
    x = np.array([0.3, -0.2, 0.5])
    expl = est.explain(x)
    occluded = x.copy()
    occluded[1] = est.reference_[1]
    want = xaiframe_black_box(x[None])[0] - xaiframe_black_box(occluded[None])[0]
    np.testing.assert_allclose(expl.attributions[:, 1], want)


@pytest.mark.parametrize("params", [{"n_background": 0}, {"n_background": 2.5}, {"use_trajectory_states": 1},
                                    {"random_state": -1}])
def test_explainer_rejects_bad_parameters(params):
    with pytest.raises(ValueError, match=next(iter(params))):
        ${camel}Explainer(**params).validate_params()
'''

TEST_ENVIRONMENT = '''

def test_environment_complies():
    check_environment(SPEC)


def test_environment_steps_in_policy_units():
    env = ${camel}Env()
    env.reset(seed=0)
    v0 = env.current_state()[1]
    env.step(np.array([1.0], dtype=np.float32))  # policy +1 = the largest force
    assert env.current_state()[1] > v0
'''

TEST_BOTH = '''

def test_explainer_on_its_environment():
    env = SPEC.make_env()
    check_explainer(${camel}Explainer(n_background=50), SPEC.load_agent(), FitData(domain=env, env_name=SPEC.name))
'''

TEST_REGISTERED = '''

def test_plugin_is_installed_and_registered():
    """Passes once the distribution is installed (pip install -e .): xaiframe finds it through its entry point."""
    import importlib.metadata as md

    from xaiframe import plugins

    if "$name" not in {ep.name for ep in md.entry_points(group="xaiframe")}:
        pytest.skip("$dist is not installed")
    assert not [e for e in plugins.plugin_errors() if "'$name'" in e]
$registered_checks'''

README = '''\
# $dist

$what for xaiframe, scaffolded by `xaiframe new-plugin $name`.

| file | what |
| --- | --- |
| `pyproject.toml` | the distribution; the entry point `$name = "$pkg.plugin"` in the group `xaiframe` is how xaiframe finds it |
| `$pkg/plugin.py` | the `@xaiframe.hookimpl` functions that register what the plugin provides |
$rows| `conftest.py` | `pytest_plugins = ["xaiframe.testing"]`: the fixtures `xaiframe_black_box`, `xaiframe_domain`, `xaiframe_fit_data` |
| `tests/test_$name.py` | `check_explainer` / `check_environment` (xaiframe's compliance suites) and a few checks of its own |

## Install, test, run

```bash
pip install -e .              # or: pip install .
python -m pytest              # the plugin's tests
xaiframe plugins              # lists $provides, provided by $dist
$run_line
```

## Next steps

$next
The names: `$name` is the entry-point name$and_names. To rename one, change
its `name` attribute (names must match `[a-z][a-z0-9_]{0,63}`: they become file names in run folders);
a name another installed plugin already provides is reported by `xaiframe plugins` and skipped.
`xaiframe plugins --strict` exits non-zero when any plugin fails to load.
'''


# ------------------------------------------------------------------------------------------- filling in
def _camel(name: str) -> str:
    return "".join(part[:1].upper() + part[1:] for part in name.split("_") if part) or "Plugin"


def plugin_files(name: str, explainer: bool = True, environment: bool = True) -> dict[str, str]:
    """The files of a plugin distribution named ``name``: relative path -> text (nothing written)."""
    check_plugin_name(name)
    if not (explainer or environment):
        explainer = environment = True
    pkg = f"xaiframe_{name}"
    what = " and ".join(w for w, on in (("an explainer", explainer), ("an environment", environment)) if on)
    values = {
        "name": name, "pkg": pkg, "dist": "xaiframe-" + name.replace("_", "-"), "camel": _camel(name),
        "what": what[0].upper() + what[1:], "gym_dep": ', "gymnasium"' if environment else "",
    }

    def fill(template: str, **extra: str) -> str:
        return Template(template).substitute(values, **extra)

    files: dict[str, str] = {"pyproject.toml": fill(PYPROJECT), f"{pkg}/__init__.py": fill(INIT),
                             "conftest.py": CONFTEST}
    files[f"{pkg}/plugin.py"] = (
        PLUGIN_HEAD + (fill(PLUGIN_ENVIRONMENT_IMPORT) if environment else "")
        + (fill(PLUGIN_EXPLAINER_IMPORT) if explainer else "")
        + (fill(PLUGIN_EXPLAINER) if explainer else "") + (fill(PLUGIN_ENVIRONMENT) if environment else ""))
    imports = (f"\nfrom {pkg}.env import SPEC, {values['camel']}Env" if environment else "") + \
        (f"\nfrom {pkg}.explainer import {values['camel']}Explainer" if explainer else "")
    suites = ", ".join(c for c, on in (("check_environment", environment), ("check_explainer", explainer)) if on)
    test = fill(TEST_HEAD, checks=suites, imports=imports + "\n",
                fitdata="\nfrom xaiframe import FitData" if explainer and environment else "")
    checks = ""
    if explainer:
        files[f"{pkg}/explainer.py"] = fill(EXPLAINER)
        test += fill(TEST_EXPLAINER)
        checks += (f"    info = plugins.explainers()[\"{name}\"]\n"
                   f"    assert info.distribution == \"{values['dist']}\" and info.plugin == \"{name}\"\n")
    if environment:
        files[f"{pkg}/env.py"] = fill(ENV)
        test += fill(TEST_ENVIRONMENT)
        checks += (f"    assert plugins.environments()[\"{name}\"].distribution == \"{values['dist']}\"\n"
                   f"    assert plugins.load_agent(\"{name}\").output_names == (\"force\",)\n")
    if explainer and environment:
        test += fill(TEST_BOTH)
    test += fill(TEST_REGISTERED, registered_checks=checks)
    files[f"tests/test_{name}.py"] = test

    rows = ""
    next_steps = []
    if explainer:
        rows += (f"| `{pkg}/explainer.py` | `{values['camel']}Explainer`, an occlusion explainer that works as it is: "
                 f"attributions = f(x) − f(x with the feature set to its background mean) |\n")
        next_steps.append(f"- Replace `_fit`/`_explain` in `{pkg}/explainer.py` with your method; keep parameters "
                          f"stored untouched in `__init__`, checked in `_validate_params`, and learned attributes "
                          f"ending in `_`. `check_explainer` in the tests says which convention broke.")
    if environment:
        rows += (f"| `{pkg}/env.py` | `{values['camel']}Env` (an `XaiEnv`: names, units, bounds, "
                 f"`control_period_s`, `sample_states`, `current_state`, `reset`/`step`), its `EnvSpec` and a PD "
                 f"controller as the agent |\n")
        next_steps.append(f"- Put your dynamics into `{pkg}/env.py` and your agent into `load_agent` (a "
                          f"`xaiframe.BlackBox` reporting physical units: `BlackBox.from_callable`, "
                          f"`BlackBox.from_torch`, ...). `step` receives the policy's action in [-1, 1]; "
                          f"`check_environment` in the tests checks names, bounds, seeding and the agent.")
    provides = " and ".join(w for w, on in ((f"the explainer `{name}`", explainer),
                                            (f"the environment `{name}`", environment)) if on)
    if explainer and environment:
        run = f"xaiframe compare --env {name} --explainers {name} --steps 50"
    elif explainer:
        run = f"xaiframe compare --env pendulum --explainers {name} --steps 50"
    else:
        run = f"xaiframe compare --env {name} --explainers lime --steps 50"
    and_names = " and ".join(f"the {w}'s name" for w, on in (("explainer", explainer), ("environment", environment))
                             if on)
    and_names = f" and {and_names}" if not (explainer and environment) else \
        ", the explainer's name and the environment's name"
    files["README.md"] = fill(README, rows=rows, provides=provides, run_line=run, next="\n".join(next_steps) + "\n",
                              and_names=and_names)
    return files


def scaffold_plugin(name: str, out_dir: str | os.PathLike, explainer: bool = True,
                    environment: bool = True) -> Path:
    """Write the plugin distribution ``name`` into ``out_dir/name`` and return that folder.

    ``explainer``/``environment`` choose the skeletons (both ``False`` means both). ``ValueError`` for a
    bad name or a target that exists and is not an empty folder (nothing is overwritten).
    """
    files = plugin_files(name, explainer, environment)
    target = Path(out_dir) / name
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise ValueError(f"{target} already exists and is not an empty folder; give another --out or NAME")
    target.mkdir(parents=True, exist_ok=True)
    for rel, text in files.items():
        path = target / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return target
