"""Comparison metrics computed from a run's records: latency, deadline misses, smoothness.

Smoothness is measured on L1-normalised attributions (each output's row
divided by the sum of its absolute values, Paper A eq. 8 form), so methods
whose raw attributions have different scales are comparable:

``mean_abs_change``
    mean over consecutive steps (within an episode) of
    ``sum_f |phi_t - phi_{t-1}|``, averaged over outputs; 0 = constant
    explanation, 2 = a complete flip of every output's attribution.
``lipschitz_median``
    median over consecutive steps of ``||Delta phi||_2 / ||Delta state||_2``
    (``phi`` flattened over outputs; steps where the state did not move are
    skipped): how much the explanation moves per unit of state change.

Read them next to how much the agent's action itself moves
(:func:`action_change`): an explanation that faithfully follows a chattering
policy is not smooth, and that is not the explainer's fault.

Trust (:mod:`xaiframe.run.trust`): a surrogate method's entry gets ``episode_fidelity``,
its gap to the agent on the explained steps, computed from the records' ``gap.*``,
``gap_pct.*`` and ``trusted`` columns (:func:`episode_fidelity`), and with a
fallback configured ``fallback``, how often and how fast the fallback ran
(:func:`fallback_stats`).

Faithfulness (:mod:`xaiframe.run.faithfulness`, measured on the black box by the runner and
streamed to ``metrics.csv``): an attribution method's entry gets ``faithfulness``, the means
over the measured steps of each metric (:func:`faithfulness_summary`, computed from
``metrics.csv`` only, NaN left out), and ``action_smoothness`` (:func:`action_smoothness_summary`,
from its records and the trajectory's actions: does the explanation move when the action moves).

Failures: each method's entry has ``errors`` (records with ``ok = 0``),
``first_error`` (the message of the earliest failed step, ``None`` when none
failed) and ``failed`` (no successful step while there were steps). Records
of a step that has no trajectory row (the step in progress when a run was
interrupted) are left out by the runner with :func:`records_in_trajectory`.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import pandas as pd

from xaiframe.run.faithfulness import FAST_METRICS, FULL_METRICS, action_smoothness
from xaiframe.run.trust import record_gaps

__all__ = ["latency_stats", "smoothness", "action_change", "summarize_method", "records_in_trajectory",
           "episode_fidelity", "fallback_stats", "FAITHFULNESS_METRICS", "metric_names", "faithfulness_summary",
           "metrics_cost", "action_smoothness_summary"]


def _step_keys(df: pd.DataFrame) -> pd.MultiIndex:
    ep = pd.to_numeric(df["episode"], errors="coerce").to_numpy(dtype=np.float64)
    st = pd.to_numeric(df["step"], errors="coerce").to_numpy(dtype=np.float64)
    return pd.MultiIndex.from_arrays([ep, st])


def records_in_trajectory(records: pd.DataFrame, trajectory: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``records`` whose ``(episode, step)`` is a row of ``trajectory``.

    A step's records are written before its trajectory row, so a run stopped
    mid-step can hold records of a step that never finished; counting only
    steps in the trajectory keeps ``steps == n + errors`` for every method.
    """
    if records.empty:
        return records
    if trajectory.empty:
        return records.iloc[:0]
    keep = _step_keys(records).isin(_step_keys(trajectory))
    return records if keep.all() else records[keep]


def latency_stats(latency_s: np.ndarray) -> dict[str, float]:
    lat = np.asarray(latency_s, dtype=np.float64)
    lat = lat[np.isfinite(lat)]
    if lat.size == 0:
        return {k: float("nan") for k in ("mean", "p50", "p95", "p99", "max")}
    return {
        "mean": float(lat.mean()),
        "p50": float(np.percentile(lat, 50)),
        "p95": float(np.percentile(lat, 95)),
        "p99": float(np.percentile(lat, 99)),
        "max": float(lat.max()),
    }


def _normalised(attr: np.ndarray) -> np.ndarray:
    """(n, n_outputs, n_features) -> rows divided by their L1 norm (zero rows stay zero)."""
    norm = np.abs(attr).sum(axis=2, keepdims=True)
    return np.divide(attr, norm, out=np.zeros_like(attr), where=norm > 0)


