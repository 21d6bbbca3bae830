"""One run at a time per run folder: the lock file ``RUN/.lock``.

Two runs streaming into the same folder interleave their rows and leave
neither intact, so the runner holds ``RUN/.lock`` for the whole run. The file
holds JSON ``{"pid", "host", "started", "program"}`` naming its owner, so a
refusal can say who holds the folder.

How the lock is held: on POSIX the file is opened and locked with
``flock(LOCK_EX | LOCK_NB)``; the kernel releases that lock when its process
ends, however it ends (SIGKILL included), so a lock file left behind by a
dead run is recognised as stale without guessing. Its recorded pid is still
checked: a lock file naming a live process on this host is respected even if
it is not flock-ed (another tool, a file system without ``flock``), and one
from another host is never taken over (its pid cannot be checked from here).
A stale lock is taken over with a warning. Where ``fcntl`` is missing
(Windows) the file is created with ``O_CREAT | O_EXCL`` and staleness is
judged by the recorded pid alone.

The lock file is removed when the run ends, also on exceptions and
``KeyboardInterrupt`` (the runner releases it in ``finally``).
"""
from __future__ import annotations

import json
import os
import socket
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "RunFolderBusyError", "RunLock", "read_lock"]

LOCK_NAME = ".lock"


class RunFolderBusyError(ValueError):
    """The run folder is locked by another run that is (or may be) still going."""


def _host() -> str:
    try:
        return socket.gethostname()
    except OSError:  # pragma: no cover
        return ""


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:  # pragma: no cover - e.g. Windows quirks: assume alive, the safe side
        return True
    return True


def read_lock(path: str | Path) -> dict[str, Any] | None:
    """The owner recorded in a lock file, ``{}`` when it is empty or unreadable, ``None`` when it is absent."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return {}
    try:
        info = json.loads(text)
    except ValueError:
        return {}
    return info if isinstance(info, dict) else {}


def _owner(info: dict[str, Any]) -> str:
    pid = info.get("pid", "?")
    host = info.get("host") or "?"
    started = info.get("started")
    return f"pid {pid} on {host}" + (f", started {started}" if started else "")


class RunLock:
    """``with RunLock(folder, warn=print): ...`` holds ``folder/.lock`` or raises :class:`RunFolderBusyError`.

    ``OSError`` from creating or writing the lock file (read-only folder, disk
    full) propagates; the caller turns it into its own storage error.
    """

    def __init__(self, folder: str | Path, warn: Callable[[str], None] | None = None) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._warn = warn or (lambda msg: None)
        self._fd: int | None = None
        self._ino: tuple[int, int] | None = None

    # ------------------------------------------------------------------ helpers
    def _content(self) -> bytes:
        info = {"pid": os.getpid(), "host": _host(), "started": datetime.now(timezone.utc).isoformat(),
                "program": "xaiframe"}
        return (json.dumps(info) + "\n").encode()

    def _busy(self, info: dict[str, Any] | None, why: str = "") -> RunFolderBusyError:
        who = _owner(info) if info else "an unknown process"
        return RunFolderBusyError(
            f"run folder {self.folder} is in use by another xaiframe run ({who}){why}; wait for it to end or "
            f"choose another output folder (if no run is using it, delete {self.path})")

    def _judge_previous(self, info: dict[str, Any] | None, flocked: bool) -> None:
        """Raise if the previous owner may be alive; warn when taking over a stale lock.

        ``flocked``: we hold the flock, so no process holds it through another open file, this one included.
        """
        if not info:
            if info == {}:
                self._warn(f"warning: {self.path} was empty or unreadable (a run that died while starting?); "
                           f"taken over")
            return
        pid = info.get("pid")
        if not isinstance(pid, int) or isinstance(pid, bool):
            self._warn(f"warning: {self.path} names no valid pid ({pid!r}); taken over")
            return
        same_host = info.get("host") == _host()
        if pid == os.getpid() and same_host and not flocked:
            raise RunFolderBusyError(f"run folder {self.folder} is already in use by this process (pid {pid})")
        if not same_host:
            raise self._busy(info, " - a lock from another host cannot be checked from here")
        if pid != os.getpid() and _pid_alive(pid):
            raise self._busy(info)
        self._warn(f"warning: stale lock {self.path} of a run that is no longer running ({_owner(info)}); taken over")

    # ------------------------------------------------------------------ acquire / release
    def acquire(self) -> "RunLock":
        if self._fd is not None:
            raise RuntimeError("lock already held")
        if fcntl is None:  # pragma: no cover - Windows
            return self._acquire_exclusive()
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:  # held by a live process (BlockingIOError), or flock unsupported
                os.close(fd)
                raise self._busy(read_lock(self.path)) from None
            # the file may have been removed (and recreated) by its previous owner between open and flock
            st = os.fstat(fd)
            try:
                cur = os.stat(self.path)
            except FileNotFoundError:
                cur = None
            if cur is not None and (cur.st_dev, cur.st_ino) == (st.st_dev, st.st_ino):
                break
            os.close(fd)
        else:  # pragma: no cover - a folder whose lock file keeps changing
            raise self._busy(None, " - its lock file keeps changing")
        try:
            raw = os.pread(fd, 4096, 0)
            info: dict[str, Any] | None = None
            if raw:
                try:
                    parsed = json.loads(raw.decode(errors="replace"))
                    info = parsed if isinstance(parsed, dict) else {}
                except ValueError:
                    info = {}
            self._judge_previous(info, flocked=True)
            data = self._content()
            os.ftruncate(fd, 0)
            if os.pwrite(fd, data, 0) != len(data):
                raise OSError(28, "short write of the lock file")
        except BaseException:
            os.close(fd)
            raise
        self._fd, self._ino = fd, (st.st_dev, st.st_ino)
        return self

    def _acquire_exclusive(self) -> "RunLock":  # pragma: no cover - Windows
        for _ in range(10):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                info = read_lock(self.path)
                if info is None:
                    continue
                self._judge_previous(info or None, flocked=False)  # raises while the owner may be alive
                try:
                    os.unlink(self.path)
                except FileNotFoundError:
                    pass
                continue
            try:
                os.write(fd, self._content())
            except BaseException:
                os.close(fd)
                os.unlink(self.path)
                raise
            self._fd = fd
            return self
        raise self._busy(read_lock(self.path))

    def release(self) -> None:
        """Remove the lock file (only if it is still ours) and unlock; never raises."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            cur = os.stat(self.path)
            if self._ino is None or (cur.st_dev, cur.st_ino) == self._ino:
                os.unlink(self.path)
        except OSError:
            pass
        try:
            os.close(fd)
        except OSError:  # pragma: no cover
            pass

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()
