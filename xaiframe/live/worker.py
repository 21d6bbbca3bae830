"""One explainer in its own process: take the newest state, explain it, send the finished record back.

A worker is forked from the session with its explainer already fitted (no
refit, nothing pickled on the way in). It ignores Ctrl-C (the session owns
shutdown), pins its thread count (``torch.set_num_threads`` and the BLAS
pools through ``threadpoolctl`` when present; the ``OMP``/``MKL`` environment
variables are set before anything in the worker creates a pool), optionally
pins itself to CPUs, and then loops: wait for a wake-up, copy the newest state
from the :class:`~xaiframe.live.slot.StateSlot` if it is newer than the last
one it explained (counting the states it skipped), explain it on a read-only
copy, check the explanation, compute a surrogate's trust verdict against the
agent's action (outside the timed window), format the record row (the same
format as the offline runner's, plus the live columns) and send it with the
explanation through its pipe. Before explaining it writes the state's
sequence number and start into shared memory, so that if it dies (or hangs)
mid-explanation the session knows which step was lost and for how long it has
been at it. It dies with the session's process, and after each explanation
checks its own memory against its limit (:mod:`xaiframe.live.watchdog`): over
it, it tells the session and exits, to be replaced by a fresh fork.
"""
from __future__ import annotations

import json
import os
import pickle
import signal
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from xaiframe.core.explanation import explanation_problem
from xaiframe.core.threads import limit_threads
from xaiframe.core.validation import error_text
from xaiframe.live.slot import StateSlot, WakePipe
from xaiframe.live.watchdog import RssProbe, auto_rss_limit_mb, die_with_parent
from xaiframe.run.records import RecordWriter
from xaiframe.run.trust import assess

__all__ = ["WorkerConfig", "worker_main", "limit_threads", "pack_message", "unpack_message"]

_FRAME = struct.Struct("<II")  # lengths of the JSON header and of the record row; the rest is the pickled explanation


