"""Keeping live workers in bounds: they die with their session's process, hang no longer than a timeout, and
grow no larger than a memory limit.

*Parent death.* A worker asks Linux to SIGKILL it when the thread that forked
it ends (``PR_SET_PDEATHSIG``; the session forks every worker from its
collector thread, which lives as long as the session), checks once that its
parent did not die before it asked, and runs a small thread that exits the
process when it has been reparented (``os.getppid()`` changed: every POSIX
system, for a worker not stuck in C code holding the GIL). A send to a dead
session fails on the pipe and ends the worker quietly. So ``kill -9`` of the
process holding a :class:`~xaiframe.live.LiveSession` leaves no worker running.

*Hangs* (:func:`hang_timeout_for`, :func:`is_overdue`). A worker writes the
state's sequence number and the explanation's start (``time.monotonic_ns``,
the same clock in every process) to shared memory before it explains; the
session's collector thread looks every 0.1 s, and a worker seen busy with the
same state past ``hang_timeout_s`` on two looks in a row is SIGKILLed. Its
step gets an error record, the worker is restarted (counted in ``run.json``
as a ``hang``), and the method produces records again. ``hang_timeout_s="auto"``
(the default) is ``HANG_BUDGETS`` (20) times the longer of the method's time
budget and the period, at least ``HANG_MIN_S`` (2 s) for a method with a time
budget and ``HANG_UNBUDGETED_S`` (10 s) for one without: an anytime explainer
ends near its budget, so 20 budgets is a hang, while an unbudgeted one may
legitimately take many periods (Kernel SHAP on the docking task: 0.13 s, and
several times that on a loaded machine). ``None``: no watchdog.

*Memory* (:func:`auto_rss_limit_mb`, :func:`process_rss_mb`). After each
explanation (after its record is sent), a worker reads its resident set size
(``/proc/self/statm``; elsewhere the peak from ``getrusage``); over
``max_worker_rss_mb`` it tells the session and exits, and the session starts
a new one (counted as a ``memory`` restart; no step is lost). The default,
``"auto"``, is twice the worker's RSS when it started, at least
``DEFAULT_RSS_FLOOR_MB`` (1024 MB): a fresh fork shares most of its pages with
the session, so its start is the baseline and a doubling is growth, not
working set. ``None``: no limit.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from typing import Any

import numpy as np

__all__ = ["HANG_BUDGETS", "HANG_MIN_S", "HANG_UNBUDGETED_S", "DEFAULT_RSS_FLOOR_MB", "RSS_GROWTH",
           "PARENT_CHECK_S", "is_real_number", "hang_timeout_for", "check_hang_timeout", "check_rss_limit", "is_overdue",
           "auto_rss_limit_mb", "process_rss_mb", "RssProbe", "die_with_parent"]

#: an explanation is hung after this many times the longer of its time budget and the period ...
HANG_BUDGETS = 20
#: ... and at least this long (seconds) for a method with a time budget ...
HANG_MIN_S = 2.0
#: ... or this long for one without
HANG_UNBUDGETED_S = 10.0
#: ``max_worker_rss_mb="auto"``: at least this many MB ...
DEFAULT_RSS_FLOOR_MB = 1024.0
#: ... and this many times the worker's RSS when it started
RSS_GROWTH = 2.0
#: how often a worker's thread checks that its session's process is still its parent (seconds)
PARENT_CHECK_S = 0.5
#: a worker's exit code when it found itself orphaned
ORPHAN_EXIT = 70

_PR_SET_PDEATHSIG = 1


def is_real_number(value: Any) -> bool:
    """A real number (Python's or NumPy's) that is not a bool (``True`` is an ``int`` to Python, not a time to us)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_hang_timeout(value: Any) -> float | str | None:
    """``hang_timeout_s`` as given: ``"auto"``, ``None`` or a positive number of seconds (else ValueError/TypeError)."""
    if value is None or value == "auto":
        return value
    if not is_real_number(value):
        raise TypeError(f"hang_timeout_s must be a number of seconds, 'auto' or None, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and 0 < v <= 86_400):
        raise ValueError(f"hang_timeout_s must be a number of seconds in (0, 86400], 'auto' or None, got {value!r}")
    return v


def check_rss_limit(value: Any) -> float | str | None:
    """``max_worker_rss_mb`` as given: ``"auto"``, ``None`` or a positive number of MB (else ValueError/TypeError)."""
    if value is None or value == "auto":
        return value
    if not is_real_number(value):
        raise TypeError(f"max_worker_rss_mb must be a number of MB, 'auto' or None, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and 0 < v <= 2**40):
        raise ValueError(f"max_worker_rss_mb must be a positive number of MB, 'auto' or None, got {value!r}")
    return v


def hang_timeout_for(given: float | str | None, *, budget_s: float | None, period_s: float) -> float | None:
    """The hang timeout of one method: ``given`` seconds, ``None`` (no watchdog), or for ``"auto"`` the
    module docstring's rule from its time budget (``None``: it has none) and the period."""
    if given is None or given != "auto":
        return None if given is None else float(given)
    longest = max(float(budget_s or 0.0), float(period_s))
    floor = HANG_UNBUDGETED_S if budget_s is None else HANG_MIN_S
    return float(max(floor, HANG_BUDGETS * longest))


def is_overdue(seq: int, started_ns: int, now_ns: int, timeout_s: float | None) -> bool:
    """Whether a worker busy with state ``seq`` (``-1``: idle) since ``started_ns`` has run past ``timeout_s``."""
    return timeout_s is not None and seq >= 0 and now_ns - started_ns > timeout_s * 1e9


def auto_rss_limit_mb(start_rss_mb: float) -> float:
    """``max_worker_rss_mb="auto"`` for a worker whose RSS was ``start_rss_mb`` when it started."""
    return float(max(DEFAULT_RSS_FLOOR_MB, RSS_GROWTH * float(start_rss_mb)))


def process_rss_mb(pid: int | str = "self") -> float | None:
    """Resident set size of process ``pid`` in MB (``/proc``), or ``None`` where it cannot be read."""
    try:
        with open(f"/proc/{pid}/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class RssProbe:
    """This process's RSS in MB, read cheaply and often (``/proc/self/statm`` kept open; else ``getrusage``'s peak)."""

    def __init__(self) -> None:
        self._page_mb = 1.0
        self._fd: int | None = None
        try:
            self._page_mb = os.sysconf("SC_PAGE_SIZE") / 2**20
            self._fd = os.open("/proc/self/statm", os.O_RDONLY)
        except (OSError, ValueError, AttributeError):
            self._fd = None

    def __call__(self) -> float | None:
        if self._fd is not None:
            try:
                return int(os.pread(self._fd, 128, 0).split()[1]) * self._page_mb
            except (OSError, ValueError, IndexError):
                return None
        try:
            import resource

            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        except (ImportError, OSError):
            return None
        return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KB on Linux


def die_with_parent(parent_pid: int) -> None:
    """Make this (forked) process end when ``parent_pid`` does (module docstring); call first thing in a worker."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # died before we asked
        os._exit(ORPHAN_EXIT)

    def watch() -> None:
        while True:
            time.sleep(PARENT_CHECK_S)
            if os.getppid() != parent_pid:
                os._exit(ORPHAN_EXIT)

    threading.Thread(target=watch, name="xaiframe-live-parent-watch", daemon=True).start()
