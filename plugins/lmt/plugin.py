"""Entry point of the ``lmt`` plugin: the LMT explainer and the ``build-tree`` command."""
from __future__ import annotations

from typing import Callable

import xaiframe

from .cli import HELP, configure
from .explainer import LMTExplainer


@xaiframe.hookimpl
def register_explainers(register: Callable) -> None:
    """The ``lmt`` explainer."""
    register(LMTExplainer)


@xaiframe.hookimpl
def register_commands(register: Callable) -> None:
    """``xaiframe build-tree``."""
    register("build-tree", HELP, configure, "xaiframe_lmt.build_command:run")  # imported when it runs
