"""The Explainer protocol and its scikit-learn style base class.

An explainer is configured in ``__init__`` (parameters stored untouched),
fitted with ``fit(black_box, data)`` which returns ``self``, and then explains
one state with ``explain(x)`` or many with ``explain_batch(X)``. Capability
tags tell the runner and ``check_explainer`` what to expect of it.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from .blackbox import BlackBox, validate_states
from .environment import StateDomain
from .explanation import Explanation

__all__ = ["ExplainerTags", "FitData", "Explainer", "NotFittedError"]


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
    """

    kind: Literal["attribution", "counterfactual"] = "attribution"
    needs_background: bool = True
    deterministic: bool = True
    model_agnostic: bool = True
    efficiency: bool = False
    surrogate: bool = False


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

    # ------------------------------------------------------------ parameters
    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        return [p.name for p in sig.parameters.values() if p.name != "self" and p.kind in kinds]

    def get_params(self) -> dict[str, Any]:
        """The constructor parameters, as stored (scikit-learn convention)."""
        return {k: getattr(self, k) for k in self._param_names()}

    def set_params(self, **params: Any) -> "Explainer":
        valid = set(self._param_names())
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
        self._validate_params()
        self.black_box_ = black_box
        self.feature_names_ = black_box.feature_names
        self.output_names_ = black_box.output_names
        self._fit(black_box, data)
        return self

    def _validate_params(self) -> None:
        """Raise ``ValueError`` naming the bad parameter; called at the start of ``fit``."""

    def _fit(self, black_box: BlackBox, data: FitData) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _check_fitted(self) -> None:
        if not hasattr(self, "black_box_"):
            raise NotFittedError(f"{type(self).__name__} is not fitted yet: call fit(black_box, data) first")

    # ------------------------------------------------------------ explaining
    def explain(self, x: Any) -> Explanation:
        """Explain one state of shape ``(n_features,)``."""
        self._check_fitted()
        arr = validate_states(x, self.feature_names_, what="state")
        if arr.shape[0] != 1:
            raise ValueError(f"explain takes one state, got {arr.shape[0]}; use explain_batch")
        return self._explain(arr[0])

    def explain_batch(self, X: Any) -> list[Explanation]:
        """Explain each row of ``X``; subclasses may override with a vectorised version."""
        self._check_fitted()
        arr = validate_states(X, self.feature_names_)
        return [self._explain(row) for row in arr]

    def _explain(self, x: np.ndarray) -> Explanation:  # pragma: no cover - abstract
        raise NotImplementedError

    # ----------------------------------------------------------- reporting
    def summary_extras(self) -> dict[str, Any]:
        """Extra entries for this method in ``summary.json`` (e.g. the LMT's fidelity)."""
        return {}
