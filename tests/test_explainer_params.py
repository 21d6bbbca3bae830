"""``validate_params()`` of every built-in explainer: every bad value of every parameter is a ValueError naming it.

Values are the ones ``--set`` produces (the CLI parses them as JSON): ints (also
huge), floats (also nan/inf), strings, lists, dicts, bools and None. Nothing is
fitted: validation runs before any work, and a bad value never costs a fit.
"""
from __future__ import annotations

from pathlib import Path

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xaiframe import BlackBox, FitData
from xaiframe.core.limits import MAX_ITERATIONS, MAX_JOBS, MAX_LEAVES, MAX_SAMPLES, MAX_TREES
from xaiframe.plugins import get_environment, get_explainer
from xaiframe_cfe import CounterfactualExplainer
from xaiframe_cfe.explainer import MAX_CANDIDATES_PER_LEAF, MAX_CORRECTION_ROUNDS, MAX_FEATURES_CHANGED
from xaiframe_lime.explainer import LimeExplainer
from xaiframe_lmt.explainer import MAX_EXTRA_COPIES, LMTExplainer
from xaiframe_lmt.tree import MAX_THRESHOLDS
from xaiframe_shap.explainer import KernelShapExplainer
from xaiframe_shap_amortized.explainer import AmortizedShapExplainer

NAN, INF = float("nan"), float("inf")
EXPLAINERS = {"lmt": LMTExplainer, "cfe": CounterfactualExplainer, "shap_kernel": KernelShapExplainer,
              "lime": LimeExplainer, "shap_amortized": AmortizedShapExplainer}

#: not a number at all, or not a usable one, whatever the parameter's range
_NOT_INT = [1.5, "abc", "64", NAN, INF, -INF, [1], {"a": 1}, True, False, 10**30, -10**30]
_NOT_FLOAT = ["abc", "0.1", NAN, INF, -INF, [0.1], {"a": 1}, True, False, 10**400]
_NOT_BOOL = [0, 1, "true", "yes", None, NAN, [True], {"a": True}]
_BAD_SEED = [-1, 1.5, "abc", "0", NAN, INF, [1], {"a": 1}, True, 10**30, 2**32]
_BAD_PATH = ["", "   ", 5, 1.5, [1], {"a": 1}, True, NAN, "no/such/tree.json", "nul\x00byte"]


def ints(low: int, high: int, none_ok: bool = False) -> list:
    out = _NOT_INT + [low - 1, high + 1]
    return out if none_ok else out + [None]


def floats(*extra, none_ok: bool = False) -> list:
    return _NOT_FLOAT + list(extra) + ([] if none_ok else [None])


