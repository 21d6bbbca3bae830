"""The operator view (Paper C Fig. 6, Paper B Fig. 4): the system as it looks, and a few large bars.

Left, the environment's own scene (``EnvSpec.draw_scene``: the vessel in the
harbour with its thruster forces, or the pendulum's rod and torque); right,
the compressed attributions of the step: eq. 12 (``sum_a |I_a,F|`` over the
actions) summed over the environment's feature groups (docking: Distance,
Heading, Obstacle, Velocity, SPEC §3), shown as shares of the whole decision
so the bars read the same for every method. Little text, readable at a glance.
Environments without a scene get a panel of their state within its valid range.

Trust: on a step where a surrogate method (the LMT) is untrusted (its
prediction is off the agent's action by more than the run's threshold, see
:mod:`xaiframe.run.trust`) the view says so in words across the top, in a framed
label an operator cannot miss ("UNTRUSTED: lmt off by 48 % of range on a2"),
and does not present the surrogate's story as the agent's: when the run's
fallback explained that step, its attributions are drawn instead (the title
says whose they are); otherwise the surrogate's bars are drawn hatched and
grey, under the label.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from xaiframe.viz.data import RunView, compress_attributions, load_run
from xaiframe.viz.style import POSITIVE, label_with_unit, new_figure

__all__ = ["operator_view", "draw_operator_frame", "draw_state_panel"]


def draw_state_panel(ax: Any, rv: RunView, state: np.ndarray, overlay: np.ndarray | None = None) -> None:
    """Fallback scene: each state feature as a marker within its valid range (for environments without a scene)."""
    feats = rv.feature_names
    span = np.where(rv.state_high > rv.state_low, rv.state_high - rv.state_low, 1.0)
    pos = np.clip((np.asarray(state) - rv.state_low) / span, -0.05, 1.05)
    y = np.arange(len(feats))[::-1]
    ax.hlines(y, 0, 1, color="#DDDDDD", lw=6)
    ax.plot(pos, y, "o", color=POSITIVE, markersize=11)
    if overlay is not None:
        opos = np.clip((np.asarray(overlay) - rv.state_low) / span, -0.05, 1.05)
        ax.plot(opos, y, "D", color="#CC79A7", markersize=9, mfc="none", mew=2)
    for yi, f, u, v in zip(y, feats, rv.feature_units, state):  # labels inside, so no layout can clip them
        ax.text(0.0, yi + 0.28, f"{label_with_unit(f, u)} = {v:.4g}", fontsize=9, va="bottom", color="#333333")
    ax.set_yticks([])
    ax.set_ylim(-0.6, len(feats) - 0.1)
    ax.set_xlim(-0.1, 1.1)
    ax.set_xticks([0, 1], ["low", "high"])
    ax.set_title("state within its valid range", fontsize=10)


def scene_of(ax: Any, rv: RunView, states: np.ndarray, actions: np.ndarray, idx: int,
           overlay: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    if rv.draw_scene is not None:
        rv.draw_scene(ax, states, actions, idx, overlay=overlay)
    else:
        draw_state_panel(ax, rv, states[idx], None if overlay is None else overlay[0])


def _compressed_row(rv: RunView, method: str, episode: int, step: int, row: Any = None) -> np.ndarray:
    row = rv.row(method, episode, step) if row is None else row
    attr = np.array([[row[f"attr.{o}.{f}"] for f in rv.feature_names] for o in rv.action_names], dtype=np.float64)
    return compress_attributions(attr, rv.feature_names, rv.groups())


#: the untrusted label's frame and text (Okabe-Ito vermillion on pale yellow; the words carry the meaning)
UNTRUSTED_EDGE = "#D55E00"
UNTRUSTED_FACE = "#FFF3C4"


def step_trust_label(rv: RunView, method: str, episode: int, step: int) -> str:
    """``"UNTRUSTED: ..."`` when ``method`` is a surrogate untrusted on ``step``, else ``""``."""
    st = rv.trust(method, episode) if rv.is_surrogate(method) else None
    verdict = st.at(step) if st is not None else None
    return verdict[1] if verdict is not None and not verdict[0] else ""


def _trust_text(fig: Figure) -> Any:
    """The figure's one untrusted label (created hidden on first use, reused by every animation frame)."""
    label = getattr(fig, "xai_trust_label", None)
    if label is None:
        label = fig.text(0.5, 0.915, "", ha="center", va="top", fontsize=14, fontweight="bold", color="#000000",
                         bbox=dict(boxstyle="round,pad=0.35", fc=UNTRUSTED_FACE, ec=UNTRUSTED_EDGE, lw=3),
                         zorder=10)
        label.set_visible(False)
        fig.xai_trust_label = label
    return label


