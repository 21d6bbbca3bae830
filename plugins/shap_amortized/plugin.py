"""Entry point of the ``shap_amortized`` plugin: the amortized SHAP explainer and ``train-amortized``."""
from __future__ import annotations

from collections.abc import Callable

import xaiframe

from .cli import HELP, configure
from .explainer import AmortizedShapExplainer


@xaiframe.hookimpl
def register_explainers(register: Callable) -> None:
    """The ``shap_amortized`` explainer."""
    register(AmortizedShapExplainer)


@xaiframe.hookimpl
def register_commands(register: Callable) -> None:
    """``xaiframe train-amortized``."""
    register("train-amortized", HELP, configure, "xaiframe_shap_amortized.train_command:run")  # imported when it runs
