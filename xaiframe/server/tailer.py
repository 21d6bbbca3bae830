"""Tail a run folder: new complete CSV rows as they are written, never a partial one, never a file outside it.

:class:`CsvTail` follows one CSV file by byte offset. Each :meth:`CsvTail.poll`
reads what was appended since the last one and returns the rows that end in a
line break; an unfinished last row (a writer in the middle of it, or a run
killed while writing it) stays in the buffer until its line end arrives. A
file that shrank or was replaced (``--overwrite``) is reported as a reset.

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
from pathlib import Path

__all__ = ["CsvTail", "inside", "read_small_file", "MAX_READ_PER_POLL"]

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
