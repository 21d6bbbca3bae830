"""Colours, labels and the figure factory shared by every view.

Colours come from the Okabe–Ito palette, which stays distinguishable with the
common colour-vision deficiencies (the thesis notes its green/red bars should
change): positive contributions are blue, negative ones orange, and the
counterfactual overlay is a reddish purple. Figures are made with
:class:`matplotlib.figure.Figure` on the Agg canvas, never through pyplot, so
nothing ever tries to open a window.
"""
from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["POSITIVE", "NEGATIVE", "AGENT", "SURROGATE", "OVERLAY", "feature_colors", "feature_styles",
           "new_figure", "label_with_unit", "figure_png", "figure_rgba"]

#: positive / negative contribution (Okabe–Ito blue / orange)
POSITIVE = "#0072B2"
NEGATIVE = "#E69F00"
#: the agent's own action, the surrogate's prediction, the counterfactual overlay
AGENT = "#000000"
SURROGATE = "#0072B2"
OVERLAY = "#CC79A7"

_LINE_COLOURS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#000000", "#999999",
                 "#8C6D31")
_LINE_STYLES = ("-", "--", "-.", ":")


def feature_colors(n: int) -> list[str]:
    """``n`` line colours, the same feature always getting the same colour in every panel."""
    return [_LINE_COLOURS[i % len(_LINE_COLOURS)] for i in range(n)]


def feature_styles(n: int) -> list[str]:
    """Line styles that change once the colours repeat, so more than nine features stay apart."""
    return [_LINE_STYLES[(i // len(_LINE_COLOURS)) % len(_LINE_STYLES)] if i >= len(_LINE_COLOURS)
            else "-" for i in range(n)]


def new_figure(width_in: float, height_in: float, dpi: float = 100.0) -> Figure:
    """A figure on the Agg canvas (no pyplot, no screen) with readable default fonts."""
    fig = Figure(figsize=(width_in, height_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def label_with_unit(name: str, unit: str) -> str:
    """``"x~ [m]"``; units that say "no unit" (``""``, ``"-"``) are left out."""
    return f"{name} [{unit}]" if unit and unit != "-" else name


def figure_png(fig: Figure, dpi: float | None = None) -> bytes:
    """The figure as PNG bytes (for the HTML report and ``docs/``)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi if dpi is not None else fig.dpi)
    return buf.getvalue()


def figure_rgba(fig: Figure) -> np.ndarray:
    """The rendered figure as an ``(height, width, 4)`` uint8 array (animation frames, tests)."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).copy()