def smoothness(episodes: np.ndarray, states: np.ndarray, attributions: np.ndarray,
               steps: np.ndarray | None = None) -> dict[str, float]:
    """Smoothness of attributions ``(n, n_outputs, n_features)`` over ordered steps of ``episodes``.

    With ``steps``, only records of consecutive steps are compared (a failed or, in a live run, skipped
    step breaks the sequence instead of joining its neighbours into one larger change).
    """
    phi = _normalised(np.asarray(attributions, dtype=np.float64))
    ep = np.asarray(episodes)
    same = ep[1:] == ep[:-1]
    if steps is not None:
        st = np.asarray(steps)
        same = same & (st[1:] == st[:-1] + 1)
    if phi.shape[0] < 2 or not same.any():
        return {"mean_abs_change": float("nan"), "lipschitz_median": float("nan")}
    d_phi = (phi[1:] - phi[:-1])[same]
    d_state = (np.asarray(states)[1:] - np.asarray(states)[:-1])[same]
    l1 = np.abs(d_phi).sum(axis=2).mean(axis=1)
    num = np.sqrt((d_phi.reshape(len(d_phi), -1) ** 2).sum(axis=1))
    den = np.sqrt((d_state ** 2).sum(axis=1))
    moved = den > 0
    return {
        "mean_abs_change": float(l1.mean()),
        "lipschitz_median": float(np.median(num[moved] / den[moved])) if moved.any() else float("nan"),
    }


