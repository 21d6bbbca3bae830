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
    ``cf_state.<feature>``, ``cf_action.<output>`` (the best one; the black box's action);
    for surrogate methods (``tags.surrogate``) the trust columns of :mod:`xaiframe.run.trust`:
    ``gap.<output>`` (surrogate prediction - agent action, physical units, signed; for
    counterfactual surrogates the tree's prediction at the factual state), ``gap_pct.<output>``
    (``|gap|`` in % of the action's range) and, for counterfactual surrogates, ``cf_gap.<output>``,
    ``cf_gap_pct.<output>`` (the tree's prediction at the best counterfactual - the black box's
    action there); then in every records file ``trusted`` (1/0 for surrogate methods, empty
    for the others and for error rows) and ``trust_reason`` (empty when trusted, else why not,
    e.g. ``a2 off by 47.9 % of range (threshold 5 %)``); plus ``extras`` (JSON) for
    method-specific detail. The trust columns are optional on reading (runs written before them
    read as before). Records of a live run (:mod:`xaiframe.live`, ``run.json`` has ``live``) also
    have, before the trust columns, ``state_time_ns`` (wall clock when the state was produced),
    ``staleness_s`` (explanation end - state time), ``skipped_before`` (newer states the worker
    skipped since its previous explanation: latest-wins) and ``worker`` (its process id); a live
    run explains only the steps its workers took, so steps without a record are not "missing".
``records/<surrogate>_fallback.csv``
    when a fallback method is configured: one attribution row of the fallback per step on which
    the surrogate was untrusted (``method`` = the fallback's name), the same columns as an
    attribution method's records plus ``surrogate`` (the surrogate's name) and ``trust_reason``
    (the surrogate's reason); :func:`read_fallbacks` reads them.
``metrics.csv`` (optional; runs with faithfulness metrics)
    one row per measured step and attribution method, appended and flushed as produced
    (:class:`MetricsWriter`): ``episode, step, method``, then per metric ``<metric>`` (combined over
    the outputs) and ``<metric>.<output>`` (per output), then ``n_evaluations`` (black-box rows the
    step's metrics spent, all methods together: the same on every row of a step), ``seconds`` (wall
    time of the step's metrics, all methods together), ``seconds_sensitivity`` (this method's
    max-sensitivity re-explanations; ``nan`` at level ``fast``) and ``error`` (empty, or why this
    row's values are NaN). :func:`read_metrics` reads it (``None`` when the run has none).
``summary.json``
    the comparison (see :mod:`xaiframe.run.summary`).

Numbers are written with Python's shortest round-trip repr (``nan``, ``inf``,
``-inf`` for non-finite ones); rows end in ``\\r\\n``. An error text has its line
breaks replaced by spaces, so a row never contains a raw line break.

Writing. Every row is formatted into one string first, checked (lengths of
state, action, attributions; extras serialisable as JSON) and only then
written with one write: a wrong-length state or extras JSON cannot hold raise
``ValueError`` and nothing is written. Rows are flushed one by one, so an
interrupted run keeps every step it finished; a row for a step whose
explainer raised has ``ok = 0`` and the error.

Reading. :func:`load_run_json` and :func:`read_run` check everything the
summary and the views use and raise :class:`RunFolderError` (an
:class:`xaiframe.core.artifacts.ArtifactError`, so a ``ValueError``) naming the
file, the field and the problem. ``run.json`` is read with the limits of
:func:`xaiframe.core.artifacts.read_json_artifact` (NaN allowed, as written) and
its schema checked: ``env``/``agent`` strings, ``control_period_s`` positive
and finite, ``feature_names``/``action_names`` non-empty lists of unique
strings that do not clash with the trajectory's own columns, units (strings
or null) and bounds (numbers, not NaN, ``low <= high``) of the right lengths,
``methods`` an object whose keys match :data:`xaiframe.core.names.NAME_PATTERN` and
whose entries have a ``kind`` of ``attribution``/``counterfactual`` and
dicts for ``params``/``tags``/``extras`` when present. CSV files: a missing,
empty or unparsable file, missing or duplicate columns, and non-numeric
values in numeric columns are errors. A last row without its line end (the
run was killed or the disk filled while writing it) is dropped with a
:class:`TruncatedRowWarning` naming the file and the line; every earlier row
is kept.
"""
from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

if TYPE_CHECKING:  # pandas is imported where a table is read: the listing commands start without it
    import pandas as pd

from xaiframe.core.artifacts import (
    check_choice,
    check_dict,
    check_float,
    check_header,
    check_int,
    check_str,
    check_str_list,
    check_type,
    field,
    read_json_artifact,
    sub_field,
    write_json_atomic,
)
from xaiframe.core.explanation import AttributionExplanation, CounterfactualExplanation, jsonable
from xaiframe.core.names import check_name, is_valid_name
from xaiframe.run.csv_io import (
    MAX_CSV_BYTES,
    RowFile,
    RunFolderError,
    RunFolderWarning,
    TruncatedRowWarning,
    as_run_error,
    format_number,
    format_vector,
    one_line_error,
    read_csv_table,
    row_text,
)

__all__ = ["RUN_FORMAT", "RUN_FORMAT_VERSION", "RecordWriter", "TrajectoryWriter", "RunFolderError",
           "RunFolderWarning", "TruncatedRowWarning", "read_run", "read_fallbacks", "fallback_path", "load_run_json",
           "check_run_meta", "read_csv_table", "write_json", "MAX_CSV_BYTES", "MetricsWriter", "read_metrics",
           "METRICS_FILE"]

RUN_FORMAT = "xaiframe-run"
RUN_FORMAT_VERSION = 1
KINDS = ("attribution", "counterfactual")
_TRAJ_FIXED = ("episode", "step", "sim_time_s", "reward")
_RECORD_FIXED = ("method", "episode", "step", "sim_time_s", "wall_start_ns", "wall_end_ns", "latency_s", "ok",
                 "error")
_CF_FIELDS = ("found", "valid", "feasible", "leaves_searched", "n_counterfactuals")
_TRUST_FIELDS = ("trusted", "trust_reason")
#: live runs (:mod:`xaiframe.live`): when the state was produced (wall clock, ns), its age when the explanation
#: ended, how many newer states the worker skipped before taking this one, and the worker's process id
LIVE_FIELDS = ("state_time_ns", "staleness_s", "skipped_before", "worker")
_MAX_INDEX = 10**12  # largest episode/step number accepted


def _gap_columns(kind: str, outputs: Sequence[str]) -> list[str]:
    """A surrogate's gap columns (see :mod:`xaiframe.run.trust`)."""
    prefixes = ("gap", "gap_pct") + (("cf_gap", "cf_gap_pct") if kind == "counterfactual" else ())
    return [f"{p}.{o}" for p in prefixes for o in outputs]


def fallback_path(run_dir: str | Path, surrogate: str) -> Path:
    """``records/<surrogate>_fallback.csv`` of a run folder."""
    return Path(run_dir) / "records" / f"{surrogate}_fallback.csv"


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (temp file + rename, removed on failure) so a crash never leaves half a file.

    NaN is allowed (written as ``NaN``, as :func:`load_run_json` reads it); a
    value JSON cannot hold raises :class:`xaiframe.core.artifacts.ArtifactError`
    naming the file and the field before anything is written.
    """
    write_json_atomic(Path(path), jsonable(obj), allow_nan=True, indent=2)


class RecordWriter:
    """Streams one method's explanation records to ``records/<method>.csv``."""

    def __init__(self, path: Path | None, method: str, kind: str, feature_names: Sequence[str],
                 output_names: Sequence[str], *, surrogate: bool = False, fallback_for: str | None = None,
                 live: bool = False) -> None:
        """``surrogate`` adds the gap columns (``gap.*``, ``gap_pct.*``, for counterfactuals ``cf_gap*.*``);
        ``fallback_for`` (a surrogate's name) makes this a fallback file with a ``surrogate`` column;
        ``live`` adds :data:`LIVE_FIELDS` (live runs). ``path=None`` makes a formatter only
        (:meth:`format_row`, no file): a live worker formats its rows, the session writes them."""
        check_name(method, "method")
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
        if fallback_for is not None:
            check_name(fallback_for, "surrogate")
            if kind != "attribution" or surrogate:
                raise ValueError("a fallback's records are attributions of a method that is not a surrogate")
        self.method, self.kind = method, kind
        self.surrogate, self.fallback_for, self.live = bool(surrogate), fallback_for, bool(live)
        self.features, self.outputs = list(feature_names), list(output_names)
        cols = list(_RECORD_FIXED)
        cols += [f"state.{f}" for f in self.features] + [f"action.{o}" for o in self.outputs]
        if kind == "attribution":
            cols += [f"attr.{o}.{f}" for o in self.outputs for f in self.features]
            cols += [f"base.{o}" for o in self.outputs] + [f"pred.{o}" for o in self.outputs]
        else:
            cols += list(_CF_FIELDS)
            cols += [f"cf_state.{f}" for f in self.features] + [f"cf_action.{o}" for o in self.outputs]
        if self.surrogate:
            cols += _gap_columns(kind, self.outputs)
        if fallback_for is not None:
            cols.append("surrogate")
        if self.live:
            cols += list(LIVE_FIELDS)
        cols += list(_TRUST_FIELDS)
        cols.append("extras")
        if len(set(cols)) != len(cols):
            raise ValueError(f"records of {method}: feature/output names give duplicate columns")
        self.columns = cols
        self.path = None if path is None else Path(path)
        self._fh: RowFile | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = RowFile(self.path)
            self._fh.write(row_text(cols))

    def format_row(self, episode: int, step: int, sim_time: float, wall_start_ns: int, wall_end_ns: int,
                   latency_s: float, state: np.ndarray, action: np.ndarray, explanation: Any = None,
                   error: str = "", *, assessment: Any = None, trust_reason: str = "",
                   live: tuple[int, float, int, int] | None = None) -> str:
        """The CSV text of one record (checked; ``ValueError`` naming the method, step and problem).

        ``assessment`` (an :class:`xaiframe.run.trust.Assessment`) fills a surrogate's gap and trust columns
        (NaN gaps and an empty ``trusted`` without one); ``trust_reason`` is a fallback row's reason;
        ``live`` is ``(state_time_ns, staleness_s, skipped_before, worker)`` for a live writer.
        """
        where = f"records of {self.method}, episode {episode}, step {step}"
        nf, no = len(self.features), len(self.outputs)
        try:
            head = [self.method, int(episode), int(step), format_number(sim_time), int(wall_start_ns), int(wall_end_ns),
                    format_number(latency_s)]
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"{where}: episode, step, times must be numbers: {exc}") from None
        row: list[Any] = head + [0 if error else 1, one_line_error(error)]
        row += format_vector(state, nf, "state", where) + format_vector(action, no, "action", where)
        nan = "nan"
        if self.kind == "attribution":
            if isinstance(explanation, AttributionExplanation):
                attr = np.asarray(explanation.attributions, dtype=np.float64)
                if attr.shape != (no, nf):
                    raise ValueError(f"{where}: attributions have shape {attr.shape}, expected {(no, nf)}")
                pred = explanation.prediction if explanation.prediction is not None else np.full(no, np.nan)
                row += [format_number(v) for v in attr.ravel()]
                row += format_vector(explanation.base_values, no, "base_values", where)
                row += format_vector(pred, no, "prediction", where)
            else:
                row += [nan] * (no * nf + 2 * no)
        else:
            if isinstance(explanation, CounterfactualExplanation):
                best = explanation.best
                ls = explanation.extras.get("leaves_searched", "") if isinstance(explanation.extras, dict) else ""
                if isinstance(ls, (list, dict, str)) and ls != "":
                    raise ValueError(f"{where}: extras['leaves_searched'] must be a number, got {ls!r}")
                row += [int(explanation.found), int(bool(best and best.valid)), int(bool(best and best.feasible)),
                        ls, len(explanation.counterfactuals)]
                if best is not None:
                    row += format_vector(best.cf_state, nf, "cf_state", where) + format_vector(best.cf_action, no, "cf_action",
                                                                                   where)
                else:
                    row += [nan] * (nf + no)
            else:
                row += [""] * 5 + [nan] * (nf + no)
        if self.surrogate:
            parts = [("gap", None if assessment is None else assessment.gap),
                     ("gap_pct", None if assessment is None else assessment.gap_pct)]
            if self.kind == "counterfactual":
                parts += [("cf_gap", None if assessment is None else assessment.cf_gap),
                          ("cf_gap_pct", None if assessment is None else assessment.cf_gap_pct)]
            for what, v in parts:
                row += [nan] * no if v is None else format_vector(v, no, what, where)
        if self.fallback_for is not None:
            row.append(self.fallback_for)
        if self.live:
            if live is None:
                raise ValueError(f"{where}: a live record needs its state time, staleness, skipped count and worker")
            try:
                row += [int(live[0]), format_number(live[1]), int(live[2]), int(live[3])]
            except (TypeError, ValueError, OverflowError, IndexError) as exc:
                raise ValueError(f"{where}: live fields must be numbers: {exc}") from None
        if assessment is not None and self.surrogate and not error:
            row += [1 if assessment.trusted else 0, "" if assessment.trusted else one_line_error(assessment.reason)]
        else:
            row += ["", one_line_error(trust_reason)]
        extras: dict[str, Any] = {}
        if explanation is not None:
            if not isinstance(explanation.extras, dict):
                raise ValueError(f"{where}: extras is a {type(explanation.extras).__name__}, not a dict")
            extras = dict(explanation.extras)
            if isinstance(explanation, CounterfactualExplanation):
                extras["message"] = explanation.message
                extras["counterfactuals"] = [c.as_dict() for c in explanation.counterfactuals]
        try:
            text = json.dumps(jsonable(extras), separators=(",", ":"), allow_nan=True) if extras else ""
        except (TypeError, ValueError, RecursionError) as exc:
            raise ValueError(f"{where}: extras cannot be written as JSON: {exc}") from None
        row.append(text)
        if len(row) != len(self.columns):  # pragma: no cover - a bug in this writer, never a partial row
            raise ValueError(f"{where}: {len(row)} fields for {len(self.columns)} columns")
        return row_text(row)

    def write(self, episode: int, step: int, sim_time: float, wall_start_ns: int, wall_end_ns: int,
              latency_s: float, state: np.ndarray, action: np.ndarray, explanation: Any = None,
              error: str = "", *, assessment: Any = None, trust_reason: str = "",
              live: tuple[int, float, int, int] | None = None) -> None:
        """Check and write one record as a whole row; on ``ValueError`` nothing was written."""
        self.write_text(self.format_row(episode, step, sim_time, wall_start_ns, wall_end_ns, latency_s, state,
                                        action, explanation, error, assessment=assessment,
                                        trust_reason=trust_reason, live=live))

    def write_text(self, text: str | bytes) -> None:
        """Write a row :meth:`format_row` made (possibly in another process, by a formatter like this one;
        as text, or as its UTF-8 bytes)."""
        if self._fh is None:
            raise ValueError(f"records of {self.method}: this writer is a formatter only (no file)")
        self._fh.write(text)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


class TrajectoryWriter:
    """Streams the agent's own steps (state, action, reward) to ``trajectory.csv``."""

    def __init__(self, path: Path, feature_names: Sequence[str], output_names: Sequence[str]) -> None:
        self.path = Path(path)
        self.features, self.outputs = list(feature_names), list(output_names)
        cols = list(_TRAJ_FIXED) + self.features + [f"action.{o}" for o in self.outputs]
        if len(set(cols)) != len(cols):
            raise ValueError(f"trajectory: feature/action names give duplicate columns {cols}")
        self._fh = RowFile(self.path)
        self._fh.write(row_text(cols))

    def write(self, episode: int, step: int, sim_time: float, reward: float, state: np.ndarray,
              action: np.ndarray) -> None:
        """Check and write one step as a whole row; on ``ValueError`` nothing was written."""
        where = f"trajectory, episode {episode}, step {step}"
        try:
            head = [int(episode), int(step), format_number(sim_time), format_number(reward)]
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"{where}: episode, step, time and reward must be numbers: {exc}") from None
        row = head + format_vector(state, len(self.features), "state", where) + format_vector(action, len(self.outputs),
                                                                                  "action", where)
        self._fh.write(row_text(row))

    def close(self) -> None:
        self._fh.close()


# --------------------------------------------------------------------------- reading
def _check_bounds_array(meta: dict[str, Any], path: Path, key: str, n: int) -> None:
    v = field(meta, key, path, types=list)
    for i, x in enumerate(v):
        check_float(x, path, sub_field(key, i), max_abs=None, allow_inf=True)
    if len(v) != n:
        raise RunFolderError(path, key, f"has {len(v)} value(s), expected {n}")


def check_run_meta(meta: Any, path: str | Path) -> dict[str, Any]:
    """``run.json``'s content checked against the schema (see the module docstring); returns ``meta``."""
    path = Path(path)
    with as_run_error():
        check_header(meta, path, format=RUN_FORMAT, versions={RUN_FORMAT_VERSION})
        check_str(field(meta, "env", path), path, "env")
        check_str(field(meta, "agent", path), path, "agent")
        check_float(field(meta, "control_period_s", path), path, "control_period_s", positive=True, max_abs=1e9)
        fnames = check_str_list(field(meta, "feature_names", path), path, "feature_names", unique=True)
        anames = check_str_list(field(meta, "action_names", path), path, "action_names", unique=True)
        for i, f in enumerate(fnames):
            if f in _TRAJ_FIXED or f.startswith("action."):
                raise RunFolderError(path, f"feature_names[{i}]", f"{f!r} clashes with a trajectory.csv column")
        for key, n in (("feature_units", len(fnames)), ("action_units", len(anames))):
            units = field(meta, key, path, default=None)
            if units is not None:
                check_str_list(units, path, key, non_empty=False, length=n, allow_none=True)
        for low_key, high_key, n in (("state_low", "state_high", len(fnames)),
                                     ("action_low", "action_high", len(anames))):
            for key in (low_key, high_key):
                _check_bounds_array(meta, path, key, n)
            lo, hi = np.asarray(meta[low_key], dtype=np.float64), np.asarray(meta[high_key], dtype=np.float64)
            if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
                k, arr = (low_key, lo) if np.any(np.isnan(lo)) else (high_key, hi)
                raise RunFolderError(path, f"{k}[{int(np.argmax(np.isnan(arr)))}]", "is NaN, expected a number")
            if np.any(lo > hi):
                i = int(np.argmax(lo > hi))
                raise RunFolderError(path, f"{low_key}[{i}]", f"{lo[i]} is above {high_key}[{i}] = {hi[i]}")
        for key in ("finished",):
            v = field(meta, key, path, default=None)
            if v is not None:
                check_type(v, bool, path, key)
        for key in ("seed", "episodes_requested", "max_steps", "fit_episodes"):
            v = field(meta, key, path, default=None)
            if v is not None:
                check_int(v, path, key, -(2**63), 2**63 - 1)
        for key in ("started_at", "finished_at"):
            v = field(meta, key, path, default=None)
            if v is not None:
                check_str(v, path, key)
        v = field(meta, "trust_threshold", path, default=None)
        if v is not None:
            check_float(v, path, "trust_threshold", positive=True, high=1.0)
        fb = field(meta, "fallback", path, default=None)
        if fb is not None:
            check_dict(fb, path, "fallback")
            name = field(fb, "method", path, "fallback")
            if not is_valid_name(name if isinstance(name, str) else ""):
                raise RunFolderError(path, "fallback.method", f"{name!r} is not a valid method name")
            surrogates = field(fb, "surrogates", path, "fallback", default=[])
            check_str_list(surrogates, path, "fallback.surrogates", non_empty=False, unique=True)
            for i, m in enumerate(surrogates):
                if not is_valid_name(m):
                    raise RunFolderError(path, f"fallback.surrogates[{i}]", f"{m!r} is not a valid method name")
        methods = check_dict(field(meta, "methods", path), path, "methods")
        for name, info in methods.items():
            where = sub_field("methods", name)
            if not is_valid_name(name):
                raise RunFolderError(path, where, f"{name!r} is not a valid method name (it becomes a file name: "
                                                  f"lower-case letters, digits and underscores, starting with a "
                                                  f"letter, at most 64 characters)")
            check_dict(info, path, where)
            check_choice(field(info, "kind", path, where), KINDS, path, f"{where}.kind")
            for key in ("params", "tags", "extras"):  # when present, an object (null is not one)
                if key in info:
                    check_dict(info[key], path, f"{where}.{key}")
            for key in ("class", "fit_error"):
                v = field(info, key, path, where, default=None)
                if v is not None:
                    check_str(v, path, f"{where}.{key}", max_len=100_000)
            v = field(info, key := "fit_time_s", path, where, default=None)
            if v is not None:
                check_float(v, path, f"{where}.{key}", allow_nan=True, max_abs=None, allow_inf=True)
    return meta


def load_run_json(run_dir: str | Path) -> dict[str, Any]:
    """``run.json`` of a run folder, checked for format, version and schema (:class:`RunFolderError`)."""
    with as_run_error():
        if not isinstance(run_dir, (str, os.PathLike)):
            raise RunFolderError(repr(run_dir), None, f"a run folder must be a path, got {type(run_dir).__name__}")
        run_dir = Path(run_dir)
        try:
            is_dir = run_dir.is_dir()
        except (OSError, ValueError) as exc:
            raise RunFolderError(run_dir, None, f"not a usable path: {exc}") from None
        if not is_dir:
            raise RunFolderError(run_dir, None, "is not a run folder (it is a file, not a folder)" if run_dir.exists()
                                 else "is not a run folder (no such directory)")
        path = run_dir / "run.json"
        try:
            present = path.exists()
        except (OSError, ValueError) as exc:
            raise RunFolderError(path, None, f"not a usable path: {exc}") from None
        if not present:
            raise RunFolderError(run_dir, None, "is not a run folder: run.json is missing")
        meta = read_json_artifact(path, what="run.json", allow_nan=True)
    return check_run_meta(meta, path)


def _kind_columns(kind: str, features: list[str], outputs: list[str]) -> tuple[list[str], list[str], list[str]]:
    """(required columns, float columns, blankable float columns) of a records CSV of ``kind``."""
    floats = ["sim_time_s", "latency_s"] + [f"state.{f}" for f in features] + [f"action.{o}" for o in outputs]
    blank: list[str] = []
    if kind == "attribution":
        floats += [f"attr.{o}.{f}" for o in outputs for f in features]
        floats += [f"base.{o}" for o in outputs] + [f"pred.{o}" for o in outputs]
    else:
        blank = list(_CF_FIELDS)
        floats += [f"cf_state.{f}" for f in features] + [f"cf_action.{o}" for o in outputs]
    required = list(dict.fromkeys([*_RECORD_FIXED, *floats, *blank, "extras"]))
    # optional (runs written before the trust columns lack them): read as numbers when present
    floats += _gap_columns("counterfactual", outputs)
    floats.append("staleness_s")  # live runs
    blank.append("trusted")
    return required, floats, blank


def _check_trusted(df: pd.DataFrame, path: Path) -> None:
    """``trusted`` holds 1, 0 or nothing."""
    if "trusted" not in df.columns:
        return
    v = df["trusted"].to_numpy(dtype=np.float64)
    bad = ~np.isnan(v) & (v != 0) & (v != 1)
    if bad.any():
        i = int(np.argmax(bad))
        raise RunFolderError(path, "trusted", f"row {i + 1}: {v[i]!r} is not 1, 0 or empty")


def read_run(run_dir: str | Path) -> tuple[dict[str, Any], pd.DataFrame, dict[str, pd.DataFrame]]:
    """``(run.json, trajectory, {method: records})`` of a run folder, all checked (:class:`RunFolderError`)."""
    meta = load_run_json(run_dir)
    run_dir = Path(run_dir)
    features, outputs = list(meta["feature_names"]), list(meta["action_names"])
    traj_path = run_dir / "trajectory.csv"
    if not traj_path.is_file():
        raise RunFolderError(run_dir, None, "trajectory.csv is missing")
    index = (0, _MAX_INDEX)
    trajectory = read_csv_table(traj_path, required=["episode", "step", *features, *(f"action.{a}" for a in outputs)],
                                ints={"episode": index, "step": index},
                                floats=["sim_time_s", "reward", *features, *(f"action.{a}" for a in outputs)])
    _check_unique_steps(trajectory, traj_path)
    cols = [*features, *(f"action.{a}" for a in outputs)]
    values = trajectory[cols].to_numpy(dtype=np.float64)
    if values.size and not np.isfinite(values).all():  # the runner checks every state and action it writes
        row, col = np.argwhere(~np.isfinite(values))[0]
        raise RunFolderError(traj_path, cols[col], f"row {row + 1}: {values[row, col]} is not a finite number")
    records: dict[str, pd.DataFrame] = {}
    for method, info in meta["methods"].items():
        p = run_dir / "records" / f"{method}.csv"
        if not p.is_file():
            if info.get("fit_error"):
                continue
            raise RunFolderError(run_dir, None, f"records/{method}.csv is missing")
        required, floats, blank = _kind_columns(info["kind"], features, outputs)
        df = _read_records(p, required, floats, blank)
        _check_unique_steps(df, p)
        records[method] = df
    return meta, trajectory, records


def _check_unique_steps(df: pd.DataFrame, path: Path) -> None:
    """One row per (episode, step): a duplicated row (a file appended twice, an edit) would be counted twice."""
    if len(df) and df.duplicated(["episode", "step"]).any():
        first = df[df.duplicated(["episode", "step"])].iloc[0]
        raise RunFolderError(path, None, f"episode {int(first['episode'])} step {int(first['step'])} has more than "
                                         f"one row")


def _read_records(p: Path, required: list[str], floats: list[str], blank: list[str]) -> pd.DataFrame:
    index = (0, _MAX_INDEX)
    df = read_csv_table(p, required=required, floats=floats, blank_floats=blank,
                        strings=["method", "error", "extras", "trust_reason", "surrogate"],
                        ints={"episode": index, "step": index, "ok": (0, 1),
                              "wall_start_ns": (0, 2**62), "wall_end_ns": (0, 2**62),
                              "state_time_ns": (0, 2**62), "skipped_before": (0, 2**62), "worker": (0, 2**62)})
    _check_trusted(df, p)
    return df


def read_fallbacks(run_dir: str | Path, meta: dict[str, Any] | None = None) -> dict[str, pd.DataFrame]:
    """``{surrogate: fallback records}`` of a run folder (``records/<surrogate>_fallback.csv``), checked.

    The surrogates are those ``run.json``'s ``fallback.surrogates`` lists; a run without a fallback gives
    ``{}``, and a listed file that is missing (the run stopped before it was created) is left out.
    """
    meta = load_run_json(run_dir) if meta is None else meta
    fb = meta.get("fallback")
    if not isinstance(fb, dict):
        return {}
    features, outputs = list(meta["feature_names"]), list(meta["action_names"])
    required, floats, blank = _kind_columns("attribution", features, outputs)
    out: dict[str, pd.DataFrame] = {}
    for surrogate in fb.get("surrogates", []):
        p = fallback_path(run_dir, surrogate)
        if p.is_file():
            out[surrogate] = _read_records(p, [*required, "surrogate"], floats, blank)
    return out


# --------------------------------------------------------------------------- faithfulness metrics
METRICS_FILE = "metrics.csv"
_METRICS_FIXED = ("episode", "step", "method")
_METRICS_TAIL = ("n_evaluations", "seconds", "seconds_sensitivity", "error")


class MetricsWriter:
    """Streams the faithfulness metrics of each measured step to ``metrics.csv``, one whole row per method.

    ``metrics`` are the metric names (columns ``<metric>``, ``<metric>.<output>``). As with
    :class:`RecordWriter`, a row is formatted and checked first and written with one write, so a
    wrong-length value raises ``ValueError`` and writes nothing.
    """

    def __init__(self, path: Path, output_names: Sequence[str], metrics: Sequence[str]) -> None:
        self.path = Path(path)
        self.outputs, self.metrics = list(output_names), list(metrics)
        for m in self.metrics:
            if not is_valid_name(m):
                raise ValueError(f"metric name {m!r} is not a valid name")
        cols = list(_METRICS_FIXED)
        for m in self.metrics:
            cols += [m] + [f"{m}.{o}" for o in self.outputs]
        cols += list(_METRICS_TAIL)
        if len(set(cols)) != len(cols):
            raise ValueError("metrics.csv: metric/output names give duplicate columns")
        self.columns = cols
        self._fh = RowFile(self.path)
        self._fh.write(row_text(cols))

    def format_row(self, episode: int, step: int, method: str, values: Any, n_evaluations: int, seconds: float,
                   seconds_sensitivity: float = float("nan"), error: str = "") -> str:
        """``values``: ``{metric: {"per_output": [...], "combined": v}}``; a metric left out is written as NaN."""
        where = f"metrics of {method}, episode {episode}, step {step}"
        check_name(method, "method")
        try:
            row: list[Any] = [int(episode), int(step), method]
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"{where}: episode and step must be integers: {exc}") from None
        no = len(self.outputs)
        values = values or {}
        for m in self.metrics:
            v = values.get(m)
            if v is None:
                row += ["nan"] * (1 + no)
                continue
            try:
                combined = format_number(v["combined"])
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{where}: {m} has no numeric 'combined' value: {exc}") from None
            row += [combined] + format_vector(v.get("per_output"), no, f"{m} per output", where)
        try:
            row += [int(n_evaluations), format_number(seconds), format_number(seconds_sensitivity), one_line_error(error)]
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"{where}: n_evaluations and seconds must be numbers: {exc}") from None
        return row_text(row)

    def write(self, *args: Any, **kwargs: Any) -> None:
        """Check and write one row (arguments of :meth:`format_row`); on ``ValueError`` nothing was written."""
        self._fh.write(self.format_row(*args, **kwargs))

    def close(self) -> None:
        self._fh.close()


