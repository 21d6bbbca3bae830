"""Entry point of the ``lmt_shap`` plugin: the exact interventional SHAP explainer of the linear model tree."""
from __future__ import annotations

from collections.abc import Callable

import xaiframe

from .explainer import LMTShapExplainer


@xaiframe.hookimpl
def register_explainers(register: Callable) -> None:
    """The ``lmt_shap`` explainer."""
    register(LMTShapExplainer)
