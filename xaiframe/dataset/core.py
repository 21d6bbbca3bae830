"""Explain every state of a dataset in shards, on a backend, resumably; read the shards back.

The explainer is fitted once by the caller and shipped to the workers with
``backend.share``. Shard ``i`` holds rows ``[i*chunk, (i+1)*chunk)``. Each
row is explained on its own with ``explainer.explain(x)``: the built-in
explainers are deterministic given their ``random_state`` and the state
(LIME and Kernel SHAP seed each explanation from both, see
:mod:`xaiframe.core.seeding`), so the results do not depend on the chunk size, the
order or the worker, and are bitwise the same on every backend (a time budget,
``time_budget_s``, makes them depend on the clock instead).

Folder layout (format ``xaiframe-explain-dataset`` version 1)::

    manifest.json                 parameters, input fingerprint, shard table (rewritten atomically after each shard)
    shards/part-00000.parquet     one file per shard, written atomically as it finishes

Shard columns: ``row`` (0-based index into the input), the source's extra
columns (a robot log's ``state_time_ns`` and ``logged.<output>``, see
:class:`StateStream`; none for an array), ``state.<feature>``,
``pred.<output>`` (the black box's output), then for attribution methods
``attr.<output>.<feature>`` and ``base.<output>``, for counterfactual methods
``cf.found``, ``cf.count``, ``cf.state.<feature>``, ``cf.action.<output>``,
``cf.valid``, ``cf.feasible``, ``cf.cost`` (the best counterfactual; NaN when
none), then ``latency_s`` (the explain call alone), ``worker``, ``ok`` and
``error`` (null when ok). A row whose explanation raised has ``ok`` false,
the error, and NaN results; the shard's other rows are unaffected.

The states may also come as a :class:`StateStream` (a robot log, read by
:mod:`.bag`): counted first, then read again shard by shard as the backend
asks for them, so no more than a few shards' states are ever held; a
resumed run reads the stream again and explains only the shards not done.
``batch=True`` explains a shard at once where the explainer has a
vectorised ``explain_arrays`` (lmt): the same attributions bit for bit as
one ``explain(x)`` per row, the black box called once for the shard (its
``pred`` may differ from the one-state forward in the last bits: BLAS
blocking), ``latency_s`` the shard's explain time per row; rows the batch
cannot give finite results for are explained one by one as without it.

Nothing in a folder is trusted beyond what it can be checked against: the
manifest's fields are checked when it is read (the shard table lists shard
``i`` at position ``i`` with the file ``shards/part-<i>.parquet`` and the row
range ``[i*chunk, min(n_rows, (i+1)*chunk))``), and a done shard's file, on
resuming and in :func:`read_results`, must resolve inside the folder (no
symbolic link out of it), have the recorded SHA-256, the manifest's columns
and exactly its own rows in its ``row`` column.
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.artifacts import write_bytes_atomic, write_json_atomic
from xaiframe.core.limits import DEFAULT_CHUNK, MAX_CHUNK, check_count
from xaiframe.core.threads import driver_threads, use_threads
from xaiframe.core.validation import error_text
from xaiframe.dataset.states import states_from_frame
from xaiframe.dataset.stream import StateStream, StreamTasks, check_states, is_stream
from xaiframe.run.config import RunConfig, resolve_config
from xaiframe.run.fitted import params_json
from xaiframe.run.tasks import LocalBackend

__all__ = [
    "DEFAULT_CHUNK",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "MAX_CHUNK",
    "DatasetFolderError",
    "StateStream",
    "explain_dataset",
    "iter_results",
    "read_manifest",
    "read_results",
    "shard_columns",
]

FORMAT = "xaiframe-explain-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SHARDS = "shards"


class DatasetFolderError(ValueError):
    """The output folder holds something else, or a run with other arguments or input (one line)."""


class _DamagedManifest(DatasetFolderError):
    """An explain-dataset manifest (format and version right) whose fields do not hold together."""


@dataclass(frozen=True)
class _Job:
    """What every task gets (shipped once): the fitted explainer and how to lay out its results."""

    explainer: Any
    kind: str
    feature_names: tuple[str, ...]
    output_names: tuple[str, ...]
    #: the driver's BLAS/torch thread counts: a float sum over another thread count differs in its last bits
    threads: dict[str, int]
    #: explain a shard at once through ``explain_arrays`` where the explainer has it (see the module docstring)
    batch: bool = False


def shard_columns(kind: str, feature_names: Sequence[str], output_names: Sequence[str],
                  extra: Sequence[str] = ()) -> list[str]:
    """The column names of a shard, in order (see the module docstring); ``extra``: a stream's extra columns."""
    cols = ["row", *extra, *(f"state.{f}" for f in feature_names), *(f"pred.{o}" for o in output_names)]
    if kind == "attribution":
        cols += [f"attr.{o}.{f}" for o in output_names for f in feature_names]
        cols += [f"base.{o}" for o in output_names]
    else:
        cols += ["cf.found", "cf.count", *(f"cf.state.{f}" for f in feature_names),
                 *(f"cf.action.{o}" for o in output_names), "cf.valid", "cf.feasible", "cf.cost"]
    return cols + ["latency_s", "worker", "ok", "error"]


