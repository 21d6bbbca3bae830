"""``check_explainer``: the compliance suite a plugin author runs in their own tests.

Like scikit-learn's ``check_estimator``, it checks the conventions the runner
and the CLI rely on, with messages that say which one broke::

    from xaiframe.testing import check_explainer

    def test_my_explainer_complies(black_box, data):
        check_explainer(MyExplainer(random_state=0), black_box, data)

Checks: parameters stored untouched in ``__init__`` and round-tripping through
``get_params``; no fitted (``_``-suffixed) attributes before ``fit``;
``validate_params()`` accepts the given parameters, returns ``None`` and fits
nothing; ``NotFittedError`` before ``fit``; ``fit`` returns ``self``;
``explain`` works on valid states and its explanation types, shapes, names and
finiteness match the black box; ``explain_batch`` agrees with ``explain``; bad
input (wrong width, NaN) raises ``ValueError``; seeded determinism when tagged
deterministic; efficiency (attributions sum to ``prediction - base_values``,
prediction equal to the black box's) when tagged; counterfactual actions are
the black box's own; ``save_fitted`` returns ``None`` or JSON-serialisable
parameters that reload an explainer explaining the same (checked in a
temporary folder).

``check_environment(spec)`` is the same for environment plugins. For a plugin's own tests,
``pytest_plugins = ["xaiframe.testing"]`` in its ``conftest.py`` gives the fixtures
``xaiframe_black_box`` (3 features, 2 outputs), ``xaiframe_domain`` and ``xaiframe_fit_data``::

    pytest_plugins = ["xaiframe.testing"]          # conftest.py

    def test_complies(xaiframe_black_box, xaiframe_fit_data):
        check_explainer(MyExplainer(random_state=0), xaiframe_black_box, xaiframe_fit_data)

Time budgets: an explainer with a ``time_budget_s`` parameter claims to keep
a budget (:mod:`xaiframe.core.budget`). The budget case rejects bad budgets in
``validate_params`` (0, -1, NaN, inf, ``"fast"``, ``True``), fits a copy with
``"auto"``, then (as a live engine does) sets ``time_budget_s`` to the
check's budget on the fitted copy and times ``explain`` from outside: each
state's wall time must be within :func:`xaiframe.core.budget.within_budget` (10 %
+ 2 ms), the explanation must report that budget, its own ``elapsed_s`` (not
more than the wall time), a ``budget_met`` that agrees with it and a
``quality`` dict, all JSON-serialisable. A state that overruns is retried
(:data:`BUDGET_ATTEMPTS` tries in all) so that one preemption by the
scheduler is not a failure; an explainer that overruns every time is. Pass
the template without a budget (``time_budget_s=None``): the other checks
compare explanations, which a clock-dependent budget may change.
"""
from __future__ import annotations

import copy
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.budget import BUDGET_ABS_TOL_S, BUDGET_REL_TOL, control_period_of, within_budget
from xaiframe.core.environment import BoxDomain, EnvSpec, XaiEnv
from xaiframe.core.explainer import Explainer, FitData, NotFittedError
from xaiframe.core.explanation import AttributionExplanation, CounterfactualExplanation
from xaiframe.core.names import check_name

__all__ = ["check_explainer", "check_time_budget", "check_environment", "ComplianceError", "BUDGET_ATTEMPTS",
           "toy_black_box", "toy_domain"]

#: tries per state before an overrun of the budget is a failure
BUDGET_ATTEMPTS = 3
#: extra ``explain`` calls on one fitted instance (after the first ones), to catch failures on a later call
REPEATED_CALLS = 8


class ComplianceError(AssertionError):
    """An explainer broke one of the conventions ``check_explainer`` verifies."""


def _fail(explainer: Explainer, check: str, detail: str) -> None:
    raise ComplianceError(f"{type(explainer).__name__} fails {check}: {detail}")


