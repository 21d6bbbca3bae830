"""Sinks: where a live session hands its steps and records besides the run folder (a Foxglove server, ...).

A sink is any object with the four methods of :class:`LiveSink`; pass them as
``LiveSession(..., sinks=[...])``. :class:`SinkHub` is the session's side: it
checks them, queues the submitted steps, hands each record over and drops a
sink that fails. The guarantees a sink gets:

- ``open(meta)`` once, in the session's constructor, after the explainers are
  fitted and before the first worker is forked; ``meta`` is the run's
  ``run.json`` as it is at the start (built the same way without a run folder;
  ``methods`` holds the fitted methods). Treat it as read-only.
- ``steps(steps)`` and ``write(result, record)`` only from the session's
  collector thread (at ``close()``: from the thread calling it), never from the
  control loop's thread, and never two calls at once. ``submit`` only appends
  the step to a queue (a deque: no lock, no I/O).
- Every submitted step reaches ``steps`` once, in submission order, as
  :class:`LiveStep`\\ s: with the next result that arrives after it (before that
  result's ``write``) and the rest at ``close()``. A step the session never
  explains still arrives; more than :data:`MAX_QUEUED_STEPS` steps waiting for a
  result drop the oldest (counted in ``run.json``'s ``live.sinks``).
- ``write`` gets every record the session receives, successful or not, once,
  in the order it receives them (each method's in step order): the
  :class:`~xaiframe.live.LiveResult` and the record as written to
  ``records/<method>.csv``, as ``{column: the CSV field's text}`` (the same with
  or without a run folder), so a sink can send the file's numbers to the last bit
  without unpickling the explanation.
- ``close()`` once: at the session's ``close()`` after every record and step
  was handed over (before ``summary.json`` is written), or when the session
  fails to start after opening it.
- A sink that raises is reported once (the session's log, and ``run.json``'s
  ``live.sinks``), closed, and not called again; the session and the other sinks
  go on.

A sink must not block: it runs in the thread that also receives and writes the
records, in the control loop's process (the loop itself is not held up, but a
slow sink delays the records behind it and holds the GIL while it works).
"""
from __future__ import annotations

import csv
from collections import deque
from typing import Any, Callable, Mapping, NamedTuple, Protocol, Sequence

import numpy as np

from xaiframe.core.validation import error_text
from xaiframe.live.result import LiveResult

__all__ = ["LiveSink", "LiveStep", "SinkHub", "MAX_QUEUED_STEPS", "check_sinks"]

#: steps kept for the sinks while no result arrives (then the oldest are dropped)
MAX_QUEUED_STEPS = 65_536
_METHODS = ("open", "steps", "write", "close")


class LiveStep(NamedTuple):
    """One submitted step, as ``trajectory.csv`` holds it, with the state's wall-clock time."""

    seq: int
    episode: int
    step: int
    #: ``step * control_period_s``, as trajectory.csv's ``sim_time_s``
    sim_time_s: float
    #: the state and the action (physical units; the sinks' own copies, shared by all sinks: do not modify)
    state: np.ndarray
    action: np.ndarray
    reward: float
    #: the state's wall-clock time in ns (the records' ``state_time_ns``)
    time_ns: int


class LiveSink(Protocol):
    """What a live session calls on a sink (module docstring for when and from which thread)."""

    def open(self, meta: Mapping[str, Any]) -> None:
        """The session starts: the run's ``run.json`` (read-only)."""

    def steps(self, steps: Sequence[LiveStep]) -> None:
        """Steps submitted since the previous call, in order."""

    def write(self, result: LiveResult, record: Mapping[str, str]) -> None:
        """One finished record: the result and its row, ``{column: CSV text}``."""

    def close(self) -> None:
        """The session ended (or failed to start)."""


def check_sinks(sinks: Any) -> list[Any]:
    """``sinks`` as a list, each checked to have the four methods; ``TypeError`` naming the one that lacks one."""
    if sinks is None:
        return []
    if isinstance(sinks, (str, bytes, Mapping)) or not hasattr(sinks, "__iter__"):
        raise TypeError(f"sinks must be a list of sink objects, got {type(sinks).__name__}")
    out = list(sinks)
    for i, s in enumerate(out):
        missing = [m for m in _METHODS if not callable(getattr(s, m, None))]
        if missing:
            raise TypeError(f"sinks[{i}] ({type(s).__name__}) lacks {', '.join(m + '()' for m in missing)}: a sink has "
                            f"open(meta), steps(steps), write(result, record) and close()")
    if len({id(s) for s in out}) != len(out):
        raise ValueError("the same sink is given twice")
    return out


