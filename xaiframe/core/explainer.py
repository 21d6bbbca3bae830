"""The Explainer protocol and its scikit-learn style base class.

An explainer is configured in ``__init__`` (parameters stored untouched),
checked with ``validate_params()`` (no work; ``fit`` calls it first, the CLI
before anything else), fitted with ``fit(black_box, data)`` which returns
``self``, and then explains one state with ``explain(x)`` or many with
``explain_batch(X)``; an explanation with a problem (wrong kind, names or
shapes, NaN) is a ``ValueError`` there, not a record. ``save_fitted(prefix)``
lets a fitted explainer be reloaded without refitting (``None``: it cannot).
Capability tags tell the runner and ``check_explainer`` what to expect of it.
The ``check_*_param`` helpers give ``_validate_params`` the same checks and
messages everywhere.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.environment import StateDomain
from xaiframe.core.explanation import AttributionExplanation, Explanation, explanation_problem
from xaiframe.core.limits import check_count
from xaiframe.core.validation import is_int, short_repr

__all__ = ["ExplainerTags", "FitData", "Explainer", "NotFittedError", "MAX_RANDOM_STATE", "check_int_param",
           "check_number_param", "check_bool_param", "check_choice_param", "check_seed_param", "check_path_param",
           "short_repr"]

#: largest ``random_state`` an explainer accepts: numpy's classic 32-bit seed range
MAX_RANDOM_STATE = 2**32 - 1


class NotFittedError(RuntimeError):
    """Raised when ``explain`` is called before ``fit``."""


@dataclass(frozen=True)
class ExplainerTags:
    """What an explainer is and promises.

    kind: ``"attribution"`` or ``"counterfactual"``.
    needs_background: it needs states from ``data`` (all built-ins do).
    deterministic: same ``random_state`` -> same explanations.
    model_agnostic: it only queries the black box (no gradients, no internals).
    efficiency: attributions sum to ``prediction - base_values`` (SHAP's
    efficiency/local accuracy); ``check_explainer`` verifies it when set.
    surrogate: explanations come from a surrogate model (the LMT).
    trains_model: ``fit`` trains a model for the agent (minutes) unless it loads saved or shipped weights; an
    own agent's default methods leave it out (``compare``/``live`` without ``--explainers``).
    light: an explanation takes microseconds whatever its budget (a tree look-up, a network forward); a live
    worker of it leaves its core to the others, so ``time_budget_s="auto"`` does not count it.
    """

    kind: Literal["attribution", "counterfactual"] = "attribution"
    needs_background: bool = True
    deterministic: bool = True
    model_agnostic: bool = True
    efficiency: bool = False
    surrogate: bool = False
    trains_model: bool = False
    light: bool = False


@dataclass
class FitData:
    """What ``fit`` gets besides the black box.

    ``domain`` gives feature/action names, bounds and ``sample_states`` (an
    environment is one); ``trajectory_states`` are states the agent actually
    visited, which surrogates mix into their training data (Paper D §5.2).
    """

    domain: StateDomain
    trajectory_states: np.ndarray | None = None
    #: the environment's name when known, for messages and defaults
    env_name: str | None = None

    def sample_background(self, n: int, rng: np.random.Generator, include_trajectories: bool = False) -> np.ndarray:
        """``n`` states from ``domain.sample_states``, plus the trajectory states if asked; finite-checked."""
        states = np.asarray(self.domain.sample_states(n, rng), dtype=np.float64)
        if include_trajectories and self.trajectory_states is not None:
            traj = np.asarray(self.trajectory_states, dtype=np.float64).reshape(-1, states.shape[1])
            states = np.concatenate([states, traj])
        if not np.all(np.isfinite(states)):
            raise ValueError("background states contain NaN or inf")
        return states


class Explainer:
    """Base class for explainers; subclasses set ``name``/``tags`` and implement ``_fit``/``_explain``."""

    name: ClassVar[str] = ""
    tags: ClassVar[ExplainerTags] = ExplainerTags()
    #: other explainers whose environment defaults (``EnvSpec.explainer_defaults``) this one shares, in order,
    #: before its own: a method built on another's model (``lmt_shap`` on ``lmt``'s tree and ``shap_kernel``'s
    #: background) then gets the same tree and background on every environment without a section of its own.
    #: Only the parameters this class takes are used.
    shares_defaults_with: ClassVar[tuple[str, ...]] = ()

    # ------------------------------------------------------------ parameters
    @classmethod
    def param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        return [p.name for p in sig.parameters.values() if p.name != "self" and p.kind in kinds]

    def get_params(self) -> dict[str, Any]:
        """The constructor parameters, as stored (scikit-learn convention)."""
        return {k: getattr(self, k) for k in self.param_names()}

    def set_params(self, **params: Any) -> "Explainer":
        valid = set(self.param_names())
        for k, v in params.items():
            if k not in valid:
                raise ValueError(f"{type(self).__name__} has no parameter {k!r}; valid: {sorted(valid)}")
            setattr(self, k, v)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    # --------------------------------------------------------------- fitting
    def fit(self, black_box: BlackBox, data: FitData) -> "Explainer":
        """Validate parameters, fit on ``data`` and return ``self``."""
        if not isinstance(black_box, BlackBox):
            raise TypeError(f"black_box must be an xaiframe BlackBox, got {type(black_box).__name__}")
        if tuple(data.domain.feature_names) != black_box.feature_names:
            raise ValueError(
                f"data features {tuple(data.domain.feature_names)} do not match the black box's {black_box.feature_names}"
            )
        self.validate_params()
        self.black_box_ = black_box
        self.feature_names_ = black_box.feature_names
        self.output_names_ = black_box.output_names
        self._fit(black_box, data)
        return self

    def validate_params(self, domain: StateDomain | None = None) -> None:
        """Check the constructor parameters without fitting anything; ``ValueError`` naming method and parameter.

        Called at the start of ``fit``; the CLI and the runner call it before
        any work, so a typo in ``--set`` fails at once instead of after minutes
        of fitting. With ``domain`` (an environment), parameters that name
        features or outputs are checked against its names too
        (:meth:`_validate_names`: an OFS group naming an unknown feature, a
        target of the wrong length); ``fit`` checks them again against the black
        box. A plugin's ``_validate_params`` that raises ``TypeError`` (e.g.
        comparing a str with a number) is reported as a ``ValueError`` too.
        """
        prefix = f"{self.name or type(self).__name__}: "
        try:
            self._validate_params()
            if domain is not None:
                self._validate_names(tuple(domain.feature_names), tuple(domain.action_names))
        except ValueError as exc:
            msg = str(exc)
            if msg.startswith(prefix):
                raise
            raise ValueError(prefix + msg) from None
        except (TypeError, OverflowError) as exc:
            raise ValueError(f"{prefix}invalid parameter value: {exc}") from None

    def _validate_params(self) -> None:
        """Raise ``ValueError`` naming the bad parameter; called by ``validate_params`` (no fitting here)."""

    def _validate_names(self, feature_names: tuple[str, ...], output_names: tuple[str, ...]) -> None:
        """Raise ``ValueError`` for a parameter naming features/outputs the system does not have (optional hook)."""

    def _fit(self, black_box: BlackBox, data: FitData) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _check_fitted(self) -> None:
        if not hasattr(self, "black_box_"):
            raise NotFittedError(f"{type(self).__name__} is not fitted yet: call fit(black_box, data) first")

    # ------------------------------------------------------------ explaining
    def explain(self, x: Any) -> Explanation:
        """Explain one state of shape ``(n_features,)``; ``ValueError`` if the explainer returns garbage."""
        self._check_fitted()
        arr = validate_states(x, self.feature_names_, what="state")
        if arr.shape[0] != 1:
            raise ValueError(f"explain takes one state, got {arr.shape[0]}; use explain_batch")
        return self._checked(self._explain(arr[0]))

    def explain_batch(self, X: Any) -> list[Explanation]:
        """Explain each row of ``X``; subclasses may override with a vectorised version."""
        self._check_fitted()
        arr = validate_states(X, self.feature_names_)
        return [self._checked(self._explain(row)) for row in arr]

    def _checked(self, expl: Any) -> Any:
        """``expl`` if it is a usable explanation of this explainer's kind, else ``ValueError(f"{name}: {problem}")``.

        The problem is :func:`xaiframe.core.explanation.explanation_problem`'s. On
        the hot path (an attribution of the exact class with this explainer's
        names, shapes and finite numbers, a dict of extras) a quick test
        passes it without that function's JSON probe of the extras, which
        costs several times an LMT explanation; everything else gets the full
        check.
        """
        if not self._quick_ok(expl):
            problem = explanation_problem(expl, self.tags.kind, self.feature_names_, self.output_names_)
            if problem is not None:
                raise ValueError(f"{self.name}: {problem}")
        return expl

    def _quick_ok(self, expl: Any) -> bool:
        """A cheap sufficient test for "no problem" (a few µs); ``False`` only means "check fully"."""
        if type(expl) is not AttributionExplanation or self.tags.kind != "attribution":
            return False
        fn, on = self.feature_names_, self.output_names_
        if not ((expl.feature_names is fn or expl.feature_names == fn)
                and (expl.output_names is on or expl.output_names == on)):
            return False
        a, b, p = expl.attributions, expl.base_values, expl.prediction
        n_o = len(on)
        if a.shape != (n_o, len(fn)) or b.shape != (n_o,):
            return False
        if p is not None and p.shape != (n_o,):
            return False
        # a finite sum means every term is finite (NaN and inf propagate); an overflowing sum goes the slow way.
        # Small arrays are summed as Python floats: several times cheaper than NumPy reductions at this size.
        if a.size <= 64:
            total = sum(map(sum, a.tolist())) + sum(b.tolist()) + (0.0 if p is None else sum(p.tolist()))
        else:
            total = float(_add_reduce(a, None)) + float(_add_reduce(b, None)) + (
                0.0 if p is None else float(_add_reduce(p, None)))
        return total - total == 0.0 and type(expl.extras) is dict

    def _explain(self, x: np.ndarray) -> Explanation:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------- saving
    def save_fitted(self, path_prefix: Path | str) -> dict[str, Any] | None:
        """Save the fitted state next to ``path_prefix``; return constructor parameters that reload it, or ``None``.

        Contract: called on a fitted explainer (``NotFittedError`` otherwise,
        for explainers that save). It writes files whose names start with
        ``path_prefix`` (e.g. ``f"{path_prefix}.tree.json"``, parent folders
        created) and returns a JSON-serialisable dict of constructor
        parameters; ``type(self)(**{**self.get_params(), **returned})``
        fitted on the same black box and domain (trajectory states not
        needed) explains every state as this explainer does, without the
        original fitting work. Paths in it are absolute or as given; the
        runner stores them relative to the run folder (``reload_params`` in
        ``run.json``). ``None`` (this default) means "cannot be saved; refit".
        """
        return None

    # ----------------------------------------------------------- reporting
    def summary_extras(self) -> dict[str, Any]:
        """Extra entries for this method in ``summary.json`` (e.g. the LMT's fidelity)."""
        return {}


_add_reduce = np.add.reduce


# ------------------------------------------------------------------ parameter checks for ``_validate_params``
# Each raises ``ValueError`` naming the parameter; ``validate_params`` puts the method's name in front.
# Values arrive from JSON (``--set``) as int, float (also nan/inf), str, list, dict, bool or None.

def check_int_param(value: Any, name: str, low: int, high: int) -> int:
    """An integer (not a bool) in ``[low, high]`` (the same check and message as the CLI's counts)."""
    return check_count(value, name, low, high)


def check_number_param(value: Any, name: str, low: float = -np.inf, high: float = np.inf, *,
                       low_open: bool = False, high_open: bool = False) -> float:
    """A finite real number (int or float, not a bool) in the interval; ``low_open``/``high_open`` exclude an end."""
    v = float("nan")
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
        try:
            v = float(value)
        except OverflowError:
            v = float("nan")
    inside = np.isfinite(v) and (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not inside:
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise ValueError(f"{name} must be a finite number in {lo}{low:g}, {high:g}{hi}, got {short_repr(value)}")
    return v


def check_bool_param(value: Any, name: str) -> bool:
    """``True`` or ``False`` (NumPy bools too; not 0/1, not strings)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false, got {short_repr(value)}")
    return bool(value)


def check_choice_param(value: Any, name: str, choices: tuple[str, ...]) -> str:
    """One of the strings ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {short_repr(value)}")
    return value


def check_seed_param(value: Any, name: str = "random_state") -> None:
    """``None`` or an integer seed in ``[0, MAX_RANDOM_STATE]``."""
    if value is not None and (not is_int(value) or not 0 <= value <= MAX_RANDOM_STATE):
        raise ValueError(f"{name} must be None or an integer from 0 to {MAX_RANDOM_STATE:,}, got {short_repr(value)}")


def check_path_param(value: Any, name: str, must_exist: bool = True) -> None:
    """``None`` or a non-empty path (str or ``os.PathLike``); with ``must_exist``, an existing file."""
    if value is None:
        return
    if isinstance(value, str):
        ok = bool(value.strip()) and "\x00" not in value
    else:
        ok = isinstance(value, Path)
    if not ok:
        raise ValueError(f"{name} must be None or a file path, got {short_repr(value)}")
    if must_exist:
        try:
            is_file = Path(value).is_file()
        except (OSError, ValueError):
            is_file = False
        if not is_file:
            raise ValueError(f"{name}: {short_repr(str(value))} is not an existing file")
