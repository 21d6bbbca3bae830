"""Tail a run folder: new complete CSV rows as they are written, never a partial one, never a file outside it.

:class:`CsvTail` follows one CSV file by byte offset. Each :meth:`CsvTail.poll`
reads what was appended since the last one and returns the rows that end in a
line break; an unfinished last row (a writer in the middle of it, or a run
killed while writing it) stays in the buffer until its line end arrives. A
file that shrank or was replaced (``--overwrite``) is reported as a reset.

:class:`CsvRows` follows a file the same way but keeps only an index of its
rows (each one's byte offset and length, and the few columns asked for),
found in bulk (:func:`scan_rows`: line ends, quotes and separators located
with numpy, no per-row Python parsing), so a day-long run's files are indexed
in seconds; :meth:`CsvRows.read` reads chosen rows back, parsed, when an item
is built.

Only regular files inside the run folder are read: a path whose real path
(symlinks resolved) leaves the folder, or that is a FIFO, device or directory,
is refused (:attr:`CsvTail.refused` says why) and read as absent. Files are
opened with ``O_NOFOLLOW | O_NONBLOCK`` and checked again with ``fstat``.

:class:`RunFeed` (in :mod:`xaiframe.server.feed`) polls the tails of one run
folder and turns the rows into the page's JSON items.
"""
from __future__ import annotations

import csv
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["MAX_READ_PER_POLL", "CsvRows", "CsvTail", "RowBatch", "inside", "parse_flags", "parse_floats",
           "parse_ints", "read_small_file", "scan_rows"]

#: at most this many bytes are read from one file per poll (the rest follows on the next ones)
MAX_READ_PER_POLL = 8 * 1024 * 1024
#: longest single row accepted (a longer one is skipped: it cannot be a record of this format)
MAX_ROW_BYTES = 4 * 1024 * 1024


def inside(root: Path, path: Path) -> bool:
    """True when ``path``'s real path (symlinks resolved) is ``root`` (a real path) or inside it."""
    try:
        real = os.path.realpath(path)
    except (OSError, ValueError):
        return False
    r = str(root)
    return real == r or real.startswith(r.rstrip(os.sep) + os.sep)


def _open_regular(root: Path, path: Path) -> tuple[int | None, str]:
    """``(fd, "")`` for a regular file inside ``root``; ``(None, why)`` otherwise (``why`` empty: absent)."""
    try:
        os.lstat(path)
    except FileNotFoundError:
        return None, ""
    except (OSError, ValueError) as exc:
        return None, f"cannot be read: {exc}"
    if not inside(root, path):
        return None, "points outside the run folder (refused)"
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            return None, "is not a regular file (refused)"
        # a symlink inside the folder to a file inside the folder is fine: open its target
        fd = os.open(os.path.realpath(path), flags)
    except FileNotFoundError:
        return None, ""
    except (OSError, ValueError) as exc:
        return None, f"cannot be read: {exc}"
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        return None, "is not a regular file (refused)"
    return fd, ""


def read_small_file(root: Path, path: Path, max_bytes: int = 16 * 1024 * 1024) -> tuple[bytes | None, str]:
    """The whole of a small regular file inside ``root`` (``run.json``, ``summary.json``), or ``(None, why)``."""
    fd, why = _open_regular(root, path)
    if fd is None:
        return None, why
    try:
        size = os.fstat(fd).st_size
        if size > max_bytes:
            return None, f"is larger than {max_bytes} bytes (refused)"
        chunks = []
        while True:
            b = os.read(fd, 1 << 20)
            if not b:
                break
            chunks.append(b)
        return b"".join(chunks), ""
    finally:
        os.close(fd)