def _name(sink: Any) -> str:
    return type(sink).__name__


class SinkHub:
    """The session's sinks: open them, queue the steps, hand each record over, drop one that fails."""

    def __init__(self, sinks: Sequence[Any], say: Callable[[str], Any]) -> None:
        self.sinks = list(sinks)
        self._say = say
        self._steps: deque[LiveStep] = deque(maxlen=MAX_QUEUED_STEPS)
        self.queued = 0  # steps appended so far (the loop's thread)
        self.handed = 0  # steps taken off the queue (the collector's)
        self.errors: dict[str, str] = {}
        self._names = [_name(s) for s in self.sinks]
        self._columns: dict[str, list[str]] = {}
        self._opened = self._closed = False
        self.alive = bool(self.sinks)  # some sink is still called

    def _fail(self, sink: Any, what: str, exc: BaseException) -> None:
        i = next(k for k, s in enumerate(self.sinks) if s is sink)
        label = f"{self._names[i]} #{i}" if self._names.count(self._names[i]) > 1 else self._names[i]
        text = f"{what}() raised {error_text(exc)}"
        self.errors[label] = text
        self._say(f"warning: sink {label}: {text}; it is dropped, the session goes on")
        self.sinks[i] = None
        self.alive = any(x is not None for x in self.sinks)
        if what != "close":
            try:
                sink.close()
            except Exception:  # noqa: BLE001 - it failed already; it is dropped either way
                pass

    def _call(self, what: str, *args: Any) -> None:
        for sink in self.sinks:
            if sink is None:
                continue
            try:
                getattr(sink, what)(*args)
            except Exception as exc:  # noqa: BLE001 - a failing sink is dropped, the session goes on
                self._fail(sink, what, exc)

    def open(self, meta: Mapping[str, Any], columns: Mapping[str, Sequence[str]]) -> None:
        """Open every sink with ``meta``; ``columns``: each method's records columns (to read its rows)."""
        self._columns = {m: list(c) for m, c in columns.items()}
        self._opened = True
        self._call("open", meta)

    def add_step(self, step: LiveStep) -> None:
        """Queue a submitted step (the control loop's thread: one deque append; none once every sink is dropped)."""
        if self.alive:
            self._steps.append(step)
            self.queued += 1

    def _flush_steps(self) -> None:
        batch = []
        while self._steps:
            try:
                batch.append(self._steps.popleft())
            except IndexError:  # pragma: no cover - only this thread takes from the queue
                break
        if batch:
            self.handed += len(batch)
            self._call("steps", batch)

    def result(self, result: LiveResult, row: str | bytes | None) -> None:
        """Hand the queued steps, then ``result`` with its record row (CSV text; ``None``: steps only)."""
        if self._closed or not self.alive:
            self._steps.clear()
            return
        self._flush_steps()
        if row is None:
            return
        text = row.decode("utf-8") if isinstance(row, bytes) else row
        cols = self._columns.get(result.method)
        if cols is None:
            return
        fields = next(csv.reader([text.rstrip("\r\n")]), [])
        if len(fields) != len(cols):  # pragma: no cover - the worker and this list come from one RecordWriter
            self._say(f"warning: sinks: a record of {result.method} has {len(fields)} fields for {len(cols)} "
                      f"columns; not handed over")
            return
        self._call("write", result, dict(zip(cols, fields)))

    def close(self) -> None:
        """Hand the last steps over and close every sink (once)."""
        if self._closed or not self._opened:
            self._closed = True
            return
        try:
            if self.alive:
                self._flush_steps()
        finally:
            self._closed = True
            self._call("close")

    def report(self) -> dict[str, Any]:
        """What ``run.json``'s ``live.sinks`` says: the sinks, their errors, steps dropped from the queue."""
        return {"sinks": list(self._names), "errors": dict(self.errors),
                "steps_dropped": max(0, self.queued - self.handed - len(self._steps)) if self.alive else 0}
