"""The backend interface, the in-process backend, ``open_backend`` and the shared command-line options."""
from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterator

from xaiframe.core.argtypes import count, text
from xaiframe.core.errors import UsageError
from xaiframe.run.tasks import Backend, LocalBackend, TaskOutcome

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
        from xaiframe.distributed.ray_backend import RayBackend  # lazy: ray is an optional extra
    except ImportError:
        raise UsageError(RAY_MISSING) from None
    backend = RayBackend.start(address=address, workers=workers or os.cpu_count() or 1)
    try:
        yield backend
    finally:
        backend.close()


def add_backend_options(parser: argparse.ArgumentParser) -> None:
    """``--backend``, ``--address`` and ``--workers`` on a command's parser (the same help everywhere)."""
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help="where the work runs: local = in this process, one task at a time; ray = on Ray "
                             "workers (needs the ray extra: pip install 'xaiframe[ray]') (default: local)")
    parser.add_argument("--address", type=text("a Ray address"), default=None, metavar="ADDR",
                        help="with --backend ray: join this running Ray cluster (HOST:PORT of 'ray start --head') "
                             "instead of starting an embedded one on 127.0.0.1 (default: embedded)")
    parser.add_argument("--workers", type=count(1, MAX_WORKERS), default=None, metavar="N",
                        help=f"with --backend ray and no --address: CPU slots of the embedded Ray, 1 to "
                             f"{MAX_WORKERS} (default: this machine's CPU count)")
