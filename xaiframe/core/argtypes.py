"""The one place the command line checks what it is given: counts, seeds, numbers, names, paths.

Every ``type=`` of every ``xaiframe`` option comes from here, so a count has
the same bounds (:mod:`xaiframe.core.limits`, printed in ``--help``) and the same
message wherever it is typed, and nothing a user types can start work that
runs without end (``--episodes 10^30``) or die in a traceback deep inside
(an ``OverflowError``, a matplotlib error for ``--dpi 1e30``). Paths are
checked before any work: an output file's folder must be writable, its name
short enough for the file system; an input file must exist and be readable.
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import re
from pathlib import Path
from typing import Any, Callable, Sequence

from xaiframe.core.errors import UsageError
from xaiframe.core.limits import MAX_SEED

__all__ = ["count", "seed", "bounded_float", "names", "text", "parse_float", "parse_floats", "writable_dir",
           "writable_file", "readable_file", "parse_set_value", "NONE_WORDS"]

# An ASCII decimal number: Python's float() also takes '١٢٣' (Arabic-Indic digits), '1_000' and ' 5 '.
_FLOAT_RE = re.compile(r"[+-]?(?:\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?|inf|infinity|nan)", re.I)
_INT_RE = re.compile(r"[+-]?\d+")
#: ``--set m.p=none`` (or ``null``) means Python's ``None``
NONE_WORDS = ("none", "null")


def _int_text(text: str) -> int | None:
    t = text.strip()
    if not t.isascii() or not _INT_RE.fullmatch(t) or len(t) > 40:
        return None
    return int(t)


def count(low: int, high: int) -> Callable[[str], int]:
    """argparse type: an integer in ``[low, high]`` (ASCII digits only)."""

    def parse(text: str) -> int:
        v = _int_text(text)
        if v is None:
            raise argparse.ArgumentTypeError(f"expected an integer from {low} to {high:,}, got {text!r}")
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"expected an integer from {low} to {high:,}, got {v:,}")
        return v

    parse.__name__ = "count"  # argparse names the type in its messages
    return parse


def seed() -> Callable[[str], int]:
    """argparse type: a seed, a non-negative integer up to :data:`xaiframe.core.limits.MAX_SEED`."""
    return count(0, MAX_SEED)


def parse_float(text: str) -> float | None:
    """An ASCII decimal number (``nan``/``inf`` included), else ``None``."""
    t = text.strip()
    if not t.isascii() or not _FLOAT_RE.fullmatch(t):
        return None
    return float(t)


def bounded_float(low: float, high: float, *, low_open: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number in ``[low, high]`` (``(low, high]`` with ``low_open``)."""
    shown = f"{'(' if low_open else '['}{low:g}, {high:g}]"

    def parse(text: str) -> float:
        v = parse_float(text)
        if v is None or not math.isfinite(v) or v > high or v < low or (low_open and v == low):
            raise argparse.ArgumentTypeError(f"expected a number in {shown}, got {text!r}")
        return v

    parse.__name__ = "number"
    return parse


def names(text: str) -> list[str]:
    """argparse type: a comma-separated list of distinct names (``lmt,,lime`` and ``lmt,lmt`` are refused)."""
    parts = [s.strip() for s in text.split(",")]
    if not any(parts):
        raise argparse.ArgumentTypeError("expected a comma-separated list of names")
    if not all(parts):
        raise argparse.ArgumentTypeError(f"an empty name in {text!r}")
    dup = sorted({p for p in parts if parts.count(p) > 1})
    if dup:
        raise argparse.ArgumentTypeError(f"{dup[0]!r} is named twice in {text!r}")
    return parts


def text(what: str = "value") -> Callable[[str], str]:
    """argparse type: a non-empty string (an empty ``--env ''`` or ``--out ''`` must not mean the default)."""

    def parse(value: str) -> str:
        if not value.strip():
            raise argparse.ArgumentTypeError(f"expected {what}, got an empty string")
        if "\x00" in value:
            raise argparse.ArgumentTypeError(f"expected {what}, got a string with a NUL byte")
        return value

    parse.__name__ = what
    return parse


