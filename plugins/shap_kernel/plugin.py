"""Registers the Kernel SHAP explainer (``shap_kernel``) with xaiframe; shap itself is imported only by ``backend="shap"``."""
from __future__ import annotations

from typing import Callable

import xaiframe

from .explainer import KernelShapExplainer


@xaiframe.hookimpl
def register_explainers(register: Callable[[type], None]) -> None:
    register(KernelShapExplainer)
