"""``LMTShapExplainer``: exact interventional SHAP values of the linear model tree (plugin name ``lmt_shap``).

The tree is got exactly as ``lmt`` gets it (this class *is* an :class:`~xaiframe_lmt.LMTExplainer` with the
same parameters and defaults: ``tree_path``, the shipped tree, or a fit; the same fidelity table, trust
monitoring through ``tags.surrogate`` and ``surrogate_black_box``). What changes is the attribution: instead
of the leaf decomposition (Paper A eq. 8), the Shapley values of the tree's (clipped) prediction for the
interventional game ``v(S) = E_b[f(x_S, b_~S)]`` over the weighted k-means background Kernel SHAP uses
(:func:`xaiframe_shap.background.kmeans_background` of ``n_background_states`` states drawn with the same
seed, ``n_background`` centres), computed exactly from the tree structure
(:mod:`xaiframe_lmt_shap.kernels`). So ``lmt_shap`` answers SHAP's question about the tree, against the
same background ``shap_kernel`` answers it about the agent with.

Efficiency holds: ``sum_f phi[o, f] = prediction[o] - base_values[o]``, with ``base_values`` the weighted
background mean of the tree's prediction and ``prediction`` the tree's clipped prediction at the state.
``extras["exact"]`` is false only when a clipped output needed more than ``max_enumerated`` free features
enumerated for some background point (``extras["inexact_points"]`` counts them); those points' games are
then the unclipped closed form rescaled to their clipped total (efficiency still holds).
"""
from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.budget import Deadline, budget_extras, resolve_budget, within_budget
from xaiframe.core.explainer import (ExplainerTags, FitData, check_bool_param, check_int_param, check_path_param,
                                     short_repr)
from xaiframe.core.explanation import AttributionExplanation
from xaiframe.core.jit import warm_kernels
from xaiframe_lmt import LMTExplainer
from xaiframe_lmt.attributions import FeatureGroups
from xaiframe_shap.background import Background, kmeans_background
from xaiframe_shap.explainer import check_background_params

from .model import COUNT_NAMES, MAX_ENUMERATED, TreeShapModel

__all__ = ["BACKGROUND_FORMAT", "LMTShapExplainer"]

#: ``format`` of a saved background (``.npz`` with ``data``, ``weights`` and this tag)
BACKGROUND_FORMAT = "xaiframe-lmt-shap-background-v1"


