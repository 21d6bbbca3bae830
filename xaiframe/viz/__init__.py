"""Pictures of explanations: developer and operator views, counterfactual and tree views, comparisons, report.

Every function reads a run folder (or a :class:`RunView` from
:func:`load_run`) and returns a :class:`matplotlib.figure.Figure` on the Agg
canvas (no window is ever opened); ``animate_episode`` and ``write_report``
write a GIF and a self-contained HTML file.
"""
from .animate import animate_episode
from .bars import attribution_bars
from .comparison import fidelity_figure, latency_figure, smoothness_figure
from .counterfactual import counterfactual_sentence, counterfactual_view
from .data import RunFolderError, RunView, compress_attributions, load_run, normalise_attributions
from .developer import developer_view
from .operator import operator_view
from .report import report_html, write_report
from .style import figure_png, figure_rgba
from .tree import tree_path_view

__all__ = [
    "RunFolderError", "RunView", "load_run", "normalise_attributions", "compress_attributions",
    "attribution_bars", "developer_view", "operator_view", "counterfactual_view", "counterfactual_sentence",
    "tree_path_view", "latency_figure", "smoothness_figure", "fidelity_figure", "animate_episode",
    "write_report", "report_html", "figure_png", "figure_rgba",
]