BAD: dict[str, dict[str, list]] = {
    "lmt": {
        "time_budget_s": [0, -1, NAN, INF, "fast", True, [1], 3601],
        "extra_states": ["abc", 5, NAN, True, {"a": 1}, [], [1.0, 2.0], [[NAN, 0.0, 0.0]], np.zeros((0, 3))],
        "extra_copies": ints(1, MAX_EXTRA_COPIES),
        "extra_radius": floats(-0.1, 1.5),
        "tree_path": _BAD_PATH,
        "max_leaves": ints(1, MAX_LEAVES),
        "min_samples_leaf": ints(1, MAX_SAMPLES),
        "n_samples": ints(1, MAX_SAMPLES),
        "ofs": ["", "abc", "0:", "x:a", "-1:a", "1.5:a", [1], [], {}, {"a": ["x"]}, {0: "x"}, {-1: ["x"]},
                {"1.5": ["x"]}, {True: ["x"]}, {0: [1.5]}, {0: [None]}, {0: [""]}, {0: [True]}, 5, NAN, True,
                {0: {"x": 1}}],
        "exclude_features": ["l", 5, [1.5], [None], [""], [True], [[1]], {"l": 1}, True, NAN],
        "iterations": ints(1, MAX_ITERATIONS),
        "n_trees": ints(1, MAX_TREES),
        "n_jobs": [x for x in _NOT_INT if x != -10**30] + [0, MAX_JOBS + 1, -MAX_JOBS - 1],
        "random_state": _BAD_SEED,
        "feature_groups": [{}, [], "a", 5, {"A": []}, {"A": "a"}, {"": ["a"]}, {"A": [1.5]}, {"A": [None]},
                           {1: ["a"]}, True, NAN, [["a"]]],
        "n_thresholds": ints(2, MAX_THRESHOLDS),
        "n_thresholds_psv": ints(2, MAX_THRESHOLDS),
        "jitter": floats(-0.1, 0.6, 10**30),
        "multi_output": ["", "JOINT", "sep", 1, None, True, ["joint"], {"joint": 1}, NAN],
        "trajectory_fraction": floats(-0.1, 1.0, 1.5),
        "test_fraction": floats(-0.1, 1.0, 1.5),
        "on_policy": ["yes", 1, 0, 0.5, NAN, [1], {"nope": 1}, {"episodes": 0}, {"episodes": 1.5},
                      {"action_noise": 2.0}, {"rounds": True}, {"max_steps": 0}, {"threshold": 0}],
        "output_weights": [5, 2.0, "a2=4", [], [0], [-1], [NAN], [INF], ["a"], [True], [None], [[1]], [1e7],
                           {"a2": 0}, {"a2": "4"}, {"a2": NAN}, {"a2": 1e7}, {"a2": None}, {1: 4}, {"": 1},
                           True, NAN, np.ones((2, 2))],
        "clip_to_action_range": _NOT_BOOL,
        "use_shipped": _NOT_BOOL,
        "progress": _NOT_BOOL,
    },
    "cfe": {
        "time_budget_s": [0, -1, NAN, INF, "fast", True, [1], 3601],
        "num_exp": ints(1, MAX_LEAVES) + [65],  # 65 > max_leaves_searched=64
        "validity_threshold": floats(0, 0.0, -0.1, 1.5),
        "distance_weight": floats(-1, 1e7),
        "output_weight": floats(0, 0.0, -1, 1e7),
        "sparsity_weight": floats(-1, 1e7),
        "norm": ["", "l3", "L1", 1, None, True, ["l1"], {"l1": 1}, NAN],
        "max_features_changed": ints(1, MAX_FEATURES_CHANGED),
        "max_leaves_searched": ints(1, MAX_LEAVES),
        "candidates_per_leaf": ints(1, MAX_CANDIDATES_PER_LEAF),
        "correction_rounds": ints(0, MAX_CORRECTION_ROUNDS),
        "correction_leaves": ints(0, MAX_LEAVES),
        "target": ["abc", "1.0", [], ["a"], [NAN], [INF], [[1.0]], [True], [None], {"torque": 1}, True, NAN, INF,
                   10**400],
        "constraints": ["no_such", ["no_such"], [1], 5, {"pendulum_circle": 1}, True, NAN, [None],
                        [["pendulum_circle"]], ""],
        "check_constraints": ["no_such", ["no_such"], [1], 5, {"pendulum_circle": 1}, True, NAN, [None],
                              [["pendulum_circle"]], ""],
        "constraint_tol": floats(0, 0.0, -1, 1e4),
        "feature_map": ["no_such", "", 5, [1], {"a": 1}, True, NAN, ["pendulum_angle"]],
        "tree_path": _BAD_PATH,
        "use_shipped": _NOT_BOOL,
        "max_leaves": ints(1, MAX_LEAVES),
        "min_samples_leaf": ints(1, MAX_SAMPLES),
        "n_samples": ints(0, MAX_SAMPLES),
        "random_state": _BAD_SEED,
        "progress": _NOT_BOOL,
    },
    "shap_kernel": {
        "time_budget_s": [0, -1, NAN, INF, "fast", True, [1], 3601],
        "n_background": ints(1, MAX_SAMPLES) + [3000],  # 3000 > n_background_states=2000
        "n_background_states": ints(1, MAX_SAMPLES) + [50],  # 50 < n_background=100
        "use_trajectory_states": _NOT_BOOL,
        "nsamples": ["Auto", "", "100"] + ints(1, MAX_SAMPLES),
        "l1_reg": [True, "auto", "AIC", "", "num_features(0)", "num_features(x)", "num_features(-1)",
                   "num_features(1e3)", "num_features(99999999999)", -0.1, NAN, INF, 1e7, [1], {"a": 1}, None],
        "random_state": _BAD_SEED,
        "backend": ["fast", 1, None, True],
        "n_jobs": ints(1, 64),
    },
    "lime": {
        "time_budget_s": [0, -1, NAN, INF, "fast", True, [1], 3601],
        "num_samples": ints(2, MAX_SAMPLES),
        "n_background": ints(2, MAX_SAMPLES),
        "use_trajectory_states": _NOT_BOOL,
        "kernel_width": floats(0, -1, 1e-9, 1e7, 10**30, none_ok=True),
        "discretize_continuous": _NOT_BOOL,
        "discretizer": ["", "Quartile", "entropy", 1, None, True, ["quartile"], {"decile": 1}, NAN],
        "sample_around_instance": _NOT_BOOL,
        "random_state": _BAD_SEED,
        "backend": ["fast", 1, None, True],
    },
    "shap_amortized": {
        "time_budget_s": [0, -1, NAN, INF, "fast", True, [1], 3601],
        "n_background": ints(1, MAX_SAMPLES) + [3000],  # 3000 > n_background_states=2000
        "n_background_states": ints(1, MAX_SAMPLES) + [50],  # 50 < n_background=100
        "use_trajectory_states": _NOT_BOOL,
        "random_state": _BAD_SEED,
        "width": ints(1, 4096),
        "depth": ints(1, 8),
        "epochs": ints(1, 100_000),
        "batch_size": ints(1, MAX_SAMPLES),
        "learning_rate": floats(0, -1e-3, 1.5),
        "n_train_states": ints(2, MAX_SAMPLES),
        "trajectory_fraction": floats(-0.1, 1.5),
        "coalitions": ["All", "", "64", 0, 1, 3, 63, 2.0, -2, 100_002, None, True, [2], {"a": 1}, NAN],
        "n_holdout_states": ints(0, MAX_SAMPLES),
        "weights_path": _BAD_PATH,
        "use_shipped": _NOT_BOOL,
        "progress": [0, 1, "true", "yes", NAN, [True], {"a": True}],  # None: on a terminal only
    },
}

