"""Entry point of the ``cfe`` plugin: registers :class:`CounterfactualExplainer` with xaiframe."""
from __future__ import annotations

import xaiframe

from .explainer import CounterfactualExplainer


@xaiframe.hookimpl
def register_explainers(register) -> None:
    register(CounterfactualExplainer)
