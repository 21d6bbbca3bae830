"""What a live session hands back: one finished explanation (:class:`LiveResult`), and the time budget an
``auto`` explainer gets per worker (:func:`auto_budget`)."""
from __future__ import annotations

import math
import os
import time
from typing import Any


class LiveResult:
    """One finished explanation of a live session (or the error instead of one).

    ``explanation`` is unpickled from the worker's bytes the first time it is read (the collector thread
    only passes the bytes on, so it holds the control loop's GIL for as short a time as possible).
    """

    __slots__ = ("method", "seq", "episode", "step", "ok", "error", "state_time", "end_time", "latency_s",
                 "staleness_s", "skipped_before", "worker", "trusted", "trust_reason", "_payload", "_explanation")

    def __init__(self, method: str, seq: int, episode: int, step: int, explanation: Any = None, ok: bool = False,
                 error: str = "", state_time: float = 0.0, end_time: float = 0.0, latency_s: float = 0.0,
                 staleness_s: float = 0.0, skipped_before: int = 0, worker: int = 0, trusted: bool | None = None,
                 trust_reason: str = "", payload: bytes = b"") -> None:
        self.method, self.seq, self.episode, self.step = method, seq, episode, step
        self.ok, self.error = ok, error
        #: the state's time and the explanation's end, ``time.monotonic()`` seconds
        self.state_time, self.end_time = state_time, end_time
        self.latency_s, self.staleness_s = latency_s, staleness_s
        self.skipped_before, self.worker = skipped_before, worker
        self.trusted, self.trust_reason = trusted, trust_reason
        self._payload, self._explanation = payload, explanation

    @property
    def explanation(self) -> Any:
        """The explanation (an :class:`~xaiframe.AttributionExplanation` or counterfactual one), or ``None``."""
        if self._explanation is None and self._payload:
            import pickle

            self._explanation = pickle.loads(self._payload)  # our own worker's bytes, in this process's pipe
            self._payload = b""
        return self._explanation

    @property
    def age_s(self) -> float:
        """Seconds since the explained state was produced (grows while it stays the newest)."""
        return time.monotonic() - self.state_time

    def __repr__(self) -> str:
        return (f"LiveResult({self.method!r}, step={self.step}, ok={self.ok}, staleness_s={self.staleness_s:.4f}, "
                f"skipped_before={self.skipped_before})")


def auto_budget(period_s: float, n_workers: int, n_cpus: int | None = None, share: float = 0.8) -> float:
    """``time_budget_s="auto"`` in live mode: ``share`` of one period divided among the workers sharing a core.

    With ``w`` workers on ``c`` cores, ``ceil(w / c)`` share each core; each
    gets ``share * period_s / ceil(w / c)`` of wall time per explanation, so
    all of them can finish every period; the rest of the period (20 %) is the
    margin for waking, sending and the control loop itself. A live session
    counts as ``w`` only the workers that keep a core busy (not those tagged ``light``).
    """
    n_cpus = n_cpus or usable_cpu_count()
    return share * float(period_s) / max(1, math.ceil(n_workers / max(1, n_cpus)))


def usable_cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1