def _batch(X: np.ndarray, job: _Job) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float] | None:
    """``(pred, attributions, base values, rows finite, explain seconds per row)`` of a shard at once, or ``None``.

    ``None`` (the rows explained one by one) unless ``job.batch``, an attribution explainer with
    ``explain_arrays`` and no time budget, and results of the right shapes.
    """
    ex = job.explainer
    arrays = getattr(ex, "explain_arrays", None)
    if not job.batch or job.kind != "attribution" or arrays is None or getattr(ex, "time_budget_s", None) is not None:
        return None
    n, n_f, n_o = len(X), len(job.feature_names), len(job.output_names)
    try:
        pred = np.asarray(ex.black_box_(X), dtype=np.float64)
        t0 = time.perf_counter()
        a = arrays(X)
        per_row = (time.perf_counter() - t0) / max(n, 1)
        attr = np.asarray(a["attributions"], dtype=np.float64)
        base = np.asarray(a["base_values"], dtype=np.float64)
    except Exception:  # noqa: BLE001 - row by row then, where each row's own error is recorded
        return None
    if pred.shape != (n, n_o) or attr.shape != (n, n_o, n_f) or base.shape != (n, n_o):
        return None
    fine = np.isfinite(pred).all(axis=1) & np.isfinite(attr).all(axis=(1, 2)) & np.isfinite(base).all(axis=1)
    return pred, attr, base, fine, per_row


def _explain_chunk(task: tuple[Any, ...], job: _Job) -> dict[str, Any]:
    """On a worker: explain each row of one shard; a row that raises is recorded (ok false), the rest go on.

    ``task``: ``(shard index, first row, states)``, and from a stream its extra columns (passed through).
    """
    use_threads(job.threads)
    start, X = task[1], task[2]
    n, n_f, n_o = len(X), len(job.feature_names), len(job.output_names)
    bb = job.explainer.black_box_
    pred = np.full((n, n_o), np.nan)
    latency = np.full(n, np.nan)
    ok = np.zeros(n, dtype=bool)
    errors: list[str | None] = [None] * n
    attribution = job.kind == "attribution"
    if attribution:
        attr, base = np.full((n, n_o, n_f), np.nan), np.full((n, n_o), np.nan)
    else:
        found, count = np.zeros(n, dtype=bool), np.zeros(n, dtype=np.int64)
        cf_state, cf_action = np.full((n, n_f), np.nan), np.full((n, n_o), np.nan)
        valid, feasible, cost = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.full(n, np.nan)
    batch = _batch(X, job)
    rows: Any = range(n)
    if batch is not None:
        b_pred, b_attr, b_base, fine, per_row = batch
        pred[fine], attr[fine], base[fine], latency[fine], ok[fine] = (b_pred[fine], b_attr[fine], b_base[fine],
                                                                       per_row, True)
        rows = np.flatnonzero(~fine).tolist()
    for r in rows:
        x = X[r]
        try:
            p = np.asarray(bb(x[None, :]), dtype=np.float64)[0]
            t0 = time.perf_counter()
            expl = job.explainer.explain(x)
            latency[r] = time.perf_counter() - t0
            if expl.kind != job.kind:
                raise ValueError(f"returned a {expl.kind} explanation, expected {job.kind}")
            pred[r] = p
            if attribution:
                attr[r], base[r] = expl.attributions, expl.base_values
            else:
                found[r], count[r] = bool(expl.found), len(expl.counterfactuals)
                best = expl.best
                if best is not None:
                    cf_state[r], cf_action[r] = best.cf_state, best.cf_action
                    valid[r], feasible[r], cost[r] = bool(best.valid), bool(best.feasible), float(best.cost)
            ok[r] = True
        except Exception as exc:  # noqa: BLE001 - one state's failure is that row's record, not the shard's
            errors[r] = error_text(exc)
    cols: dict[str, Any] = {"row": np.arange(start, start + n, dtype=np.int64)}
    if len(task) > 3:
        cols.update(task[3])
    cols.update({f"state.{f}": X[:, j] for j, f in enumerate(job.feature_names)})
    cols.update({f"pred.{o}": pred[:, k] for k, o in enumerate(job.output_names)})
    if attribution:
        cols.update({f"attr.{o}.{f}": attr[:, k, j] for k, o in enumerate(job.output_names)
                     for j, f in enumerate(job.feature_names)})
        cols.update({f"base.{o}": base[:, k] for k, o in enumerate(job.output_names)})
    else:
        cols.update({"cf.found": found, "cf.count": count})
        cols.update({f"cf.state.{f}": cf_state[:, j] for j, f in enumerate(job.feature_names)})
        cols.update({f"cf.action.{o}": cf_action[:, k] for k, o in enumerate(job.output_names)})
        cols.update({"cf.valid": valid, "cf.feasible": feasible, "cf.cost": cost})
    cols.update({"latency_s": latency, "ok": ok, "error": errors})
    return cols