class CsvTail:
    """Follow one CSV file of a run folder: its header and each new complete row, in order."""

    def __init__(self, root: Path, path: Path) -> None:
        self.root, self.path = root, path
        self.header: list[str] | None = None
        self.offset = 0
        self._buf = b""
        self._ident: tuple[int, int] | None = None
        self.refused = ""
        #: rows skipped because they could not be parsed (wrong field count, bad UTF-8, too long)
        self.bad_rows = 0
        self.rows_read = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes of an unfinished last row held back."""
        return len(self._buf)

    def poll(self) -> tuple[list[list[str]], bool]:
        """``(new complete rows, reset)``: ``reset`` when the file was replaced or shrank (start over)."""
        fd, why = _open_regular(self.root, self.path)
        self.refused = why
        if fd is None:
            return [], False
        reset = False
        try:
            st = os.fstat(fd)
            ident = (st.st_dev, st.st_ino)
            if self._ident is not None and (ident != self._ident or st.st_size < self.offset):
                reset = True
                self.header, self.offset, self._buf = None, 0, b""
                self.rows_read = 0
            self._ident = ident
            if st.st_size <= self.offset:
                return [], reset
            os.lseek(fd, self.offset, os.SEEK_SET)
            data = os.read(fd, min(st.st_size - self.offset, MAX_READ_PER_POLL))
        finally:
            os.close(fd)
        self.offset += len(data)
        buf = self._buf + data
        cut = buf.rfind(b"\n") + 1
        self._buf = buf[cut:]
        if len(self._buf) > MAX_ROW_BYTES:  # no row of this format is that long: drop it, count it
            self._buf = b""
            self.bad_rows += 1
        if cut == 0:
            return [], reset
        lines = buf[:cut].split(b"\n")[:-1]
        rows: list[list[str]] = []
        for raw in lines:
            try:
                text = raw.rstrip(b"\r").decode("utf-8")
            except UnicodeDecodeError:
                self.bad_rows += 1
                continue
            if not text:
                continue
            try:
                fields = next(csv.reader([text]))
            except (csv.Error, StopIteration):
                self.bad_rows += 1
                continue
            if self.header is None:
                self.header = fields
                continue
            if len(fields) != len(self.header):
                self.bad_rows += 1
                continue
            rows.append(fields)
        self.rows_read += len(rows)
        return rows, reset


# --------------------------------------------------------------------------- rows found in bulk
def scan_rows(buf: bytes | memoryview, ncols: int, want: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                       list[tuple[np.ndarray, np.ndarray]], int]:
    """The rows of ``buf`` (complete lines, each ending in ``\\n``) as :class:`CsvTail` reads them, found in bulk.

    Returns ``(starts, lengths, good, fields, bad)``: for every line that holds a row, its offset in ``buf``
    and its length with the line break; ``good`` marks the rows of ``ncols`` fields (quotes balanced, UTF-8);
    ``fields[k]`` the ``(start, end)`` offsets in ``buf`` of column ``want[k]`` of each good row (as
    written: a quoted field keeps its quotes); ``bad`` counts the lines that are not rows of this file (a
    wrong number of fields, unbalanced quotes, bytes that are not UTF-8). Empty lines are skipped.
    """
    a = np.frombuffer(buf, dtype=np.uint8)
    special = a == 10
    special |= a == 34
    special |= a == 44
    pos = np.flatnonzero(special)  # every line break, quote and comma, in order
    del special
    kind = a[pos]
    quote = kind == 34
    if quote.any():
        # a run of adjacent quotes (an escaped "" inside a quoted field) holds no comma: it counts as one
        # quote when its length is odd and as none when even
        qi = np.flatnonzero(quote)
        run_start = np.ones(len(qi), dtype=bool)
        run_start[1:] = np.diff(pos[qi]) != 1
        firsts = np.flatnonzero(run_start)
        odd_run = (np.diff(np.append(firsts, len(qi))) & 1) == 1
        drop = np.ones(len(qi), dtype=bool)
        drop[firsts[odd_run]] = False
        keep = np.ones(len(pos), dtype=bool)
        keep[qi[drop]] = False
        pos, kind = pos[keep], kind[keep]
        quote = kind == 34
    newline = kind == 10
    ends = pos[newline]
    starts = np.zeros(len(ends), dtype=np.int64)
    starts[1:] = ends[:-1] + 1
    stops = ends.copy()  # end of the row's text: before "\r\n" or "\n"
    cr = (ends > starts) & (a[np.maximum(ends - 1, 0)] == 13)
    stops[cr] -= 1
    line = np.cumsum(newline) - newline  # the line each character is on
    quotes_so_far = np.cumsum(quote)
    q_line = quotes_so_far[newline]  # quotes up to each line's end
    q_before = np.zeros(len(ends), dtype=np.int64)
    q_before[1:] = q_line[:-1]
    odd = ((q_line - q_before) & 1) == 1
    comma = np.flatnonzero(kind == 44)
    sep_ok = ((quotes_so_far[comma] - q_before[line[comma]]) & 1) == 0  # not inside quotes
    seps = pos[comma[sep_ok]]
    nsep = np.bincount(line[comma[sep_ok]], minlength=len(ends))[:len(ends)]
    first = np.zeros(len(ends), dtype=np.int64)
    first[1:] = np.cumsum(nsep)[:-1]
    blank = stops == starts
    good = (nsep == ncols - 1) & ~odd & ~blank
    try:
        str(buf, "utf-8")
    except UnicodeDecodeError:  # rare: find the lines that are not text
        for k in np.flatnonzero(good).tolist():
            try:
                str(buf[starts[k]:stops[k]], "utf-8")
            except UnicodeDecodeError:
                good[k] = False
    keep = ~blank
    bad = int(np.count_nonzero(keep & ~good))
    starts, stops, ends, good, first = starts[keep], stops[keep], ends[keep], good[keep], first[keep]
    g = np.flatnonzero(good)
    fields = []
    for col in want:
        lo = starts[g] if col == 0 else seps[first[g] + col - 1] + 1
        hi = stops[g] if col == ncols - 1 else seps[first[g] + col]
        fields.append((lo, hi))
    return starts, (ends - starts + 1), good, fields, bad


def _gather(a: np.ndarray, lo: np.ndarray, hi: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Fields as rows of a ``(n, width)`` byte matrix, padded with ``pad``; and the mask of real bytes."""
    width = int((hi - lo).max()) if len(lo) else 0
    idx = lo[:, None] + np.arange(width)
    mask = idx < hi[:, None]
    return np.where(mask, a[np.minimum(idx, max(len(a) - 1, 0))], pad).astype(np.uint8), mask


