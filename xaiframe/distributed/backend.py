"""The backend interface, the in-process backend, ``open_backend`` and the shared command-line options."""
from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from ..cli_errors import UsageError
from ..validation import error_text

__all__ = [
    "BACKENDS",
    "MAX_WORKERS",
    "RAY_MISSING",
    "Backend",
    "LocalBackend",
    "TaskOutcome",
    "add_backend_options",
    "open_backend",
]

#: the backend names ``--backend`` accepts; ``local`` is the default
BACKENDS = ("local", "ray")
#: upper bound of ``--workers`` (CPU slots of an embedded Ray)
MAX_WORKERS = 1024
RAY_MISSING = "--backend ray needs the ray extra: pip install 'xaiframe[ray]'"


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
        _check_retries(retries)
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


def _check_retries(retries: int) -> None:
    if not isinstance(retries, int) or isinstance(retries, bool) or retries < 0:
        raise ValueError(f"retries must be an integer >= 0, got {retries!r}")


@contextlib.contextmanager
def open_backend(name: str = "local", address: str | None = None,
                 workers: int | None = None) -> Iterator[Backend]:
    """The backend ``name`` for the ``with`` block; an embedded Ray it started is shut down at the end.

    ``address`` (Ray only) joins an existing cluster; ``workers`` (Ray only)
    is the embedded Ray's CPU count (default ``os.cpu_count()``). Bad
    combinations and a missing ``ray`` are :class:`UsageError`.
    """
    if name not in BACKENDS:
        raise UsageError(f"unknown backend {name!r}; choose one of: {', '.join(BACKENDS)}")
    if name == "local":
        if address is not None:
            raise UsageError("--address goes with --backend ray (the local backend runs in this process)")
        if workers is not None and workers != 1:
            raise UsageError("--workers goes with --backend ray (the local backend runs one task at a time)")
        yield LocalBackend()
        return
    if workers is not None and (not isinstance(workers, int) or not 1 <= workers <= MAX_WORKERS):
        raise UsageError(f"--workers must be an integer from 1 to {MAX_WORKERS}, got {workers!r}")
    if address is not None and workers is not None:
        raise UsageError("--workers sizes an embedded Ray; with --address the cluster's own CPUs are used")
    try:
        from .ray_backend import RayBackend
    except ImportError:
        raise UsageError(RAY_MISSING) from None
    backend = RayBackend.start(address=address, workers=workers or os.cpu_count() or 1)
    try:
        yield backend
    finally:
        backend.close()


def add_backend_options(parser: argparse.ArgumentParser) -> None:
    """``--backend``, ``--address`` and ``--workers`` on a command's parser (the same help everywhere)."""
    from ..cli_types import count, text

    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help="where the work runs: local = in this process, one task at a time; ray = on Ray "
                             "workers (needs the ray extra: pip install 'xaiframe[ray]') (default: local)")
    parser.add_argument("--address", type=text("a Ray address"), default=None, metavar="ADDR",
                        help="with --backend ray: join this running Ray cluster (HOST:PORT of 'ray start --head') "
                             "instead of starting an embedded one on 127.0.0.1 (default: embedded)")
    parser.add_argument("--workers", type=count(1, MAX_WORKERS), default=None, metavar="N",
                        help=f"with --backend ray and no --address: CPU slots of the embedded Ray, 1 to "
                             f"{MAX_WORKERS} (default: this machine's CPU count)")