#: values that must pass (a sample of each form the docstrings promise)
GOOD: dict[str, dict[str, list]] = {
    "lmt": {"max_leaves": [1, MAX_LEAVES, np.int64(64)], "ofs": ["0:x,y;2:theta_dot", {"0": ["x"], "3": [1]},
                                                               [["x"], ["y", 2]], {0: []}],
            "exclude_features": [[], ["l"], ("l", 0)], "n_jobs": [None, -1, 2], "random_state": [None, 0, 2**32 - 1],
            "feature_groups": [{"A": ["x", 1]}], "jitter": [0, 0.5], "multi_output": ["separate"],
            "output_weights": [{"a2": 8}, {}, [1, 2.5], np.array([1.0, 4.0])], "trajectory_fraction": [0, 0.99],
            "clip_to_action_range": [np.bool_(False)], "time_budget_s": [None, "auto", 0.001, 3600],
            "on_policy": [None, False, True, {}, {"episodes": 5, "action_noise": 0.2, "max_steps": 10}]},
    "cfe": {"target": [1.5, [0.0], (1, -1), np.array([0.5])], "constraints": ["pendulum_circle", ["pendulum_circle"],
                                                                              [], None],
            "feature_map": [None, "none", "NONE", "pendulum_angle"], "n_samples": [0], "validity_threshold": [1],
            "distance_weight": [0], "num_exp": [64], "max_features_changed": [MAX_FEATURES_CHANGED],
            "correction_rounds": [0, MAX_CORRECTION_ROUNDS], "correction_leaves": [0, MAX_LEAVES]},
    "shap_kernel": {"nsamples": ["auto", 1, MAX_SAMPLES], "l1_reg": [False, 0, 0.0, 0.01, "aic", "bic",
                                                                     "num_features(2)", np.False_],
                    "n_background": [2000], "time_budget_s": [None, "auto", 0.05, np.float64(0.5)],
                    "backend": ["native", "shap"], "n_jobs": [1, 2, 64, np.int64(2)]},
    "lime": {"kernel_width": [None, 0.75, 3], "discretizer": ["quartile", "decile"], "num_samples": [2],
             "backend": ["native", "lime"]},
    "shap_amortized": {"progress": [None, True, np.bool_(False)], "learning_rate": [1e-6, 1], "n_train_states": [2],
                       "trajectory_fraction": [0, 1], "n_holdout_states": [0], "time_budget_s": [None, "auto", 0.05],
                       "coalitions": ["auto", "all", 2, 64, 100_000, np.int64(8)],
                       "weights_path": [None, str(Path(__file__).resolve().parents[1] / "plugins" / "shap_amortized"
                                                  / "weights" / "pendulum.json")]},
}


def _error(cls, param, value) -> str | None:
    """``validate_params()`` with ``param=value``: None when accepted, else the ValueError's message."""
    est = cls(**{param: value})
    try:
        assert est.validate_params() is None
    except ValueError as exc:
        return str(exc)
    fitted = [a for a in vars(est) if a.endswith("_") and not a.startswith("_")]
    assert not fitted, f"validate_params fitted {fitted}"
    return None


