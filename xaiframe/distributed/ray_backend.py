"""The Ray backend: tasks on Ray workers, at most ``2 x workers`` in flight, retried here so attempts are counted.

Imported only for ``--backend ray`` (``import ray`` fails here when the extra
is missing; :func:`open_backend` turns that into a one-line error). An
embedded Ray does not outlive its driver, however that ends: its processes
are tagged, watched and swept (:mod:`.reaper`).
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import subprocess
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import ray

from xaiframe.core.errors import UsageError
from xaiframe.core.validation import error_text
from xaiframe.distributed.reaper import TAG_ENVIRONMENT, TAG_VAR, new_tag, reap_stale, start_watcher
from xaiframe.run.tasks import TaskOutcome, check_retries

__all__ = ["LOOPBACK", "RayBackend"]

#: the only address an embedded Ray binds to and advertises
LOOPBACK = "127.0.0.1"

# The last shared object a worker process fetched: a task's explainer is deserialised once per worker, not once
# per task. One entry only, so a long-lived worker of a cluster does not pile up old objects.
_shared_cache: dict[str, Any] = {}


def _worker_id() -> str:
    ctx = ray.get_runtime_context()
    return f"{ctx.get_node_id()[:8]}/{os.getpid()}"


def _resolve_shared(shared: Any) -> Any:
    if not isinstance(shared, _Shared):
        return shared
    key = shared.ref.hex()
    if key not in _shared_cache:
        _shared_cache.clear()
        _shared_cache[key] = ray.get(shared.ref)
    return _shared_cache[key]


def _call(fn: Callable[[Any, Any], Any], task: Any, shared: Any) -> tuple[bool, Any, str]:
    """On the worker: ``(True, value, worker)`` or ``(False, "Type: message", worker)``; never raises."""
    try:
        return True, fn(task, _resolve_shared(shared)), _worker_id()
    except Exception as exc:  # noqa: BLE001 - the driver decides about retries
        return False, error_text(exc), _worker_id()


class _Shared:
    """An object put into Ray's object store once; wrapped so Ray passes the reference, not a copy per task."""

    def __init__(self, ref: Any) -> None:
        self.ref = ref


def _system_error(exc: BaseException) -> str:
    """One line for a Ray failure (a lost worker or node, an argument that cannot be unpickled there)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):  # RayTaskError wraps what went wrong on the worker
        return error_text(cause)
    lines = [ln for ln in _ANSI.sub("", str(exc)).strip().splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"[:500]


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


# Ray >= 2.5x turns a node address of 127.0.0.1 into this machine's routable address and its servers listen on
# every interface, unless it believes it runs a single-machine instance (the mode it uses on macOS and Windows).
# For an embedded Ray, or a cluster on this machine's loopback, xaiframe switches that mode on: the driver, the
# raylet, the GCS and every worker (which inherit the variable) then bind to and advertise 127.0.0.1 only.
_SINGLE_MACHINE_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def _loopback_only() -> tuple[str | None, Any]:
    """Switch Ray to its single-machine (loopback) mode; returns what :func:`_restore` puts back."""
    from ray._private import ray_constants

    saved = (os.environ.get(_SINGLE_MACHINE_VAR), getattr(ray_constants, "ENABLE_RAY_CLUSTER", None))
    os.environ[_SINGLE_MACHINE_VAR] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    return saved


def _restore(saved: tuple[str | None, Any] | None) -> None:
    if saved is None:
        return
    from ray._private import ray_constants

    env, const = saved
    if env is None:
        os.environ.pop(_SINGLE_MACHINE_VAR, None)
    else:
        os.environ[_SINGLE_MACHINE_VAR] = env
    if const is not None:
        ray_constants.ENABLE_RAY_CLUSTER = const


@contextlib.contextmanager
def _tagged_environment(tag: str) -> Iterator[None]:
    """The tag (and ``SPT_NOENV``) in this process's environment for the ``with`` block only (see :mod:`.reaper`)."""
    values = {**TAG_ENVIRONMENT, TAG_VAR: tag}
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _release(watcher: subprocess.Popen | None, timeout: float = 10.0) -> None:
    """Close the watcher's pipe (it reaps the cluster's leftovers and exits) and wait a while for it."""
    if watcher is None:
        return
    with contextlib.suppress(OSError):
        watcher.stdin.close()
    with contextlib.suppress(subprocess.TimeoutExpired):
        watcher.wait(timeout=timeout)  # else it finishes on its own


