"""Where independent tasks run, as the run library sees it: the :class:`Backend` interface, how a task ended
(:class:`TaskOutcome`) and the in-process :class:`LocalBackend`.

The Ray backend and ``open_backend`` are in :mod:`xaiframe.distributed`; a run's fan-out
(:mod:`xaiframe.run.fanout`) and ``explain-dataset`` only need this interface."""
from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from xaiframe.core.validation import error_text


@dataclass(frozen=True)
class TaskOutcome:
    """How one task ended: ``value`` (``fn``'s return) or ``error`` (one line) after ``attempts`` tries."""

    #: the task's position in the ``tasks`` given to ``run``
    index: int
    value: Any
    #: ``None``, or ``"ExcType: message"`` of the last failed attempt (a lost worker counts as a failure)
    error: str | None
    #: a short id of the process that ran the last attempt (``"local"``, or Ray's ``node/pid``)
    worker: str
    attempts: int

    @property
    def ok(self) -> bool:
        return self.error is None


class Backend(Protocol):
    """What a command needs of a backend (see the package docstring)."""

    name: str
    #: parallel task slots (the local backend: 1)
    workers: int

    def share(self, obj: Any) -> Any:
        """Ship a large object to the workers once; pass the result as ``run(..., shared=...)``."""

    def run(self, fn: Callable[[Any, Any], Any], tasks: Sequence[Any], shared: Any = None,
            retries: int = 1) -> Iterator[TaskOutcome]:
        """Call ``fn(task, shared)`` for every task, each retried up to ``retries`` times; outcomes as they end."""


class LocalBackend:
    """Tasks run one after another in this process; an exception fails (and retries) only its own task."""

    name = "local"
    workers = 1

    def share(self, obj: Any) -> Any:
        return obj

    def run(self, fn: Callable[[Any, Any], Any], tasks: Sequence[Any], shared: Any = None,
            retries: int = 1) -> Iterator[TaskOutcome]:
        check_retries(retries)
        for index, task in enumerate(tasks):
            error = None
            for attempt in range(1, retries + 2):
                try:
                    value = fn(task, shared)
                except Exception as exc:  # noqa: BLE001 - a failing task is recorded, the others go on
                    error = error_text(exc)
                    continue
                yield TaskOutcome(index, value, None, "local", attempt)
                break
            else:
                yield TaskOutcome(index, None, error, "local", retries + 1)


def check_retries(retries: int) -> None:
    if not isinstance(retries, int) or isinstance(retries, bool) or retries < 0:
        raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
