"""The run folder format: what the runner streams to disk, and how to read it back.

A run folder holds (format ``xaiframe-run``, version 1):

``run.json``
    written first: format name/version, environment, agent, feature/action
    names, units and bounds, control period, seed, the explainers with their
    parameters and tags, and ``finished`` (false until the run completes).
``trajectory.csv``
    one row per step: ``episode, step, sim_time_s, reward, <feature>..., action.<name>...``.
``records/<method>.csv``
    one row per explanation, appended and flushed as it is produced:
    ``method, episode, step, sim_time_s, wall_start_ns, wall_end_ns, latency_s, ok, error``,
    the state (``state.<feature>``) and action (``action.<output>``), then
    for attributions ``attr.<output>.<feature>``, ``base.<output>``, ``pred.<output>``;
    for counterfactuals ``found, valid, feasible, leaves_searched, n_counterfactuals``,
    ``cf_state.<feature>``, ``cf_action.<output>`` (the best one; the black box's action),
    plus ``extras`` (JSON) for method-specific detail.
``fit.json``
    per method: fit time, fit error if any, and ``summary_extras()`` (e.g. LMT fidelity).
``summary.json``
    the comparison (see :mod:`xaiframe.summary`).

Rows are flushed one by one, so an interrupted run keeps every step it
finished; a row for a step whose explainer raised has ``ok = 0`` and the error.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from .explanation import AttributionExplanation, CounterfactualExplanation, _jsonable

__all__ = ["RUN_FORMAT", "RUN_FORMAT_VERSION", "RecordWriter", "TrajectoryWriter", "RunFolderError",
           "read_run", "load_run_json", "write_json"]

RUN_FORMAT = "xaiframe-run"
RUN_FORMAT_VERSION = 1


class RunFolderError(ValueError):
    """A run folder that is missing files, corrupt, or of another format version."""


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (temp file + rename) so a crash never leaves half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2, allow_nan=True) + "\n")
    tmp.replace(path)


def _fmt(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))


class RecordWriter:
    """Streams one method's explanation records to ``records/<method>.csv``."""

    def __init__(self, path: Path, method: str, kind: str, feature_names: Sequence[str],
                 output_names: Sequence[str]) -> None:
        self.path = Path(path)
        self.method, self.kind = method, kind
        self.features, self.outputs = list(feature_names), list(output_names)
        cols = ["method", "episode", "step", "sim_time_s", "wall_start_ns", "wall_end_ns", "latency_s", "ok", "error"]
        cols += [f"state.{f}" for f in self.features] + [f"action.{o}" for o in self.outputs]
        if kind == "attribution":
            cols += [f"attr.{o}.{f}" for o in self.outputs for f in self.features]
            cols += [f"base.{o}" for o in self.outputs] + [f"pred.{o}" for o in self.outputs]
        else:
            cols += ["found", "valid", "feasible", "leaves_searched", "n_counterfactuals"]
            cols += [f"cf_state.{f}" for f in self.features] + [f"cf_action.{o}" for o in self.outputs]
        cols.append("extras")
        self.columns = cols
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("w", newline="")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(cols)
        self._fh.flush()

    def write(self, episode: int, step: int, sim_time: float, wall_start_ns: int, wall_end_ns: int,
              latency_s: float, state: np.ndarray, action: np.ndarray, explanation: Any = None,
              error: str = "") -> None:
        row: list[Any] = [self.method, episode, step, _fmt(sim_time), wall_start_ns, wall_end_ns, _fmt(latency_s),
                          0 if error else 1, error]
        row += [_fmt(v) for v in state] + [_fmt(v) for v in action]
        nan = "nan"
        if self.kind == "attribution":
            n = len(self.outputs) * len(self.features) + 2 * len(self.outputs)
            if isinstance(explanation, AttributionExplanation):
                pred = explanation.prediction if explanation.prediction is not None else np.full(len(self.outputs), np.nan)
                row += [_fmt(v) for v in explanation.attributions.ravel()]
                row += [_fmt(v) for v in explanation.base_values] + [_fmt(v) for v in pred]
            else:
                row += [nan] * n
        else:
            n = 5 + len(self.features) + len(self.outputs)
            if isinstance(explanation, CounterfactualExplanation):
                best = explanation.best
                row += [int(explanation.found), int(bool(best and best.valid)), int(bool(best and best.feasible)),
                        explanation.extras.get("leaves_searched", ""), len(explanation.counterfactuals)]
                if best is not None:
                    row += [_fmt(v) for v in best.cf_state] + [_fmt(v) for v in best.cf_action]
                else:
                    row += [nan] * (len(self.features) + len(self.outputs))
            else:
                row += [""] * 5 + [nan] * (len(self.features) + len(self.outputs))
        extras: dict[str, Any] = {}
        if explanation is not None:
            extras = dict(explanation.extras)
            if isinstance(explanation, CounterfactualExplanation):
                extras["message"] = explanation.message
                extras["counterfactuals"] = [c.as_dict() for c in explanation.counterfactuals]
        row.append(json.dumps(_jsonable(extras), separators=(",", ":"), allow_nan=True) if extras else "")
        self._csv.writerow(row)
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class TrajectoryWriter:
    """Streams the agent's own steps (state, action, reward) to ``trajectory.csv``."""

    def __init__(self, path: Path, feature_names: Sequence[str], output_names: Sequence[str]) -> None:
        self._fh = Path(path).open("w", newline="")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(["episode", "step", "sim_time_s", "reward"] + list(feature_names)
                           + [f"action.{o}" for o in output_names])
        self._fh.flush()

    def write(self, episode: int, step: int, sim_time: float, reward: float, state: np.ndarray,
              action: np.ndarray) -> None:
        self._csv.writerow([episode, step, _fmt(sim_time), _fmt(reward)] + [_fmt(v) for v in state]
                           + [_fmt(v) for v in action])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def load_run_json(run_dir: str | Path) -> dict[str, Any]:
    """``run.json`` of a run folder, checked for format and version."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir} is not a run folder (no such directory)")
    path = run_dir / "run.json"
    if not path.is_file():
        raise RunFolderError(f"{run_dir} is not a run folder: run.json is missing")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RunFolderError(f"{path} is corrupt: {exc}") from None
    if meta.get("format") != RUN_FORMAT:
        raise RunFolderError(f"{path} is not an xaiframe run (format {meta.get('format')!r})")
    if meta.get("format_version") != RUN_FORMAT_VERSION:
        raise RunFolderError(
            f"{path} has format version {meta.get('format_version')!r}; this xaiframe reads version {RUN_FORMAT_VERSION}"
        )
    return meta


def read_run(run_dir: str | Path) -> tuple[dict[str, Any], pd.DataFrame, dict[str, pd.DataFrame]]:
    """``(run.json, trajectory, {method: records})`` of a run folder; clear errors for missing files."""
    run_dir = Path(run_dir)
    meta = load_run_json(run_dir)
    traj_path = run_dir / "trajectory.csv"
    if not traj_path.is_file():
        raise RunFolderError(f"{run_dir}: trajectory.csv is missing")
    trajectory = pd.read_csv(traj_path)
    records: dict[str, pd.DataFrame] = {}
    for method in meta.get("methods", {}):
        p = run_dir / "records" / f"{method}.csv"
        if not p.is_file():
            if meta["methods"][method].get("fit_error"):
                continue
            raise RunFolderError(f"{run_dir}: records/{method}.csv is missing")
        try:
            records[method] = pd.read_csv(p, keep_default_na=False, na_values=["nan"])
        except Exception as exc:  # noqa: BLE001 - pandas raises many types
            raise RunFolderError(f"{p} could not be read: {exc}") from None
    return meta, trajectory, records