class LMTShapExplainer(LMTExplainer):
    """Exact interventional SHAP of the LMT surrogate; every ``lmt`` parameter, plus:

    ``n_background`` / ``n_background_states`` / ``use_trajectory_states``: the k-means background, as
    ``shap_kernel`` takes them (same checks, same defaults, same seed ``random_state``), so both explain
    against the identical weighted background; ``background_path``: a saved background (``.npz``, see
    ``save_fitted``) instead of k-means; ``interactions``: also the pairwise SHAP interaction values
    (``extras["interactions"]``, ``(outputs, features, features)``, symmetric, rows summing to the
    attributions; several times slower); ``max_enumerated``: most free features of one background point whose
    clipped game is enumerated exactly (0..``MAX_ENUMERATED``).
    """

    name: ClassVar[str] = "lmt_shap"
    tags: ClassVar[ExplainerTags] = ExplainerTags(kind="attribution", surrogate=True, model_agnostic=True,
                                                   deterministic=True, efficiency=True)
    #: an environment's tree (``lmt``: the shipped tree where it has one) and background (``shap_kernel``)
    shares_defaults_with: ClassVar[tuple[str, ...]] = ("lmt", "shap_kernel")

    def __init__(self, n_background: int = 100, n_background_states: int = 2000, use_trajectory_states: bool = False,
                 background_path: str | None = None, interactions: bool = False, max_enumerated: int = 12,
                 **lmt_params: Any) -> None:
        super().__init__(**lmt_params)
        self.n_background = n_background
        self.n_background_states = n_background_states
        self.use_trajectory_states = use_trajectory_states
        self.background_path = background_path
        self.interactions = interactions
        self.max_enumerated = max_enumerated

    # ------------------------------------------------------------ params
    def _validate_params(self) -> None:
        super()._validate_params()
        check_background_params(self.n_background, self.n_background_states, self.use_trajectory_states)
        check_path_param(self.background_path, "background_path")
        check_bool_param(self.interactions, "interactions")
        check_int_param(self.max_enumerated, "max_enumerated", 0, MAX_ENUMERATED)

    # ---------------------------------------------------------------- fit
    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        super()._fit(black_box, data)  # the tree, exactly as lmt gets it
        if self.background_path is not None:
            self.background_ = _load_background(self.background_path, black_box.n_features)
            self.background_source_ = "loaded"
        else:  # shap_kernel's background: the same states (same seed, same stream) and the same k-means
            rng = np.random.default_rng(self.random_state)
            states = data.sample_background(int(self.n_background_states), rng,
                                            include_trajectories=bool(self.use_trajectory_states))
            self.background_ = kmeans_background(states, int(self.n_background))
            self.background_source_ = "kmeans"
        tree = self.tree_model_
        self.shap_model_ = TreeShapModel(tree.trees_, self.background_.data, self.background_.weights,
                                         bounds=tree.bounds(), max_enumerated=int(self.max_enumerated))
        self.expected_value_ = self.shap_model_.base_values
        self._shap_groups = FeatureGroups(self.feature_groups, tree.feature_names_) if self.feature_groups else None
        # compile (or load) the kernel now, not in the first recorded explanation
        warm_kernels(lambda w: self.shap_model_.explain(w, interactions=bool(self.interactions)),
                     np.asarray(self.background_.data[:1]))

    # ----------------------------------------------------------- explain
    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        budget = resolve_budget(self.time_budget_s, self.control_period_s_)
        deadline = Deadline(budget)
        expl = self._records(x[None], self.shap_model_.explain(x[None], interactions=bool(self.interactions)))[0]
        if budget is not None:
            elapsed = deadline.elapsed()
            expl.extras.update(budget_extras(budget, elapsed, within_budget(budget, elapsed),
                                             {"in_budget": bool(elapsed <= budget), "exact": expl.extras["exact"]}))
        return expl

    def _records(self, X: np.ndarray, a: dict[str, np.ndarray]) -> list[AttributionExplanation]:
        counts = a["counts"].tolist()
        out = []
        for i in range(len(X)):
            c = dict(zip(COUNT_NAMES, counts[i]))
            extras: dict[str, Any] = {"exact": c["inexact_points"] == 0, **c, "prediction_source": "lmt",
                                      "n_background": len(self.background_.data)}
            if "interactions" in a:
                extras["interactions"] = a["interactions"][i]
            if self._shap_groups is not None:
                extras["groups"] = {"names": list(self._shap_groups.names),
                                    "attributions": self._shap_groups.apply(a["attributions"][i])}
            out.append(AttributionExplanation(self.name, X[i], a["attributions"][i], a["base_values"][i],
                                              self.feature_names_, self.output_names_, prediction=a["prediction"][i],
                                              extras=extras))
        return out

    def explain_arrays(self, X: Any) -> dict[str, np.ndarray]:
        """Vectorised explanation of many states: ``attributions``, ``base_values``, ``prediction``, ``counts``
        (and ``interactions`` when on)."""
        self._check_fitted()
        arr = validate_states(X, self.feature_names_)
        return self.shap_model_.explain(arr, interactions=bool(self.interactions))

    def explain_batch(self, X: Any) -> list[AttributionExplanation]:
        """Explain each row of ``X``: one compiled pass over all rows, then one record per state."""
        self._check_fitted()
        arr = validate_states(X, self.feature_names_)
        budget = resolve_budget(self.time_budget_s, self.control_period_s_)
        deadline = Deadline(budget)
        out = [self._checked(e) for e in self._records(arr, self.shap_model_.explain(arr, bool(self.interactions)))]
        if budget is not None and out:
            each = deadline.elapsed() / len(out)  # the vectorised work shared evenly
            met = within_budget(budget, each)
            for e in out:
                e.extras.update(budget_extras(budget, each, met, {"in_budget": bool(each <= budget),
                                                                  "exact": e.extras["exact"]}))
        return out

    # ------------------------------------------------------------- saving
    def save_fitted(self, path_prefix: Path | str) -> dict[str, Any]:
        """The tree (as ``lmt`` saves it) and the background (``f"{path_prefix}.background.npz"``)."""
        out = super().save_fitted(path_prefix)
        path = Path(f"{path_prefix}.background.npz")
        np.savez(path, data=self.background_.data, weights=self.background_.weights,
                 format=np.array(BACKGROUND_FORMAT))
        out["background_path"] = str(path)
        return out

    # ---------------------------------------------------------- reporting
    def summary_extras(self) -> dict[str, Any]:
        info = super().summary_extras()
        info["shap"] = {"n_background": len(self.background_.data), "background": self.background_source_,
                        "expected_value": self.expected_value_.tolist(), "leaves": int(self.shap_model_.n_leaves),
                        "background_groups": int(self.shap_model_.n_groups)}
        return info

    @staticmethod
    def format_explanation(expl: AttributionExplanation, env: Any = None) -> str:
        """Developer view: state, per output the prediction against the base value and the Shapley values."""
        lines = ["state: " + ", ".join(f"{f}={v:.4g}" for f, v in zip(expl.feature_names, expl.state))]
        for o, name in enumerate(expl.output_names):
            lines.append(f"{name}: tree {expl.prediction[o]:.4g} = E[tree] {expl.base_values[o]:.4g} + "
                         + ", ".join(f"{f} {v:+.3f}" for f, v in zip(expl.feature_names, expl.attributions[o])))
        if not expl.extras.get("exact", True):
            lines.append(f"not exact: {expl.extras.get('inexact_points')} background points had too many free "
                         "features to enumerate their clipped game")
        return "\n".join(lines)


