"""The tree path view (Paper A Fig. 2a): the decision path of one step from the root to its leaf.

Read from the records' ``extras`` only (``path``: a list of
``{node, feature, threshold, went_left}``; ``leaf``; ``coef`` and
``intercept`` of the leaf's linear functions), so any surrogate that records
its path this way can be drawn and the core never imports a plugin. Each
decision shows the test, the state's value and the side taken; the leaf box
lists its linear function per action, terms ordered by how much they
contribute at this state.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import FancyBboxPatch

from xaiframe.viz.data import RunView, load_run
from xaiframe.viz.style import POSITIVE, new_figure

#: text colour of "no, right" (a darker orange than the bars, readable on white)
_RIGHT_TEXT = "#A65E00"

__all__ = ["tree_path_view", "leaf_function_text", "has_tree_path"]


def has_tree_path(rv: RunView, method: str) -> bool:
    """True when ``method``'s records carry a decision path in ``extras``."""
    df = rv.records.get(method)
    if df is None or "extras" not in df.columns or df.empty:
        return False
    first = df.loc[df["ok"].astype(int) == 1, "extras"]
    return bool(len(first)) and isinstance(first.iloc[0], str) and '"path"' in first.iloc[0]


def leaf_function_text(output: str, coef: np.ndarray, intercept: float, feature_names: list[str],
                       state: np.ndarray, max_terms: int = 4) -> str:
    """``"f1 = 40.2 + 0.12·x~ − 3.1·psi~ (+2 more)"``, the terms contributing most at ``state`` first."""
    contrib = np.abs(coef * state)
    order = [i for i in np.argsort(-contrib) if coef[i] != 0.0]
    parts = [f"{intercept:.3g}"]
    for i in order[:max_terms]:
        sign = "−" if coef[i] < 0 else "+"
        parts.append(f"{sign} {abs(coef[i]):.3g}·{feature_names[i]}")
    more = len(order) - max_terms
    return f"{output} = " + " ".join(parts) + (f"  (+{more} more)" if more > 0 else "")


def feature_name(step: dict[str, Any], feature_names: list[str]) -> str:
    f = step.get("feature", step.get("feature_name"))
    if isinstance(f, (int, np.integer)) and not isinstance(f, bool):
        if not 0 <= int(f) < len(feature_names):
            raise ValueError(f"path step names feature index {f}, but there are {len(feature_names)} features")
        return feature_names[int(f)]
    if f not in feature_names:
        raise ValueError(f"path step names feature {f!r}, which is not a feature of this run")
    return str(f)


def _draw_path(ax: Any, y: float, path: list[dict[str, Any]], leaf: Any, fn_lines: list[str], feats: list[str],
               units: list[str], state: np.ndarray, leaf_title: str) -> float:
    """Draw one root-to-leaf chain starting at height ``y`` (inches from the top); returns the next free ``y``."""
    n = len(path)
    for k, p in enumerate(path):
        f = feature_name(p, feats)
        i = feats.index(f)
        thr = float(p["threshold"])
        left = bool(p["went_left"])
        unit = units[i] if units[i] not in ("", "-") else ""
        colour = POSITIVE if left else _RIGHT_TEXT
        x0 = 0.4 + 0.15 * min(k, 5)
        ax.add_patch(FancyBboxPatch((x0, y - 0.22), 3.0, 0.44, boxstyle="round,pad=0.02,rounding_size=0.08",
                                    fc="#F5F5F5", ec="#999999", lw=1))
        ax.text(x0 + 0.12, y, f"node {p.get('node', '?')}:  {f} ≤ {thr:.4g} {unit}", fontsize=10, va="center")
        ax.text(x0 + 3.12, y, f"{f} = {state[i]:.4g} {unit}  →  {'yes, left' if left else 'no, right'}",
                fontsize=9.5, va="center", color=colour, fontweight="bold")
        ax.annotate("", xy=(x0 + 0.35, y + 0.4), xytext=(x0 + 0.35, y + 0.22),
                    arrowprops=dict(arrowstyle="-|>", color="#777777", lw=1.2))
        y += 0.62
    lx = 0.4 + 0.15 * min(n, 5)
    box_h = 0.5 + 0.3 * len(fn_lines)
    ax.add_patch(FancyBboxPatch((lx, y - 0.22), 7.3 - lx, box_h, boxstyle="round,pad=0.02,rounding_size=0.08",
                                fc="#E8F1F8", ec=POSITIVE, lw=1.5))
    ax.text(lx + 0.12, y + 0.03, f"leaf {leaf}" + leaf_title, fontsize=10, fontweight="bold", va="center")
    for j, line in enumerate(fn_lines):
        ax.text(lx + 0.3, y + 0.33 + 0.3 * j, line, fontsize=9, va="center", family="monospace")
    return y + box_h + 0.35


def tree_path_view(run: str | Path | RunView, method: str, step: int | None = None, *, episode: int = 0,
                   dpi: float = 100.0) -> Figure:
    """Root-to-leaf decisions of one step (default: the last) and the leaf's linear functions.

    A surrogate with one tree per output (``path`` a list of paths, ``leaf`` a
    list) gets one chain per output, each with that output's function.
    """
    rv = load_run(run)
    step = rv.step_index(step, episode)
    extras = rv.extras(method, episode, step)
    path = extras.get("path")
    if not isinstance(path, list):
        raise ValueError(f"{method}'s records have no decision path in extras (is it a tree surrogate?)")
    row = rv.row(method, episode, step)
    feats, units, outs = rv.feature_names, rv.feature_units, rv.action_names
    state = np.array([row[f"state.{f}"] for f in feats], dtype=np.float64)
    coef = np.asarray(extras.get("coef", []), dtype=np.float64)
    icpt = np.asarray(extras.get("intercept", []), dtype=np.float64).reshape(-1)
    has_fn = coef.shape == (len(outs), len(feats)) and icpt.shape == (len(outs),)
    fns = [leaf_function_text(o, coef[j], float(icpt[j]), feats, state) for j, o in enumerate(outs)] if has_fn else []
    separate = bool(path) and isinstance(path[0], list)
    if separate:
        leaves = extras.get("leaf") if isinstance(extras.get("leaf"), list) else ["?"] * len(path)
        chains = [(p, lf, fns[j:j + 1] if fns else [], f" ({outs[j]}'s tree)" if j < len(outs) else "")
                  for j, (p, lf) in enumerate(zip(path, leaves))]
    else:
        chains = [(path, extras.get("leaf", "?"), fns, ": linear function per action" if fns else "")]
    height = 0.9 + sum(0.62 * len(c[0]) + 0.85 + 0.3 * len(c[2]) for c in chains)
    fig = new_figure(8.0, height, dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, 8.0)
    ax.set_ylim(height, 0)
    ax.axis("off")
    ax.text(0.25, 0.45, f"{method} · decision path at step {step} (t = {float(row['sim_time_s']):.1f} s)",
            fontsize=12, va="center")
    y = 1.0
    for p, lf, lines, title in chains:
        y = _draw_path(ax, y, p, lf, lines, feats, units, state, title)
    return fig
