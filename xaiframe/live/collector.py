"""The collector thread's side of a live session: it forks the workers, receives their records, restarts them.

:class:`Collector` is the half of :class:`~xaiframe.live.LiveSession` that
runs in the session's collector thread (and only there, apart from
:meth:`~Collector.drain` at close): it forks each worker (so that their
parent-death signal follows a thread that lives as long as the session,
:mod:`xaiframe.live.watchdog`), waits on their pipes and process sentinels,
writes each record it receives to the run folder, keeps the newest result per
method, wakes the session's readers and calls ``on_result``. Every 0.1 s it
looks for a hung explanation and kills its worker. A worker that ended
without being asked to - it crashed, was killed as hung, or left because it
outgrew its memory limit - gets an error record for the step it was
explaining (none for memory: it leaves between explanations), is counted in
``run.json`` (``restarts``, ``restart_reasons``, ``crashes``,
``memory_restarts``) and is forked again, unless crashes and hangs (and
memory restarts of a worker that could not do two explanations) have used up
``max_restarts``: then its method is given up (``failed``) and the others go
on.

The session's state it works on (``_workers``, ``_cond``, ``_ring``,
``meta``...) is set up by :class:`~xaiframe.live.LiveSession.__init__`.
"""
from __future__ import annotations

import os
import signal
import threading
import time
import warnings
from multiprocessing.connection import wait as wait_ready
from pathlib import Path
from typing import Any, Callable

from xaiframe.core.explainer import Explainer
from xaiframe.core.validation import error_text
from xaiframe.live.result import LiveResult
from xaiframe.live.slot import WakePipe
from xaiframe.live.watchdog import is_overdue
from xaiframe.live.worker import WorkerConfig, unpack_message, worker_main
from xaiframe.run.records import RecordWriter, write_json

__all__ = ["Collector", "WorkerHandle", "RING", "RESULTS_KEPT"]

#: submitted states kept in memory so a crashed worker's step still gets its (error) record
RING = 4096
#: results kept for :meth:`LiveSession.results` when nobody is reading them yet
RESULTS_KEPT = 10_000


class WorkerHandle:
    """The session's handle on one method's worker process (replaced on restart)."""

    def __init__(self, method: str, explainer: Explainer, config: WorkerConfig, writer: RecordWriter | None) -> None:
        self.method, self.explainer, self.config, self.writer = method, explainer, config, writer
        self.process: Any = None
        self.conn: Any = None
        self.wake: WakePipe | None = None
        self.busy: Any = None
        self.pid = 0
        self.ready = threading.Event()
        self.restarts = 0
        self.crashes: list[str] = []
        self.last_seq = -1
        self.failed = ""  # set when it died more often than max_restarts: no more restarts
        self.stopped = False
        self.hang_timeout_s: float | None = None
        self.reasons: dict[str, int] = {}  # restarts by reason: crash, hang, memory
        self.failures = 0  # restarts that count towards max_restarts
        self.end_reason: tuple[str, str] | None = None  # why the session ended it (hang) or it ended (memory)
        self.suspect = -1  # the seq seen overdue once: killed when seen overdue again
        self.explained_last = 0  # explanations of the worker that left over its memory limit