def action_change(episodes: np.ndarray, actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> dict[str, Any]:
    """Mean ``|a_t - a_{t-1}|`` over consecutive steps within an episode, in fractions of each action's range.

    ``per_action`` per output, ``mean_abs_change`` their mean (0 = the action
    never moves, 1 = it jumps across its whole range every step).
    """
    a = np.asarray(actions, dtype=np.float64)
    ep = np.asarray(episodes)
    span = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    span = np.where(np.isfinite(span) & (span > 0), span, 1.0)
    same = ep[1:] == ep[:-1] if len(ep) > 1 else np.zeros(0, dtype=bool)
    if a.ndim != 2 or not same.any():
        return {"mean_abs_change": float("nan"), "per_action": [float("nan")] * (a.shape[1] if a.ndim == 2 else 0)}
    d = (np.abs(a[1:] - a[:-1])[same] / span).mean(axis=0)
    return {"mean_abs_change": float(d.mean()), "per_action": [float(v) for v in d]}


def summarize_method(df: pd.DataFrame, kind: str, feature_names: Sequence[str], output_names: Sequence[str],
                     control_period_s: float, n_steps: int | None = None) -> dict[str, Any]:
    """One method's ``summary.json`` entry from its records.

    ``n_steps``: the run's number of steps (default: the number of records),
    for ``failed`` = no successful record while there were steps.
    """
    ok = pd.to_numeric(df["ok"], errors="coerce").fillna(0).to_numpy() == 1
    good = df[ok].sort_values(["episode", "step"])
    bad = df[~ok]
    first_error = None
    if len(bad):
        bad = bad.sort_values(["episode", "step"], kind="stable")
        first_error = str(bad["error"].iloc[0]) if "error" in bad else ""
        first_error = first_error or "error record without a message"
    steps = len(df) if n_steps is None else int(n_steps)
    lat = good["latency_s"].to_numpy(dtype=np.float64)
    entry: dict[str, Any] = {
        "kind": kind,
        "n": int(ok.sum()),
        "errors": int((~ok).sum()),
        "first_error": first_error,
        "failed": bool(steps > 0 and int(ok.sum()) == 0),
        "latency_s": latency_stats(lat),
        "deadline_miss_rate": float(np.mean(lat > control_period_s)) if lat.size else float("nan"),
    }
    if kind == "attribution":
        cols = [f"attr.{o}.{f}" for o in output_names for f in feature_names]
        attr = good[cols].to_numpy(dtype=np.float64).reshape(len(good), len(output_names), len(feature_names))
        states = good[[f"state.{f}" for f in feature_names]].to_numpy(dtype=np.float64)
        entry["smoothness"] = smoothness(good["episode"].to_numpy(), states, attr, good["step"].to_numpy())
    else:
        found = good["found"].astype(float).to_numpy() if len(good) else np.zeros(0)
        feas = good["feasible"].astype(float).to_numpy() if len(good) else np.zeros(0)
        entry["found_rate"] = float(found.mean()) if found.size else float("nan")
        entry["validity_rate"] = float(good["valid"].astype(float).mean()) if len(good) else float("nan")
        entry["feasibility_rate"] = float(feas[found > 0].mean()) if (found > 0).any() else float("nan")
        ls = pd.to_numeric(good["leaves_searched"], errors="coerce")
        entry["leaves_searched"] = float(ls.mean()) if ls.notna().any() else float("nan")
    return entry


def _ok_rows(df: pd.DataFrame) -> pd.DataFrame:
    ok = pd.to_numeric(df["ok"], errors="coerce").fillna(0).to_numpy() == 1
    return df[ok].sort_values(["episode", "step"], kind="stable")


def _gap_stats(gap: np.ndarray | None, pct: np.ndarray, outputs: Sequence[str], thr_pct: float,
               untrusted: np.ndarray | None) -> dict[str, Any]:
    """Per output MAE/max (physical and % of range) over the finite rows; worst output by MAE %."""
    per: dict[str, Any] = {}
    for j, o in enumerate(outputs):
        p = pct[:, j]
        fin = np.isfinite(p)
        entry: dict[str, Any] = {}
        if gap is not None:
            a = np.abs(gap[:, j])
            entry["mae"] = float(a[fin].mean()) if fin.any() else float("nan")
            entry["max"] = float(a[fin].max()) if fin.any() else float("nan")
        entry["mae_pct"] = float(p[fin].mean()) if fin.any() else float("nan")
        entry["max_pct"] = float(p[fin].max()) if fin.any() else float("nan")
        if untrusted is not None:  # over the threshold on this output (no finite gap counts as over)
            entry["untrusted_share"] = float(np.mean(~(p <= thr_pct))) if len(p) else float("nan")
        per[o] = entry
    maes = [per[o]["mae_pct"] for o in outputs]
    finite = [i for i, v in enumerate(maes) if np.isfinite(v)]
    worst = max(finite, key=lambda i: maes[i]) if finite else None
    out: dict[str, Any] = {"n": int(len(pct)), "outputs": per,
                           "worst_output": None if worst is None else outputs[worst],
                           "worst_mae_pct": float("nan") if worst is None else float(maes[worst])}
    if untrusted is not None:
        out["untrusted_share"] = float(untrusted.mean()) if len(untrusted) else float("nan")
    return out


def episode_fidelity(df: pd.DataFrame, kind: str, output_names: Sequence[str], action_low: Any, action_high: Any,
                     threshold: float) -> dict[str, Any] | None:
    """A surrogate's fidelity on the explained steps, from its records (``ok`` rows; see :mod:`xaiframe.run.trust`).

    ``{"threshold_pct", "n", "outputs": {o: {"mae", "mae_pct", "max", "max_pct", "untrusted_share"}},
    "worst_output", "worst_mae_pct", "untrusted_share"}``: ``mae``/``max`` of ``|gap|`` in the
    action's unit, ``*_pct`` in % of its range, ``untrusted_share`` per output the share of steps
    over the threshold on that output and overall the share of steps with ``trusted = 0``; the
    worst output is the one with the largest ``mae_pct``. A counterfactual surrogate adds
    ``"counterfactual"``: the same MAE/max % of ``cf_gap_pct`` over the steps with a counterfactual
    (not part of ``trusted``). ``None`` when the records hold no gap and none can be derived.
    """
    outs = list(output_names)
    good = _ok_rows(df)
    g = record_gaps(good, kind, outs, action_low, action_high, threshold)
    if g is None:
        return None
    thr_pct = 100.0 * float(threshold)
    entry: dict[str, Any] = {"threshold_pct": thr_pct}
    entry.update(_gap_stats(g["gap"], g["gap_pct"], outs, thr_pct, ~g["trusted"]))
    if g["cf_gap_pct"] is not None:
        cf = g["cf_gap_pct"]
        has = np.isfinite(cf).all(axis=1)
        entry["counterfactual"] = _gap_stats(None, cf[has], outs, thr_pct, None)
    return entry


def fallback_stats(df: pd.DataFrame | None, method: str, n_steps: int, control_period_s: float) -> dict[str, Any]:
    """How often the fallback ran for one surrogate: ``{"method", "runs", "share", "errors", "latency_s",
    "deadline_miss_rate"}`` from its fallback records (``runs`` counts every row, ``share`` = runs / steps)."""
    rows = df if df is not None else pd.DataFrame({"ok": [], "latency_s": []})
    ok = pd.to_numeric(rows["ok"], errors="coerce").fillna(0).to_numpy() == 1 if len(rows) else np.zeros(0, bool)
    lat = rows["latency_s"].to_numpy(dtype=np.float64)[ok] if len(rows) else np.zeros(0)
    return {"method": method, "runs": int(len(rows)), "share": float(len(rows) / n_steps) if n_steps else float("nan"),
            "errors": int((~ok).sum()), "latency_s": latency_stats(lat),
            "deadline_miss_rate": float(np.mean(lat > control_period_s)) if lat.size else float("nan")}


# --------------------------------------------------------------------------- faithfulness (metrics.csv)
#: summary / metrics.csv name of each :mod:`xaiframe.run.faithfulness` metric, in table order
FAITHFULNESS_METRICS = {"correlation": "correlation", "infidelity": "infidelity",
                        "infidelity_scaled": "infidelity_scaled", "deletion": "deletion_auc",
                        "max_sensitivity": "max_sensitivity"}


def metric_names(level: str) -> list[str]:
    """The metrics.csv / summary names of a level's metrics (``"none"``: none)."""
    module = {"fast": FAST_METRICS, "full": FULL_METRICS}.get(level, ())
    return [FAITHFULNESS_METRICS[m] for m in module]


def _nanmean(v: Any) -> float:
    a = np.asarray(v, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def faithfulness_summary(rows: pd.DataFrame, output_names: Sequence[str], level: str, every: int) -> dict[str, Any]:
    """One method's ``faithfulness`` entry from its ``metrics.csv`` rows: means over the measured steps.

    ``{"correlation", "infidelity", "infidelity_scaled", "deletion_auc", "max_sensitivity",
    "per_output": {metric: {output: mean}}, "steps", "level", "every"}``; each mean leaves NaN
    steps out (NaN when no step has a value; ``max_sensitivity`` is NaN at level ``fast``).
    """
    out: dict[str, Any] = {}
    per: dict[str, Any] = {}
    for m in FAITHFULNESS_METRICS.values():
        out[m] = _nanmean(rows[m]) if m in rows.columns else float("nan")
        if m in rows.columns:
            per[m] = {o: _nanmean(rows[f"{m}.{o}"]) if f"{m}.{o}" in rows.columns else float("nan")
                      for o in output_names}
    out["per_output"] = per
    out["steps"] = int(len(rows))
    out["level"] = level
    out["every"] = int(every)
    return out


def metrics_cost(metrics: pd.DataFrame, level: str, every: int) -> dict[str, Any]:
    """The run's ``metrics`` entry: level, every, measured steps and the cost per measured step.

    ``evaluations_per_step`` / ``seconds_per_step``: means over the measured steps of the step's
    black-box rows and wall time (all methods together); ``seconds_sensitivity_per_step``: per method
    the mean time of its max-sensitivity re-explanations (level ``full``).
    """
    steps = metrics.drop_duplicates(["episode", "step"]) if len(metrics) else metrics
    out: dict[str, Any] = {"level": level, "every": int(every), "steps": int(len(steps)),
                           "evaluations_per_step": _nanmean(steps["n_evaluations"]) if len(steps) else float("nan"),
                           "seconds_per_step": _nanmean(steps["seconds"]) if len(steps) else float("nan")}
    if level == "full" and "seconds_sensitivity" in metrics.columns:
        out["seconds_sensitivity_per_step"] = {
            str(m): _nanmean(g["seconds_sensitivity"]) for m, g in metrics.groupby("method", sort=True)}
    return out


def action_smoothness_summary(records: pd.DataFrame, trajectory: pd.DataFrame, feature_names: Sequence[str],
                              output_names: Sequence[str], action_low: Any, action_high: Any) -> dict[str, Any]:
    """:func:`xaiframe.run.faithfulness.action_smoothness` of one attribution method's ``ok`` records.

    The action is the trajectory's (joined on episode and step); consecutive means consecutive step
    numbers of one episode, so a failed step breaks the sequence instead of joining its neighbours.
    ``{"tracking", "change_per_action", "still_change", "per_output": {metric: {output: v}}, "steps"}``.
    """
    outs = list(output_names)
    good = _ok_rows(records)
    acts = trajectory[["episode", "step", *(f"action.{o}" for o in outs)]]
    joined = good[["episode", "step", *(f"attr.{o}.{f}" for o in outs for f in feature_names)]].merge(
        acts, on=["episode", "step"], how="inner", sort=True)
    ep = joined["episode"].to_numpy(dtype=np.int64)
    st = joined["step"].to_numpy(dtype=np.int64)
    new = np.ones(len(joined), dtype=bool)
    new[1:] = (ep[1:] != ep[:-1]) | (st[1:] != st[:-1] + 1)
    segment = np.cumsum(new)
    attr = joined[[f"attr.{o}.{f}" for o in outs for f in feature_names]].to_numpy(dtype=np.float64)
    attr = attr.reshape(len(joined), len(outs), len(feature_names))
    a = joined[[f"action.{o}" for o in outs]].to_numpy(dtype=np.float64)
    with np.errstate(all="ignore"):
        res = action_smoothness(segment, attr, a, np.asarray(action_low, dtype=np.float64),
                                np.asarray(action_high, dtype=np.float64))
    keys = ("tracking", "change_per_action", "still_change")
    out: dict[str, Any] = {k: float(res[k]["combined"]) for k in keys}
    out["per_output"] = {k: {o: float(v) for o, v in zip(outs, res[k]["per_output"])} for k in keys}
    out["steps"] = int(res["steps"])
    return out
