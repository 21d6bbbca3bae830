"""Reading and writing versioned artifacts: one set of checks, one error type.

Every versioned file xaiframe reads back (a saved tree, a run folder's
``run.json`` and ``summary.json``, a shipped agent's metadata) goes through
:func:`read_json_artifact`, which checks, in this order:

1. the path: a ``str`` or ``os.PathLike``; an unusable one (too long, a NUL
   byte, no permission, ...) is reported, not raised as ``OSError``;
2. the file: present, a regular file, at most ``max_bytes`` (default
   :data:`MAX_BYTES`, 256 MiB), UTF-8 text;
3. nesting: at most ``max_depth`` (default :data:`MAX_DEPTH`, 64) levels of
   ``[``/``{``, counted *before* parsing, so a nesting bomb cannot exhaust the
   recursion limit;
4. strict JSON: ``NaN``/``Infinity`` and numbers that overflow to infinity
   are rejected unless ``allow_nan`` (run folders hold NaN as written);
5. ``format`` (a string equal to the expected one) and ``format_version`` (an
   ``int`` - not a ``bool``, not ``1.0`` - in ``versions``).

The schema helpers (:func:`field`, :func:`check_int`, :func:`check_float`,
:func:`check_str_list`, :func:`check_float_array`, :func:`check_int_array`,
...) then check types, shapes, ranges and finite numbers. Numbers read from
artifacts are bounded: ``|v| <=`` :data:`MAX_ABS` (``1e15``) unless a helper is
given another bound, so ``1e308`` in a coefficient is an error, not an
overflow three steps later.

Every problem is an :class:`ArtifactError` (a ``ValueError``) whose message is
``"{path}: {field}: {problem}"`` (``"{path}: {problem}"`` for problems of the
file as a whole); fields are written like ``trees[0].coef[3][0][1]``.

Writes go through :func:`write_text_atomic` / :func:`write_json_atomic`: a
temporary file in the target's folder, then ``os.replace``; on any failure
(disk full, interrupt, a value JSON cannot hold) the temporary file is removed
and the target is left as it was.
"""
from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import re
import secrets
import stat
from pathlib import Path
from typing import Any, Collection, Iterable, Sequence

import numpy as np

__all__ = ["ArtifactError", "MAX_BYTES", "MAX_DEPTH", "MAX_ABS", "MAX_LIST", "read_json_artifact",
           "read_bytes_artifact", "check_file", "check_header", "parse_json_text", "json_depth", "sub_field", "field", "check_type", "check_dict",
           "check_bool", "check_str", "check_int", "check_float", "check_str_list", "check_choice",
           "check_float_array", "check_int_array", "canonical_json", "checksum", "verify_checksum",
           "find_json_problem", "write_bytes_atomic", "write_text_atomic", "write_json_atomic"]

#: largest artifact file read, in bytes (256 MiB)
MAX_BYTES = 256 * 1024 * 1024
#: deepest ``[``/``{`` nesting accepted in an artifact (xaiframe's own files need fewer than 10)
MAX_DEPTH = 64
#: largest absolute value of a number read from an artifact unless a check says otherwise
MAX_ABS = 1e15
#: longest list of names (features, actions, outputs) accepted
MAX_LIST = 100_000
#: bytes read at a time from a file that grows while it is read
_READ_CHUNK = 1 << 20

_MISSING = object()


class ArtifactError(ValueError):
    """A versioned file that is missing, unreadable, corrupt, of another version or fails its schema.

    ``path`` is the file (or folder), ``field`` the place inside it (``None``
    for the file as a whole), ``problem`` what is wrong; ``str()`` is
    ``"{path}: {field}: {problem}"`` without the field part when it is ``None``.
    The one-argument form ``ArtifactError(message)`` is kept for old callers.
    """

    def __init__(self, path: Any, field: str | None = None, problem: str | None = None) -> None:
        if problem is None and field is None:  # legacy: one ready-made message
            self.path, self.field, self.problem = None, None, str(path)
        else:
            self.path = None if path is None else str(path)
            self.field = field
            self.problem = "" if problem is None else str(problem)
        super().__init__(str(self))

    def __str__(self) -> str:
        parts = []
        if self.path is not None:
            p = self.path
            parts.append(p if len(p) <= 300 else f"{p[:140]}…{p[-140:]} ({len(p)} characters)")
        if self.field:
            parts.append(self.field)
        parts.append(self.problem)
        return ": ".join(parts)

    def __reduce__(self):  # keep copy/deepcopy working with the three-argument constructor
        return (type(self), (self.path, self.field, self.problem))


