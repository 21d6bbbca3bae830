"""The developer view of an episode (Paper C Fig. 5; Paper B Fig. 5–7).

One row per action: that action's attributions over time for each method
(one column per method, all on the same axes so Kernel SHAP's smoothness,
LIME's noise and the LMT's jumps at leaf borders can be compared at a
glance), and in the last column the action itself, the agent's in black and
every surrogate's prediction beside it with the gap between them shaded. The
bottom row shows the states over time, each scaled to its valid range so
features of very different units share one panel. A feature has the same
colour in every panel.

Trust: the steps on which a surrogate is untrusted (:mod:`xaiframe.run.trust`)
are hatched in its attribution panels and in the action panels, its column
title says on what share of the steps, and with ``cursor_step`` on an
untrusted step a framed label across the top says so in words
("UNTRUSTED: lmt off by 48 % of range on a2"; the animation updates it).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from xaiframe.viz.data import RunView, load_run, normalise_attributions, step_runs
from xaiframe.viz.style import AGENT, feature_colors, feature_styles, label_with_unit, new_figure

__all__ = ["developer_view", "set_cursor_label"]

_SURROGATE_COLOURS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7")


def developer_view(run: str | Path | RunView, methods: Sequence[str] | None = None, *, episode: int = 0,
                   normalise: bool = True, cursor_step: int | None = None, dpi: float = 100.0) -> Figure:
    """Attributions of every method, the actions (agent vs surrogates, gap shaded) and the states of an episode.

    ``methods`` default to every attribution method of the run. With
    ``normalise`` (default) each output's attributions are divided by their L1
    norm per step (the form of Paper A eq. 8), so methods reporting on
    different scales share one y axis in [-1, 1]; otherwise the raw recorded
    values are drawn (still on shared axes). ``cursor_step`` draws a vertical
    line at that step (the animation moves it).
    """
    rv = load_run(run)
    methods = list(methods) if methods is not None else rv.methods("attribution")
    if not methods:
        raise ValueError(f"{rv.path} has no attribution records to draw a developer view from")
    for m in methods:
        rv.check_method(m, "attribution")
    steps, states, actions = rv.episode(episode)
    dt = rv.control_period_s
    outs, feats = rv.action_names, rv.feature_names
    n_out, n_m = len(outs), len(methods)
    colours, styles = feature_colors(len(feats)), feature_styles(len(feats))

    width, height = 2.9 * (n_m + 1) + 1.6, 1.75 * (n_out + 1) + 1.3
    fig = new_figure(width, height, dpi)
    gs = fig.add_gridspec(n_out + 1, n_m + 1, hspace=0.42, wspace=0.12, left=0.85 / width,
                          right=1 - 0.75 / width, top=1 - 0.95 / height, bottom=0.55 / height)
    first_attr = None
    attr_axes = []
    data = {m: rv.attributions(m, episode) for m in methods}
    trust = {m: rv.trust(m, episode) for m in methods if rv.is_surrogate(m)}
    trust = {m: t for m, t in trust.items() if t is not None}

    def hatch_untrusted(ax, m: str) -> None:
        t = trust.get(m)
        if t is None:
            return
        for a, b in step_runs(t.steps, ~t.trusted):
            ax.axvspan((a - 0.5) * dt, (b + 0.5) * dt, facecolor="none", edgecolor="#D55E00", hatch="///", lw=0,
                       alpha=0.6, zorder=0)

    for j, m in enumerate(methods):
        st, attr = data[m]
        shown = normalise_attributions(attr) if normalise else attr
        for i, o in enumerate(outs):
            ax = fig.add_subplot(gs[i, j], sharex=first_attr, sharey=first_attr)
            first_attr = first_attr or ax
            attr_axes.append(ax)
            for k, f in enumerate(feats):
                ax.plot(st * dt, shown[:, i, k], color=colours[k], ls=styles[k], lw=1.2, label=f)
            ax.axhline(0.0, color="#888888", lw=0.6)
            hatch_untrusted(ax, m)
            if i == 0:
                t = trust.get(m)
                bad = int((~t.trusted).sum()) if t is not None else 0
                ax.set_title(m + (f" · UNTRUSTED on {bad / len(t.trusted):.0%} of steps (hatched)" if bad else ""),
                             fontsize=11 if not bad else 9, fontweight="bold")
            if j == 0:
                unit = rv.action_units[i]
                ax.set_ylabel(f"{label_with_unit(o, unit)}\n" + ("share" if normalise else "attribution"),
                              fontsize=9)
            else:
                ax.tick_params(labelleft=False)
            ax.tick_params(labelbottom=False, labelsize=8)
            ax.grid(alpha=0.25)
    surrogates = [m for m in methods if rv.is_surrogate(m)]
    act_axes = []
    for i, o in enumerate(outs):
        ax = fig.add_subplot(gs[i, n_m], sharex=first_attr)
        act_axes.append(ax)
        t = steps * dt
        ax.plot(t, actions[:, i], color=AGENT, lw=1.6, label="agent")
        for c, m in zip(_SURROGATE_COLOURS, surrogates):
            ps, pred = rv.predictions(m, episode)
            agent_at = np.interp(ps, steps, actions[:, i])
            ax.plot(ps * dt, pred[:, i], color=c, lw=1.2, ls="--", label=f"{m} (surrogate)")
            ax.fill_between(ps * dt, agent_at, pred[:, i], color=c, alpha=0.25, lw=0)
            hatch_untrusted(ax, m)
        ax.yaxis.tick_right()
        ax.tick_params(labelbottom=False, labelsize=8)
        ax.grid(alpha=0.25)
        if i == 0:
            ax.set_title("action" + (" (gap to surrogate shaded)" if surrogates else ""), fontsize=10)
        ax.set_ylabel(label_with_unit(o, rv.action_units[i]), fontsize=9)
        ax.yaxis.set_label_position("right")
    sax = fig.add_subplot(gs[n_out, :n_m], sharex=first_attr)
    lax = fig.add_subplot(gs[n_out, n_m])
    lax.axis("off")
    span = np.where(rv.state_high > rv.state_low, rv.state_high - rv.state_low, 1.0)
    scaled = 2.0 * (states - rv.state_low) / span - 1.0
    for k, f in enumerate(feats):
        sax.plot(steps * dt, scaled[:, k], color=colours[k], ls=styles[k], lw=1.4,
                 label=f"{label_with_unit(f, rv.feature_units[k])} ∈ [{rv.state_low[k]:.3g}, {rv.state_high[k]:.3g}]")
    sax.set_ylabel("state\n(−1 … 1 = valid range)", fontsize=9)
    sax.set_xlabel("time [s]", fontsize=9)
    sax.grid(alpha=0.25)
    sax.tick_params(labelsize=8)
    h, l = sax.get_legend_handles_labels()
    lax.legend(h, l, loc="center left", fontsize=7 if len(feats) > 5 else 8, frameon=False,
               title="state [unit] ∈ valid range", title_fontsize=8)
    act_axes[-1].tick_params(labelbottom=True)
    act_axes[-1].set_xlabel("time [s]", fontsize=9)
    handles, labels = attr_axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(len(feats), 9), fontsize=9, frameon=False,
               bbox_to_anchor=(0.5, 1 - 0.3 / height), title=None)
    if surrogates:
        h2, l2 = act_axes[0].get_legend_handles_labels()
        act_axes[0].legend(h2, l2, fontsize=7, loc="best", frameon=False)
    if cursor_step is not None:
        fig.xai_cursors = [ax.axvline(cursor_step * dt, color="#CC79A7", lw=1.5)
                           for ax in attr_axes + act_axes + [sax]]
        if trust:
            fig.xai_trust = trust
            fig.xai_trust_label = fig.text(1 - 0.25 / width, 1 - 0.04 / height, "", ha="right", va="top", fontsize=12,
                                           fontweight="bold", color="#000000", zorder=10,
                                           bbox=dict(boxstyle="round,pad=0.3", fc="#FFF3C4", ec="#D55E00", lw=2.5))
            set_cursor_label(fig, cursor_step)
    what = "attributions normalised per step (share of |attribution|)" if normalise else "attributions as recorded"
    fig.suptitle(f"developer view · {rv.env} · episode {episode} · {what}", fontsize=10, x=0.01, y=1 - 0.06 / height,
                 ha="left", va="top", color="#444444")
    return fig


def set_cursor_label(fig: Figure, step: int) -> str:
    """Set the developer view's untrusted label for the cursor at ``step``; returns its text (``""``: trusted)."""
    label = getattr(fig, "xai_trust_label", None)
    if label is None:
        return ""
    texts = []
    for t in fig.xai_trust.values():
        verdict = t.at(int(step))
        if verdict is not None and not verdict[0]:
            texts.append(verdict[1])
    text = "   ·   ".join(texts)
    label.set_text(text)
    label.set_visible(bool(text))
    return text
