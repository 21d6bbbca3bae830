"""Old import paths of the modules that moved into packages in 0.2 keep working.

Before 0.2 the core was flat (``xaiframe.runner``, ``xaiframe.records``,
``xaiframe.faithfulness``, ...). Those modules now live in packages by
responsibility (:mod:`xaiframe.core`, :mod:`xaiframe.run`,
:mod:`xaiframe.agents`, :mod:`xaiframe.cli`). ``import xaiframe.runner`` still
works: a meta-path finder answers an old name with the module at its new place
(the same module object, so classes, ``isinstance`` and pickles agree), with a
``DeprecationWarning`` naming the new path. New code imports the new paths.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

#: old module name -> the module's place since 0.2
MOVED: dict[str, str] = {
    "xaiframe.artifacts": "xaiframe.core.artifacts",
    "xaiframe.blackbox": "xaiframe.core.blackbox",
    "xaiframe.budget": "xaiframe.core.budget",
    "xaiframe.environment": "xaiframe.core.environment",
    "xaiframe.explainer": "xaiframe.core.explainer",
    "xaiframe.explanation": "xaiframe.core.explanation",
    "xaiframe.jit": "xaiframe.core.jit",
    "xaiframe.kernels": "xaiframe.core.kernels",
    "xaiframe.limits": "xaiframe.core.limits",
    "xaiframe.names": "xaiframe.core.names",
    "xaiframe.rollout": "xaiframe.core.rollout",
    "xaiframe.seeding": "xaiframe.core.seeding",
    "xaiframe.surrogate": "xaiframe.core.surrogate",
    "xaiframe.threads": "xaiframe.core.threads",
    "xaiframe.validation": "xaiframe.core.validation",
    "xaiframe.faithfulness": "xaiframe.run.faithfulness",
    "xaiframe.records": "xaiframe.run.records",
    "xaiframe.run_lock": "xaiframe.run.lock",
    "xaiframe.runner": "xaiframe.run.runner",
    "xaiframe.summary": "xaiframe.run.summary",
    "xaiframe.trust": "xaiframe.run.trust",
    "xaiframe.distributed.episodes": "xaiframe.run.fanout",
    "xaiframe.live.stats": "xaiframe.run.live_stats",
    "xaiframe.gym_adapter": "xaiframe.agents.gym_adapter",
    "xaiframe.own_agent": "xaiframe.agents.own_agent",
    "xaiframe.sb3_safe": "xaiframe.agents.sb3_safe",
    "xaiframe.cli_errors": "xaiframe.core.errors",
    "xaiframe.cli_types": "xaiframe.core.argtypes",
    "xaiframe.scaffold": "xaiframe.cli.scaffold",
    "xaiframe.dataset.command": "xaiframe.cli.dataset",
    "xaiframe.server.commands": "xaiframe.cli.view",
    "xaiframe.viz.commands": "xaiframe.cli.viz",
}


class _AliasLoader(importlib.abc.Loader):
    """Loads an old name as the module at its new place (imported once, under the new name)."""

    def __init__(self, new: str) -> None:
        self.new = new
        self.own_spec: importlib.machinery.ModuleSpec | None = None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        warnings.warn(f"{spec.name} moved to {self.new}; import it from there", DeprecationWarning, stacklevel=2)
        module = importlib.import_module(self.new)
        self.own_spec = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run (the module ran under its new name); give it back its own spec, which import replaced."""
        module.__spec__ = self.own_spec


class _MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the old names in :data:`MOVED` and nothing else."""

    def find_spec(self, fullname: str, path: object = None, target: object = None):
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(new))


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once per process)."""
    if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedModuleFinder())
