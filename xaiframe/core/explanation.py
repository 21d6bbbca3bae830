"""Explanation records: what an explainer returns for one state.

Two kinds, matching the thesis: feature attributions (Kernel SHAP, LIME, the
LMT) and counterfactuals (Paper E). Both are plain dataclasses of NumPy
arrays plus a free-form ``extras`` dict for method-specific detail (the LMT's
leaf id and decision path, LIME's local fit score, ...).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["AttributionExplanation", "Counterfactual", "CounterfactualExplanation", "Explanation", "explanation_problem"]


@dataclass
class AttributionExplanation:
    """Per-output feature attributions for one state.

    ``attributions[o, f]`` is feature ``f``'s contribution to output ``o``;
    ``base_values[o]`` is the reference the attributions are relative to
    (``E[f]`` for SHAP, the local intercept for LIME, the leaf's constant for
    the LMT). ``prediction`` is the black box's (or surrogate's, see
    ``extras``) output at ``state``.
    """

    method: str
    state: np.ndarray
    attributions: np.ndarray
    base_values: np.ndarray
    feature_names: tuple[str, ...]
    output_names: tuple[str, ...]
    prediction: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    kind: str = "attribution"

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state, dtype=np.float64)
        self.attributions = np.asarray(self.attributions, dtype=np.float64)
        self.base_values = np.asarray(self.base_values, dtype=np.float64)
        self.feature_names = tuple(self.feature_names)
        self.output_names = tuple(self.output_names)
        expected = (len(self.output_names), len(self.feature_names))
        if self.attributions.shape != expected:
            raise ValueError(f"attributions must have shape {expected}, got {self.attributions.shape}")
        if self.base_values.shape != (expected[0],):
            raise ValueError(f"base_values must have shape {(expected[0],)}, got {self.base_values.shape}")
        if self.prediction is not None:
            self.prediction = np.asarray(self.prediction, dtype=np.float64)

    def normalized(self) -> np.ndarray:
        """Attributions divided by their L1 norm per output (Paper A eq. 8 form); zero rows stay zero."""
        norm = np.abs(self.attributions).sum(axis=1, keepdims=True)
        return np.divide(self.attributions, norm, out=np.zeros_like(self.attributions), where=norm > 0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "kind": self.kind,
            "state": self.state.tolist(),
            "feature_names": list(self.feature_names),
            "output_names": list(self.output_names),
            "attributions": self.attributions.tolist(),
            "base_values": self.base_values.tolist(),
            "prediction": None if self.prediction is None else self.prediction.tolist(),
            "extras": jsonable(self.extras),
        }


@dataclass
class Counterfactual:
    """One counterfactual: a nearby state and the black box's own action there.

    ``valid`` means the black box confirmed it: its action at ``cf_state``
    differs from the factual action by at least the explainer's threshold.
    ``surrogate_action`` is what the surrogate (LMT) predicted, kept for
    diagnostics; ``cf_action`` is always the black box's.
    """

    cf_state: np.ndarray
    cf_action: np.ndarray
    delta_state: np.ndarray
    delta_action: np.ndarray
    valid: bool
    feasible: bool = True
    surrogate_action: np.ndarray | None = None
    leaf: int | None = None
    cost: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {
            "cf_state": np.asarray(self.cf_state).tolist(),
            "cf_action": np.asarray(self.cf_action).tolist(),
            "delta_state": np.asarray(self.delta_state).tolist(),
            "delta_action": np.asarray(self.delta_action).tolist(),
            "valid": bool(self.valid),
            "feasible": bool(self.feasible),
            "surrogate_action": None if self.surrogate_action is None else np.asarray(self.surrogate_action).tolist(),
            "leaf": self.leaf,
            "cost": float(self.cost),
        }


@dataclass
class CounterfactualExplanation:
    """Counterfactuals for one state, best first; ``found`` is False (with ``message``) when none was valid."""

    method: str
    state: np.ndarray
    action: np.ndarray
    counterfactuals: list[Counterfactual]
    feature_names: tuple[str, ...]
    output_names: tuple[str, ...]
    found: bool
    message: str = ""
    extras: dict[str, Any] = field(default_factory=dict)
    kind: str = "counterfactual"

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state, dtype=np.float64)
        self.action = np.asarray(self.action, dtype=np.float64)
        self.feature_names = tuple(self.feature_names)
        self.output_names = tuple(self.output_names)

    @property
    def best(self) -> Counterfactual | None:
        return self.counterfactuals[0] if self.counterfactuals else None

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "kind": self.kind,
            "state": self.state.tolist(),
            "action": self.action.tolist(),
            "feature_names": list(self.feature_names),
            "output_names": list(self.output_names),
            "found": bool(self.found),
            "message": self.message,
            "counterfactuals": [c.as_dict() for c in self.counterfactuals],
            "extras": jsonable(self.extras),
        }


Explanation = AttributionExplanation | CounterfactualExplanation


def jsonable(obj: Any) -> Any:
    """Convert NumPy scalars/arrays inside nested containers to plain Python."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def explanation_problem(expl: Any, kind: str, feature_names: tuple[str, ...] | list[str],
                        output_names: tuple[str, ...] | list[str]) -> str | None:
    """Why ``expl`` is not a usable explanation of ``kind`` for these names, or ``None`` when it is.

    The runner records a step whose explanation has a problem as an error
    (``ok = 0``) instead of writing garbage: ``None`` or a dict instead of an
    explanation, the other kind, other feature/output names, wrong shapes,
    non-finite attributions, or extras that JSON cannot hold.
    """
    import json

    want = AttributionExplanation if kind == "attribution" else CounterfactualExplanation
    if not isinstance(expl, want):
        return f"returned {type(expl).__name__}, expected {want.__name__}"
    if tuple(expl.feature_names) != tuple(feature_names):
        return f"explanation features {tuple(expl.feature_names)} are not the black box's {tuple(feature_names)}"
    if tuple(expl.output_names) != tuple(output_names):
        return f"explanation outputs {tuple(expl.output_names)} are not the black box's {tuple(output_names)}"
    n_f, n_o = len(feature_names), len(output_names)
    if isinstance(expl, AttributionExplanation):
        if expl.attributions.shape != (n_o, n_f) or expl.base_values.shape != (n_o,):
            return f"attributions/base values have shapes {expl.attributions.shape}/{expl.base_values.shape}"
        if not (np.all(np.isfinite(expl.attributions)) and np.all(np.isfinite(expl.base_values))):
            return "returned non-finite attributions or base values (NaN or inf)"
        if expl.prediction is not None and (expl.prediction.shape != (n_o,) or not np.all(np.isfinite(expl.prediction))):
            return f"prediction has shape {expl.prediction.shape} or non-finite values"
    else:
        if expl.action.shape != (n_o,):
            return f"action has shape {expl.action.shape}, expected {(n_o,)}"
        for i, c in enumerate(expl.counterfactuals):
            if not isinstance(c, Counterfactual):
                return f"counterfactual {i} is a {type(c).__name__}, not a Counterfactual"
            if np.shape(c.cf_state) != (n_f,) or np.shape(c.cf_action) != (n_o,):
                return f"counterfactual {i} has state/action shapes {np.shape(c.cf_state)}/{np.shape(c.cf_action)}"
            if not (np.all(np.isfinite(np.asarray(c.cf_state, dtype=np.float64)))
                    and np.all(np.isfinite(np.asarray(c.cf_action, dtype=np.float64)))):
                return f"counterfactual {i} has non-finite values"
    if not isinstance(expl.extras, dict):
        return f"extras is a {type(expl.extras).__name__}, not a dict"
    try:
        json.dumps(jsonable(expl.extras), allow_nan=True)
    except (TypeError, ValueError) as exc:
        return f"extras cannot be written as JSON: {exc}"
    return None