def parse_floats(text: str, n: int, what: str) -> list[float]:
    """``n`` comma- (or space-) separated finite ASCII numbers, else :class:`UsageError` naming ``what``."""
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    vals = []
    for p in parts:
        v = parse_float(p)
        if v is None:
            raise UsageError(f"{what} must be {n} comma-separated numbers, got {p!r} in {text!r}")
        vals.append(v)
    if len(vals) != n:
        raise UsageError(f"{what} must have {n} values, got {len(vals)}")
    bad = [i for i, v in enumerate(vals) if not math.isfinite(v)]
    if bad:
        raise UsageError(f"{what}: value {bad[0] + 1} is {vals[bad[0]]}; every value must be a finite number")
    return vals


def parse_set_value(text: str) -> Any:
    """A ``--set`` value: JSON when it is JSON (numbers, lists, true/false), ``none``/``null`` as None, else the text."""
    import json

    t = text.strip()
    if t.lower() in NONE_WORDS:
        return None
    try:
        return json.loads(t)
    except (ValueError, RecursionError):  # not JSON; also ints of more than 4300 digits (Python's own limit)
        return t


def _os_problem(exc: OSError) -> str:
    if exc.errno == errno.ENAMETOOLONG:
        return "the file name is too long"
    if exc.errno == errno.ENOTDIR or (exc.errno == errno.EEXIST and not isinstance(exc, FileExistsError)):
        return "a part of the path is a file, not a folder"
    if exc.errno == errno.EROFS:
        return "the file system is read-only"
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    return exc.strerror or str(exc)


def _short(path: Path | str, limit: int = 120) -> str:
    s = str(path)
    return s if len(s) <= limit else s[:limit // 2] + "…" + s[-limit // 2:]


def writable_dir(path: str | Path, what: str = "output folder") -> Path:
    """Create ``path`` if needed and check a file can be written in it; :class:`UsageError` otherwise."""
    p = Path(path)
    if str(path) == "":
        raise UsageError(f"{what}: an empty path is not a folder")
    try:
        if p.exists() and not p.is_dir():
            raise UsageError(f"cannot write to {what} {_short(p)}: a part of the path is a file, not a folder")
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".xaiframe-write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to {what} {_short(p)}: {_os_problem(exc)}") from None
    return p


def writable_file(path: str | Path, suffixes: Sequence[str] = (), what: str = "output file") -> Path:
    """Check ``path`` can be written (folder writable, name valid, not a folder) before any work is done."""
    p = Path(path)
    if str(path) == "" or p.name in ("", ".", ".."):
        raise UsageError(f"{what}: give a file name, got {str(path)!r}")
    if suffixes and p.suffix.lower() not in suffixes:
        raise UsageError(f"{what} {_short(p)} must end in {' or '.join(suffixes)}")
    try:
        if p.is_dir():
            raise UsageError(f"{what} {_short(p)} is a folder; give a file name")
    except OSError as exc:
        raise UsageError(f"cannot write {what} {_short(p)}: {_os_problem(exc)}") from None
    parent = writable_dir(p.parent if str(p.parent) else Path("."), what=f"folder of the {what}")
    try:  # the name itself (a 300-character name passes the folder check)
        probe = parent / (p.name + f".xaiframe-probe-{os.getpid()}")
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UsageError(f"cannot write {what} {_short(p)}: {_os_problem(exc)}") from None
    return p


def readable_file(path: str | Path, what: str = "file") -> Path:
    """``path`` if it is an existing, readable file; :class:`UsageError` naming ``what`` otherwise."""
    p = Path(path)
    if str(path) == "":
        raise UsageError(f"{what}: an empty path is not a file")
    try:
        if not p.exists():
            raise UsageError(f"{what} {_short(p)} not found")
        if not p.is_file():
            raise UsageError(f"{what} {_short(p)} is not a file")
        with p.open("rb"):
            pass
    except OSError as exc:
        raise UsageError(f"cannot read {what} {_short(p)}: {_os_problem(exc)}") from None
    return p
