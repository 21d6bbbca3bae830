"""Occlusion attributions: how much the action changes when one feature is replaced by its background mean."""
from __future__ import annotations

import numpy as np

from xaiframe import AttributionExplanation, BlackBox, Explainer, ExplainerTags, FitData


class OcclusionExplainer(Explainer):
    """``phi[o, f] = b(x)[o] - b(x with x_f := mean_f)[o]``; the base value is ``b(mean)``."""

    name = "occlusion"
    tags = ExplainerTags(kind="attribution", needs_background=True, deterministic=True, model_agnostic=True)

    def __init__(self, n_background: int = 500, random_state: int | None = 0) -> None:
        self.n_background = n_background
        self.random_state = random_state

    def _validate_params(self) -> None:
        if not isinstance(self.n_background, int) or self.n_background < 1:
            raise ValueError(f"n_background must be a positive integer, got {self.n_background!r}")

    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        rng = np.random.default_rng(self.random_state)
        self.reference_ = data.domain.sample_states(self.n_background, rng).mean(axis=0)
        self.base_values_ = black_box(self.reference_)[0]

    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        occluded = np.repeat(x[None, :], len(x) + 1, axis=0)
        idx = np.arange(len(x))
        occluded[idx + 1, idx] = self.reference_
        out = self.black_box_(occluded)
        return AttributionExplanation(self.name, x, (out[0][None, :] - out[1:]).T, self.base_values_,
                                      self.feature_names_, self.output_names_, prediction=out[0])


__all__ = ["OcclusionExplainer"]
