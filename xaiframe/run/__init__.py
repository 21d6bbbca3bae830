"""The shared run library: what ``compare``, ``live``, ``explain-dataset`` and the Ray fan-out all use.

Owns one run's configuration (:class:`~xaiframe.run.config.RunConfig`, validated
once), the run folder and its lock (:mod:`.folder`, :mod:`.lock`), the episode
loop and its sinks (:mod:`.episode`), the records streamed to disk and read back
(:mod:`.records`), the fitted explainers saved beside them (:mod:`.fitted`), the
summary and its metrics (:mod:`.summarize`, :mod:`.summary`), trust
(:mod:`.trust`), faithfulness (:mod:`.faithfulness`), episodes as backend tasks
(:mod:`.fanout`), the text tables (:mod:`.tables`) and the entry points
:func:`~xaiframe.run.runner.run_explained` and :func:`~xaiframe.run.runner.compare`.

May import: :mod:`xaiframe.core` and the plugin host (:mod:`xaiframe.plugins`).
Not the modes (live, server, viz, dataset, distributed), not the command line.
"""
from __future__ import annotations

from typing import Any

#: the run library's entry points, importable from the package: ``from xaiframe.run import RunConfig, compare``
_ENTRY_POINTS = {"RunConfig": "xaiframe.run.config", "run_explained": "xaiframe.run.runner",
                 "compare": "xaiframe.run.runner", "summarize_run": "xaiframe.run.summarize"}

__all__ = sorted(_ENTRY_POINTS)


def __getattr__(name: str) -> Any:
    """The entry points on first use, so importing one module of the package does not import the runner."""
    if name in _ENTRY_POINTS:
        import importlib  # lazy: the runner (pandas, every run module) loads only when an entry point is used

        return getattr(importlib.import_module(_ENTRY_POINTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
