"""Attribution bar plots for one step (thesis Fig. 12a, Paper A Fig. 2b), in a colour-blind-safe pair."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.figure import Figure

from xaiframe.viz.data import RunView, load_run
from xaiframe.viz.style import NEGATIVE, POSITIVE, label_with_unit, new_figure

__all__ = ["attribution_bars", "draw_bars", "sign_legend"]


def draw_bars(ax: Any, values: np.ndarray, labels: Sequence[str], title: str = "", value_fmt: str = "{:+.3g}",
              xlim: tuple[float, float] | None = None, fontsize: float = 9.0) -> None:
    """Horizontal bars, first label on top; positive blue, negative orange, each bar labelled with its value."""
    v = np.asarray(values, dtype=np.float64)
    y = np.arange(len(v))[::-1]
    colours = [POSITIVE if x >= 0 else NEGATIVE for x in v]
    ax.barh(y, np.nan_to_num(v), color=colours, height=0.7, hatch=None)
    ax.set_yticks(y, labels, fontsize=fontsize)
    ax.axvline(0.0, color="#444444", lw=0.8)
    lim = xlim or (min(0.0, float(np.nanmin(v)) if v.size else 0.0), max(0.0, float(np.nanmax(v)) if v.size else 0.0))
    span = (lim[1] - lim[0]) or 1.0
    ax.set_xlim(lim[0] - 0.28 * span, lim[1] + 0.28 * span)
    for yi, x in zip(y, v):
        if np.isfinite(x) and x != 0.0:  # exact zeros (features a method ignores) stay unlabelled
            ax.text(x + (0.02 * span if x >= 0 else -0.02 * span), yi, value_fmt.format(x), va="center",
                    ha="left" if x >= 0 else "right", fontsize=fontsize - 1)
    if title:
        ax.set_title(title, fontsize=fontsize + 1)
    ax.tick_params(axis="x", labelsize=fontsize - 1)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def _fmt_value(v: float) -> str:
    return f"{v:.3g}"


def attribution_bars(run: str | Path | RunView, method: str, step: int | None = None, *, episode: int = 0,
                     output: str | None = None, dpi: float = 100.0) -> Figure:
    """Bars of one step's attributions: for ``output`` (an action name), or one panel per action (default).

    Heights are the attributions exactly as recorded; each feature is labelled
    with its name, its value at that step and its unit.
    """
    rv = load_run(run)
    rv.check_method(method, "attribution")
    step = rv.step_index(step, episode)
    row = rv.row(method, episode, step)
    outputs = rv.action_names if output is None else [output]
    if output is not None and output not in rv.action_names:
        raise ValueError(f"output {output!r} is not an action of this run; actions: {rv.action_names}")
    feats, units = rv.feature_names, rv.feature_units
    labels = [f"{f} = {_fmt_value(row[f'state.{f}'])}" + (f" {u}" if u and u != "-" else "")
              for f, u in zip(feats, units)]
    n = len(outputs)
    cols = 1 if n == 1 else min(n, 3)
    rows = int(np.ceil(n / cols))
    fig = new_figure(max(6.0, 4.6 * cols), 0.42 * len(feats) * rows + 1.0 * rows + 0.9, dpi)
    axes = fig.subplots(rows, cols, squeeze=False)
    for i, o in enumerate(outputs):
        ax = axes.flat[i]
        vals = np.array([row[f"attr.{o}.{f}"] for f in feats], dtype=np.float64)
        unit = rv.action_units[rv.action_names.index(o)]
        draw_bars(ax, vals, labels if i % cols == 0 else [""] * len(feats),
                  title=f"{label_with_unit(o, unit)} = {_fmt_value(row[f'action.{o}'])}")
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle(f"{method}: contributions at step {step} (t = {row['sim_time_s']:.1f} s)", fontsize=10,
                 x=0.02, ha="left")
    sign_legend(fig, loc="lower center")
    fig.tight_layout(rect=(0, 0.5 / fig.get_figheight(), 1, 1 - 0.35 / fig.get_figheight()))
    return fig


def sign_legend(fig: Figure, loc: str = "upper right", fontsize: float = 8.0) -> None:
    """The two bar colours explained, in one line."""
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(color=POSITIVE, label="pushes the action up"),
                        Patch(color=NEGATIVE, label="pushes it down")],
               loc=loc, ncol=2, fontsize=fontsize, frameon=False)