def _shard_name(i: int) -> str:
    return f"{SHARDS}/part-{i:05d}.parquet"


def _write_shard(out: Path, i: int, cols: dict[str, Any], worker: str, order: list[str]) -> tuple[str, int]:
    """Write one shard atomically; returns ``(sha256 of the file, its size)``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = dict(cols)
    data["worker"] = [worker] * len(cols["row"])
    table = pa.table({c: data[c] for c in order})
    sink = pa.BufferOutputStream()
    # dictionary encoding for the two text columns only: tried on every float column it costs ~5x the write
    # time of a wide shard and makes the file larger (the values read back are the same either way)
    pq.write_table(table, sink, use_dictionary=["worker", "error"])
    raw = sink.getvalue().to_pybytes()
    write_bytes_atomic(out / _shard_name(i), raw)
    return hashlib.sha256(raw).hexdigest(), len(raw)


def _shard_table(out: Path, entry: Mapping[str, Any], columns: Sequence[str], *, rows_only: bool = False) -> Any:
    """A done shard's table (only its ``row`` column with ``rows_only``), its file checked against the manifest.

    The file must resolve inside ``out`` and be a regular file with the
    recorded SHA-256, the columns ``columns`` and, in its ``row`` column,
    exactly the entry's row range; :class:`DatasetFolderError` otherwise.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = out / entry["file"]
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError):  # RuntimeError: a symbolic link loop
        real = None
    if real is not None and not real.is_relative_to(out.resolve()):
        raise DatasetFolderError(f"{path}: resolves to {real}, outside the folder (a shard file must be in the "
                                 f"folder's {SHARDS}/, not a link out of it)")
    try:
        if real is None or not real.is_file():
            raise FileNotFoundError(path)
        raw = real.read_bytes()
    except OSError:
        raw = None
    if raw is None or hashlib.sha256(raw).hexdigest() != entry["sha256"]:
        raise DatasetFolderError(f"{path}: missing or not the file the manifest recorded (SHA-256 differs)")
    try:
        names = pq.read_schema(pa.BufferReader(raw)).names
        if names != list(columns):
            raise DatasetFolderError(f"{path}: holds other columns than the manifest's "
                                     f"({_column_difference(names, columns)})")
        table = pq.read_table(pa.BufferReader(raw), columns=["row"] if rows_only else None)
    except DatasetFolderError:
        raise
    except Exception as exc:  # noqa: BLE001 - pyarrow's errors for a file that is not parquet
        raise DatasetFolderError(f"{path}: cannot be read as parquet: {' '.join(str(exc).split())[:200]}") from None
    start, stop = entry["rows"]
    got = table.column("row")
    values = got.to_numpy(zero_copy_only=False) if got.null_count == 0 and pa.types.is_integer(got.type) else None
    if values is None or len(values) != stop - start or not np.array_equal(values, np.arange(start, stop)):
        held = (f"rows {values[0]} to {values[-1]}" if values is not None and len(values) else
                "no rows" if values is not None else f"a {got.type} row column with {got.null_count} nulls")
        raise DatasetFolderError(f"{path}: holds {held}, not shard {entry['index']}'s rows {start} to {stop - 1} "
                                 f"(a file of another shard or run?)")
    return table


