"""LIME for regression, one local linear model per output (Paper B §3.2; SPEC §4).

``lime.lime_tabular.LimeTabularExplainer`` in regression mode, with Paper B's
setup: ``num_samples = 5000`` perturbations per explanation and a background
of ``n_background = 2000`` states inside the valid ranges (drawn with
``data.domain.sample_states``), explained once per output.

Attributions: with ``discretize_continuous=True`` (LIME's default and Paper
B's setup: features are binned into quartiles of the background) LIME fits a
ridge model on "is in the same bin as x" indicators, which are all 1 at ``x``;
with ``False`` it fits on standardised features ``z``. In both cases the
attribution of feature ``f`` is ``coef_f · z_f(x)`` (``z = 1`` for the bins),
so ``base_values + attributions.sum(axis=1)`` equals LIME's own local
prediction ``extras["local_prediction"]`` — an additive reading of LIME's
coefficients. LIME is not efficient: that local prediction generally differs
from the black box's output (``prediction``), and ``extras["score"]`` (the
weighted R² of the local fit) says how well the local model fits.

Seeding: LIME draws perturbations from one ``RandomState``. Each explanation
reseeds it from ``(random_state, x)``, so the result depends only on the state
and the parameters, not on how many explanations came before; every output of
one state shares the same perturbations (the black box is evaluated once per
state, not once per output).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from xaiframe.blackbox import BlackBox
from xaiframe.explainer import (Explainer, ExplainerTags, FitData, check_bool_param, check_choice_param,
                                check_int_param, check_number_param, check_seed_param)
from xaiframe.explanation import AttributionExplanation
from xaiframe.limits import MAX_SAMPLES
from xaiframe.seeding import state_seed

__all__ = ["LimeExplainer", "MIN_KERNEL_WIDTH", "MAX_KERNEL_WIDTH"]

_DISCRETIZERS = ("quartile", "decile", "entropy")
#: kernel widths LIME can use: distances are in standardised units (about 1 per feature), so a width outside
#: this range gives every sample the same weight or none at all (weights underflow to zero and the fit fails)
MIN_KERNEL_WIDTH, MAX_KERNEL_WIDTH = 1e-3, 1e6


class _SharedNeighbourhood:
    """The black box as LIME's ``predict_fn`` for one output, evaluating each neighbourhood only once."""

    def __init__(self, black_box: BlackBox) -> None:
        self.black_box = black_box
        self.X: np.ndarray | None = None
        self.Y: np.ndarray | None = None

    def output(self, k: int):
        def predict(X: np.ndarray) -> np.ndarray:
            if self.X is None or self.X.shape != X.shape or not np.array_equal(self.X, X):
                self.X, self.Y = np.array(X, dtype=np.float64), self.black_box(X)
            return self.Y[:, k]

        return predict