def _same(a: Any, b: Any) -> bool:
    if a is b:
        return True
    try:
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            return bool(np.array_equal(a, b))
        return bool(a == b)
    except Exception:
        return False


def _call(explainer: Explainer, step: str, fn: Any, *args: Any) -> Any:
    """``fn(*args)``; any exception becomes a :class:`ComplianceError` naming the step and the error."""
    try:
        return fn(*args)
    except ComplianceError:
        raise
    except Exception as exc:  # noqa: BLE001 - what the explainer raised is the finding
        _fail(explainer, step, f"raised {type(exc).__name__}: {exc}")


def _check_defaults_stored(explainer: Explainer) -> None:
    """``type(explainer)()`` stores each parameter's signature default unchanged (when all have defaults)."""
    import inspect

    sig = inspect.signature(type(explainer).__init__)
    names = type(explainer).param_names()
    defaults = {n: sig.parameters[n].default for n in names}
    if any(d is inspect.Parameter.empty for d in defaults.values()):
        return  # a required parameter: nothing to default-construct
    try:
        inst = type(explainer)()
    except Exception as exc:  # noqa: BLE001
        _fail(explainer, "default construction", f"{type(explainer).__name__}() raised {type(exc).__name__}: {exc}")
    for n, d in defaults.items():
        got = getattr(inst, n, inspect.Parameter.empty)
        if got is inspect.Parameter.empty:
            _fail(explainer, "parameter storage", f"__init__ does not store parameter {n!r} as an attribute")
        if not _same(got, d):
            hint = ""
            if isinstance(got, np.random.Generator) or isinstance(got, np.random.RandomState):
                hint = " (store the seed as given and create the random generator in fit, from the seed)"
            _fail(explainer, "parameter storage", f"__init__ changed the default of {n!r} from {d!r} to "
                                                  f"{got!r}{hint}; __init__ must store parameters untouched "
                                                  f"(check and derive in validate_params/fit)")


def _clone(explainer: Explainer) -> Explainer:
    return type(explainer)(**copy.deepcopy(explainer.get_params()))


def _check_explanation(explainer: Explainer, expl: Any, black_box: BlackBox, x: np.ndarray,
                       efficiency_atol: float) -> None:
    """One explanation's contract; ``explainer`` is the fitted instance (a surrogate's own model is checked)."""
    tags = explainer.tags
    names = (black_box.feature_names, black_box.output_names)
    if tags.kind == "attribution":
        if not isinstance(expl, AttributionExplanation):
            _fail(explainer, "explanation type", f"kind 'attribution' must return AttributionExplanation, got {type(expl).__name__}")
        if expl.attributions.shape != (black_box.n_outputs, black_box.n_features):
            _fail(explainer, "attribution shape", f"{expl.attributions.shape} != {(black_box.n_outputs, black_box.n_features)}")
        if (expl.feature_names, expl.output_names) != names:
            _fail(explainer, "names", f"explanation names {(expl.feature_names, expl.output_names)} != black box {names}")
        if not (np.all(np.isfinite(expl.attributions)) and np.all(np.isfinite(expl.base_values))):
            _fail(explainer, "finiteness", "attributions or base values contain NaN/inf")
        if tags.efficiency:
            if expl.prediction is None:
                _fail(explainer, "efficiency", "tagged efficiency=True but the explanation has no prediction")
            # a surrogate explains its own model: its prediction is the surrogate's, not the black box's
            own = tags.surrogate and callable(getattr(explainer, "surrogate_black_box", None))
            fx = (explainer.surrogate_black_box() if own else black_box)(x)[0]
            if not np.allclose(expl.prediction, fx, atol=efficiency_atol, rtol=0):
                whose = "surrogate's (surrogate_black_box())" if own else "black box's"
                _fail(explainer, "efficiency", f"prediction {expl.prediction} is not the {whose} {fx}")
            gap = expl.attributions.sum(axis=1) - (expl.prediction - expl.base_values)
            if np.max(np.abs(gap)) > efficiency_atol:
                _fail(explainer, "efficiency", f"attributions miss prediction - base_values by {np.max(np.abs(gap)):.3g}")
    elif tags.kind == "counterfactual":
        if not isinstance(expl, CounterfactualExplanation):
            _fail(explainer, "explanation type", f"kind 'counterfactual' must return CounterfactualExplanation, got {type(expl).__name__}")
        if (expl.feature_names, expl.output_names) != names:
            _fail(explainer, "names", f"explanation names {(expl.feature_names, expl.output_names)} != black box {names}")
        if not np.allclose(expl.action, black_box(x)[0]):
            _fail(explainer, "factual action", "the explanation's action is not the black box's action at the state")
        if not expl.found and not expl.message:
            _fail(explainer, "explicit failure", "found=False needs a message saying why")
        if expl.found and not any(c.valid for c in expl.counterfactuals):
            _fail(explainer, "found flag", "found=True but no counterfactual is valid")
        for c in expl.counterfactuals:
            if c.cf_state.shape != (black_box.n_features,) or c.cf_action.shape != (black_box.n_outputs,):
                _fail(explainer, "counterfactual shape", f"{c.cf_state.shape}, {c.cf_action.shape}")
            if not np.allclose(c.cf_action, black_box(c.cf_state)[0]):
                _fail(explainer, "black-box confirmation", "cf_action is not the black box's action at cf_state")
            if not (np.allclose(c.delta_state, c.cf_state - expl.state) and np.allclose(c.delta_action, c.cf_action - expl.action)):
                _fail(explainer, "deltas", "delta_state/delta_action do not equal the differences")
    else:
        _fail(explainer, "tags", f"unknown kind {tags.kind!r}")


