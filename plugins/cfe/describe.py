"""Counterfactuals in words: "if theta_dot had been 0.8 rad/s higher, torque would have been 1.1 N·m lower".

:func:`describe` turns one counterfactual's deltas into that sentence (only
the features and actions that changed; engineered features such as the
pendulum's angle when the tree was built on them, because "theta 0.3 rad
higher" reads better than two tip coordinates); :func:`format_explanation`
is the CLI's multi-line view: the state, every counterfactual with its
flags, the black box's and the tree's actions, and the search statistics or
the reason nothing was found.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from xaiframe import CounterfactualExplanation

__all__ = ["describe", "format_explanation"]


def _num(v: float) -> str:
    return f"{abs(v):.3g}"


def _changes(names: Sequence[str], units: Sequence[str], deltas: np.ndarray, ref: np.ndarray,
             verb: str) -> list[str]:
    """``["theta_dot had been 0.8 rad/s higher", "x 0.1 m lower"]``: the verb only on the first change."""
    parts = []
    for n, u, d, r in zip(names, units, deltas, ref):
        if abs(d) <= 1e-9 * (1.0 + abs(r)):
            continue
        unit = f" {u}" if u else ""
        lead = f"{n} {verb} " if not parts else f"{n} "
        parts.append(f"{lead}{_num(d)}{unit} {'higher' if d > 0 else 'lower'}")
    return parts


def _join(parts: list[str]) -> str:
    if len(parts) <= 1:
        return "".join(parts)
    return ", ".join(parts[:-1]) + " and " + parts[-1]


def describe(expl: CounterfactualExplanation, feature_units: Sequence[str] | None = None,
             action_units: Sequence[str] | None = None, which: int = 0, space: str = "auto") -> str:
    """One counterfactual of ``expl`` as a sentence.

    ``space='auto'`` uses the engineered features when the tree was built on
    them (``extras['engineered_names']``), ``'state'`` always the black box's
    features. Units default to empty (the explanation does not carry them).
    """
    if space not in ("auto", "state"):
        raise ValueError(f"space must be 'auto' or 'state', got {space!r}")
    if not expl.counterfactuals:
        return f"no counterfactual: {expl.message}" if expl.message else "no counterfactual"
    if not 0 <= which < len(expl.counterfactuals):
        raise ValueError(f"which={which} but the explanation has {len(expl.counterfactuals)} counterfactuals")
    cf = expl.counterfactuals[which]
    names, units = list(expl.feature_names), list(feature_units or [""] * len(expl.feature_names))
    deltas, ref = np.asarray(cf.delta_state), np.asarray(expl.state)
    ex = expl.extras
    details = ex.get("details") or []
    if space == "auto" and "engineered_names" in ex and which < len(details) and "engineered_delta" in details[which]:
        names, units = list(ex["engineered_names"]), list(ex.get("engineered_units") or [""] * len(names))
        deltas, ref = np.asarray(details[which]["engineered_delta"]), np.asarray(ex["engineered_factual"])
    if len(units) != len(names):
        raise ValueError(f"got {len(units)} feature units for {len(names)} features")
    a_units = list(action_units or [""] * len(expl.output_names))
    if len(a_units) != len(expl.output_names):
        raise ValueError(f"got {len(a_units)} action units for {len(expl.output_names)} actions")
    feats = _join(_changes(names, units, deltas, ref, "had been"))
    acts = _join(_changes(expl.output_names, a_units, np.asarray(cf.delta_action), np.asarray(expl.action),
                          "would have been"))
    cond = f"if {feats}" if feats else "without any change of state"
    result = acts if acts else "the action would have stayed the same"
    sentence = f"{cond}, {result}"
    if not cf.valid:
        sentence += " (not a valid counterfactual: the change is below the threshold)"
    if not cf.feasible:
        sentence += " (infeasible: the state violates a known constraint)"
    return sentence


def _fmt_vec(names: Sequence[str], values: np.ndarray, units: Sequence[str] | None = None) -> str:
    units = units or [""] * len(names)
    return ", ".join(f"{n}={v:.4g}{(' ' + u) if u else ''}" for n, v, u in zip(names, values, units))


def format_explanation(expl: CounterfactualExplanation, env: Any = None) -> str:
    """The CLI view of a counterfactual explanation; ``env`` (optional) supplies units."""
    f_units = tuple(getattr(env, "feature_units", ()) or ()) if env is not None else ()
    a_units = tuple(getattr(env, "action_units", ()) or ()) if env is not None else ()
    f_units = f_units if len(f_units) == len(expl.feature_names) else None
    a_units = a_units if len(a_units) == len(expl.output_names) else None
    ex = expl.extras
    lines = [f"state:  {_fmt_vec(expl.feature_names, expl.state, f_units)}",
             f"action: {_fmt_vec(expl.output_names, expl.action, a_units)} (black box)"]
    if ex.get("mode") == "contrast":
        lines.append(f"asked:  why this action and not {_fmt_vec(expl.output_names, np.asarray(ex['target']), a_units)}?")
    if not expl.found:
        lines.append(f"no valid counterfactual: {expl.message}")
    details = ex.get("details") or []
    for i, cf in enumerate(expl.counterfactuals):
        flags = ["valid" if cf.valid else "NOT valid", "feasible" if cf.feasible else "INFEASIBLE"]
        where = f"leaf {cf.leaf}"
        if i < len(details) and "tree_distance" in details[i]:
            where += f", {details[i]['tree_distance']} level(s) up the tree"
        if i < len(details) and details[i].get("stage") == "correction":
            where += ", found by correcting the leaf with the black box's own values"
        lines.append(f"counterfactual {i + 1} ({where}; {', '.join(flags)}):")
        lines.append("  " + describe(expl, f_units, a_units, which=i))
        lines.append(f"  cf state:  {_fmt_vec(expl.feature_names, cf.cf_state, f_units)}")
        lines.append(f"  cf action: {_fmt_vec(expl.output_names, cf.cf_action, a_units)} (black box)"
                     + (f"; tree predicted {_fmt_vec(expl.output_names, cf.surrogate_action, a_units)}"
                        if cf.surrogate_action is not None else ""))
    lines.append(f"searched {ex.get('leaves_searched', '?')} leaves, {ex.get('black_box_states', '?')} "
                 "black-box evaluations")
    return "\n".join(lines)
