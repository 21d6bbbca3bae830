"""Entry point of the ``shap_amortized`` plugin: the amortized SHAP explainer and ``train-amortized``."""
from __future__ import annotations

from collections.abc import Callable

import xaiframe

from .explainer import AmortizedShapExplainer


@xaiframe.hookimpl
def register_explainers(register: Callable) -> None:
    register(AmortizedShapExplainer)


@xaiframe.hookimpl
def register_commands(register: Callable) -> None:
    from .cli import HELP, configure, run

    register("train-amortized", HELP, configure, run)
