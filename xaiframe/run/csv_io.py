"""The run folder's CSV at the byte level: rows written whole, tables read back bounded and checked, and the
errors both report (:class:`RunFolderError`, :class:`RunFolderWarning`)."""
from __future__ import annotations

import csv
import io
import math
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import numpy as np

from xaiframe.core.artifacts import ArtifactError, read_bytes_artifact

if TYPE_CHECKING:  # pandas loads when a table is read, not when the writers are imported
    import pandas as pd


#: largest records/trajectory CSV read back (4 GiB)
MAX_CSV_BYTES = 4 * 1024**3


class RunFolderError(ArtifactError):
    """A run folder that is missing files, corrupt, or of another format version."""


class RunFolderWarning(UserWarning):
    """Something in a run folder was damaged and worked around (the message says what)."""


class TruncatedRowWarning(RunFolderWarning):
    """A CSV's incomplete last row (interrupted write) was dropped; the earlier rows are kept."""


@contextmanager
def as_run_error() -> Iterator[None]:
    try:
        yield
    except RunFolderError:
        raise
    except ArtifactError as exc:
        raise RunFolderError(exc.path, exc.field, exc.problem) from None


def format_number(v: Any) -> str:
    v = float(v)
    return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))


def format_vector(v: Any, n: int, what: str, where: str) -> list[str]:
    """``v`` as ``n`` formatted numbers, else ``ValueError`` (before anything is written)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {what} is not numeric: {exc}") from None
    if a.ndim != 1 or a.shape[0] != n:
        raise ValueError(f"{where}: {what} has shape {a.shape}, expected ({n},)")
    return [format_number(x) for x in a]


def row_text(fields: list[Any]) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerow(fields)
    return buf.getvalue()


class RowFile:
    """An unbuffered file that takes whole rows: one ``write`` per row (looped only if the OS writes less)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh = open(path, "wb", buffering=0)

    def write(self, text: str | bytes) -> None:
        data = memoryview(text if isinstance(text, bytes) else text.encode("utf-8"))
        while data:
            n = self._fh.write(data)
            data = data[n:]

    def close(self) -> None:
        self._fh.close()

    @property
    def closed(self) -> bool:
        return self._fh.closed


def one_line_error(error: Any) -> str:
    return str(error).replace("\r\n", " ").replace("\n", " ").replace("\r", " ")


def _lines(text: str) -> Iterator[str]:
    """The lines of ``text`` (each with its ``"\\n"``) one at a time, as iterating ``io.StringIO(text)`` gives them."""
    pos = 0
    while pos < len(text):
        end = text.find("\n", pos) + 1 or len(text)
        yield text[pos:end]
        pos = end


def read_csv_table(path: Path, *, required: Sequence[str], ints: dict[str, tuple[int, int]],
                   floats: Sequence[str] = (), blank_floats: Sequence[str] = (), strings: Sequence[str] = (),
                   na_strict: bool = True) -> pd.DataFrame:
    """A run-folder CSV read and checked; an incomplete last row is dropped with a :class:`TruncatedRowWarning`.

    ``ints`` maps integer columns to their ``(low, high)``; ``floats`` are
    numeric columns (``nan``/``inf`` allowed, as written); ``blank_floats``
    may also be empty (error rows of counterfactual methods); ``strings`` are
    kept as text with empty cells as ``""``.
    """
    import pandas as pd  # here, not at import: the listing commands start without pandas

    with as_run_error():
        data = read_bytes_artifact(path, what=path.name, max_bytes=MAX_CSV_BYTES)
    # memory in proportion to the file: the bytes once, checked as UTF-8 text once, and parsed from the bytes
    # themselves (no text copy of the whole file is kept while pandas parses)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RunFolderError(path, None, f"is not UTF-8 text (byte {exc.start})") from None
    if not text.strip():
        raise RunFolderError(path, None, "is empty (not even a header row)")
    if not text.endswith("\n"):
        cut = text.rfind("\n") + 1
        if cut == 0:
            raise RunFolderError(path, None, "holds only an incomplete header row (interrupted while writing?)")
        line = text.count("\n", 0, cut) + 1
        dropped = len(text) - cut
        warnings.warn(f"{path}: line {line}: dropped an incomplete last row ({dropped} characters, "
                      f"written when the run was interrupted); the {line - 2} complete row(s) before it are kept",
                      TruncatedRowWarning, stacklevel=3)
        data = data[:data.rfind(b"\n") + 1]  # the same cut in bytes ("\n" is one byte in UTF-8)
    try:
        header = next(csv.reader(_lines(text)))
    except (csv.Error, StopIteration) as exc:
        raise RunFolderError(path, "header", f"cannot be parsed: {exc}") from None
    del text
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise RunFolderError(path, "header", f"has duplicate columns {dup[:10]}")
    missing = [c for c in required if c not in header]
    if missing:
        raise RunFolderError(path, None, f"lacks columns {missing[:10]}{' ...' if len(missing) > 10 else ''}")
    try:
        df = pd.read_csv(io.BytesIO(data), dtype=str, keep_default_na=False, na_filter=False,
                         engine="c", on_bad_lines="error", encoding="utf-8")
    except Exception as exc:  # noqa: BLE001 - pandas raises many types for damaged CSV
        msg = str(exc).strip().replace("\n", " ")
        raise RunFolderError(path, None, f"cannot be parsed as CSV: {type(exc).__name__}: {msg[:300]}") from None
    del data
    out = pd.DataFrame(index=df.index)
    for c in df.columns:
        col = df[c]
        if c in ints:
            lo, hi = ints[c]
            vals = pd.to_numeric(col, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
            with np.errstate(invalid="ignore"):
                bad = ~np.isfinite(vals) | (vals < lo) | (vals > hi) | (vals != np.floor(vals))
            if bad.any():
                i = int(np.argmax(bad))
                raise RunFolderError(path, c, f"row {i + 1}: {col.iloc[i]!r} is not an integer from {lo} to {hi}")
            # exact for the large ns timestamps too
            try:
                out[c] = col.astype(np.int64)
            except (ValueError, OverflowError, TypeError):
                out[c] = vals.astype(np.int64)
        elif c in floats or c in blank_floats:
            num = pd.to_numeric(col, errors="coerce").astype(np.float64)
            allowed = {"nan", "NaN", "inf", "-inf", "Infinity", "-Infinity"} | ({""} if c in blank_floats else set())
            bad = num.isna() & ~col.isin(allowed)
            if bad.any():
                i = int(np.argmax(bad.to_numpy()))
                raise RunFolderError(path, c, f"row {i + 1}: {col.iloc[i]!r} is not a number")
            out[c] = num
        else:
            out[c] = col
    return out