def _explanations_equal(a: Any, b: Any) -> bool:
    if isinstance(a, AttributionExplanation):
        return np.allclose(a.attributions, b.attributions, atol=1e-9) and np.allclose(a.base_values, b.base_values, atol=1e-9)
    if isinstance(a, CounterfactualExplanation):
        return a.found == b.found and len(a.counterfactuals) == len(b.counterfactuals) and all(
            np.allclose(c.cf_state, d.cf_state, atol=1e-9) for c, d in zip(a.counterfactuals, b.counterfactuals))
    return False


def check_explainer(explainer: Explainer, black_box: BlackBox, data: FitData, n_states: int = 3,
                    seed: int = 0, efficiency_atol: float = 1e-6, time_budget_s: float = 0.05) -> None:
    """Run every compliance check on an unfitted ``explainer``; raises :class:`ComplianceError`.

    ``explainer`` is used as a template (it is cloned from ``get_params``), so
    pass the configuration you want checked, e.g. a small ``nsamples`` for speed.
    ``time_budget_s`` is the budget the time-budget case holds an explainer
    with a ``time_budget_s`` parameter to (see the module docstring).
    """
    if not isinstance(explainer, Explainer):
        raise ComplianceError(f"{type(explainer).__name__} is not a subclass of xaiframe.Explainer")
    if not type(explainer).name:
        _fail(explainer, "name", "the class attribute `name` is empty")

    # parameters: a default-constructed instance stores exactly the signature's defaults
    _check_defaults_stored(explainer)
    # parameters: stored untouched, round trip, nothing fitted yet
    params = explainer.get_params()
    rebuilt = type(explainer)(**params)
    for k, v in params.items():
        if isinstance(v, (np.random.Generator, np.random.RandomState)):
            _fail(explainer, "parameter storage", f"__init__ stored {k!r} as a {type(v).__name__}: store the seed "
                                                  f"as given (an int or None) and create the generator in fit")
        if not _same(getattr(rebuilt, k), v):
            _fail(explainer, "parameter storage", f"__init__ changed parameter {k!r} ({v!r} -> {getattr(rebuilt, k)!r})")
    fitted_attrs = [a for a in vars(rebuilt) if a.endswith("_") and not a.startswith("_")]
    if fitted_attrs:
        _fail(explainer, "no fitted attributes before fit", f"__init__ set {fitted_attrs}")

    # parameters validate without fitting
    try:
        res = rebuilt.validate_params()
    except Exception as exc:  # noqa: BLE001
        _fail(explainer, "validate_params", f"the given parameters were rejected: {type(exc).__name__}: {exc}")
    if res is not None:
        _fail(explainer, "validate_params", f"must return None, returned {type(res).__name__}")
    fitted_attrs = [a for a in vars(rebuilt) if a.endswith("_") and not a.startswith("_")]
    if fitted_attrs:
        _fail(explainer, "validate_params", f"validate_params must not fit anything, but it set {fitted_attrs}")

    rng = np.random.default_rng(seed)
    X = np.atleast_2d(data.domain.sample_states(n_states, rng))

    # not fitted
    fresh = _clone(explainer)
    try:
        fresh.explain(X[0])
    except NotFittedError:
        pass
    except Exception as exc:  # noqa: BLE001
        _fail(explainer, "not-fitted error", f"explain before fit raised {type(exc).__name__}, expected NotFittedError")
    else:
        _fail(explainer, "not-fitted error", "explain before fit did not raise")

    # fit returns self, parameters unchanged by fit
    est = _clone(explainer)
    before = copy.deepcopy(est.get_params())
    returned = _call(explainer, "fit", est.fit, black_box, data)
    if returned is not est:
        _fail(explainer, "fit returns self", f"fit returned {type(returned).__name__}")
    for k, v in before.items():
        if not _same(getattr(est, k), v):
            _fail(explainer, "parameters untouched by fit", f"fit changed parameter {k!r}")

    # explanations
    single = [_call(explainer, "explain on valid states", est.explain, x) for x in X]
    batch = _call(explainer, "explain_batch on valid states", est.explain_batch, X)
    for x, expl in zip(X, single):
        _check_explanation(est, expl, black_box, x, efficiency_atol)
    if len(batch) != len(X):
        _fail(explainer, "explain_batch", f"returned {len(batch)} explanations for {len(X)} states")
    for x, b in zip(X, batch):
        _check_explanation(est, b, black_box, x, efficiency_atol)

    # repeated calls: an explainer that keeps state between calls must not break on a later one
    for i in range(REPEATED_CALLS):
        x = X[i % len(X)]
        again = _call(explainer, f"explain, call {len(X) + i + 1} (repeated calls on the same fitted instance)",
                      est.explain, x)
        _check_explanation(est, again, black_box, x, efficiency_atol)
        if explainer.tags.deterministic and not _explanations_equal(again, single[i % len(X)]):
            _fail(explainer, "determinism", f"call {len(X) + i + 1} explained state {i % len(X)} differently "
                                            f"than the first call did")

    # bad input
    for bad, what in ((np.zeros(black_box.n_features + 1), "a state of the wrong width"),
                      (np.where(np.arange(black_box.n_features) == 0, np.nan, X[0]), "a state with NaN")):
        try:
            est.explain(bad)
        except ValueError:
            pass
        except Exception as exc:  # noqa: BLE001
            _fail(explainer, "bad input", f"{what} raised {type(exc).__name__}, expected ValueError")
        else:
            _fail(explainer, "bad input", f"{what} was accepted")

    # determinism
    if explainer.tags.deterministic:
        if not all(_explanations_equal(a, b) for a, b in zip(single, batch)):
            _fail(explainer, "determinism", "explain and explain_batch disagree on the same states")
        again = _call(explainer, "a second fit with the same parameters", _clone(explainer).fit, black_box, data)
        repeat = [_call(explainer, "explain after a second fit", again.explain, x) for x in X]
        if not all(_explanations_equal(a, b) for a, b in zip(single, repeat)):
            _fail(explainer, "seeded determinism", "two fits with the same parameters gave different explanations")

    _check_save_fitted(explainer, est, black_box, data, X, single)
    if "time_budget_s" in params:
        check_time_budget(explainer, black_box, data, time_budget_s, X, efficiency_atol)