def draw_operator_frame(fig: Figure, rv: RunView, method: str, episode: int, step: int,
                        axes: tuple[Any, Any] | None = None) -> tuple[Any, Any]:
    """Draw (or redraw, for animations) the operator view of ``step`` into ``fig``; returns the two axes."""
    steps, states, actions = rv.episode(episode)
    idx = int(np.searchsorted(steps, step))
    label = step_trust_label(rv, method, episode, step)
    fb_row = rv.fallback_row(method, episode, step) if label else None
    shares = _compressed_row(rv, method, episode, step, fb_row)
    if axes is None:
        gs = fig.add_gridspec(1, 2, width_ratios=(1.0, 1.0), wspace=0.42, left=0.02, right=0.96, top=0.80,
                              bottom=0.11)  # room above for the untrusted label
        axes = (fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1]))
    sax, bax = axes
    sax.clear()
    bax.clear()
    scene_of(sax, rv, states, actions, idx)
    names = list(rv.groups())
    y = np.arange(len(names))[::-1]
    doubtful = bool(label) and fb_row is None  # the surrogate's own story on a step it is not trusted on
    bax.barh(y, 100.0 * shares, color="#BBBBBB" if doubtful else POSITIVE, height=0.62,
             hatch="//" if doubtful else None, edgecolor="#555555" if doubtful else None)
    bax.set_xlim(0, 100)
    bax.set_yticks(y, names, fontsize=15)
    bax.tick_params(axis="x", labelsize=10)
    bax.set_xlabel("share of the decision [%]", fontsize=11)
    for yi, v in zip(y, shares):
        inside = 100.0 * v > 80.0
        bax.text(100.0 * v - 2.0 if inside else 100.0 * v + 2.0, yi, f"{100.0 * v:.0f} %", va="center",
                 ha="right" if inside else "left", fontsize=14, fontweight="bold",
                 color="white" if inside else "#222222")
    for side in ("top", "right"):
        bax.spines[side].set_visible(False)
    if fb_row is not None:
        bax.set_title(f"what the decision rests on, per the fallback {rv.fallback_method}", fontsize=11)
    elif doubtful:
        bax.set_title(f"{method}'s story - not trusted at this step", fontsize=12)
    else:
        bax.set_title("what the decision rests on", fontsize=12)
    if not np.any(shares > 0):
        bax.text(50, np.mean(y), "no attribution at this step\n(the explanation is constant here)", ha="center",
                 va="center", fontsize=12, color="#555555")
    t = float(rv.row(method, episode, step)["sim_time_s"])
    fig.suptitle(f"t = {t:.1f} s    ·    {method}", fontsize=13, x=0.02, ha="left")
    if label or getattr(fig, "xai_trust_label", None) is not None:
        text = _trust_text(fig)
        text.set_text(label + (f" · bars: {rv.fallback_method}" if fb_row is not None else ""))
        text.set_visible(bool(label))
    return axes


def operator_view(run: str | Path | RunView, method: str, step: int | None = None, *, episode: int = 0,
                  dpi: float = 100.0) -> Figure:
    """The operator's picture of one step (default: the last) explained by ``method``."""
    rv = load_run(run)
    rv.check_method(method, "attribution")
    step = rv.step_index(step, episode)
    fig = new_figure(10.0, 5.0, dpi)
    draw_operator_frame(fig, rv, method, episode, step)
    return fig
