"""Counterfactual views (thesis Fig. 12b, Paper E Fig. 3–4).

The scene of the step with the counterfactual state and the black box's
action there drawn over the actual ones in a second colour (for the pendulum
this is Fig. 12b: the counterfactual rod and torque), beside it the
Δstate / Δaction table (Paper E Fig. 4), and under both the explanation in
its sentence form: "if s had been Δs different, a would have been Δa
different".
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from xaiframe.viz.data import RunView, load_run
from xaiframe.viz.operator import scene_of
from xaiframe.viz.style import OVERLAY, label_with_unit, new_figure

__all__ = ["counterfactual_view", "counterfactual_sentence", "changed"]


def changed(delta: np.ndarray, span: np.ndarray, rel_tol: float = 1e-6) -> np.ndarray:
    """Which entries of ``delta`` are real changes (more than ``rel_tol`` of their range)."""
    return np.abs(np.asarray(delta)) > rel_tol * np.where(np.asarray(span) > 0, span, 1.0)


def _amount(v: float, unit: str) -> str:
    u = f" {unit}" if unit and unit != "-" else ""
    return f"{abs(v):.3g}{u} {'higher' if v > 0 else 'lower'}"


def counterfactual_sentence(feature_names: Sequence[str], feature_units: Sequence[str], delta_state: np.ndarray,
                            state_span: np.ndarray, action_names: Sequence[str], action_units: Sequence[str],
                            delta_action: np.ndarray, action_span: np.ndarray, max_actions: int = 3) -> str:
    """The counterfactual in words; actions listed by how much of their range they change, at most ``max_actions``."""
    ds = np.asarray(delta_state, dtype=np.float64)
    da = np.asarray(delta_action, dtype=np.float64)
    fs = [f"{f} had been {_amount(d, u)}" for f, u, d, c in
          zip(feature_names, feature_units, ds, changed(ds, state_span)) if c]
    rel = np.abs(da) / np.where(np.asarray(action_span) > 0, action_span, 1.0)
    order = [i for i in np.argsort(-rel) if changed(da, action_span)[i]][:max_actions]
    acts = [f"{action_names[i]} would have been {_amount(da[i], action_units[i])}" for i in order]
    if not fs:
        return "The counterfactual state equals the actual one."
    if not acts:
        return f"If {_join(fs)}, the action would have been the same."
    return f"If {_join(fs)}, {_join(acts)}."


def _join(parts: list[str]) -> str:
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def counterfactual_view(run: str | Path | RunView, method: str, step: int | None = None, *, episode: int = 0,
                        dpi: float = 100.0) -> Figure:
    """The counterfactual of one step (default: the first step where one was found) over the actual system."""
    rv = load_run(run)
    df = rv.method_rows(method, episode, "counterfactual")
    if df.empty:
        raise ValueError(f"{method} has no successful records in episode {episode}")
    if step is None:
        found_steps = df.loc[df["found"].astype(float) > 0, "step"]
        step = int(found_steps.iloc[0]) if len(found_steps) else int(df["step"].iloc[-1])
    step = rv.step_index(step, episode)
    row = rv.row(method, episode, step)
    feats, acts = rv.feature_names, rv.action_names
    state = np.array([row[f"state.{f}"] for f in feats], dtype=np.float64)
    action = np.array([row[f"action.{a}"] for a in acts], dtype=np.float64)
    found = bool(float(row["found"] or 0) > 0)
    steps, states, actions = rv.episode(episode)
    idx = int(np.searchsorted(steps, step))

    fig = new_figure(12.0, 5.6, dpi)
    gs = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.25), height_ratios=(1.0, 0.16), wspace=0.05, hspace=0.05,
                          left=0.02, right=0.98, top=0.9, bottom=0.02)
    sax, tax, txt = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[1, :])
    tax.axis("off")
    txt.axis("off")
    fig.suptitle(f"counterfactual · {method} · step {step} (t = {float(row['sim_time_s']):.1f} s)", fontsize=12,
                 x=0.02, ha="left")
    if not found:
        scene_of(sax, rv, states, actions, idx)
        message = rv.extras(method, episode, step).get("message") or "no counterfactual found"
        tax.text(0.02, 0.5, _wrap(f"No counterfactual for this step: {message}", 60), fontsize=12, va="center")
        return fig
    flags = [("valid" if float(row["valid"] or 0) > 0 else "not valid"),
             ("feasible" if float(row["feasible"] or 0) > 0 else "not feasible")]
    fig.suptitle(f"counterfactual · {method} · step {step} (t = {float(row['sim_time_s']):.1f} s) · "
                 + " · ".join(flags), fontsize=12, x=0.02, ha="left")
    cf_state = np.array([row[f"cf_state.{f}"] for f in feats], dtype=np.float64)
    cf_action = np.array([row[f"cf_action.{a}"] for a in acts], dtype=np.float64)
    scene_of(sax, rv, states, actions, idx, overlay=(cf_state, cf_action))
    sspan, aspan = rv.state_high - rv.state_low, rv.action_high - rv.action_low
    ds, da = cf_state - state, cf_action - action
    cs, ca = changed(ds, sspan), changed(da, aspan)
    cells, colours = [], []
    for f, u, s, c, d, ch in zip(feats, rv.feature_units, state, cf_state, ds, cs):
        cells.append([label_with_unit(f, u), f"{s:.4g}", f"{c:.4g}", f"{d:+.3g}" if ch else "·"])
        colours.append("#F6E6F0" if ch else "white")
    for a, u, s, c, d, ch in zip(acts, rv.action_units, action, cf_action, da, ca):
        cells.append([label_with_unit(a, u), f"{s:.4g}", f"{c:.4g}", f"{d:+.3g}" if ch else "·"])
        colours.append("#F6E6F0" if ch else "#F3F3F3")
    table = tax.table(cellText=cells, colLabels=["", "actual", "counterfactual", "Δ"], loc="center",
                      cellLoc="right", colLoc="right", colWidths=(0.3, 0.22, 0.26, 0.18))
    table.auto_set_font_size(False)
    table.set_fontsize(10)
    table.scale(1.0, 1.25)
    for (r, c), cell in table.get_celld().items():
        cell.set_edgecolor("#DDDDDD")
        if r == 0:
            cell.set_text_props(fontweight="bold", color=OVERLAY if c == 2 else "black")
        else:
            cell.set_facecolor(colours[r - 1])
            if c == 0:
                cell.set_text_props(ha="left")
    sentence = counterfactual_sentence(feats, rv.feature_units, ds, sspan, acts, rv.action_units, da, aspan)
    engineered = engineered_sentence(rv.extras(method, episode, step), acts, rv.action_units, da, aspan)
    if engineered is None:
        txt.text(0.01, 0.5, _wrap(sentence, 115), fontsize=12, va="center", color="#222222")
    else:  # the surrogate searched in engineered features (e.g. the pendulum's angle): say it in those first
        txt.text(0.01, 0.72, _wrap(engineered, 115), fontsize=12, va="center", color="#222222")
        txt.text(0.01, 0.18, _wrap("In the black box's features: " + sentence, 140), fontsize=9.5, va="center",
                 color="#555555")
    fig.xai_sentence = sentence
    fig.xai_engineered_sentence = engineered
    return fig


def engineered_sentence(extras: dict, action_names: Sequence[str], action_units: Sequence[str], da: np.ndarray,
                         action_span: np.ndarray) -> str | None:
    """The sentence in the explainer's engineered features, when its ``extras`` record them.

    Reads ``engineered_names``/``engineered_units`` and the best counterfactual's
    ``details[0]["engineered_delta"]`` (as the counterfactual plugin records them).
    """
    names, details = extras.get("engineered_names"), extras.get("details")
    if not names or not isinstance(details, list) or not details or not isinstance(details[0], dict):
        return None
    delta = details[0].get("engineered_delta")
    if delta is None or len(delta) != len(names):
        return None
    units = list(extras.get("engineered_units") or [""] * len(names))
    ref = np.abs(np.asarray(extras.get("engineered_factual", np.ones(len(names))), dtype=np.float64))
    return counterfactual_sentence(names, units, np.asarray(delta, dtype=np.float64), np.maximum(ref, 1.0),
                                   action_names, action_units, da, action_span)