class Collector:
    """The collector thread's methods of a :class:`~xaiframe.live.LiveSession` (module docstring)."""

    # set up by LiveSession.__init__
    _workers: dict[str, WorkerHandle]
    _ctx: Any
    _slot: Any
    _cpus: tuple[int, ...] | None
    _cond: threading.Condition
    _closed: bool
    _max_restarts: int
    _ring: dict[int, tuple]
    _by_seq: dict[tuple[str, int], LiveResult]
    _results: Any
    _latest: dict[str, LiveResult]
    _spawned: threading.Event
    _spawn_error: BaseException | None
    _storage_error: str
    _callback_error: str
    _on_result: Callable[[LiveResult], Any] | None
    _say: Callable[[str], Any]
    control_period_s: float
    meta: dict[str, Any] | None
    out: Path | None

    def _save_meta(self) -> None:
        if self.out is not None and self.meta is not None:
            write_json(self.out / "run.json", self.meta)

    def _start(self, w: WorkerHandle) -> None:
        """Fork ``w``'s process (again, after a crash); it continues after the newest step it handled."""
        index = list(self._workers).index(w.method)
        if self._cpus:
            w.config.cpus = (self._cpus[index % len(self._cpus)],)
        parent_end, child_end = self._ctx.Pipe(duplex=False)
        wake = WakePipe()
        busy = self._ctx.RawArray("q", 2)
        busy[0] = -1
        w.ready.clear()
        w.end_reason, w.suspect = None, -1
        p = self._ctx.Process(target=worker_main, name=f"xaiframe-live-{w.method}", daemon=True,
                              args=(w.config, w.explainer, self._slot, wake, child_end, busy, w.last_seq))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # fork with the collector thread running
            p.start()
        child_end.close()  # only the worker holds the write end: its death is an EOF here
        os.close(wake.r)  # the worker's end
        w.process, w.conn, w.wake, w.busy, w.pid = p, parent_end, wake, busy, p.pid
        if self.meta is not None:
            self.meta["live"]["workers"][w.method]["pids"].append(p.pid)

    def _collect(self) -> None:
        if self._cpus:  # off the control loop's CPU too: Linux pins threads one by one
            try:
                os.sched_setaffinity(0, set(self._cpus))
            except (AttributeError, OSError):
                pass
        try:  # the workers are forked here: their parent-death signal follows this thread (module docstring)
            for w in self._workers.values():
                self._start(w)
        except BaseException as exc:  # noqa: BLE001 - handed to __init__, which raises it
            self._spawn_error = exc
            return
        finally:
            self._spawned.set()
        next_look = 0
        while True:
            now = time.monotonic_ns()
            if now >= next_look:
                self._look_for_hangs(now)
                next_look = now + 100_000_000
            live = [w for w in self._workers.values() if w.conn is not None]
            if not live:
                if self._closed:
                    return
                time.sleep(0.05)
                continue
            handles: list[Any] = [w.conn for w in live] + [w.process.sentinel for w in live]
            try:
                ready = wait_ready(handles, timeout=0.1)
            except OSError:  # a handle closed under us (close() killing): look again
                continue
            for w in live:
                if w.conn in ready:
                    self._drain(w)
            for w in live:
                if w.conn is not None and w.process.sentinel in ready:
                    self._drain(w)
                    self._worker_died(w)

    def _look_for_hangs(self, now_ns: int) -> None:
        """Kill a worker seen busy with the same state past its hang timeout on two looks in a row."""
        for w in self._workers.values():
            if w.conn is None or w.end_reason is not None or w.hang_timeout_s is None or self._closed:
                continue
            seq, started, again = int(w.busy[0]), int(w.busy[1]), int(w.busy[0])
            if seq != again or not is_overdue(seq, started, now_ns, w.hang_timeout_s):
                w.suspect = -1
                continue
            if w.suspect != seq:  # first time: a torn read of the start is not a hang
                w.suspect = seq
                continue
            w.end_reason = ("hang", f"its explanation ran past hang_timeout_s={w.hang_timeout_s:g} s: worker "
                                    f"{w.pid} was killed")
            try:
                os.kill(w.pid, signal.SIGKILL)
            except OSError:  # it ended by itself meanwhile
                pass

    def _drain(self, w: WorkerHandle) -> None:
        """Read every complete message ``w`` sent; EOF (it died) just stops reading."""
        conn = w.conn
        try:
            while conn is not None and conn.poll(0):
                self._handle(w, *unpack_message(conn.recv_bytes()))
        except (EOFError, OSError):
            pass
        except Exception as exc:  # noqa: BLE001 - a garbled message (killed mid-send) is dropped
            self._say(f"warning: {w.method}: a message from its worker could not be read: {error_text(exc)}")

    def _handle(self, w: WorkerHandle, info: dict[str, Any], row: bytes, payload: bytes) -> None:
        tag = info.get("tag")
        if tag == "ready":
            if self.meta is not None:
                entry = self.meta["live"]["workers"][w.method]
                entry["start_rss_mb"] = info.get("rss_mb")
                entry["max_worker_rss_mb"] = info.get("max_rss_mb")
            if w.config.max_rss_mb == "auto":  # its replacements keep the first worker's limit
                w.config.max_rss_mb = info.get("max_rss_mb")
            w.ready.set()
            return
        if tag == "memory":
            w.end_reason = ("memory", f"worker {w.pid} reached {info['rss_mb']:.0f} MB after "
                                      f"{info['explained']} explanation(s), over max_worker_rss_mb="
                                      f"{info['max_rss_mb']:.0f}")
            w.explained_last = int(info["explained"])
            return
        if tag == "stopped":
            w.stopped = True
            with self._cond:
                self._cond.notify_all()
            return
        self._write_row(w, row)
        result = LiveResult(method=w.method, seq=info["seq"], episode=info["episode"], step=info["step"],
                            payload=payload, ok=bool(info["ok"]), error=info["error"],
                            state_time=info["t_mono_ns"] * 1e-9, end_time=info["end_mono_ns"] * 1e-9,
                            latency_s=info["latency_s"], staleness_s=info["staleness_s"],
                            skipped_before=info["skipped_before"], worker=info["worker"], trusted=info["trusted"],
                            trust_reason=info["trust_reason"])
        self._publish(w, result)

    def _publish(self, w: WorkerHandle, result: LiveResult) -> None:
        with self._cond:
            w.last_seq = max(w.last_seq, result.seq)
            if result.ok:
                self._latest[w.method] = result
            self._by_seq[(w.method, result.seq)] = result
            if len(self._by_seq) > RING * max(1, len(self._workers)):
                for k in list(self._by_seq)[: len(self._by_seq) // 2]:
                    del self._by_seq[k]
            self._results.append(result)
            self._cond.notify_all()
        if self._on_result is not None:
            try:
                self._on_result(result)
            except Exception as exc:  # noqa: BLE001 - a user's callback must not stop the collector
                if not self._callback_error:
                    self._callback_error = error_text(exc)
                    self._say(f"warning: on_result raised (reported once): {self._callback_error}")

    def _write_row(self, w: WorkerHandle, text: str | bytes) -> None:
        if w.writer is None or self._storage_error:
            return
        try:
            w.writer.write_text(text)
        except OSError as exc:
            self._storage_error = f"cannot write records/{w.method}.csv: {exc}"
            self._say(f"warning: {self._storage_error}; records are no longer written")

    def _lost_step(self, w: WorkerHandle, why: str) -> None:
        """An error record for the step ``w`` was explaining when it died (if that state is still known)."""
        seq = int(w.busy[0]) if w.busy is not None else -1
        if seq < 0:
            return
        w.busy[0] = -1
        if seq <= w.last_seq:  # its record arrived before it died: nothing was lost
            return
        item = self._ring.get(seq)
        if item is None:
            w.last_seq = max(w.last_seq, seq)
            return
        episode, step, x, a, t_wall, t_mono = item
        now_wall, now_mono = time.time_ns(), time.monotonic_ns()
        started = int(w.busy[1])
        latency = max(0.0, (now_mono - started) * 1e-9)
        err = f"{w.method}: {why}"
        if w.writer is not None:
            row = w.writer.format_row(episode, step, step * self.control_period_s,
                                      now_wall - int(latency * 1e9), now_wall, latency, x, a, None, err,
                                      live=(t_wall, (now_mono - t_mono) * 1e-9, 0, w.pid))
            self._write_row(w, row)
        self._publish(w, LiveResult(method=w.method, seq=seq, episode=episode, step=step, explanation=None, ok=False,
                                    error=err, state_time=t_mono * 1e-9, end_time=now_mono * 1e-9,
                                    latency_s=latency, staleness_s=(now_mono - t_mono) * 1e-9, skipped_before=0,
                                    worker=w.pid))

    def _worker_died(self, w: WorkerHandle) -> None:
        """A worker ended: restart it (or give its method up), saying why: ``crash``, ``hang`` or ``memory``."""
        w.process.join(0.5)
        code = w.process.exitcode
        self._release(w)
        if w.stopped or self._closed:
            return
        reason, detail = w.end_reason or ("crash", f"its worker process {w.pid} died (exit code {code})")
        if reason == "memory":  # between explanations: no step lost; futile only if it cannot do two
            counts = w.explained_last <= 1
        else:
            counts = True
            w.crashes.append(f"pid {w.pid}: {detail}" if reason == "hang" else f"pid {w.pid}: exit code {code}")
        if counts and w.failures >= self._max_restarts:
            w.failed = f"{detail}; restarted {w.restarts} times already, the method is given up"
        w.failures += counts
        if reason != "memory":
            self._lost_step(w, w.failed or detail + (" and restarted" if reason == "hang" else
                                                     " while explaining this step; it was restarted"))
        self._say(f"{'warning' if reason != 'memory' else 'note'}: {w.method}: {detail}; "
                  f"{'given up' if w.failed else 'restarting it'}")
        entry = self.meta["live"]["workers"][w.method] if self.meta is not None else {}
        entry["crashes"] = list(w.crashes)
        if reason == "memory":
            entry.setdefault("memory_restarts", []).append(detail)
        if w.failed:
            entry["failed"] = w.failed
            with self._cond:
                self._cond.notify_all()
        else:
            w.restarts += 1
            w.reasons[reason] = w.reasons.get(reason, 0) + 1
            entry["restarts"], entry["restart_reasons"] = w.restarts, dict(w.reasons)
            self._start(w)
        self._save_meta_quietly()

    def _save_meta_quietly(self) -> None:
        """``run.json`` now (a restart: the page and a killed session's folder show it); at worst, at close."""
        try:
            self._save_meta()
        except (OSError, RuntimeError, TypeError, ValueError):  # e.g. the loop adding a key at this moment
            pass

    def _release(self, w: WorkerHandle) -> None:
        for obj in (w.conn,):
            try:
                obj.close()
            except Exception:  # noqa: BLE001
                pass
        if w.wake is not None:
            try:
                os.close(w.wake.w)
            except OSError:
                pass
        w.conn, w.wake = None, None