class LimeExplainer(Explainer):
    """LIME attributions ``(n_outputs, n_features)``, one regression explanation per output.

    Parameters
    ----------
    num_samples:
        perturbations per explanation (5000 in Paper B).
    n_background:
        states drawn with ``sample_states``: LIME's training data (means, standard deviations, bins).
    use_trajectory_states:
        also add ``data.trajectory_states`` to the background when given (default off, so the
        background is "states inside the valid ranges" as in Paper B and the same for every run).
    kernel_width:
        width of LIME's exponential kernel; ``None`` is LIME's default ``0.75 · sqrt(n_features)``.
    discretize_continuous:
        bin features (LIME's default, used in Paper B) or fit on standardised features.
    discretizer:
        ``"quartile"``, ``"decile"`` or ``"entropy"`` (used when discretizing).
    sample_around_instance:
        draw perturbations around ``x`` rather than around the background mean (only without
        discretization; LIME's default is ``False``).
    random_state:
        ``None`` or a non-negative int; seeds the background and the perturbations.

    ``validate_params()`` checks them before any work: ``num_samples`` and ``n_background`` integers from 2
    to ``xaiframe.limits.MAX_SAMPLES``, ``kernel_width`` None or a number in
    [:data:`MIN_KERNEL_WIDTH`, :data:`MAX_KERNEL_WIDTH`], the flags true/false, ``discretizer`` a known one
    (``"entropy"`` only without discretization: it needs class labels, which regression does not have),
    ``random_state`` None or 0..2**32 - 1.
    """

    name = "lime"
    tags = ExplainerTags(kind="attribution", needs_background=True, deterministic=True,
                         model_agnostic=True, efficiency=False, surrogate=False)

    def __init__(self, num_samples: int = 5000, n_background: int = 2000, use_trajectory_states: bool = False,
                 kernel_width: float | None = None, discretize_continuous: bool = True,
                 discretizer: str = "quartile", sample_around_instance: bool = False,
                 random_state: int | None = None) -> None:
        self.num_samples = num_samples
        self.n_background = n_background
        self.use_trajectory_states = use_trajectory_states
        self.kernel_width = kernel_width
        self.discretize_continuous = discretize_continuous
        self.discretizer = discretizer
        self.sample_around_instance = sample_around_instance
        self.random_state = random_state

    # ------------------------------------------------------------ validation
    def _validate_params(self) -> None:
        check_int_param(self.num_samples, "num_samples", 2, MAX_SAMPLES)
        check_int_param(self.n_background, "n_background", 2, MAX_SAMPLES)
        for pname in ("use_trajectory_states", "discretize_continuous", "sample_around_instance"):
            check_bool_param(getattr(self, pname), pname)
        if self.kernel_width is not None:
            check_number_param(self.kernel_width, "kernel_width", MIN_KERNEL_WIDTH, MAX_KERNEL_WIDTH)
        check_choice_param(self.discretizer, "discretizer", _DISCRETIZERS)
        if self.discretizer == "entropy" and self.discretize_continuous:
            raise ValueError("discretizer 'entropy' needs class labels, which LIME's regression mode does not have; "
                             "use 'quartile' or 'decile' (or discretize_continuous=False)")
        check_seed_param(self.random_state)

    # ---------------------------------------------------------------- fitting
    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        from lime.lime_tabular import LimeTabularExplainer

        rng = np.random.default_rng(self.random_state)
        states = data.sample_background(self.n_background, rng, include_trajectories=self.use_trajectory_states)
        self.background_ = states
        # one RandomState shared by LIME's sampler, discretizer and base; reseeded per explanation
        self._rs = np.random.RandomState(0)
        self.lime_ = LimeTabularExplainer(
            states, mode="regression", feature_names=list(black_box.feature_names),
            kernel_width=None if self.kernel_width is None else float(self.kernel_width),
            discretize_continuous=bool(self.discretize_continuous), discretizer=self.discretizer,
            sample_around_instance=bool(self.sample_around_instance), feature_selection="none",
            random_state=self._rs,
        )
        self._predict = _SharedNeighbourhood(black_box)

    # -------------------------------------------------------------- explaining
    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        if self.random_state is not None:
            self._rs.seed(state_seed(self.random_state, x))
        else:
            self._rs.seed(np.random.SeedSequence().generate_state(1)[0])
        n_out, n_feat = len(self.output_names_), len(self.feature_names_)
        attributions = np.zeros((n_out, n_feat))
        intercepts = np.zeros(n_out)
        scores = np.zeros(n_out)
        local_pred = np.zeros(n_out)
        state = self._rs.get_state()
        for k in range(n_out):
            self._rs.set_state(state)  # the same neighbourhood for every output
            exp = self.lime_.explain_instance(x, self._predict.output(k), num_features=n_feat,
                                              num_samples=int(self.num_samples))
            z = np.asarray(exp.domain_mapper.scaled_row, dtype=np.float64)
            for f, coef in exp.local_exp[1]:
                attributions[k, f] = coef * z[f]
            intercepts[k] = float(exp.intercept[1])
            scores[k] = float(exp.score)
            local_pred[k] = float(np.ravel(exp.local_pred)[0])
        prediction = np.asarray(self._predict.Y[0], dtype=np.float64)  # row 0 of LIME's neighbourhood is x itself
        return AttributionExplanation(
            method=self.name,
            state=x,
            attributions=attributions,
            base_values=intercepts,
            feature_names=self.feature_names_,
            output_names=self.output_names_,
            prediction=prediction,
            extras={"score": scores.tolist(), "local_prediction": local_pred.tolist(),
                    "num_samples": int(self.num_samples)},
        )

    def summary_extras(self) -> dict[str, Any]:
        if not hasattr(self, "lime_"):
            return {}
        return {"num_samples": int(self.num_samples), "n_background": int(len(self.background_)),
                "discretize_continuous": bool(self.discretize_continuous)}
