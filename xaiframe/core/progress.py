"""Progress of long work that a log can hold: a bar on a terminal, lines in a log file, nothing when off.

A tqdm bar redraws one line with carriage returns: on a terminal that is what a person wants, in a log file
(``xaiframe compare ... 2> run.log``, a CI job, a systemd unit) it is one unreadable line, or nothing at all
when tqdm decides the stream is not interactive. :func:`progress_bar` therefore gives a tqdm bar only when
the stream is a terminal; otherwise a :class:`LineProgress` that writes a plain line at most every
``every_s`` seconds (``desc: 120/1,200 state (10 %), 31 s elapsed, ~4 min 39 s left``) and a last line
when it closes, if it wrote any: work that ends within ``every_s`` leaves the log untouched.
:func:`announce` says, before a long fit, what it is and how long it is expected to take.
"""
from __future__ import annotations

import sys
import time
from typing import IO, Any

__all__ = ["LineProgress", "progress_bar", "announce", "format_duration", "LONG_WORK_S"]

#: work expected to take longer than this is announced before it starts (:func:`announce`)
LONG_WORK_S = 30.0


def format_duration(seconds: float) -> str:
    """``42 s``, ``3 min 5 s``, ``1 h 12 min``: a duration a person reads at a glance."""
    s = max(0.0, float(seconds))
    if s < 60:
        return f"{s:.0f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60)} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60)} min"


class LineProgress:
    """tqdm's ``update``/``set_postfix``/``close`` (and ``with``) for a log: a line every ``every_s`` seconds."""

    def __init__(self, total: int | None, desc: str, unit: str = "step", file: IO[str] | None = None,
                 every_s: float = 10.0, clock: Any = time.monotonic) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.file = file if file is not None else sys.stderr
        self.every_s = float(every_s)
        self.n = 0
        self.postfix = ""
        self.lines = 0
        self._clock = clock
        self._start = self._last = clock()
        self._closed = False

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        now = self._clock()
        if now - self._last >= self.every_s:
            self._last = now
            self._write(now)

    def set_postfix(self, ordered_dict: Any = None, refresh: bool = True, **kwargs: Any) -> None:
        items = dict(ordered_dict or {}, **kwargs)
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)

    def set_description(self, desc: str, refresh: bool = True) -> None:
        self.desc = desc

    def refresh(self) -> None:
        """Nothing to redraw: a line is written when the interval has passed."""

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.lines:  # the end of work that was reported on; short work leaves no line
            self._write(self._clock(), done=True)

    def line(self, now: float, done: bool = False) -> str:
        """The progress line at ``now`` (the clock's time)."""
        elapsed = now - self._start
        if self.total:
            head = f"{self.desc}: {self.n:,}/{self.total:,} {self.unit} ({100.0 * self.n / self.total:.0f} %)"
        else:
            head = f"{self.desc}: {self.n:,} {self.unit}"
        tail = f", {format_duration(elapsed)} elapsed"
        if done:
            tail += ", done"
        elif self.total and 0 < self.n < self.total:
            tail += f", ~{format_duration(elapsed * (self.total - self.n) / self.n)} left"
        return head + tail + (f" ({self.postfix})" if self.postfix else "")

    def _write(self, now: float, done: bool = False) -> None:
        self.lines += 1
        try:
            print(self.line(now, done), file=self.file, flush=True)
        except (OSError, ValueError):  # a closed or broken log: progress is never worth failing the work
            pass


class _Off:
    """Progress turned off: the same calls, no output."""

    n = 0

    def __enter__(self) -> _Off:
        return self

    def __exit__(self, *exc: Any) -> None:
        pass

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, *a: Any, **k: Any) -> None:
        pass

    def set_postfix_str(self, *a: Any, **k: Any) -> None:
        pass

    def set_description(self, *a: Any, **k: Any) -> None:
        pass

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        pass


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, OSError, ValueError):
        return False


def progress_bar(total: int | None, desc: str, enabled: bool | None = True, unit: str = "step",
                 file: IO[str] | None = None, every_s: float = 10.0) -> Any:
    """A tqdm bar when ``file`` (default stderr) is a terminal, a :class:`LineProgress` otherwise.

    ``enabled``: ``True`` (a bar or lines), ``False`` (nothing) or ``None`` (the same as ``True``: a library
    fit that takes minutes says so in the log too; short work writes nothing, see :class:`LineProgress`).
    """
    stream = file if file is not None else sys.stderr
    if enabled is False:
        return _Off()
    if _is_terminal(stream):
        from tqdm.auto import tqdm

        return tqdm(total=total, desc=desc, unit=unit, file=stream, leave=False)
    return LineProgress(total, desc, unit, stream, every_s)


def announce(what: str, expected_s: float, enabled: bool | None = True, file: IO[str] | None = None,
             threshold_s: float = LONG_WORK_S) -> bool:
    """Say ``what`` will take about ``expected_s`` before it starts, when that is over ``threshold_s``; True if said."""
    if enabled is False or not expected_s > threshold_s:
        return False
    try:
        print(f"{what}: expected to take about {format_duration(expected_s)}", file=file or sys.stderr, flush=True)
    except (OSError, ValueError):
        return False
    return True
