"""check_explainer accepts a compliant explainer and names each broken convention; the base class's checks."""
import json

import numpy as np
import pytest
from toy import ExactLinearExplainer

from xaiframe import AttributionExplanation, Explainer, ExplainerTags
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


class RejectsDefaults(ExactLinearExplainer):
    def _validate_params(self):
        raise ValueError("n_background: always wrong")


class ValidateFits(ExactLinearExplainer):
    def validate_params(self):
        self.reference_ = 0.0


class ValidateReturns(ExactLinearExplainer):
    def validate_params(self):
        return True


class SavesNonJson(ExactLinearExplainer):
    def save_fitted(self, path_prefix):
        return {"n_background": np.int64(3) * 1j}


class SavesUnknownParam(ExactLinearExplainer):
    def save_fitted(self, path_prefix):
        return {"reference_path": str(path_prefix)}


class ReloadDiffers(ExactLinearExplainer):
    def save_fitted(self, path_prefix):
        return {"random_state": 12345}


class FitReturnsNone(ExactLinearExplainer):
    def fit(self, black_box, data):
        super().fit(black_box, data)
        return None


@pytest.mark.parametrize("cls,check", [
    (ChangesParams, "parameter storage"),
    (NoNotFitted, "not-fitted error"),
    (WrongShape, "explain on valid states"),
    (FalseEfficiency, "efficiency"),
    (Random, "determinism"),
    (FitReturnsNone, "fit returns self"),
    ("RejectsDefaults", "validate_params"),
    ("ValidateFits", "validate_params"),
    ("ValidateReturns", "validate_params"),
    ("SavesNonJson", "save_fitted"),
    ("SavesUnknownParam", "save_fitted"),
    ("ReloadDiffers", "save_fitted"),
])
def test_broken_conventions_are_named(cls, check, toy_bb, toy_data):
    if isinstance(cls, str):
        cls = globals()[cls]
    with pytest.raises(ComplianceError, match=check):
        check_explainer(cls(n_background=20), toy_bb, toy_data)


class SavesReference(ExactLinearExplainer):
    """Saves its reference point as JSON and reloads it (a compliant ``save_fitted``)."""

    def __init__(self, n_background=20, random_state=0, reference_path=None):
        super().__init__(n_background, random_state)
        self.reference_path = reference_path

    def _fit(self, black_box, data):
        if self.reference_path is None:
            super()._fit(black_box, data)
        else:
            with open(self.reference_path) as f:
                self.reference_ = np.array(json.load(f))

    def save_fitted(self, path_prefix):
        path = path_prefix.with_name(path_prefix.name + ".ref.json")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.reference_.tolist()))
        return {"reference_path": str(path)}


def test_a_compliant_save_fitted_passes(toy_bb, toy_data):
    check_explainer(SavesReference(), toy_bb, toy_data)


# ------------------------------------------------------------ the base class's own checks

class ReturnsNaN(ExactLinearExplainer):
    name = "toy_nan"

    def _explain(self, x):
        e = super()._explain(x)
        e.attributions = e.attributions * np.nan
        return e


class ReturnsOtherKind(ExactLinearExplainer):
    name = "toy_dict"

    def _explain(self, x):
        return {"attributions": [0.0, 0.0]}


class ReturnsUnwritableExtras(ExactLinearExplainer):
    name = "toy_extras"

    def _explain(self, x):
        e = super()._explain(x)
        e.extras = [("f", 1.0)]
        return e


class HugeButFinite(ExactLinearExplainer):
    name = "toy_huge"

    def _explain(self, x):
        e = super()._explain(x)
        e.attributions = np.full_like(e.attributions, 1e308)  # the sum overflows: the quick test must not fail it
        return e


@pytest.mark.parametrize("cls,problem", [(ReturnsNaN, "returned non-finite attributions"),
                                         (ReturnsOtherKind, "returned dict, expected AttributionExplanation"),
                                         (ReturnsUnwritableExtras, "extras is a list, not a dict")])
def test_explain_and_explain_batch_reject_garbage(cls, problem, toy_bb, toy_data):
    e = cls(n_background=20).fit(toy_bb, toy_data)
    with pytest.raises(ValueError, match=f"^{cls.name}: {problem}"):
        e.explain(np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match=f"^{cls.name}: {problem}"):
        e.explain_batch(np.array([[0.1, 0.2], [0.3, 0.4]]))


def test_huge_finite_attributions_pass(toy_bb, toy_data):
    e = HugeButFinite(n_background=20).fit(toy_bb, toy_data)
    assert np.all(e.explain(np.array([0.1, 0.2])).attributions == 1e308)


class TypeErrorValidation(ExactLinearExplainer):
    name = "toy_typeerror"  # the toy's own check compares with <: a str raises TypeError


def test_validate_params_names_the_method_and_turns_type_errors_into_value_errors():
    with pytest.raises(ValueError, match=r"^toy_exact: n_background must be >= 1"):
        ExactLinearExplainer(n_background=0).validate_params()
    with pytest.raises(ValueError, match=r"^toy_typeerror: invalid parameter value"):
        TypeErrorValidation(n_background="abc").validate_params()
    assert ExactLinearExplainer().validate_params() is None


def test_save_fitted_default_is_none(toy_bb, toy_data, tmp_path):
    assert Explainer.save_fitted(ExactLinearExplainer().fit(toy_bb, toy_data), tmp_path / "x") is None


class ClampsDefault(ExactLinearExplainer):
    """Clamps in ``__init__``: passes with a small value given, so only the default-construction check sees it."""

    def __init__(self, n_background=200, random_state=0):
        self.n_background = min(n_background, 100)
        self.random_state = random_state


class SeedToGenerator(ExactLinearExplainer):
    def __init__(self, n_background=20, random_state=0):
        self.n_background = n_background
        self.random_state = np.random.default_rng(random_state)

    def _fit(self, black_box, data):
        self.reference_ = data.domain.sample_states(self.n_background, self.random_state).mean(axis=0)


class FailsOnNinthCall(ExactLinearExplainer):
    def _fit(self, black_box, data):
        super()._fit(black_box, data)
        self.calls_ = 0

    def _explain(self, x):
        self.calls_ += 1
        if self.calls_ == 9:  # after the 3 single and 3 batch explanations
            raise RuntimeError("a buffer ran out on the ninth call")
        return super()._explain(x)


class BadShapeInside(ExactLinearExplainer):
    def _explain(self, x):  # the dataclass itself refuses the shape: a ValueError from inside the explainer
        return AttributionExplanation(self.name, x, np.zeros((3, 3)), np.zeros(1), self.feature_names_,
                                      self.output_names_)


@pytest.mark.parametrize("cls,message", [
    (ClampsDefault, "changed the default of 'n_background' from 200 to 100"),
    (SeedToGenerator, "random_state.*Generator.*create the (random )?generator in fit"),
    (FailsOnNinthCall, "call 6 .*repeated calls.*RuntimeError: a buffer ran out"),
    (BadShapeInside, "explain on valid states: raised ValueError: attributions must have shape"),
])
def test_traps_the_issue_named_are_caught_at_the_right_step(cls, message, toy_bb, toy_data):
    with pytest.raises(ComplianceError, match=message):
        check_explainer(cls(), toy_bb, toy_data)