class RayBackend:
    """Runs ``fn(task, shared)`` as Ray tasks; see :func:`xaiframe.distributed.open_backend`."""

    name = "ray"

    def __init__(self, workers: int, started: bool, restore: tuple[str | None, Any] | None,
                 watcher: subprocess.Popen | None = None) -> None:
        self.workers = workers
        self._started = started
        self._restore = restore
        self._watcher = watcher
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_call)

    @classmethod
    def start(cls, address: str | None, workers: int) -> RayBackend:
        """Join ``address``, or start an embedded Ray with ``workers`` CPUs on 127.0.0.1 (reuse one already up)."""
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report leaves the machine
        if ray.is_initialized():
            return cls(max(1, int(ray.cluster_resources().get("CPU", 0))), started=False, restore=None)
        quiet = {"logging_level": logging.WARNING, "log_to_driver": False}
        restore = _loopback_only() if address is None or _is_loopback(address) else None
        watcher = None
        try:
            if address is not None:
                try:
                    ray.init(address=address, **quiet)
                except (ConnectionError, ValueError, RuntimeError) as exc:
                    raise UsageError(f"cannot join the Ray cluster at {address}: {' '.join(str(exc).split())}") \
                        from None
                cpus = int(ray.cluster_resources().get("CPU", 0))
            else:  # "local": a new instance even when a 'ray start' cluster runs on this machine
                reap_stale()  # an embedded Ray left by a driver that died, its watcher with it
                tag = new_tag()
                watcher = start_watcher(tag)
                with _tagged_environment(tag):  # inherited by the GCS and the raylet, so by all they start
                    ray.init(address="local", num_cpus=workers, include_dashboard=False,
                             _node_ip_address=LOOPBACK, **quiet)
                cpus = workers
        except BaseException:
            _restore(restore)
            _release(watcher)  # what a half-started Ray left is reaped
            raise
        return cls(max(1, cpus), started=True, restore=restore, watcher=watcher)

    def close(self) -> None:
        """Shut down the Ray this backend started (a joined cluster keeps running)."""
        if self._started and ray.is_initialized():
            ray.shutdown()
        self._started = False
        _release(self._watcher)  # it reaps anything the shutdown left, then exits
        self._watcher = None
        _restore(self._restore)
        self._restore = None

    def share(self, obj: Any) -> Any:
        return _Shared(ray.put(obj))

    def run(self, fn: Callable[[Any, Any], Any], tasks: Sequence[Any], shared: Any = None,
            retries: int = 1) -> Iterator[TaskOutcome]:
        check_retries(retries)
        queue: deque[tuple[int, int]] = deque((i, 1) for i in range(len(tasks)))
        pending: dict[Any, tuple[int, int]] = {}
        limit = 2 * self.workers  # a million tasks must not become a million pending objects
        try:
            while queue or pending:
                while queue and len(pending) < limit:
                    i, attempt = queue.popleft()
                    pending[self._remote.remote(fn, tasks[i], shared)] = (i, attempt)
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    i, attempt = pending.pop(ref)
                    try:
                        ok, payload, worker = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker or its node was lost
                        ok, payload, worker = False, _system_error(exc), "lost"
                    if ok:
                        yield TaskOutcome(i, payload, None, worker, attempt)
                    elif attempt <= retries:
                        queue.appendleft((i, attempt + 1))
                    else:
                        yield TaskOutcome(i, None, payload, worker, attempt)
        finally:  # an interrupted run (Ctrl-C, the consumer stopped) leaves nothing running
            for ref in pending:
                with contextlib.suppress(Exception):  # already finished, or its worker is gone
                    ray.cancel(ref, force=True)