def check_time_budget(explainer: Explainer, black_box: BlackBox, data: FitData, time_budget_s: float = 0.05,
                      X: np.ndarray | None = None, efficiency_atol: float = 1e-6) -> None:
    """The time-budget case of :func:`check_explainer` on its own: the explainer keeps ``time_budget_s`` per state."""
    if "time_budget_s" not in explainer.get_params():
        _fail(explainer, "time budget", "has no time_budget_s parameter, so it claims no budget")
    if X is None:
        X = np.atleast_2d(data.domain.sample_states(3, np.random.default_rng(0)))
    for bad in (0, -1.0, float("nan"), float("inf"), "fast", True):
        probe = type(explainer)(**{**copy.deepcopy(explainer.get_params()), "time_budget_s": bad})
        try:
            probe.validate_params()
        except ValueError as exc:
            if "time_budget_s" not in str(exc):
                _fail(explainer, "time budget", f"time_budget_s={bad!r} was rejected without naming the parameter: {exc}")
        else:
            _fail(explainer, "time budget", f"validate_params accepted time_budget_s={bad!r}")
    est = type(explainer)(**{**copy.deepcopy(explainer.get_params()), "time_budget_s": "auto"})
    est.fit(black_box, data)
    period = control_period_of(data.domain)
    expl = est.explain(X[0])
    got = expl.extras.get("time_budget_s")
    if period is None and got is not None:
        _fail(explainer, "time budget", f"'auto' without a control period must mean no budget, got {got!r}")
    if period is not None and (got is None or not math.isclose(float(got), period)):
        _fail(explainer, "time budget", f"'auto' must be the domain's control period {period:g} s, got {got!r}")
    est.set_params(time_budget_s=float(time_budget_s))  # what a live engine does to a fitted explainer
    tol = f"{time_budget_s * 1e3:.3g} ms + {BUDGET_REL_TOL:.0%} + {BUDGET_ABS_TOL_S * 1e3:g} ms"
    for x in X:
        walls = []
        for _ in range(BUDGET_ATTEMPTS):
            t0 = time.perf_counter()
            expl = est.explain(x)
            wall = time.perf_counter() - t0
            walls.append(wall)
            _check_budget_extras(explainer, expl, float(time_budget_s), wall)
            _check_explanation(est, expl, black_box, x, efficiency_atol)
            if within_budget(float(time_budget_s), wall):
                break
        else:
            _fail(explainer, "time budget", f"explain took {', '.join(f'{w * 1e3:.1f}' for w in walls)} ms in "
                                            f"{BUDGET_ATTEMPTS} tries, over its budget ({tol})")


