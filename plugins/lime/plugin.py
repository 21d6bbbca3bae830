"""Registers the LIME explainer (``lime``) with xaiframe; lime itself is imported on ``fit``."""
from __future__ import annotations

from typing import Callable

import xaiframe

from .explainer import LimeExplainer


@xaiframe.hookimpl
def register_explainers(register: Callable[[type], None]) -> None:
    register(LimeExplainer)
