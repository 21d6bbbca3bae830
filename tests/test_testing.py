"""check_explainer accepts a compliant explainer and names each broken convention."""
import numpy as np
import pytest
from toy import ExactLinearExplainer

from xaiframe import AttributionExplanation, ExplainerTags
from xaiframe.testing import ComplianceError, check_explainer


def test_compliant_explainer_passes(toy_bb, toy_data):
    check_explainer(ExactLinearExplainer(n_background=20), toy_bb, toy_data)


class ChangesParams(ExactLinearExplainer):
    def __init__(self, n_background=20, random_state=0):
        self.n_background = int(n_background) * 2
        self.random_state = random_state


class NoNotFitted(ExactLinearExplainer):
    def explain(self, x):
        return None


class WrongShape(ExactLinearExplainer):
    def _explain(self, x):
        e = super()._explain(x)
        return AttributionExplanation(self.name, x, e.attributions[:, :1], e.base_values, ("p",), e.output_names)


class FalseEfficiency(ExactLinearExplainer):
    tags = ExplainerTags(kind="attribution", efficiency=True)


class Random(ExactLinearExplainer):
    def _explain(self, x):
        e = super()._explain(x)
        e.attributions = e.attributions + np.random.default_rng().normal(size=e.attributions.shape)
        return e


class FitReturnsNone(ExactLinearExplainer):
    def fit(self, black_box, data):
        super().fit(black_box, data)
        return None


@pytest.mark.parametrize("cls,check", [
    (ChangesParams, "parameter storage"),
    (NoNotFitted, "not-fitted error"),
    (WrongShape, "attribution shape"),
    (FalseEfficiency, "efficiency"),
    (Random, "determinism"),
    (FitReturnsNone, "fit returns self"),
])
def test_broken_conventions_are_named(cls, check, toy_bb, toy_data):
    with pytest.raises(ComplianceError, match=check):
        check_explainer(cls(n_background=20), toy_bb, toy_data)