def _check_budget_extras(explainer: Explainer, expl: Any, budget: float, wall: float) -> None:
    ex = getattr(expl, "extras", None)
    if not isinstance(ex, dict):
        _fail(explainer, "time budget", "the explanation has no extras dict")
    missing = [k for k in ("time_budget_s", "elapsed_s", "budget_met", "quality") if k not in ex]
    if missing:
        _fail(explainer, "time budget", f"a budgeted explanation's extras lack {missing}")
    if not isinstance(ex["time_budget_s"], float) or not math.isclose(ex["time_budget_s"], budget):
        _fail(explainer, "time budget", f"extras time_budget_s={ex['time_budget_s']!r}, but the budget is {budget:g}")
    el = ex["elapsed_s"]
    if not isinstance(el, float) or not math.isfinite(el) or el < 0 or el > wall + 1e-4:
        _fail(explainer, "time budget", f"extras elapsed_s={el!r} is not the explanation's own time "
                                        f"(measured from outside: {wall:.6f} s)")
    if not isinstance(ex["budget_met"], bool) or ex["budget_met"] != within_budget(budget, el):
        _fail(explainer, "time budget", f"budget_met={ex['budget_met']!r} disagrees with elapsed_s={el:.6f} "
                                        f"against {budget:g} s")
    if not isinstance(ex["quality"], dict):
        _fail(explainer, "time budget", f"extras quality must be a dict, got {type(ex['quality']).__name__}")
    try:
        json.dumps({k: ex[k] for k in ("time_budget_s", "elapsed_s", "budget_met", "quality")}, allow_nan=False)
    except (TypeError, ValueError) as exc:
        _fail(explainer, "time budget", f"the budget extras are not JSON-serialisable: {exc}")