def _column_difference(names: Sequence[str], columns: Sequence[str]) -> str:
    extra, missing = [c for c in names if c not in columns], [c for c in columns if c not in names]
    if extra or missing:
        return "; ".join(f"{what} {', '.join(map(repr, cols[:3]))}{' ...' if len(cols) > 3 else ''}"
                         for what, cols in (("extra", extra), ("missing", missing)) if cols)
    return "the same names, another order or repeated"


def _is_int(v: Any, low: int, high: int | None = None) -> bool:
    return type(v) is int and v >= low and (high is None or v <= high)


def _manifest_problem(m: Mapping[str, Any]) -> str | None:
    """What does not hold together in a manifest of format version 1 (``None``: nothing)."""
    for key in ("chunk", "n_rows", "n_shards"):
        if not _is_int(m.get(key), 1, MAX_CHUNK if key == "chunk" else None):
            return f"{key!r} is {json.dumps(m.get(key))[:40]}, not a positive integer"
    chunk, n_rows = m["chunk"], m["n_rows"]
    if m["n_shards"] != math.ceil(n_rows / chunk):
        return f"'n_shards' is {m['n_shards']}, but {n_rows} rows in chunks of {chunk} make {math.ceil(n_rows / chunk)}"
    if m.get("kind") not in ("attribution", "counterfactual"):
        return f"'kind' is {json.dumps(m.get('kind'))[:40]}, not 'attribution' or 'counterfactual'"
    for key in ("feature_names", "output_names"):
        names = m.get(key)
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            return f"{key!r} is not a list of names"
    extra = m.get("extra_columns", [])
    if not isinstance(extra, list) or not all(isinstance(n, str) for n in extra) or len(set(extra)) != len(extra):
        return "'extra_columns' is not a list of distinct names"
    if m.get("columns") != shard_columns(m["kind"], m["feature_names"], m["output_names"], extra):
        return "'columns' are not the shard columns of its kind, features, outputs and extra columns"
    if not isinstance(m.get("runs"), list) or not all(isinstance(r, dict) for r in m["runs"]):
        return "'runs' is not a list of run entries"
    shards = m.get("shards")
    if not isinstance(shards, list) or len(shards) != m["n_shards"]:
        what = f"a list of {len(shards)}" if isinstance(shards, list) else f"{json.dumps(shards)[:40]}"
        return f"'shards' is {what}, not a list of its {m['n_shards']} shard entries"
    for i, s in enumerate(shards):
        rows = [i * chunk, min(n_rows, (i + 1) * chunk)]
        if not isinstance(s, dict):
            return f"shard entry {i} is not an object"
        for key, want in (("index", i), ("file", _shard_name(i)), ("rows", rows)):
            if s.get(key) != want or type(s.get(key)) is not type(want) \
                    or (key == "rows" and not all(type(r) is int for r in s["rows"])):
                return f"shard entry {i}'s {key!r} is {json.dumps(s.get(key))[:60]}, expected {json.dumps(want)}"
        if s.get("status") not in ("pending", "done", "failed") or not _is_int(s.get("attempts"), 0):
            return f"shard entry {i}'s 'status' or 'attempts' is not one a run writes"
        if s["status"] == "done":
            sha = s.get("sha256")
            if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
                return f"shard entry {i} is done but its 'sha256' is not a SHA-256"
            if not _is_int(s.get("n_ok"), 0, rows[1] - rows[0]):
                return f"shard entry {i} is done but its 'n_ok' is not a row count of the shard"
    return None


