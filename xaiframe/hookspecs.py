"""The hooks a plugin implements (pluggy), each in ``register_*(register)`` style.

A plugin module (found through the ``xaiframe`` entry-point group) defines any
of these functions decorated with ``xaiframe.hookimpl`` and calls ``register``
once per thing it provides::

    import xaiframe

    @xaiframe.hookimpl
    def register_explainers(register):
        register(MyExplainer)          # a subclass of xaiframe.Explainer
"""
from __future__ import annotations

from typing import Callable

import pluggy

from xaiframe.core.environment import EnvSpec
from xaiframe.core.explainer import Explainer

hookspec = pluggy.HookspecMarker("xaiframe")
hookimpl = pluggy.HookimplMarker("xaiframe")


@hookspec
def register_explainers(register: Callable[[type[Explainer]], None]) -> None:
    """Register explainer classes: ``register(cls)``; ``cls.name`` is the name users type."""


@hookspec
def register_environments(register: Callable[[EnvSpec], None]) -> None:
    """Register environments: ``register(EnvSpec(name=..., make_env=..., load_agent=...))``."""


@hookspec
def register_commands(register: Callable[..., None]) -> None:
    """Register extra CLI subcommands: ``register(name, help, configure, run)``.

    ``configure(parser)`` adds arguments to an ``argparse`` subparser;
    ``run(args) -> int`` executes the command and returns the exit code: a function, or its import
    path ``"package.module:function"``, imported only when the command runs (every ``xaiframe``
    start builds the parser, so ``configure``'s module should be light and the command's own module
    need not be). Raise ``xaiframe.core.errors.UsageError`` for bad input (printed as one line, exit 2).
    """
