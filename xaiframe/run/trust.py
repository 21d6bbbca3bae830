"""Trust in a surrogate's explanation of one step: its gap to the agent's action, and the verdict.

A surrogate attribution method (``tags.surrogate``, e.g. the LMT) explains
its own model, not the agent: its attributions tell the agent's story only
where that model predicts what the agent did. This module is the one place
that measures it, for the runner (per step, after the timed explanation) and
for the summary and the views (from the records, also of runs written
before these columns existed).

Per step and output ``o``:

``gap.<o>``
    surrogate prediction - agent action, in the action's physical unit
    (signed: positive when the surrogate predicts more than the agent did).
``gap_pct.<o>``
    ``|gap| / (action_high - action_low) * 100``.
``trusted``
    1 when ``gap_pct <= 100 * threshold`` on every output, else 0 (also
    when the surrogate gave no prediction, or a non-finite one: what cannot
    be checked is not trusted).
``trust_reason``
    empty when trusted, else e.g. ``"a2 off by 47.9 % of range (threshold
    5 %)"``, the outputs over the threshold worst first.

For a discrete-action agent (its outputs are one Q-value, probability or
log-probability per action, :mod:`xaiframe.agents.discrete`; ``assess(...,
discrete=True)``) a step is trusted only when, besides the gaps, the
surrogate's argmax is the agent's: the action it would pick is the one the
agent picked (``Assessment.agent_choice``/``surrogate_choice``; the reason
says e.g. ``"picks p.1, the agent p.0"``); :func:`choice_extras` is what a
record's ``extras`` carries of it. Continuous agents are assessed as before.

For a counterfactual surrogate (``cfe``) the factual gap is the tree's
prediction at the factual state (``extras["surrogate_action"]``) against the
agent's action, and ``cf_gap.<o>``/``cf_gap_pct.<o>`` compare the tree's
prediction at the best counterfactual (``Counterfactual.surrogate_action``)
with the black box's action there (``cf_action``). The counterfactual gap is
not part of ``trusted``: the counterfactual's action is the black box's own,
confirmed by querying it, so what the explanation says is true whatever the
tree predicted there; the cf gap only says how well the tree guided the
search to it (see docs/trust.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

__all__ = ["DEFAULT_TRUST_THRESHOLD", "Assessment", "check_trust_threshold", "action_span", "gaps", "verdict",
           "assess", "untrusted_label", "record_gaps", "format_pct", "choice_extras"]

#: default threshold: a surrogate is trusted on a step when it is within 5 % of every action's range
DEFAULT_TRUST_THRESHOLD = 0.05


def check_trust_threshold(value: Any, what: str = "trust_threshold") -> float:
    """``value`` as a fraction of the action range in (0, 1]; ``ValueError`` naming ``what`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} must be a number in (0, 1] (a fraction of the action range, e.g. 0.05), "
                         f"got {value!r}")
    v = float(value)
    if not math.isfinite(v) or not 0.0 < v <= 1.0:
        raise ValueError(f"{what} must be in (0, 1] (a fraction of the action range, e.g. 0.05 for 5 %), got {v!r}")
    return v


def action_span(low: Any, high: Any) -> np.ndarray:
    """``high - low`` per action; 1 where the range is empty or not finite (so a percentage stays defined)."""
    span = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    return np.where(np.isfinite(span) & (span > 0), span, 1.0)


def gaps(prediction: Any, action: Any, low: Any, high: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(prediction - action, |prediction - action| / span * 100)``, row-wise for ``(n, n_out)`` or one row."""
    pred = np.asarray(prediction, dtype=np.float64)
    act = np.asarray(action, dtype=np.float64)
    gap = pred - act
    return gap, 100.0 * np.abs(gap) / action_span(low, high)


def format_pct(v: float) -> str:
    """A percentage for sentences: one decimal (``47.9``), none from 100 on."""
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}"


def verdict(gap_pct: Any, output_names: Sequence[str], threshold: float) -> tuple[bool, str]:
    """``(trusted, reason)`` for one step's ``gap_pct`` (one value per output) at ``threshold`` (a fraction)."""
    g = np.asarray(gap_pct, dtype=np.float64).reshape(-1)
    thr = 100.0 * float(threshold)
    thr_txt = f"threshold {thr:g} %"
    if g.size != len(output_names):
        raise ValueError(f"gap_pct has {g.size} values for {len(output_names)} outputs")
    if not np.all(np.isfinite(g)):
        missing = [o for o, v in zip(output_names, g) if not math.isfinite(v)]
        return False, f"no finite surrogate prediction for {', '.join(missing)} ({thr_txt})"
    over = np.flatnonzero(g > thr)
    if over.size == 0:
        return True, ""
    order = over[np.argsort(-g[over], kind="stable")]
    parts = [f"{output_names[i]} off by {format_pct(g[i])} %" for i in order]
    return False, ", ".join(parts) + f" of range ({thr_txt})"


@dataclass
class Assessment:
    """One step's trust columns (see the module docstring); ``cf_*`` only for counterfactual surrogates."""

    gap: np.ndarray
    gap_pct: np.ndarray
    trusted: bool
    reason: str
    cf_gap: np.ndarray | None = None
    cf_gap_pct: np.ndarray | None = None
    #: discrete agents only: the agent's chosen output (its argmax) and the surrogate's (None: no prediction)
    agent_choice: int | None = None
    surrogate_choice: int | None = None

    @property
    def worst(self) -> tuple[int, float]:
        """``(output index, gap_pct)`` of the largest gap (NaN counts as the largest)."""
        g = np.where(np.isfinite(self.gap_pct), self.gap_pct, np.inf)
        i = int(np.argmax(g))
        return i, float(self.gap_pct[i])


def _vector_or_nan(v: Any, n: int) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1) if v is not None else None
    except (TypeError, ValueError):
        a = None
    return a if a is not None and a.shape == (n,) else np.full(n, np.nan)


def assess(explanation: Any, action: Any, low: Any, high: Any, output_names: Sequence[str],
           threshold: float, discrete: bool = False) -> Assessment:
    """The trust columns of one surrogate explanation of a step whose agent action was ``action``.

    An attribution explanation's ``prediction`` is the surrogate's output; a
    counterfactual explanation's factual surrogate output is
    ``extras["surrogate_action"]`` and its best counterfactual's
    ``surrogate_action``/``cf_action`` give the cf gap. A missing prediction
    gives NaN gaps and an untrusted step. ``discrete``: the outputs are a discrete agent's per-action values
    and the surrogate must also pick the agent's action (module docstring).
    """
    n = len(output_names)
    if getattr(explanation, "kind", None) == "counterfactual":
        extras = explanation.extras if isinstance(getattr(explanation, "extras", None), dict) else {}
        pred = _vector_or_nan(extras.get("surrogate_action"), n)
        best = explanation.best
        if best is not None:
            cf_gap, cf_pct = gaps(_vector_or_nan(best.surrogate_action, n), _vector_or_nan(best.cf_action, n), low,
                                  high)
        else:
            cf_gap = cf_pct = np.full(n, np.nan)
    else:
        pred = _vector_or_nan(getattr(explanation, "prediction", None), n)
        cf_gap = cf_pct = None
    gap, pct = gaps(pred, np.asarray(action, dtype=np.float64).reshape(-1), low, high)
    trusted, reason = verdict(pct, output_names, threshold)
    if not np.any(np.isfinite(pred)):
        reason = ("the explanation carries no surrogate prediction to compare with the agent's action "
                  f"(threshold {100.0 * threshold:g} %)")
    if not discrete:
        return Assessment(gap, pct, trusted, reason, cf_gap, cf_pct)
    agent = int(np.argmax(np.asarray(action, dtype=np.float64).reshape(-1)))
    own = int(np.argmax(pred)) if np.all(np.isfinite(pred)) else None
    if own is not None and own != agent:
        picks = f"picks {output_names[own]}, the agent {output_names[agent]}"
        reason = picks if trusted else f"{reason}; {picks}"
        trusted = False
    return Assessment(gap, pct, trusted, reason, cf_gap, cf_pct, agent, own)


def choice_extras(action: Any, output_names: Sequence[str], assessment: Assessment | None = None) -> dict[str, Any]:
    """What a discrete agent's record marks: ``chosen_action`` (the agent's argmax output), and for a surrogate
    ``surrogate_choice`` and ``choice_agrees`` (its argmax, and whether it is the agent's)."""
    out: dict[str, Any] = {"chosen_action": output_names[int(np.argmax(np.asarray(action, dtype=np.float64)))]}
    if assessment is not None and assessment.surrogate_choice is not None:
        out["surrogate_choice"] = output_names[assessment.surrogate_choice]
        out["choice_agrees"] = assessment.surrogate_choice == assessment.agent_choice
    return out


def untrusted_label(method: str, output: str, pct: float) -> str:
    """The label views put on an untrusted step: ``"UNTRUSTED: lmt off by 48 % of range on a2"``."""
    if not math.isfinite(pct):
        return f"UNTRUSTED: {method} gave no prediction to check"
    return f"UNTRUSTED: {method} off by {pct:.0f} % of range on {output}"


def record_gaps(df: Any, kind: str, output_names: Sequence[str], low: Any, high: Any,
                threshold: float) -> dict[str, np.ndarray] | None:
    """Gaps and verdicts of a surrogate's successful records ``df`` (a records table, ``ok`` rows only).

    Returns ``{"gap", "gap_pct" (n, n_out), "trusted" (n,) bool, "cf_gap_pct" (n, n_out) or None}``:
    the recorded ``gap.*``/``gap_pct.*``/``trusted`` columns when the run wrote them; for runs written
    before them, an attribution surrogate's gap is derived from its ``pred.*`` and ``action.*``
    columns with this module's definition at ``threshold``; ``None`` when neither is possible (a
    counterfactual surrogate's old records carry no factual prediction).
    """
    outs = list(output_names)
    gap_cols = [f"gap.{o}" for o in outs]
    if all(c in df.columns for c in gap_cols):
        gap = df[gap_cols].to_numpy(dtype=np.float64)
        pct_cols = [f"gap_pct.{o}" for o in outs]
        pct = df[pct_cols].to_numpy(dtype=np.float64) if all(c in df.columns for c in pct_cols) else \
            gaps(gap, 0.0, low, high)[1]
        if "trusted" in df.columns:
            trusted = df["trusted"].to_numpy(dtype=np.float64) == 1
        else:
            trusted = np.array([verdict(r, outs, threshold)[0] for r in pct], dtype=bool)
        cf_cols = [f"cf_gap_pct.{o}" for o in outs]
        cf = df[cf_cols].to_numpy(dtype=np.float64) if all(c in df.columns for c in cf_cols) else None
        return {"gap": gap, "gap_pct": pct, "trusted": trusted, "cf_gap_pct": cf}
    pred_cols = [f"pred.{o}" for o in outs]
    if kind != "attribution" or not all(c in df.columns for c in pred_cols):
        return None
    gap, pct = gaps(df[pred_cols].to_numpy(dtype=np.float64),
                    df[[f"action.{o}" for o in outs]].to_numpy(dtype=np.float64), low, high)
    trusted = np.array([verdict(r, outs, threshold)[0] for r in pct], dtype=bool)
    return {"gap": gap, "gap_pct": pct, "trusted": trusted, "cf_gap_pct": None}
