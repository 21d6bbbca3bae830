"""The STATES of ``explain-dataset``: a CSV or parquet file of states, or a run folder's trajectory.csv.

Columns are matched by the environment's feature names (extra columns are
ignored); a missing column, a value that is not a number, NaN or inf is a
:class:`StatesError` naming the file, the column and the row. So is a file
whose columns cannot be told apart: a header naming a column twice (CSV or
parquet), or a CSV row with more or fewer values than the header (pandas
would shift a longer row's values under the wrong columns, taking the first
ones as an index). The input's fingerprint (size + SHA-256 of the file's
bytes) lets a rerun tell it is resuming on the same data.
"""
from __future__ import annotations

import csv
import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.run.csv_io import RunFolderError
from xaiframe.run.records import load_run_json

__all__ = ["StatesError", "file_fingerprint", "load_states", "states_from_frame"]

_CSV = (".csv",)
_PARQUET = (".parquet", ".pq")


class StatesError(ValueError):
    """The states cannot be used: a one-line message naming the file, column and row."""


def file_fingerprint(path: str | Path) -> dict[str, Any]:
    """``{"size": bytes, "sha256": hex}`` of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
            size += len(block)
    return {"size": size, "sha256": h.hexdigest()}


def states_from_frame(frame: Any, feature_names: Sequence[str], where: str) -> np.ndarray:
    """The feature columns of a pandas DataFrame as a finite float64 array ``(n, n_features)``, checked."""
    import pandas as pd

    missing = [f for f in feature_names if f not in frame.columns]
    if missing:
        raise StatesError(f"{where}: column {missing[0]!r} is missing (the states need one column per feature: "
                          f"{', '.join(feature_names)})")
    if len(frame) == 0:
        raise StatesError(f"{where}: no states (the file has a header but no rows)")
    out = np.empty((len(frame), len(feature_names)), dtype=np.float64)
    for j, f in enumerate(feature_names):
        col = frame[f]
        if isinstance(col, pd.DataFrame):
            raise StatesError(f"{where}: column {f!r} appears more than once")
        if col.dtype == bool:
            raise StatesError(f"{where}: column {f!r} holds true/false values, not numbers")
        values = pd.to_numeric(col, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            r = int(bad[0])
            raw = col.iloc[r]
            what = "is empty or NaN" if _is_nan_like(raw) else (
                f"is {float(raw)!r} (states must be finite)" if isinstance(raw, (int, float, np.number))
                else f"is {str(raw)[:40]!r}, not a number")
            raise StatesError(f"{where}: column {f!r}, row {r} (0-based, header not counted) {what}"
                              + (f"; {bad.size} such rows" if bad.size > 1 else ""))
        out[:, j] = values
    return out


def _is_nan_like(v: Any) -> bool:
    try:
        return v is None or (isinstance(v, (float, np.floating)) and np.isnan(v)) or str(v).strip() == ""
    except (TypeError, ValueError):
        return False


def _duplicate(names: Sequence[str]) -> str | None:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            return name
        seen.add(name)
    return None


def _check_csv_shape(path: Path) -> None:
    """Every row of the CSV holds as many values as its header names columns, each named once (else StatesError).

    Read with the dialect pandas reads it with (comma, double quotes, blank
    lines skipped, a UTF-8 BOM dropped); the row lengths are counted in C (a
    million rows of 9 values: about 4 s), the offending line looked for only
    when there is one.
    """
    limit = csv.field_size_limit(2**31 - 1)  # pandas has no limit on a field's length
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = csv.reader(fh)
            header = next((r for r in rows if r), None)
            if header is None:
                return  # pandas says the file is empty
            name = _duplicate(header)
            if name is not None:
                raise StatesError(f"{path}: the header names column {name!r} more than once (the columns must be "
                                  f"told apart; rename or drop one)")
            if set(map(len, rows)) <= {0, len(header)}:  # 0: a blank line, skipped
                return
            fh.seek(0)
            rows = csv.reader(fh)
            next(r for r in rows if r)
            for row in rows:
                if row and len(row) != len(header):
                    raise StatesError(
                        f"{path}: line {rows.line_num} (counted from 1) holds {len(row)} values but the header "
                        f"names {len(header)} columns ({', '.join(header)[:80]}); every row needs one value per column")
    finally:
        csv.field_size_limit(limit)


def _check_parquet_columns(path: Path) -> None:
    """The parquet file names each column once (else StatesError); reads its schema only."""
    import pyarrow.parquet as pq

    name = _duplicate(pq.read_schema(path).names)
    if name is not None:
        raise StatesError(f"{path}: column {name!r} appears more than once (the columns must be told apart)")


def load_states(path: str | Path, feature_names: Sequence[str]) -> tuple[np.ndarray, Path]:
    """``(states, the file they came from)`` for a CSV/parquet file or a run folder (its ``trajectory.csv``)."""
    import pandas as pd

    p = Path(path)
    if p.is_dir():
        try:
            meta = load_run_json(p)
        except (RunFolderError, OSError) as exc:
            raise StatesError(f"{p} is a folder but not a run folder: {exc}") from None
        if tuple(meta["feature_names"]) != tuple(feature_names):
            raise StatesError(f"{p} is a run with features {list(meta['feature_names'])}, not the environment's "
                              f"{list(feature_names)}")
        p = p / "trajectory.csv"
        if not p.is_file():
            raise StatesError(f"{p.parent}: trajectory.csv is missing")
    elif not p.is_file():
        raise StatesError(f"{p}: no such file or folder")
    suffix = p.suffix.lower()
    try:
        if suffix in _CSV:
            _check_csv_shape(p)
            frame = pd.read_csv(p, low_memory=False, index_col=False)  # never an index taken from extra values
        elif suffix in _PARQUET:
            _check_parquet_columns(p)
            frame = pd.read_parquet(p, engine="pyarrow")
        else:
            raise StatesError(f"{p}: expected a .csv or .parquet file of states, or a run folder")
    except StatesError:
        raise
    except (OSError, ValueError, csv.Error, pd.errors.ParserError) as exc:
        raise StatesError(f"{p}: cannot be read as {'CSV' if suffix in _CSV else 'parquet'}: "
                          f"{' '.join(str(exc).split())[:300]}") from None
    except Exception as exc:  # noqa: BLE001 - pyarrow's own errors (a truncated or foreign file)
        raise StatesError(f"{p}: cannot be read as parquet: {type(exc).__name__}: "
                          f"{' '.join(str(exc).split())[:300]}") from None
    return states_from_frame(frame, feature_names, str(p)), p