def _check_save_fitted(explainer: Explainer, est: Explainer, black_box: BlackBox, data: FitData, X: np.ndarray,
                       single: list[Any]) -> None:
    """``save_fitted``: ``None``, or JSON-able parameters whose refit (no trajectory states) explains the same."""
    with tempfile.TemporaryDirectory(prefix="xaiframe-check-") as tmp:
        try:
            params = est.save_fitted(Path(tmp) / "fitted" / type(explainer).name)
        except Exception as exc:  # noqa: BLE001
            _fail(explainer, "save_fitted", f"raised {type(exc).__name__}: {exc}")
        if params is None:
            return
        if not isinstance(params, dict):
            _fail(explainer, "save_fitted", f"must return a dict or None, got {type(params).__name__}")
        try:
            json.dumps(params, allow_nan=False)
        except (TypeError, ValueError) as exc:
            _fail(explainer, "save_fitted", f"returned parameters that JSON cannot hold: {exc}")
        unknown = set(params) - set(explainer.get_params())
        if unknown:
            _fail(explainer, "save_fitted", f"returned unknown constructor parameters {sorted(unknown)}")
        try:
            reloaded = type(explainer)(**{**copy.deepcopy(explainer.get_params()), **params})
            reloaded.fit(black_box, FitData(domain=data.domain, trajectory_states=None, env_name=data.env_name))
            again = [reloaded.explain(x) for x in X]
        except Exception as exc:  # noqa: BLE001
            _fail(explainer, "save_fitted", f"refitting from the returned parameters failed: "
                                            f"{type(exc).__name__}: {exc}")
        if explainer.tags.deterministic and not all(_explanations_equal(a, b) for a, b in zip(single, again)):
            _fail(explainer, "save_fitted", "the explainer reloaded from save_fitted explains differently")


