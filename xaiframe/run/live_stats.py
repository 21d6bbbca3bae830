"""Figures of a live run: how much each method explained, how old its answers were, and how steady the loop was.

Per method (:func:`live_method_stats`, from the records): ``coverage`` (share
of the run's steps that got a successful explanation), ``explained``
(records, errors included), staleness p50/p95/p99/max (explanation end -
state time, successful records), ``deadline_miss_rate`` (share of
successful records whose staleness exceeds one period), ``skipped`` (states
the worker skipped: latest-wins), ``restarts`` (its worker restarted, for
any reason) with ``restart_reasons`` (``{"crash": n, "hang": n, "memory":
n}``, the reasons that occurred) and ``failed`` (why the method was given up,
when it was) when given ``run.json``'s entry of the worker, and, when the
explanations had a time budget, ``budget`` (the budget, share of explanations
that met it, and the mean of the method's quality estimate).

The loop (:func:`period_error_stats`): a control loop ticking at times
``t_k`` meant to be ``t_0 + k * period``; its *period error* at tick ``k`` is
``|(t_k - t_{k-1}) - period|`` and its *lateness* ``t_k - (t_0 + k period)``.
Both are reported as p50/p99/max in seconds.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from xaiframe.run.summary import latency_stats

__all__ = ["live_method_stats", "period_error_stats", "percentiles", "p50_p99_max"]


def percentiles(values: Any) -> dict[str, float]:
    """p50/p95/p99/max (and n) of the finite values, as the summary's latencies; NaN when there are none."""
    v = np.asarray(values, dtype=np.float64)
    stats = latency_stats(v)
    return {"n": int(np.isfinite(v).sum()), **{k: stats[k] for k in ("p50", "p95", "p99", "max")}}


def _budget_stats(extras: pd.Series) -> dict[str, Any] | None:
    budgets, met, quality = [], [], {}
    for text in extras:
        if not text:
            continue
        try:
            ex = json.loads(text)
        except ValueError:
            continue
        if not isinstance(ex, dict) or ex.get("time_budget_s") is None:
            continue
        budgets.append(float(ex["time_budget_s"]))
        met.append(bool(ex.get("budget_met", False)))
        q = ex.get("quality")
        if isinstance(q, dict):
            for k, v in q.items():
                if isinstance(v, (bool, int, float)):
                    quality.setdefault(k, []).append(float(v))
    if not budgets:
        return None
    return {"time_budget_s": float(np.median(budgets)), "met_rate": float(np.mean(met)),
            "quality_mean": {k: float(np.nanmean(v)) for k, v in quality.items()}}


def _restarts(worker: Any) -> tuple[int, dict[str, int], str]:
    """``(restarts, restart_reasons, failed)`` of a restart count or of ``run.json``'s ``live.workers`` entry."""
    if isinstance(worker, Mapping):
        n = worker.get("restarts", 0)
        reasons = worker.get("restart_reasons")
        reasons = {str(k): int(v) for k, v in reasons.items() if isinstance(v, int) and not isinstance(v, bool)} \
            if isinstance(reasons, Mapping) else {}
        failed = worker.get("failed")
        return (int(n) if isinstance(n, int) and not isinstance(n, bool) else 0), reasons, \
            (str(failed) if failed else "")
    return (int(worker) if isinstance(worker, (int, np.integer)) and not isinstance(worker, bool) else 0), {}, ""


def live_method_stats(records: pd.DataFrame, n_steps: int, period_s: float,
                      restarts: int | Mapping[str, Any] = 0) -> dict[str, Any]:
    """The live figures of one method's records (module docstring); ``restarts``: the count, or the worker's
    entry in ``run.json`` (``live.workers.<method>``) for the reasons too."""
    n_restarts, reasons, failed = _restarts(restarts)
    ok = records[records["ok"] == 1] if len(records) else records
    stale = ok["staleness_s"].to_numpy(dtype=np.float64) if "staleness_s" in ok else np.zeros(0)
    out: dict[str, Any] = {
        "coverage": float(len(ok) / n_steps) if n_steps else float("nan"),
        "explained": int(len(records)),
        "staleness_s": percentiles(stale),
        "deadline_s": float(period_s),
        "deadline_miss_rate": float(np.mean(stale > period_s)) if stale.size else float("nan"),
        "skipped": int(records["skipped_before"].sum()) if "skipped_before" in records and len(records) else 0,
        "restarts": n_restarts,
    }
    if isinstance(restarts, Mapping):
        out["restart_reasons"] = reasons
    if failed:
        out["failed"] = failed
    if "extras" in ok and len(ok):
        budget = _budget_stats(ok["extras"])
        if budget is not None:
            out["budget"] = budget
    return out


def p50_p99_max(values: Any) -> dict[str, float]:
    """p50/p99/max of ``values`` (seconds), the loop's figures."""
    v = np.asarray(values, dtype=np.float64)
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def period_error_stats(tick_times_s: Any, period_s: float, scheduled_s: Any = None) -> dict[str, Any]:
    """Period error and lateness (p50/p99/max, seconds) of a loop's tick times (module docstring).

    ``scheduled_s``: when each tick was due; without it tick ``k`` is due at ``t_0 + k * period`` (a loop
    that skipped ticks after an overrun passes its real schedule).
    """
    t = np.asarray(tick_times_s, dtype=np.float64)
    if t.size < 2:
        nan = float("nan")
        return {"ticks": int(t.size), "period_s": float(period_s),
                "period_error_s": {"p50": nan, "p99": nan, "max": nan},
                "lateness_s": {"p50": nan, "p99": nan, "max": nan}}
    due = t[0] + period_s * np.arange(t.size) if scheduled_s is None else np.asarray(scheduled_s, dtype=np.float64)
    return {"ticks": int(t.size), "period_s": float(period_s),
            "period_error_s": p50_p99_max(np.abs(np.diff(t) - period_s)), "lateness_s": p50_p99_max(t - due)}