def pack_message(header: dict[str, Any], row: str = "", explanation: Any = None) -> bytes:
    """One worker -> session message: a JSON header, the record row as text, and the pickled explanation.

    The session writes the row as it is and reads the header with ``json``; the explanation stays pickled
    bytes until someone asks for it (``LiveResult.explanation``), so the collector thread in the control
    loop's process holds the GIL as briefly as possible.
    """
    head = json.dumps(header, allow_nan=True).encode()
    body = row.encode("utf-8")
    payload = b""
    if explanation is not None:
        try:
            payload = pickle.dumps(explanation, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # noqa: BLE001 - an explanation that cannot be pickled still sends its record
            payload = b""
    return _FRAME.pack(len(head), len(body)) + head + body + payload


def unpack_message(data: bytes) -> tuple[dict[str, Any], bytes, bytes]:
    """``(header, row bytes, pickled explanation or b"")`` of :func:`pack_message`'s bytes."""
    n_head, n_row = _FRAME.unpack_from(data)
    start = _FRAME.size
    head = json.loads(data[start:start + n_head])
    row = data[start + n_head:start + n_head + n_row]
    return head, row, data[start + n_head + n_row:]


@dataclass
class WorkerConfig:
    """What a worker process needs besides its explainer and black box."""

    method: str
    kind: str
    surrogate: bool
    feature_names: tuple[str, ...]
    output_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    control_period_s: float
    trust_threshold: float
    threads: int = 1
    cpus: tuple[int, ...] | None = None
    #: added to the worker's nice value (see :func:`yield_to_control_loop`); 0 keeps the session's priority
    nice: int = 10
    #: a float replacing ``time_budget_s="auto"`` in this worker (``None``: leave the explainer as it is)
    auto_budget_s: float | None = None
    #: the session's process: the worker exits when it is no longer its parent
    parent_pid: int = 0
    #: the outputs are a discrete agent's per-action values: a surrogate must also pick the agent's action
    discrete: bool = False
    #: the worker's memory limit in MB (``"auto"``: from its RSS at start, :func:`auto_rss_limit_mb`; ``None``: none)
    max_rss_mb: float | str | None = "auto"


def yield_to_control_loop(nice: int) -> None:
    """Make this process give way to the control loop: ``nice`` added, and Linux's ``SCHED_BATCH`` policy.

    A batch process does not preempt others when it wakes, and a niced one gets a smaller share of a
    contended core; so a worker woken by ``submit`` or busy on every core never delays the loop's next
    tick. Both are allowed without privileges; where they are not available nothing changes.
    """
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:
            pass
    policy = getattr(os, "SCHED_BATCH", None)
    if policy is not None:
        try:
            os.sched_setscheduler(0, policy, os.sched_param(0))
        except (OSError, AttributeError):
            pass


def worker_main(config: WorkerConfig, explainer: Any, slot: StateSlot, wake: WakePipe, conn: Any,
                busy: Any, last_seq: int) -> None:
    """The worker's loop (runs in the child process until the slot says stop).

    On stop it still explains the newest state if it has not yet (the session publishes nothing after
    ``close``), so the last state a loop submitted before closing gets its explanation.
    """
    die_with_parent(config.parent_pid or os.getppid())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the session's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the CLI's handler inherited by the fork: a quiet exit
    yield_to_control_loop(config.nice)
    limit_threads(config.threads)
    if config.cpus:
        try:
            os.sched_setaffinity(0, config.cpus)
        except (AttributeError, OSError):
            pass
    if config.auto_budget_s is not None and getattr(explainer, "time_budget_s", None) == "auto":
        explainer.set_params(time_budget_s=config.auto_budget_s)

    pid = os.getpid()
    rss = RssProbe()
    start_mb = rss()
    limit = config.max_rss_mb
    if limit == "auto":
        limit = None if start_mb is None else auto_rss_limit_mb(start_mb)
    try:
        conn.send_bytes(pack_message({"tag": "ready", "pid": pid, "rss_mb": start_mb, "max_rss_mb": limit}))
        _serve(config, explainer, slot, wake, conn, busy, last_seq, pid, rss, limit)
    except (BrokenPipeError, ConnectionError, EOFError):  # the session is gone: nobody to send to
        os._exit(0)


def _serve(config: WorkerConfig, explainer: Any, slot: StateSlot, wake: WakePipe, conn: Any, busy: Any,
           last_seq: int, pid: int, rss: RssProbe, limit: float | None) -> None:
    formatter = RecordWriter(None, config.method, config.kind, config.feature_names, config.output_names,
                             surrogate=config.surrogate, live=True)
    explained = 0
    while True:
        item = slot.take(last_seq)
        if item is None:
            if slot.stopping:
                break
            wake.wait(0.25)
            continue
        skipped = item.seq - last_seq - 1
        busy[1] = time.monotonic_ns()  # the start first: whoever sees the new seq sees its start
        busy[0] = item.seq
        x = item.state.copy()
        x.setflags(write=False)
        wall0 = time.time_ns()
        t0 = time.perf_counter_ns()
        try:
            expl = explainer.explain(x)
            err = ""
        except Exception as exc:  # noqa: BLE001 - one failed step is a record, not the end of the worker
            expl, err = None, error_text(exc)
        t1 = time.perf_counter_ns()
        wall1 = time.time_ns()
        end_mono = time.monotonic_ns()
        if not err:
            try:
                problem = explanation_problem(expl, config.kind, config.feature_names, config.output_names)
            except Exception as exc:  # noqa: BLE001
                problem = f"explanation could not be checked: {error_text(exc)}"
            if problem:
                expl, err = None, f"{config.method}: {problem}"
        verdict = None
        if config.surrogate and not err:
            try:
                verdict = assess(expl, item.action, config.action_low, config.action_high, config.output_names,
                                 config.trust_threshold, discrete=config.discrete)
            except Exception as exc:  # noqa: BLE001 - what cannot be checked is not trusted
                expl, err = None, f"{config.method}: its gap to the agent could not be computed: {error_text(exc)}"
        staleness = (end_mono - item.t_mono_ns) * 1e-9
        latency = (t1 - t0) * 1e-9
        sim_time = item.step * config.control_period_s
        live = (item.t_wall_ns, staleness, skipped, pid)
        try:
            row = formatter.format_row(item.episode, item.step, sim_time, wall0, wall1, latency, item.state,
                                       item.action, expl, err, assessment=verdict, live=live)
        except (ValueError, TypeError) as exc:  # the row was refused before writing: an error row instead
            err = f"record could not be written: {error_text(exc)}"
            expl, verdict = None, None
            row = formatter.format_row(item.episode, item.step, sim_time, wall0, wall1, latency, item.state,
                                       item.action, None, err, live=live)
        message = {"tag": "result", "seq": item.seq, "episode": item.episode, "step": item.step, "ok": not err,
                   "error": err, "t_mono_ns": item.t_mono_ns, "end_mono_ns": end_mono, "latency_s": latency,
                   "staleness_s": staleness, "skipped_before": skipped, "worker": pid,
                   "trusted": None if verdict is None else bool(verdict.trusted),
                   "trust_reason": "" if verdict is None else verdict.reason}
        conn.send_bytes(pack_message(message, row, expl))
        busy[0] = -1
        last_seq = item.seq
        explained += 1
        if limit is not None and not slot.stopping:
            now_mb = rss()
            if now_mb is not None and now_mb > limit:  # between explanations: nothing is lost by ending here
                conn.send_bytes(pack_message({"tag": "memory", "pid": pid, "rss_mb": now_mb, "max_rss_mb": limit,
                                              "explained": explained}))
                return
    conn.send_bytes(pack_message({"tag": "stopped", "pid": pid}))

