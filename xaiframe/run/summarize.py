"""``summary.json``: a run folder's records read back and summarised per method (the comparison's figures)."""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from xaiframe.run.csv_io import RunFolderWarning
from xaiframe.run.faithfulness import LEVELS as METRIC_LEVELS
from xaiframe.run.live_stats import live_method_stats
from xaiframe.run.records import read_fallbacks, read_metrics, read_run
from xaiframe.run.summary import (
    action_change,
    action_smoothness_summary,
    episode_fidelity,
    faithfulness_summary,
    fallback_stats,
    metrics_cost,
    records_in_trajectory,
    summarize_method,
)
from xaiframe.run.trust import DEFAULT_TRUST_THRESHOLD


def summarize_run(run_dir: str | Path) -> dict[str, Any]:
    """Compute ``summary.json``'s content from a run folder's records (also for interrupted runs).

    Each method's entry has ``n`` (successful explanations), ``errors``,
    ``first_error`` (the fit error, else the first failed step's message,
    else ``None``) and ``failed`` (it failed to fit, or had no successful
    step while there were steps). Only records of steps in ``trajectory.csv``
    are counted, so ``steps == n + errors``; a records file that lost rows
    (cut or damaged) adds ``missing`` (those steps) and a ``RunFolderWarning``.
    Surrogate methods (``tags.surrogate``) get ``episode_fidelity``
    (:func:`xaiframe.run.summary.episode_fidelity`, from the records' gap columns, or
    for runs written before them from ``pred.*`` - ``action.*`` at the default
    threshold) and, when the run had a fallback, ``fallback``
    (:func:`xaiframe.run.summary.fallback_stats`). Attribution methods get ``action_smoothness``
    (from their records and the trajectory) and, when the run measured faithfulness,
    ``faithfulness`` (from ``metrics.csv`` only); the run gets ``metrics`` (level, every, measured
    steps, cost per measured step).
    """
    run_dir = Path(run_dir)
    meta, trajectory, records = read_run(run_dir)
    fallbacks = read_fallbacks(run_dir, meta)
    metrics_df = read_metrics(run_dir, meta)
    m_meta = meta.get("metrics") if isinstance(meta.get("metrics"), dict) else {}
    level = m_meta.get("level")
    if level not in METRIC_LEVELS:  # an older run, or metrics "none": a metrics.csv still says what it holds
        level = None if metrics_df is None else ("full" if "max_sensitivity" in metrics_df.columns else "fast")
    every = m_meta.get("every", 1)
    every = every if isinstance(every, int) and not isinstance(every, bool) and every >= 1 else 1
    if level is not None:
        metrics_df = (metrics_df if metrics_df is not None else
                      pd.DataFrame(columns=["episode", "step", "method", "n_evaluations", "seconds"]))
        metrics_df = records_in_trajectory(metrics_df, trajectory)
    threshold = float(meta.get("trust_threshold") or DEFAULT_TRUST_THRESHOLD)
    fb_meta = meta.get("fallback") if isinstance(meta.get("fallback"), dict) else None
    fit_info = meta.get("methods", {})
    live_meta = meta.get("live") if isinstance(meta.get("live"), dict) else None
    summary: dict[str, Any] = {
        "env": meta["env"],
        "agent": meta["agent"],
        "episodes": int(trajectory["episode"].nunique()) if len(trajectory) else 0,
        "steps": int(len(trajectory)),
        "control_period_s": float(meta["control_period_s"]),
        "finished": bool(meta.get("finished", False)),
        "trust_threshold": threshold,
        "methods": {},
    }
    names = list(meta["action_names"])
    if len(trajectory) and all(f"action.{n}" in trajectory for n in names):
        ac = action_change(trajectory["episode"].to_numpy(), trajectory[[f"action.{n}" for n in names]].to_numpy(),
                           np.asarray(meta["action_low"], dtype=np.float64),
                           np.asarray(meta["action_high"], dtype=np.float64))
        summary["action_change"] = {"mean_abs_change": ac["mean_abs_change"],
                                    "per_action": dict(zip(names, ac["per_action"]))}
    summary["metrics"] = {"level": "none", "every": every} if level is None else metrics_cost(metrics_df, level,
                                                                                              every)
    if meta.get("failed_episodes"):  # a fanned-out run's episodes that failed (the others are in the files)
        summary["failed_episodes"] = meta["failed_episodes"]
    if live_meta is not None:
        summary["live"] = {k: live_meta[k] for k in ("period_s", "speed", "nproc", "threads_per_worker",
                                                       "auto_budget_s", "submitted", "loop") if k in live_meta}
    for method, info in fit_info.items():
        if info.get("fit_error"):
            summary["methods"][method] = {"kind": info["kind"], "n": 0, "errors": 1, "fit_error": info["fit_error"],
                                          "first_error": info["fit_error"], "failed": True}
            continue
        entry = dict(info.get("extras", {}))
        # records of a step whose trajectory row was never written (the step in progress when the run stopped)
        # are left out, so that steps == n + errors for every method
        rec = records_in_trajectory(records[method], trajectory)
        deadline = float(meta["control_period_s"])  # a live run's deadline is its wall-clock loop period
        if live_meta is not None and isinstance(live_meta.get("period_s"), (int, float)) and live_meta["period_s"] > 0:
            deadline = float(live_meta["period_s"])
        entry.update(summarize_method(rec, info["kind"], meta["feature_names"], meta["action_names"],
                                      deadline, n_steps=len(trajectory)))
        entry["fit_time_s"] = info.get("fit_time_s")
        missing = len(trajectory) - int(entry.get("n", 0)) - int(entry.get("errors", 0))
        if live_meta is not None:  # a live run explains the steps its workers took: the others were skipped
            workers = live_meta.get("workers") if isinstance(live_meta.get("workers"), dict) else {}
            worker = workers.get(method) if isinstance(workers.get(method), dict) else {}
            entry["live"] = live_method_stats(rec, len(trajectory), float(live_meta.get("period_s") or
                                                                          meta["control_period_s"]),
                                              worker)  # restarts with their reasons (crash, hang, memory)
            missing = 0
        if missing > 0:  # the runner writes a record for every step: rows are gone (a cut or damaged file)
            entry["missing"] = missing
            warnings.warn(RunFolderWarning(f"{run_dir}/records/{method}.csv: {missing} of {len(trajectory)} steps "
                                           f"in trajectory.csv have no record (the file was cut or damaged); "
                                           f"they are counted as 'missing'"), stacklevel=2)
        if info["kind"] == "attribution":
            entry["action_smoothness"] = action_smoothness_summary(
                rec, trajectory, meta["feature_names"], names, meta["action_low"], meta["action_high"])
            if level is not None:
                entry["faithfulness"] = faithfulness_summary(metrics_df[metrics_df["method"] == method], names,
                                                             level, every)
        if info.get("tags", {}).get("surrogate"):
            fid = episode_fidelity(rec, info["kind"], meta["action_names"], meta["action_low"], meta["action_high"],
                                   threshold)
            if fid is not None:
                entry["episode_fidelity"] = fid
            if fb_meta is not None and method in fb_meta.get("surrogates", []):
                fb_rec = fallbacks.get(method)
                entry["fallback"] = fallback_stats(
                    None if fb_rec is None else records_in_trajectory(fb_rec, trajectory), str(fb_meta["method"]),
                    len(trajectory), float(meta["control_period_s"]))
            elif fb_meta is not None and fb_meta.get("fit_error"):
                entry["fallback"] = {"method": str(fb_meta["method"]), "fit_error": fb_meta["fit_error"], "runs": 0}
        summary["methods"][method] = entry
    return summary