# --------------------------------------------------------------------------- environments
def check_environment(spec: Any, n_states: int = 64, seed: int = 0, agent_steps: int = 50) -> None:
    """The compliance suite for an environment plugin's :class:`xaiframe.EnvSpec`; raises :class:`ComplianceError`.

    Checks: a valid name; ``make_env()`` gives an :class:`xaiframe.XaiEnv` that passes gymnasium's
    ``check_env``; names unique and as many as the spaces' dimensions, units of matching lengths; finite
    bounds with ``low <= high``; a positive, finite ``control_period_s``; ``sample_states`` returns
    ``(n, n_features)`` finite states inside ``[state_low, state_high]``, the same ones for the same seed;
    ``scale_action``/``unscale_action`` map ``-1, 0, +1`` to ``action_low``, the middle and ``action_high``
    and round-trip; and the shipped agent (when ``load_agent`` is set) is a :class:`BlackBox` with the
    environment's names whose actions on sampled states and along ``agent_steps`` steps of an episode
    are finite and inside the action bounds.
    """
    from gymnasium.utils.env_checker import check_env

    def fail(check: str, detail: str) -> None:
        raise ComplianceError(f"environment {getattr(spec, 'name', spec)!r} fails {check}: {detail}")

    if not isinstance(spec, EnvSpec):
        fail("spec", f"expected an xaiframe.EnvSpec, got {type(spec).__name__}")
    try:
        check_name(spec.name, "environment name")  # the message every other name check gives
    except ValueError as exc:
        fail("name", f"{exc} (it becomes part of file names)")
    try:
        env = spec.make_env()
    except Exception as exc:  # noqa: BLE001
        fail("make_env", f"raised {type(exc).__name__}: {exc}")
    if not isinstance(env, XaiEnv):
        fail("make_env", f"must return an xaiframe.XaiEnv, got {type(env).__name__}")
    try:
        check_env(env, skip_render_check=True)
    except Exception as exc:  # noqa: BLE001 - gymnasium's checker raises assertions and others
        fail("gymnasium check_env", f"{type(exc).__name__}: {exc}")

    nf, na = len(env.feature_names), len(env.action_names)
    for what, names, n in (("feature_names", env.feature_names, int(np.prod(env.observation_space.shape))),
                           ("action_names", env.action_names, int(np.prod(env.action_space.shape)))):
        if not names or len(set(names)) != len(names) or not all(isinstance(v, str) and v for v in names):
            fail("names", f"{what} must be unique non-empty strings, got {names!r}")
        if len(names) != n:
            fail("names", f"{len(names)} {what} for a space of {n} dimensions")
    for what, units, n in (("feature_units", env.feature_units, nf), ("action_units", env.action_units, na)):
        if units and len(units) != n:
            fail("units", f"{len(units)} {what} for {n} names")
    bounds = {}
    for key, n in (("state_low", nf), ("state_high", nf), ("action_low", na), ("action_high", na)):
        v = np.asarray(getattr(env, key), dtype=np.float64)
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            fail("bounds", f"{key} must be {n} finite numbers, got {v!r}")
        bounds[key] = v
    for lo, hi in (("state_low", "state_high"), ("action_low", "action_high")):
        if np.any(bounds[lo] > bounds[hi]):
            fail("bounds", f"{lo} is above {hi} at index {int(np.argmax(bounds[lo] > bounds[hi]))}")
    period = getattr(env, "control_period_s", None)
    if not isinstance(period, (int, float)) or isinstance(period, bool) or not (0 < period < float("inf")):
        fail("control period", f"control_period_s must be a positive number of seconds, got {period!r}")

    X = np.asarray(env.sample_states(n_states, np.random.default_rng(seed)), dtype=np.float64)
    if X.shape != (n_states, nf) or not np.all(np.isfinite(X)):
        fail("sample_states", f"must return ({n_states}, {nf}) finite states, got shape {X.shape}")
    outside = (X < bounds["state_low"] - 1e-9) | (X > bounds["state_high"] + 1e-9)
    if outside.any():
        r, c = np.argwhere(outside)[0]
        fail("sample_states", f"state {r} has {env.feature_names[c]} = {X[r, c]:g} outside "
                              f"[{bounds['state_low'][c]:g}, {bounds['state_high'][c]:g}]")
    if not np.array_equal(X, np.asarray(env.sample_states(n_states, np.random.default_rng(seed)), dtype=np.float64)):
        fail("sample_states", "two calls with generators of the same seed gave different states (use the rng given)")

    policy = np.array([-1.0, 0.0, 1.0])[:, None] * np.ones(na)
    phys = np.asarray(env.scale_action(policy), dtype=np.float64)
    want = np.stack([bounds["action_low"], (bounds["action_low"] + bounds["action_high"]) / 2, bounds["action_high"]])
    if phys.shape != want.shape or not np.allclose(phys, want):
        fail("action scaling", f"scale_action(-1, 0, +1) gave {phys.tolist()}, expected {want.tolist()}")
    back = np.asarray(env.unscale_action(phys), dtype=np.float64)
    if not np.allclose(back, policy, atol=1e-9):
        fail("action scaling", f"unscale_action(scale_action(a)) gave {back.tolist()} for {policy.tolist()}")

    if spec.load_agent is None:
        return
    try:
        agent = spec.load_agent()
    except Exception as exc:  # noqa: BLE001
        fail("load_agent", f"raised {type(exc).__name__}: {exc}")
    if not isinstance(agent, BlackBox):
        fail("load_agent", f"must return an xaiframe.BlackBox, got {type(agent).__name__}")
    if agent.feature_names != tuple(env.feature_names) or agent.output_names != tuple(env.action_names):
        fail("agent names", f"the agent's names {agent.feature_names}/{agent.output_names} are not the "
                            f"environment's {tuple(env.feature_names)}/{tuple(env.action_names)}")
    obs, _ = env.reset(seed=seed)
    states = [X]
    for _ in range(agent_steps):
        a = agent(np.asarray(obs, dtype=np.float64)[None])[0]
        states.append(np.asarray(obs, dtype=np.float64)[None])
        obs, _, terminated, truncated, _ = env.step(env.unscale_action(a).astype(np.float32))
        if terminated or truncated:
            obs, _ = env.reset()
    A = agent(np.concatenate(states))
    tol = 1e-9 * (1 + np.abs(bounds["action_high"] - bounds["action_low"]))
    if np.any(A < bounds["action_low"] - tol) or np.any(A > bounds["action_high"] + tol):
        r, c = np.argwhere((A < bounds["action_low"] - tol) | (A > bounds["action_high"] + tol))[0]
        fail("agent actions", f"the agent's {env.action_names[c]} = {A[r, c]:g} is outside "
                              f"[{bounds['action_low'][c]:g}, {bounds['action_high'][c]:g}] (it must report "
                              f"physical units, clipped to the bounds)")


