"""Pictures of explanations: developer and operator views, counterfactual and tree views, comparisons, report.

Every function reads a run folder (or a :class:`RunView` from
:func:`load_run`) and returns a :class:`matplotlib.figure.Figure` on the Agg
canvas (no window is ever opened); ``animate_episode`` and ``write_report``
write a GIF and a self-contained HTML file.

Names are imported on first use, so ``import xaiframe.viz`` (done by the
``report`` and ``animate`` commands) does not pay for matplotlib.

May import: :mod:`xaiframe.run` (the run folder and its tables), :mod:`xaiframe.core`
and the plugin host; not the other modes, not the command line.
"""
from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "RunFolderError": "data", "RunView": "data", "load_run": "data", "normalise_attributions": "data",
    "compress_attributions": "data",
    "attribution_bars": "bars", "developer_view": "developer", "operator_view": "operator",
    "counterfactual_view": "counterfactual", "counterfactual_sentence": "counterfactual",
    "tree_path_view": "tree", "latency_figure": "comparison", "smoothness_figure": "comparison",
    "fidelity_figure": "comparison", "gap_figure": "comparison", "animate_episode": "animate",
    "write_report": "report",
    "report_html": "report", "figure_png": "style", "figure_rgba": "style",
}

__all__ = list(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