def read_manifest(out_dir: str | Path) -> dict[str, Any]:
    """The manifest of an explain-dataset folder, checked to be one (:class:`DatasetFolderError` otherwise).

    Besides the format and version, the fields the folder is read by (the
    chunking, the columns, the shard table) are checked to hold together.
    """
    path = Path(out_dir) / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetFolderError(f"{out_dir}: no {MANIFEST} (not an explain-dataset folder)") from None
    except (OSError, ValueError, RecursionError) as exc:  # RecursionError: JSON nested beyond any manifest
        raise DatasetFolderError(f"{path}: cannot be read: {' '.join(str(exc).split())[:200]}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetFolderError(f"{path}: not an explain-dataset manifest (format {FORMAT!r} expected)")
    if manifest.get("version") != FORMAT_VERSION:
        raise DatasetFolderError(f"{path}: format version {manifest.get('version')!r}; this xaiframe reads version "
                                 f"{FORMAT_VERSION}")
    problem = _manifest_problem(manifest)
    if problem is not None:
        raise _DamagedManifest(f"{path}: damaged or edited: {problem}")
    return manifest


def _identity(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """What must be equal for a rerun to resume: the parameters, the input and its chunking."""
    return {k: manifest.get(k) for k in ("parameters", "input", "chunk", "n_rows", "batch")}


def _first_difference(a: Any, b: Any, where: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else k)
    return f"{where}: {json.dumps(a)[:80]} in the folder, {json.dumps(b)[:80]} now"


def check_out_dir(out_dir: str | Path, identity: Mapping[str, Any], overwrite: bool = False) -> dict[str, Any] | None:
    """Read-only: the previous manifest to resume from (``None``: none, or one ``overwrite`` will replace).

    ``identity`` holds ``parameters``, ``input``, ``chunk``, ``n_rows`` (and ``batch`` when true);
    a folder holding other files, or a run with another identity (without
    ``overwrite``), is a :class:`DatasetFolderError`. The command calls this
    before fitting, so a refused rerun costs nothing.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DatasetFolderError(f"{out} is a file, not a folder")
    shards_dir = out / SHARDS
    if shards_dir.is_symlink() or (shards_dir.exists() and not shards_dir.is_dir()):
        raise DatasetFolderError(f"{shards_dir} is a {'symbolic link' if shards_dir.is_symlink() else 'file'}; the "
                                 f"shards are written into the folder's own {SHARDS}/ folder: give another --out")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if MANIFEST not in entries:
        foreign = [e for e in entries if e != SHARDS]
        if foreign:
            raise DatasetFolderError(f"{out} is not empty and holds no explain-dataset run ({', '.join(foreign[:3])}"
                                     f"{' ...' if len(foreign) > 3 else ''}); give a new or empty folder")
        return None
    try:
        previous = read_manifest(out)
    except _DamagedManifest as exc:
        if overwrite:  # an explain-dataset folder all the same: overwrite replaces what such a run writes
            return None
        raise DatasetFolderError(f"{exc}; give another --out, or --overwrite to start it again") from None
    now = _identity(json.loads(json.dumps(dict(identity))))  # tuples as lists, as the file holds them
    if _identity(previous) == now:
        return previous
    if not overwrite:
        raise DatasetFolderError(
            f"{out} holds an explain-dataset run with other arguments or input "
            f"({_first_difference(_identity(previous), now)}); rerun with the same ones to resume it, give "
            f"another --out, or --overwrite to start it again")
    return None


def _open_folder(out: Path, manifest: dict[str, Any], overwrite: bool) -> dict[str, Any] | None:
    """:func:`check_out_dir`, then the folder made ready: an overwritten run removed, stale temporary files too."""
    import shutil

    previous = check_out_dir(out, manifest, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    if previous is None and (out / MANIFEST).exists():  # overwrite: only what an explain-dataset run writes
        (out / MANIFEST).unlink()
        shutil.rmtree(out / SHARDS, ignore_errors=True)
    (out / SHARDS).mkdir(exist_ok=True)
    for tmp in (out / SHARDS).glob(".*.tmp"):  # a run killed while writing a shard
        tmp.unlink(missing_ok=True)
    return previous


#: RunConfig fields explain_dataset has no use for: the explainer comes fitted, the states come given
DATASET_UNUSED = ("episodes", "max_steps", "seed", "episode_seeds", "fit_episodes", "trust_threshold", "fallback",
                  "metrics", "metrics_every", "extra_meta")


def explain_dataset(states: Any, explainer: Any, out_dir: str | Path, config: RunConfig | None = None, *,
                    chunk: int = DEFAULT_CHUNK, retries: int = 1, parameters: Mapping[str, Any] | None = None,
                    input_fingerprint: Mapping[str, Any] | None = None, log: Any = None,
                    input_path: str | None = None, batch: bool = False, input_report: Mapping[str, Any] | None = None,
                    **options: Any) -> dict[str, Any]:
    """Explain every row of ``states`` with the fitted ``explainer`` into ``out_dir``; returns the manifest.

    ``states``: an array ``(n, n_features)`` (or a DataFrame with the feature
    columns), or a :class:`StateStream` (its fingerprint is the default
    ``input_fingerprint``; its extra columns go into the shards; ``input_report``, JSON,
    is recorded as the manifest's ``input_report``). ``batch``: see the module docstring
    (recorded, and part of what a rerun must repeat to resume). ``config``: a :class:`~xaiframe.run.config.RunConfig`, or its fields as keywords; this mode
    uses ``backend`` (an open backend, :func:`xaiframe.distributed.open_backend`; default the local
    one), ``overwrite`` and ``progress``, and refuses the others set. ``parameters`` (JSON) and ``input_fingerprint``
    identify the run: a rerun with equal ones (and equal ``chunk`` and row
    count) resumes, skipping the shards the manifest lists as done whose file
    is there with the recorded SHA-256; other ones are refused unless
    ``overwrite`` (``input_path`` is only recorded). Tasks compute with this
    process's BLAS and torch thread counts. A shard whose task fails (a lost worker) is retried
    ``retries`` times, then recorded as failed; the others go on.
    """

    config = resolve_config(config, options, "explain_dataset")
    config.check_unused("explain_dataset", DATASET_UNUSED)
    backend, overwrite, progress = config.backend, config.overwrite, config.progress
    check_count(chunk, "chunk", 1, MAX_CHUNK)
    check_count(retries, "retries", 0, 100)
    black_box = getattr(explainer, "black_box_", None)
    if black_box is None:
        raise ValueError("explain_dataset needs a fitted explainer (call fit(black_box, data) first)")
    features, outputs = tuple(black_box.feature_names), tuple(black_box.output_names)
    stream = states if is_stream(states) else None
    extra: tuple[str, ...] = ()
    if stream is not None:
        extra = tuple(stream.extra_columns)
        n_rows = int(stream.n_rows)
        if n_rows == 0:
            raise ValueError("states: the stream holds no states")
        fingerprint = dict(input_fingerprint) if input_fingerprint is not None else dict(stream.fingerprint())
        X = None
    else:
        if hasattr(states, "columns"):
            states = states_from_frame(states, features, "states")
        X = np.ascontiguousarray(states, dtype=np.float64)
        check_states(X, len(features))
        n_rows = len(X)
        fingerprint = dict(input_fingerprint) if input_fingerprint is not None else {
            "array_sha256": hashlib.sha256(X.tobytes()).hexdigest(), "shape": list(X.shape)}
    backend = backend or LocalBackend()
    kind = explainer.tags.kind
    out = Path(out_dir)
    n_shards = math.ceil(n_rows / chunk)
    columns = shard_columns(kind, features, outputs, extra)
    manifest: dict[str, Any] = {
        "format": FORMAT, "version": FORMAT_VERSION,
        "parameters": dict(parameters) if parameters is not None else {
            "method": explainer.name, "params": params_json(explainer), "black_box": black_box.name},
        "input": fingerprint,
        "input_path": input_path, "chunk": int(chunk), "n_rows": n_rows, "n_shards": n_shards, "kind": kind,
        "feature_names": list(features), "output_names": list(outputs), "columns": columns,
        "shards": [], "runs": [],
    }
    if extra:  # absent for an array: its manifest as before
        manifest["extra_columns"] = list(extra)
    if batch:
        manifest["batch"] = True
    if input_report is not None:
        manifest["input_report"] = dict(input_report)
    json.dumps(manifest, allow_nan=False)  # parameters JSON cannot hold fail here, before any work
    previous = _open_folder(out, manifest, overwrite)
    shards = [{"index": i, "file": _shard_name(i), "rows": [i * chunk, min(n_rows, (i + 1) * chunk)],
               "status": "pending", "attempts": 0, "error": None, "worker": None, "sha256": None, "n_ok": None}
              for i in range(n_shards)]
    if previous is not None:  # checked by read_manifest: shard i at position i, with its file and rows
        manifest["runs"] = list(previous["runs"])
        for i, old in enumerate(previous["shards"]):
            if old["status"] == "done":
                try:
                    _shard_table(out, old, columns, rows_only=True)
                except DatasetFolderError:
                    continue  # missing, foreign or damaged: redone (written over, a link replaced by the file)
                shards[i] = old
    manifest["shards"] = shards
    todo = [s["index"] for s in shards if s["status"] != "done"]
    run_entry = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "backend": backend.name,
                 "workers": int(backend.workers), "shards_run": [], "shards_failed": [], "finished": None}
    manifest["runs"].append(run_entry)

    def save() -> None:
        write_json_atomic(out / MANIFEST, manifest, indent=1)

    save()
    say = log or (lambda msg: print(msg, file=sys.stderr))
    done_rows = sum(s["rows"][1] - s["rows"][0] for s in shards if s["status"] == "done")
    if done_rows:
        say(f"resuming: {n_shards - len(todo)} of {n_shards} shards already done")
    from tqdm.auto import tqdm

    bar = tqdm(total=n_rows, initial=done_rows, disable=not progress, unit="state", desc=f"explain {explainer.name}",
               file=sys.stderr, smoothing=0.1, dynamic_ncols=True)

    job = _Job(explainer, kind, features, outputs, driver_threads(), bool(batch))
    tasks: Sequence[Any]
    if stream is not None:
        tasks = StreamTasks(stream, chunk, todo, shards, len(features), extra)
    else:
        assert X is not None
        tasks = [(i, shards[i]["rows"][0], X[shards[i]["rows"][0]:shards[i]["rows"][1]]) for i in todo]
    try:
        try:
            shared = backend.share(job)
        except Exception as exc:  # noqa: BLE001 - e.g. an agent holding a lock or a file handle
            why = error_text(exc.__cause__ or exc).split(" =====")[0]  # not Ray's page-long serializability report
            raise ValueError(f"the fitted {explainer.name} cannot be shipped to the {backend.name} workers "
                             f"(pickled): {why}") from None
        for outcome in backend.run(_explain_chunk, tasks, shared=shared, retries=retries):
            i = tasks[outcome.index][0]
            entry = shards[i]
            entry.update(attempts=outcome.attempts, worker=outcome.worker)
            if outcome.error is None:
                sha, size = _write_shard(out, i, outcome.value, outcome.worker, columns)
                n_ok = int(np.count_nonzero(outcome.value["ok"]))
                entry.update(status="done", error=None, sha256=sha, bytes=size, n_ok=n_ok)
            else:
                entry.update(status="failed", error=outcome.error, sha256=None, n_ok=None)
                run_entry["shards_failed"].append(i)
            run_entry["shards_run"].append(i)
            save()
            bar.update(entry["rows"][1] - entry["rows"][0])
        run_entry["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        save()
    finally:
        bar.close()
    return manifest


def iter_results(out_dir: str | Path, columns: Sequence[str] | None = None) -> Iterator[Any]:
    """The done shards of a folder one at a time as DataFrames (``columns`` only), checked as by :func:`read_results`."""
    out = Path(out_dir)
    manifest = read_manifest(out)
    for s in manifest["shards"]:
        if s["status"] == "done":
            table = _shard_table(out, s, manifest["columns"])
            yield (table.select(list(columns)) if columns is not None else table).to_pandas()


def read_results(out_dir: str | Path, *, include_failed_rows: bool = True) -> Any:
    """The done shards of an explain-dataset folder as one pandas DataFrame, ordered by ``row``.

    A damaged manifest, or a done shard's file that resolves outside the
    folder, differs from the recorded SHA-256 (a partial or foreign file) or
    holds other columns or rows than its own, is a :class:`DatasetFolderError`
    (one line); shards not done are absent (check
    ``read_manifest(out_dir)["shards"]``).
    """
    import pandas as pd

    out = Path(out_dir)
    manifest = read_manifest(out)
    frames = [_shard_table(out, s, manifest["columns"]).to_pandas()
              for s in manifest["shards"] if s["status"] == "done"]
    if not frames:
        return pd.DataFrame(columns=manifest.get("columns", []))
    df = pd.concat(frames, ignore_index=True).sort_values("row", kind="stable").reset_index(drop=True)
    return df if include_failed_rows else df[df["ok"]].reset_index(drop=True)