# --------------------------------------------------------------------------- pytest fixtures
def toy_black_box() -> BlackBox:
    """A small multi-output black box (3 features, 2 outputs, one smooth and one piecewise-linear) for tests."""

    def fn(X: np.ndarray) -> np.ndarray:
        a = np.tanh(X[:, 0] - 0.5 * X[:, 1]) + 0.2 * X[:, 2]
        b = np.where(X[:, 0] > 0, 2.0 * X[:, 1], -X[:, 2]) + 0.5
        return np.column_stack([a, b])

    return BlackBox.from_callable(fn, ("f0", "f1", "f2"), ("out_a", "out_b"), name="xaiframe toy black box")


def toy_domain() -> Any:
    """The :class:`xaiframe.BoxDomain` of :func:`toy_black_box`: features in [-1, 1], outputs in [-2, 3]."""
    return BoxDomain(("f0", "f1", "f2"), ("out_a", "out_b"), np.full(3, -1.0), np.ones(3),
                     np.array([-2.0, -2.0]), np.array([2.0, 3.0]))


try:  # the fixtures exist when pytest does (it is a test dependency, not a runtime one)
    import pytest as _pytest
except ImportError:  # pragma: no cover
    _pytest = None

if _pytest is not None:
    @_pytest.fixture
    def xaiframe_black_box() -> BlackBox:
        """Fixture: :func:`toy_black_box` (add ``pytest_plugins = ["xaiframe.testing"]`` to a conftest.py)."""
        return toy_black_box()

    @_pytest.fixture
    def xaiframe_domain() -> Any:
        """Fixture: :func:`toy_domain`."""
        return toy_domain()

    @_pytest.fixture
    def xaiframe_fit_data(xaiframe_domain: Any) -> FitData:
        """Fixture: ``FitData`` on :func:`toy_domain` with 20 trajectory-like states, ready for ``check_explainer``."""
        states = xaiframe_domain.sample_states(20, np.random.default_rng(1))
        return FitData(domain=xaiframe_domain, trajectory_states=states, env_name="toy")