def _err(error: type[ArtifactError], path: Any, fld: str | None, problem: str) -> ArtifactError:
    return error(path, fld, problem)


def sub_field(parent: str | None, key: Any) -> str:
    """The name of ``parent``'s member ``key``: ``a.b``, ``a[3]``, or ``b`` at the top."""
    if isinstance(key, int) and not isinstance(key, bool):
        return f"{parent or ''}[{key}]"
    return f"{parent}.{key}" if parent else str(key)


def _type_name(v: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
            float: "a number", type(None): "null"}.get(type(v), type(v).__name__)


def _short(v: Any, n: int = 60) -> str:
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


# --------------------------------------------------------------------------- reading
def _check_path(path: Any, error: type[ArtifactError]) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise error(repr(path), None, f"a file path must be a string or a path, got {type(path).__name__}")
    try:
        p = Path(path)
        os.fspath(p)
    except (TypeError, ValueError) as exc:
        raise error(repr(path), None, f"not a usable path: {exc}") from None
    return p


def _stat(p: Path, error: type[ArtifactError], what: str) -> os.stat_result:
    try:
        st = os.stat(p)
    except (FileNotFoundError, NotADirectoryError):
        raise error(p, None, f"{what} not found") from None
    except OSError as exc:
        if exc.errno == errno.ENAMETOOLONG:
            raise error(p, None, f"{what} path is too long for the file system") from None
        raise error(p, None, f"{what} cannot be read: {exc.strerror or exc}") from None
    except ValueError as exc:  # embedded NUL byte
        raise error(repr(str(p)), None, f"not a usable path: {exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(p, None, f"{what} is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise error(p, None, f"{what} is not a regular file")
    return st


def check_file(path: Any, *, what: str = "file", max_bytes: int = MAX_BYTES,
               error: type[ArtifactError] = ArtifactError) -> Path:
    """``path`` as a ``Path`` once it is known to be a usable path to a regular file of at most ``max_bytes``."""
    p = _check_path(path, error)
    st = _stat(p, error, what)
    if st.st_size > max_bytes:
        raise error(p, None, f"{what} is {st.st_size:,} bytes, more than the limit of {max_bytes:,} bytes")
    return p


def read_bytes_artifact(path: Any, *, what: str = "file", max_bytes: int = MAX_BYTES,
                        error: type[ArtifactError] = ArtifactError) -> bytes:
    """The bytes of ``path``, with the path/presence/size checks of :func:`read_json_artifact`.

    Memory in proportion to the file: the file's own size (``fstat`` of the open file) is read, not
    ``max_bytes``; what a writer appends meanwhile is read after it in chunks, up to the limit.
    """
    p = check_file(path, what=what, max_bytes=max_bytes, error=error)
    try:
        with open(p, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size > max_bytes:
                raise error(p, None, f"{what} is {size:,} bytes, more than the limit of {max_bytes:,} bytes")
            chunks = [fh.read(size + 1)]  # one byte more: tells a file that grew (or reports no size)
            total = len(chunks[0])
            while total > size and total <= max_bytes:
                more = fh.read(min(_READ_CHUNK, max_bytes + 1 - total))
                if not more:
                    break
                chunks.append(more)
                total += len(more)
    except OSError as exc:
        raise error(p, None, f"{what} cannot be read: {exc.strerror or exc}") from None
    if total > max_bytes:
        raise error(p, None, f"{what} is more than the limit of {max_bytes:,} bytes")
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


# a JSON string: quote, then runs of ordinary characters and escapes (linear time, no backtracking)
_STRING_RE = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.S)
_NOT_BRACKET_RE = re.compile(r"[^\[\]{}]+")


def json_depth(text: str) -> int:
    """The deepest ``[``/``{`` nesting of JSON ``text`` (brackets inside strings do not count)."""
    if "[" not in text and "{" not in text:
        return 0
    brackets = _NOT_BRACKET_RE.sub("", _STRING_RE.sub("", text))
    if not brackets:
        return 0
    a = np.frombuffer(brackets.encode("ascii"), dtype=np.uint8)
    steps = np.where((a == ord("[")) | (a == ord("{")), 1, -1).astype(np.int64)
    return int(np.cumsum(steps).max())


def parse_json_text(text: str, *, path: Any, field: str | None = None, allow_nan: bool = False,
                    max_depth: int = MAX_DEPTH, error: type[ArtifactError] = ArtifactError) -> Any:
    """``json.loads(text)`` with the depth limit and strictness of :func:`read_json_artifact`."""
    depth = json_depth(text)
    if depth > max_depth:
        raise error(path, field, f"JSON nested {depth} levels deep, more than the limit of {max_depth}")

    def constant(name: str) -> float:
        raise ValueError(f"{name} is not a JSON number (non-finite values are not allowed here)")

    def number(s: str) -> float:
        v = float(s)
        if not allow_nan and not math.isfinite(v):
            raise ValueError(f"number {_short(s, 30)} is out of range")
        return v

    def unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in pairs:
            if k in out:  # json keeps the last one: a second "checksum" would hide an edit
                raise ValueError(f"key {_short(k, 40)} appears twice in one object")
            out[k] = v
        return out

    kwargs: dict[str, Any] = {} if allow_nan else {"parse_constant": constant}
    try:
        return json.loads(text, parse_float=number, object_pairs_hook=unique, **kwargs)
    except json.JSONDecodeError as exc:
        raise error(path, field, f"not valid JSON (truncated or corrupt?): {exc.msg} at line {exc.lineno} "
                                 f"column {exc.colno}") from None
    except (ValueError, RecursionError) as exc:
        raise error(path, field, f"not valid JSON: {exc}") from None


def read_json_artifact(path: Any, *, what: str = "file", format: str | None = None,
                       versions: Collection[int] | None = None, max_bytes: int = MAX_BYTES,
                       allow_nan: bool = False, max_depth: int = MAX_DEPTH,
                       error: type[ArtifactError] = ArtifactError) -> Any:
    """The parsed JSON document at ``path``; every problem is an ``error`` (an :class:`ArtifactError`).

    ``what`` names the file in messages about the file as a whole ("tree
    file not found"). With ``format``, the document must be an object whose
    ``"format"`` equals it; with ``versions``, its ``"format_version"`` must be
    an ``int`` (not a bool or a float) in ``versions``.
    """
    data = read_bytes_artifact(path, what=what, max_bytes=max_bytes, error=error)
    p = Path(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(p, None, f"{what} is not UTF-8 text (byte {exc.start}); is it the right file?") from None
    if not text.strip():
        raise error(p, None, f"{what} is empty")
    doc = parse_json_text(text, path=p, allow_nan=allow_nan, max_depth=max_depth, error=error)
    if format is not None or versions is not None:
        check_header(doc, p, format=format, versions=versions, error=error)
    return doc


def check_header(doc: Any, path: Any, *, format: str | None = None, versions: Collection[int] | None = None,
                 error: type[ArtifactError] = ArtifactError) -> dict[str, Any]:
    """``doc`` checked to be an object of ``format`` and one of ``versions``."""
    if not isinstance(doc, dict):
        raise error(path, None, f"top level is {_type_name(doc)}, not a JSON object")
    if format is not None:
        f = doc.get("format", _MISSING)
        if f is _MISSING:
            raise error(path, "format", f"required key is missing (expected {format!r})")
        if f != format or not isinstance(f, str):
            raise error(path, "format", f"format is {_short(f)}, expected {format!r}")
    if versions is not None:
        v = doc.get("format_version", _MISSING)
        known = ", ".join(str(x) for x in sorted(versions))
        if v is _MISSING:
            raise error(path, "format_version", "required key is missing")
        if not isinstance(v, int) or isinstance(v, bool):
            raise error(path, "format_version", f"must be an integer, got {_short(v)} ({_type_name(v)})")
        if v not in versions:
            raise error(path, "format_version", f"format version {_short(v)} is not supported (this xaiframe "
                                                 f"reads version {known})")
    return doc


# --------------------------------------------------------------------------- schema helpers
def field(obj: Any, key: str, path: Any, parent: str | None = None, *, types: type | tuple[type, ...] | None = None,
          default: Any = _MISSING, error: type[ArtifactError] = ArtifactError) -> Any:
    """``obj[key]`` of a JSON object, of ``types`` when given; missing without ``default`` is an error.

    A present ``null`` is returned as ``None`` when ``default`` is ``None``.
    """
    name = sub_field(parent, key)
    if not isinstance(obj, dict):
        raise error(path, parent, f"must be a JSON object, got {_type_name(obj)}")
    if key not in obj:
        if default is _MISSING:
            raise error(path, name, "required key is missing")
        return default
    v = obj[key]
    if v is None and default is None:
        return None
    if types is not None:
        check_type(v, types, path, name, error=error)
    return v


def check_type(v: Any, types: type | tuple[type, ...], path: Any, name: str | None,
               error: type[ArtifactError] = ArtifactError) -> Any:
    """``v`` when it is one of ``types`` (``bool`` is not an ``int`` or ``float`` here)."""
    ts = types if isinstance(types, tuple) else (types,)
    ok = isinstance(v, ts) and not (isinstance(v, bool) and bool not in ts)
    if not ok:
        want = " or ".join(_type_name(t()) if t in (dict, list, str, bool, int, float) else t.__name__ for t in ts)
        raise error(path, name, f"must be {want}, got {_short(v)} ({_type_name(v)})")
    return v


def check_dict(v: Any, path: Any, name: str | None, error: type[ArtifactError] = ArtifactError) -> dict[str, Any]:
    return check_type(v, dict, path, name, error)


def check_bool(v: Any, path: Any, name: str | None, error: type[ArtifactError] = ArtifactError) -> bool:
    return check_type(v, bool, path, name, error)


def check_str(v: Any, path: Any, name: str | None, *, non_empty: bool = False, max_len: int = 10_000,
              error: type[ArtifactError] = ArtifactError) -> str:
    check_type(v, str, path, name, error)
    if non_empty and not v:
        raise error(path, name, "must not be empty")
    if len(v) > max_len:
        raise error(path, name, f"is {len(v):,} characters long, more than {max_len:,}")
    return v


def check_choice(v: Any, choices: Sequence[Any], path: Any, name: str | None,
                 error: type[ArtifactError] = ArtifactError) -> Any:
    if not any(v == c and type(v) is type(c) for c in choices):
        raise error(path, name, f"must be one of {', '.join(repr(c) for c in choices)}, got {_short(v)}")
    return v


def check_int(v: Any, path: Any, name: str | None, low: int | None = None, high: int | None = None,
              error: type[ArtifactError] = ArtifactError) -> int:
    """An ``int`` (not a bool, not ``1.0``) in ``[low, high]``."""
    if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
        raise error(path, name, f"must be an integer, got {_short(v)} ({_type_name(v)})")
    v = int(v)
    if (low is not None and v < low) or (high is not None and v > high):
        lo = "-inf" if low is None else f"{low:,}"
        hi = "inf" if high is None else f"{high:,}"
        raise error(path, name, f"must be an integer from {lo} to {hi}, got {_short(v, 40)}")
    return v


def check_float(v: Any, path: Any, name: str | None, *, low: float | None = None, high: float | None = None,
                max_abs: float | None = MAX_ABS, allow_nan: bool = False, allow_inf: bool = False,
                positive: bool = False, error: type[ArtifactError] = ArtifactError) -> float:
    """A number (``int`` or ``float``, not bool) as ``float``: finite unless allowed, within the bounds."""
    if not isinstance(v, (int, float, np.integer, np.floating)) or isinstance(v, (bool, np.bool_)):
        raise error(path, name, f"must be a number, got {_short(v)} ({_type_name(v)})")
    try:
        x = float(v)
    except OverflowError:
        raise error(path, name, f"number {_short(v, 40)} is out of range") from None
    if math.isnan(x):
        if allow_nan:
            return x
        raise error(path, name, "is NaN, expected a finite number")
    if math.isinf(x):
        if allow_inf:
            return x
        raise error(path, name, f"is {'' if x > 0 else '-'}infinite, expected a finite number")
    if max_abs is not None and abs(x) > max_abs:
        raise error(path, name, f"|{x:.6g}| is more than the limit of {max_abs:g}")
    if positive and not x > 0:
        raise error(path, name, f"must be positive, got {x!r}")
    if (low is not None and x < low) or (high is not None and x > high):
        raise error(path, name, f"must be from {low} to {high}, got {x!r}")
    return x


def check_str_list(v: Any, path: Any, name: str | None, *, non_empty: bool = True, unique: bool = False,
                   length: int | None = None, allow_none: bool = False, max_items: int = MAX_LIST,
                   error: type[ArtifactError] = ArtifactError) -> list[Any]:
    """A list of strings (or ``None`` items with ``allow_none``), optionally non-empty, unique, of a length."""
    check_type(v, list, path, name, error)
    if length is not None and len(v) != length:
        raise error(path, name, f"has {len(v)} item(s), expected {length}")
    if non_empty and not v:
        raise error(path, name, "must not be empty")
    if len(v) > max_items:
        raise error(path, name, f"has {len(v):,} items, more than {max_items:,}")
    for i, s in enumerate(v):
        if s is None and allow_none:
            continue
        check_str(s, path, sub_field(name, i), error=error)
    if unique:
        seen: set[str] = set()
        for i, s in enumerate(v):
            if s in seen:
                raise error(path, sub_field(name, i), f"{s!r} appears more than once")
            seen.add(s)
    return list(v)


def _walk_numbers(v: Any, path: Any, name: str, depth: int, max_ndim: int, allow_null: bool,
                  error: type[ArtifactError]) -> tuple[tuple[int, ...], list[Any]]:
    """Shape and flat values of a rectangular nested list of numbers (``None`` allowed with ``allow_null``)."""
    if isinstance(v, list):
        if depth >= max_ndim:
            raise error(path, name, f"is nested deeper than {max_ndim} level(s)")
        if not v:
            return (0,), []
        shapes, flat = [], []
        for i, x in enumerate(v):
            s, f = _walk_numbers(x, path, sub_field(name, i), depth + 1, max_ndim, allow_null, error)
            if shapes and s != shapes[0]:
                raise error(path, sub_field(name, i), f"has shape {s}, its siblings {shapes[0]} (ragged array)")
            shapes.append(s)
            flat.extend(f)
        return (len(v), *shapes[0]), flat
    if v is None and allow_null:
        return (), [None]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (), [v]
    raise error(path, name, f"must be a number{' or null' if allow_null else ''}, got {_short(v)} ({_type_name(v)})")


def _first_index(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def _index_name(name: str, idx: tuple[int, ...]) -> str:
    for i in idx:
        name = sub_field(name, i)
    return name


def check_float_array(v: Any, path: Any, name: str, *, shape: tuple[int | None, ...] | None = None,
                      ndim: int | None = None, max_abs: float | None = MAX_ABS, allow_null: bool = False,
                      allow_nan: bool = False, error: type[ArtifactError] = ArtifactError) -> np.ndarray:
    """A float64 array from a nested JSON list (or an ndarray); ``None`` in ``shape`` matches any length.

    Non-numbers, ragged lists, non-finite values (``null`` becomes NaN with
    ``allow_null``) and values beyond ``max_abs`` are errors naming the first
    offending element.
    """
    want_ndim = len(shape) if shape is not None else ndim
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "biuf" or v.dtype.kind == "b":
            raise error(path, name, f"must hold numbers, holds {v.dtype}")
        arr = v.astype(np.float64)
    else:
        s, flat = _walk_numbers(v, path, name, 0, want_ndim if want_ndim is not None else 32, allow_null, error)
        if want_ndim is not None and len(s) != want_ndim and not (0 in s and len(s) < want_ndim):
            raise error(path, name, f"must be a {want_ndim}-dimensional array, has shape {s}")
        if 0 in s and want_ndim is not None and len(s) < want_ndim:
            s = s + (0,) * (want_ndim - len(s))
        try:
            arr = np.array([np.nan if x is None else x for x in flat], dtype=np.float64).reshape(s)
        except OverflowError:
            big = next(i for i, x in enumerate(flat) if isinstance(x, int) and abs(x) > 1e300)
            where = _index_name(name, tuple(int(j) for j in np.unravel_index(big, s)) if s else ())
            raise error(path, where, "number is out of range") from None
    if shape is not None:
        if arr.ndim != len(shape) or any(w is not None and w != n for w, n in zip(shape, arr.shape)):
            want = "(" + ", ".join("n" if w is None else str(w) for w in shape) + ("," if len(shape) == 1 else "") + ")"
            raise error(path, name, f"has shape {arr.shape}, expected {want}")
    nan = np.isnan(arr)
    if nan.any() and not (allow_nan or allow_null):
        raise error(path, _index_name(name, _first_index(nan)), "is NaN, expected a finite number")
    inf = np.isinf(arr)
    if inf.any():
        raise error(path, _index_name(name, _first_index(inf)), "is infinite, expected a finite number")
    if max_abs is not None:
        big = np.abs(np.where(nan, 0.0, arr)) > max_abs
        if big.any():
            i = _first_index(big)
            raise error(path, _index_name(name, i), f"|{arr[i]:.6g}| is more than the limit of {max_abs:g}")
    return arr


def check_int_array(v: Any, path: Any, name: str, *, shape: tuple[int | None, ...] | None = None,
                    low: int = -(2**63), high: int = 2**63 - 1,
                    error: type[ArtifactError] = ArtifactError) -> np.ndarray:
    """An int64 array from a nested JSON list of integers, every value in ``[low, high]``."""
    want_ndim = len(shape) if shape is not None else 32
    s, flat = _walk_numbers(v, path, name, 0, want_ndim, False, error)
    for i, x in enumerate(flat):
        where = _index_name(name, tuple(int(j) for j in np.unravel_index(i, s)) if s else ())
        if not isinstance(x, int):
            raise error(path, where, f"must be an integer, got {_short(x)}")
        if x < low or x > high:
            raise error(path, where, f"must be an integer from {low:,} to {high:,}, got {_short(x, 40)}")
    if shape is not None:
        if len(s) != len(shape) or any(w is not None and w != n for w, n in zip(shape, s)):
            raise error(path, name, f"has shape {s}, expected {tuple('n' if w is None else w for w in shape)}")
    return np.array(flat, dtype=np.int64).reshape(s)


# --------------------------------------------------------------------------- JSON problems and checksums
def find_json_problem(obj: Any, *, allow_nan: bool = False, name: str | None = None,
                      max_depth: int = MAX_DEPTH) -> tuple[str | None, str] | None:
    """``(field, problem)`` of the first value ``json.dumps`` could not write (or would write as NaN), else None.

    Catches what JSON cannot hold (objects, NumPy integers, ``bytes``, ...),
    non-finite floats when not ``allow_nan``, non-string keys that JSON would
    not convert, and nesting beyond ``max_depth`` (which also stops cycles).
    """
    def walk(v: Any, where: str | None, depth: int) -> tuple[str | None, str] | None:
        if depth > max_depth:
            return where, f"nested more than {max_depth} levels deep (a cycle?)"
        if isinstance(v, float):
            if not allow_nan and not math.isfinite(v):
                shown = "NaN" if math.isnan(v) else ("inf" if v > 0 else "-inf")
                return where, f"is {shown}: JSON cannot hold non-finite numbers, so this cannot be saved"
            return None
        if v is None or isinstance(v, (str, int, bool)):
            return None
        if isinstance(v, dict):
            for k, x in v.items():
                if not (k is None or isinstance(k, (str, int, float, bool))):
                    return where, f"has a key of type {type(k).__name__}, which JSON cannot hold"
                hit = walk(x, sub_field(where, str(k)), depth + 1)
                if hit:
                    return hit
            return None
        if isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                hit = walk(x, sub_field(where, i), depth + 1)
                if hit:
                    return hit
            return None
        return where, f"is a {type(v).__name__}, which JSON cannot hold"

    return walk(obj, name, 0)


def canonical_json(obj: Any) -> str:
    """The canonical JSON text of ``obj``: sorted keys, no spaces, strict (no NaN)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def checksum(obj: Any, *, path: Any = "<memory>", name: str | None = None,
             error: type[ArtifactError] = ArtifactError) -> str:
    """``"sha256:<hex>"`` of :func:`canonical_json` of ``obj``; a value JSON cannot hold is an error naming it."""
    problem = find_json_problem(obj, allow_nan=False, name=name)
    if problem is not None:
        raise error(path, problem[0], problem[1])
    return "sha256:" + hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def verify_checksum(stored: Any, obj: Any, path: Any, name: str = "checksum", *, covers: str = "the data",
                    error: type[ArtifactError] = ArtifactError) -> None:
    """``stored`` must be a ``"sha256:<64 hex>"`` string equal to :func:`checksum` of ``obj``."""
    if stored is _MISSING or stored is None:
        raise error(path, name, f"required key is missing (every saved file carries a checksum of {covers})")
    if not isinstance(stored, str) or re.fullmatch(r"sha256:[0-9a-f]{64}", stored) is None:
        raise error(path, name, f"must be 'sha256:' and 64 hex digits, got {_short(stored)}")
    if stored != checksum(obj, path=path, error=error):
        raise error(path, name, f"checksum mismatch: {covers} were changed or damaged after saving")


# --------------------------------------------------------------------------- atomic writes
def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``.

    On any failure the temporary file is removed and the exception (an
    ``OSError`` for disk full, permissions, too-long names) is re-raised; the
    target keeps its old content. The file gets the usual permissions (umask).
    """
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(p))
    tmp = p.with_name(f".{p.name[:100]}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise type(exc)(exc.errno, exc.strerror, str(p)) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.errno is not None:  # name the file asked for, not the temp file
            raise type(exc)(exc.errno, exc.strerror, str(p)) from None
        raise
    return p


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = False) -> Path:
    """:func:`write_bytes_atomic` of ``text`` encoded as UTF-8."""
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def write_json_atomic(path: str | os.PathLike, obj: Any, *, allow_nan: bool = False, indent: int | None = None,
                      sort_keys: bool = False, separators: tuple[str, str] | None = None, fsync: bool = False,
                      error: type[ArtifactError] = ArtifactError) -> Path:
    """Write ``obj`` as JSON (plus a newline) atomically.

    A value JSON cannot hold (or a NaN/inf with ``allow_nan=False``) raises
    ``error`` naming ``path`` and the field where it is, before anything is
    written.
    """
    problem = find_json_problem(obj, allow_nan=allow_nan)
    if problem is not None:
        raise error(path, problem[0], problem[1])
    try:
        text = json.dumps(obj, allow_nan=allow_nan, indent=indent, sort_keys=sort_keys, separators=separators)
    except (TypeError, ValueError) as exc:  # e.g. keys of mixed types with sort_keys
        raise error(path, None, f"cannot be written as JSON: {exc}") from None
    return write_text_atomic(path, text + "\n", fsync=fsync)


def iter_fields(parent: str | None, keys: Iterable[Any]) -> Iterable[str]:
    """Field names of ``parent``'s members (helper for messages)."""
    return (sub_field(parent, k) for k in keys)
