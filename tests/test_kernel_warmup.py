"""Explainers compile (or load) their numba kernels when fitted, for writable and read-only states alike.

A live worker's states are read-only arrays, which numba compiles as another signature; a kernel first met
inside an explanation made that explanation ~20-100 ms late (the first step of every live worker missed its
period). After ``fit``, explaining a read-only state must not add a compiled signature.
"""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe import FitData
from xaiframe.testing import toy_black_box, toy_domain


def _readonly_states(dom, n=3):
    X = dom.sample_states(n, np.random.default_rng(0))
    X.setflags(write=False)
    return X


def _signatures(*kernels):
    return [len(k.signatures) for k in kernels]


def test_lmt_explains_a_read_only_state_without_compiling():
    from xaiframe_lmt import attribution_kernels as K
    from xaiframe_lmt.explainer import LMTExplainer

    dom = toy_domain()
    est = LMTExplainer(max_leaves=8, n_samples=2000, random_state=0).fit(toy_black_box(), FitData(dom))
    before = _signatures(K.explain_rows)
    for x in _readonly_states(dom):
        est.explain(x)
    assert _signatures(K.explain_rows) == before


def test_cfe_explains_a_read_only_state_without_compiling():
    from xaiframe_cfe.explainer import CounterfactualExplainer
    from xaiframe_lmt import attribution_kernels as K

    dom = toy_domain()
    est = CounterfactualExplainer(max_leaves=8, n_samples=2000, random_state=0).fit(toy_black_box(), FitData(dom))
    before = _signatures(K.apply_rows, K.predict_rows)
    for x in _readonly_states(dom):
        est.explain(x)
    assert _signatures(K.apply_rows, K.predict_rows) == before


def test_shap_amortized_explains_a_read_only_state_without_compiling():
    from xaiframe_shap_amortized import head_kernel as K
    from xaiframe_shap_amortized.explainer import AmortizedShapExplainer

    dom = toy_domain()
    est = AmortizedShapExplainer(n_background=8, n_background_states=64, width=16, depth=1, epochs=1,
                                 n_train_states=50, n_holdout_states=0, random_state=0).fit(toy_black_box(),
                                                                                            FitData(dom))
    before = _signatures(K.attributions_one)
    for x in _readonly_states(dom):
        est.explain(x)
    assert _signatures(K.attributions_one) == before


@pytest.mark.parametrize("env_name", ["pendulum", "docking"])
def test_a_read_only_state_is_a_second_signature(env_name):
    """Why the warm-ups take both flavours: a read-only input really is compiled separately."""
    from xaiframe_envs import policy_kernel as K
    from xaiframe.plugins import get_environment

    spec = get_environment(env_name)
    bb = spec.load_agent()
    x = np.zeros((1, bb.n_features))
    bb(x)
    n = len(K.forward_one.signatures)
    x.setflags(write=False)
    bb(x)
    assert len(K.forward_one.signatures) in (n, n + 1)  # n if an earlier test in this process met it already
    assert any(getattr(s[0], "mutable", True) is False for s in K.forward_one.signatures)