# the constructor's signature: this class's parameters, then every lmt parameter (so get_params, --set and the
# runner see them all, and a parameter lmt gains is one of lmt_shap's too)
_OWN = [p for n, p in inspect.signature(LMTShapExplainer.__init__).parameters.items() if n != "lmt_params"]
_LMT = [p for n, p in inspect.signature(LMTExplainer.__init__).parameters.items() if n != "self"]
LMTShapExplainer.__init__.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
    _OWN + [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in _LMT])


def _load_background(path: Any, n_features: int) -> Background:
    """A background saved by ``save_fitted``: finite ``(K, n_features)`` data and ``K`` positive weights."""
    try:
        with np.load(path, allow_pickle=False) as z:
            fmt = str(z["format"]) if "format" in z else ""
            data = np.asarray(z["data"], dtype=np.float64)
            weights = np.asarray(z["weights"], dtype=np.float64)
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"background_path {short_repr(str(path))}: not a saved lmt_shap background ({exc})") from None
    if fmt != BACKGROUND_FORMAT:
        raise ValueError(f"background_path {short_repr(str(path))}: format {fmt!r}, expected {BACKGROUND_FORMAT!r}")
    if data.ndim != 2 or data.shape[1] != n_features or data.shape[0] == 0 or weights.shape != (data.shape[0],):
        raise ValueError(f"background_path {short_repr(str(path))}: data {data.shape} / weights {weights.shape} do not "
                         f"fit {n_features} features")
    if not (np.isfinite(data).all() and np.isfinite(weights).all() and (weights > 0).all()):
        raise ValueError(f"background_path {short_repr(str(path))}: non-finite data or non-positive weights")
    return Background(data, weights)