def parse_ints(buf: bytes | memoryview, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The fields ``buf[lo:hi]`` as non-negative integers (int64; ``-1`` for one that is not such an integer)."""
    out = np.full(len(lo), -1, dtype=np.int64)
    n = hi - lo
    plain = (n >= 1) & (n <= 18)
    if plain.any():
        mat, mask = _gather(np.frombuffer(buf, dtype=np.uint8), lo[plain], hi[plain], 48)
        d = mat.astype(np.int64) - 48
        digits = ((d >= 0) & (d <= 9)).all(axis=1)
        v = np.zeros(len(d), dtype=np.int64)
        for k in range(d.shape[1]):
            v = np.where(mask[:, k], v * 10 + d[:, k], v)
        out[np.flatnonzero(plain)[digits]] = v[digits]
    for k in np.flatnonzero((out < 0) & (n > 0)).tolist():  # "3.0", "+3", " 3": as the row reader reads them
        try:
            f = float(bytes(buf[lo[k]:hi[k]]))
        except ValueError:
            continue
        if f == f and f >= 0 and f == int(f) and f < 2**62:
            out[k] = int(f)
    return out


def parse_floats(buf: bytes | memoryview, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The fields ``buf[lo:hi]`` as float64 (``nan`` for an empty one or one that is not a number)."""
    if not len(lo):
        return np.zeros(0)
    mat, _mask = _gather(np.frombuffer(buf, dtype=np.uint8), lo, hi, 32)
    if mat.shape[1] <= 64 and (hi > lo).all():
        text = np.concatenate([mat, np.full((len(mat), 1), 32, np.uint8)], axis=1).tobytes()
        try:
            v = np.fromstring(text, dtype=np.float64, sep=" ")
            if len(v) == len(lo):
                return v
        except ValueError:
            pass
    out = np.full(len(lo), np.nan)
    for k in range(len(lo)):  # an empty or odd field somewhere: one at a time
        try:
            out[k] = float(bytes(buf[lo[k]:hi[k]]))
        except ValueError:
            pass
    return out


def parse_flags(buf: bytes | memoryview, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """One-character fields as their byte (``ord("1")``...), ``0`` for a field of another length."""
    a = np.frombuffer(buf, dtype=np.uint8)
    one = (hi - lo) == 1
    out = np.zeros(len(lo), dtype=np.uint8)
    out[one] = a[lo[one]]
    return out


_PARSERS = {"int": (parse_ints, -1, np.int64), "float": (parse_floats, np.nan, np.float64),
            "flag": (parse_flags, 0, np.uint8)}


@dataclass
class RowBatch:
    """The rows a :meth:`CsvRows.poll` found: file offsets and lengths, and the asked-for columns parsed."""

    offsets: np.ndarray
    lengths: np.ndarray
    fields: dict[str, np.ndarray]

    def select(self, keep: np.ndarray) -> RowBatch:
        return RowBatch(self.offsets[keep], self.lengths[keep], {c: v[keep] for c, v in self.fields.items()})

    def __len__(self) -> int:
        return len(self.offsets)


class CsvRows:
    """Follow one CSV file of a run folder like :class:`CsvTail`, keeping an index of its rows, not the rows.

    ``want`` maps the columns :meth:`poll` returns, parsed in bulk, to their kind: ``"int"`` (:func:`parse_ints`),
    ``"float"`` (:func:`parse_floats`) or ``"flag"`` (:func:`parse_flags`); a column the file lacks comes as
    ``-1``, ``nan`` or ``0``. Any row is read back whole, as text, by :meth:`read`.
    """

    def __init__(self, root: Path, path: Path, want: dict[str, str]) -> None:
        self.root, self.path, self.want = root, path, dict(want)
        self.header: list[str] | None = None
        self.offset = 0
        self._buf = b""
        self._ident: tuple[int, int] | None = None
        self.refused = ""
        self.bad_rows = 0
        self.rows_read = 0
        self.size = 0

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)

    def poll(self, max_bytes: int = MAX_READ_PER_POLL) -> tuple[RowBatch | None, bool]:
        """``(new complete rows or None, reset)``, as :meth:`CsvTail.poll`; the header row sets :attr:`header`."""
        fd, why = _open_regular(self.root, self.path)
        self.refused = why
        if fd is None:
            return None, False
        reset = False
        try:
            st = os.fstat(fd)
            ident = (st.st_dev, st.st_ino)
            if self._ident is not None and (ident != self._ident or st.st_size < self.offset):
                reset = True
                self.header, self.offset, self._buf, self.rows_read = None, 0, b"", 0
            self._ident, self.size = ident, st.st_size
            if st.st_size <= self.offset:
                return None, reset
            data = os.pread(fd, min(st.st_size - self.offset, max_bytes), self.offset)
        finally:
            os.close(fd)
        base = self.offset - len(self._buf)  # file offset of buf[0]
        self.offset += len(data)
        buf = self._buf + data
        cut = buf.rfind(b"\n") + 1
        self._buf = buf[cut:]
        if len(self._buf) > MAX_ROW_BYTES:
            self._buf = b""
            self.bad_rows += 1
        if cut == 0:
            return None, reset
        head = 0
        if self.header is None:
            while self.header is None and head < cut:  # the first non-empty line
                end = buf.index(b"\n", head) + 1
                line = buf[head:end].rstrip(b"\r\n")
                head = end
                if not line:
                    continue
                try:
                    self.header = next(csv.reader([line.decode("utf-8")]))
                except (UnicodeDecodeError, csv.Error, StopIteration):
                    self.bad_rows += 1
            if self.header is None or head >= cut:
                return None, reset
        col = {c: k for k, c in enumerate(self.header)}
        present = [c for c in self.want if c in col]
        body = memoryview(buf)[head:cut]  # no copy of the chunk
        starts, lengths, good, fields, bad = scan_rows(body, len(self.header), [col[c] for c in present])
        self.bad_rows += bad
        g = np.flatnonzero(good)
        bounds = dict(zip(present, fields))
        out = {}
        for c, kind in self.want.items():
            parse, missing, dtype = _PARSERS[kind]
            out[c] = parse(body, *bounds[c]) if c in bounds else np.full(len(g), missing, dtype=dtype)
        self.rows_read += len(g)
        return RowBatch(base + head + starts[g], lengths[g], out), reset

    def read(self, offsets: Sequence[int], lengths: Sequence[int]) -> list[list[str] | None]:
        """The rows at these file offsets, parsed (``None`` for one that no longer parses); ``[]`` if the file changed.

        Adjacent rows are read with one ``pread``; the file must still be the one that was indexed.
        """
        fd, _why = _open_regular(self.root, self.path)
        if fd is None:
            return []
        out: list[list[str] | None] = []
        try:
            st = os.fstat(fd)
            if (st.st_dev, st.st_ino) != self._ident:
                return []
            k, n = 0, len(offsets)
            while k < n:
                j = k + 1
                while j < n and offsets[j] == offsets[j - 1] + lengths[j - 1] and \
                        offsets[j] + lengths[j] - offsets[k] <= MAX_READ_PER_POLL:
                    j += 1
                blob = os.pread(fd, int(offsets[j - 1] + lengths[j - 1] - offsets[k]), int(offsets[k]))
                pos = 0
                for m in range(k, j):
                    raw = blob[pos:pos + int(lengths[m])]
                    pos += int(lengths[m])
                    try:
                        fields = next(csv.reader([raw.rstrip(b"\r\n").decode("utf-8")]))
                    except (UnicodeDecodeError, csv.Error, StopIteration):
                        fields = None
                    out.append(fields if fields is not None and len(fields) == len(self.header or []) else None)
                k = j
        finally:
            os.close(fd)
        return out