def read_metrics(run_dir: str | Path, meta: dict[str, Any] | None = None) -> pd.DataFrame | None:
    """``metrics.csv`` of a run folder, checked; ``None`` when the run has none (no metrics, or an older run).

    A last row cut off by an interrupted write is dropped with a :class:`TruncatedRowWarning`. Every
    ``method`` must be one of ``run.json``'s methods; every column other than ``method`` and ``error``
    is numeric (``nan`` allowed: a metric that is undefined at a state).
    """
    meta = load_run_json(run_dir) if meta is None else meta
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return None
    try:  # the header names the metric columns (which depend on the level); read_csv_table checks the rest
        with open(path, "rb") as fh:
            first = fh.readline(1_000_000).decode("utf-8", errors="replace")
        header = next(csv.reader(io.StringIO(first)))
    except (OSError, csv.Error, StopIteration):
        header = []
    index = (0, _MAX_INDEX)
    floats = [c for c in header if c not in (*_METRICS_FIXED, "n_evaluations", "error")]
    df = read_csv_table(path, required=[*_METRICS_FIXED, *_METRICS_TAIL[:2]], ints={
        "episode": index, "step": index, "n_evaluations": (0, 2**62)}, floats=floats, strings=["method", "error"])
    if "error" not in df.columns:
        df["error"] = ""
    known = set(meta.get("methods", {}))
    bad = ~df["method"].isin(known)
    if bad.any():
        i = int(np.argmax(bad.to_numpy()))
        raise RunFolderError(path, "method", f"row {i + 1}: {df['method'].iloc[i]!r} is not a method of run.json")
    return df