def _cases(table):
    return [pytest.param(m, p, v, id=f"{m}.{p}={v!r}"[:70]) for m, params in table.items()
            for p, values in params.items() for v in values]


def test_every_parameter_of_every_builtin_has_bad_values():
    for method, cls in EXPLAINERS.items():
        assert sorted(BAD[method]) == sorted(cls.param_names()), method


@pytest.mark.parametrize("method", sorted(EXPLAINERS))
def test_defaults_validate(method):
    assert EXPLAINERS[method]().validate_params() is None


@pytest.mark.parametrize("env", ["pendulum", "docking"])
def test_environment_defaults_validate(env):
    # each section as compare merges it (a section may only add to the ones it shares: docking's lmt_shap)
    spec = get_environment(env)
    for method in spec.explainer_defaults:
        cls = get_explainer(method)
        assert cls(**spec.defaults_for(method, cls)).validate_params() is None, (env, method)


@pytest.mark.parametrize("method,param,value", _cases(BAD))
def test_bad_value_is_a_value_error_naming_method_and_parameter(method, param, value):
    msg = _error(EXPLAINERS[method], param, value)
    assert msg is not None, f"{method}.{param}={value!r} was accepted"
    assert msg.startswith(f"{method}: ") and param in msg, msg
    assert len(msg) < 400, msg


@pytest.mark.parametrize("method,param,value", _cases(GOOD))
def test_good_value_validates(method, param, value):
    assert _error(EXPLAINERS[method], param, value) is None


def test_tree_path_must_be_a_loadable_tree(tmp_path):
    good = Path(__file__).resolve().parents[1] / "plugins" / "lmt" / "trees" / "pendulum.json"
    bad = tmp_path / "t.json"
    bad.write_text("{}")  # a tree file is checked before any work: --tree afile.txt fails at once
    for cls in (LMTExplainer, CounterfactualExplainer):
        assert cls(tree_path=str(good)).validate_params() is None
        assert cls(tree_path=good).validate_params() is None
        with pytest.raises(ValueError, match="tree_path: .*t.json"):
            cls(tree_path=bad).validate_params()


@pytest.mark.parametrize("method,param,value", [("lmt", "max_leaves", 0), ("lmt", "ofs", "abc"),
                                                ("cfe", "feature_map", "nope"), ("shap_kernel", "nsamples", NAN),
                                                ("lime", "num_samples", [1])])
def test_fit_rejects_bad_parameters_before_touching_the_black_box(method, param, value, toy_env):
    calls = []

    def f(X):
        calls.append(len(X))
        return np.zeros((len(X), 1))

    bb = BlackBox.from_callable(f, ("p", "v"), ("force",))
    with pytest.raises(ValueError, match=f"^{method}: .*{param}"):
        EXPLAINERS[method](**{param: value}).fit(bb, FitData(domain=toy_env))
    assert calls == []


# --------------------------------------------------------------------------- hypothesis: anything JSON can say
_json_scalars = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-2**70, max_value=2**70), st.sampled_from([10**30, -10**30, 2**63, 2**32, 0, 1, 2, -1]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 5e-324, NAN, INF, -INF, 0.5]),
    st.text(max_size=12), st.sampled_from(["auto", "none", "joint", "l1", "pendulum_angle", "pendulum_circle",
                                           "quartile", "entropy", "aic", "num_features(1)", "0:x;2:y", ""]),
)
_json_values = st.recursive(_json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)), max_leaves=8)


@pytest.mark.parametrize("method,param", [(m, p) for m, cls in EXPLAINERS.items() for p in cls.param_names()])
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(value=_json_values)
def test_any_json_value_is_accepted_or_a_value_error(method, param, value):
    msg = _error(EXPLAINERS[method], param, value)  # any other exception fails the test
    if msg is not None:
        assert msg.startswith(f"{method}: ") and param in msg, msg


def test_messages_do_not_print_huge_values():
    msg = _error(LMTExplainer, "max_leaves", list(range(10_000)))
    assert msg is not None and len(msg) < 300 and math.isfinite(len(msg))


def test_an_ofs_string_naming_a_depth_twice_is_refused():
    with pytest.raises(ValueError, match="depth 0 is given twice"):
        LMTExplainer(ofs="0:x;0:y").validate_params()
