"""The newest state, shared with every worker process: one slot, latest wins, no lock a worker could hold.

The control loop publishes each state into a shared-memory slot (a sequence
number, two clocks, episode and step, the state and the agent's action); a
worker that becomes free copies whatever is newest. States published while a
worker was busy are overwritten, never queued, so a slow explainer cannot
build a backlog and the loop never waits for it.

Why a seqlock and not a ``multiprocessing.Lock``: a worker that crashes (or
is killed by ``close``) while holding a lock would leave it held, and the next
``publish`` would block the control loop for ever. Here the writer never
waits: it bumps a version counter to an odd number, writes, and bumps it to
even; a reader retries when the version was odd or changed while it copied.
Only the session's one control thread writes.

Waking: each worker has a pipe; ``publish`` writes one byte to every
worker's pipe without blocking (a full pipe already means "there is news").
"""
from __future__ import annotations

import multiprocessing as mp
import os
import select
from dataclasses import dataclass

import numpy as np

__all__ = ["StateSlot", "SlotItem", "WakePipe"]

# header layout (int64): version, seq, state time (monotonic ns), state time (wall ns), episode, step, stop flag
_VERSION, _SEQ, _T_MONO, _T_WALL, _EPISODE, _STEP, _STOP = range(7)
_HEADER = 7


@dataclass(frozen=True)
class SlotItem:
    """One published state as a worker copied it."""

    seq: int
    t_mono_ns: int
    t_wall_ns: int
    episode: int
    step: int
    state: np.ndarray
    action: np.ndarray


class StateSlot:
    """Shared memory holding the newest ``(state, action)``; made before the workers fork (or pickled to them)."""

    def __init__(self, n_features: int, n_outputs: int, ctx: mp.context.BaseContext | None = None) -> None:
        ctx = ctx or mp.get_context()
        self.n_features, self.n_outputs = int(n_features), int(n_outputs)
        self._header_raw = ctx.RawArray("q", _HEADER)
        self._data_raw = ctx.RawArray("d", self.n_features + self.n_outputs)
        self._bind()
        self._header[_SEQ] = -1

    def _bind(self) -> None:
        self._header = np.frombuffer(self._header_raw, dtype=np.int64)
        self._data = np.frombuffer(self._data_raw, dtype=np.float64)

    def __getstate__(self) -> dict:
        return {"n_features": self.n_features, "n_outputs": self.n_outputs, "_header_raw": self._header_raw,
                "_data_raw": self._data_raw}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    # ------------------------------------------------------------ the writer (the control thread)
    def publish(self, seq: int, t_mono_ns: int, t_wall_ns: int, episode: int, step: int, state: np.ndarray,
                action: np.ndarray) -> None:
        """Make ``state`` the newest; never blocks."""
        h = self._header
        h[_VERSION] += 1  # odd: writing
        self._data[: self.n_features] = state
        self._data[self.n_features:] = action
        h[_SEQ], h[_T_MONO], h[_T_WALL], h[_EPISODE], h[_STEP] = seq, t_mono_ns, t_wall_ns, episode, step
        h[_VERSION] += 1  # even: consistent

    def request_stop(self) -> None:
        self._header[_STOP] = 1

    # ------------------------------------------------------------ readers (workers)
    @property
    def stopping(self) -> bool:
        return bool(self._header[_STOP])

    @property
    def newest_seq(self) -> int:
        return int(self._header[_SEQ])

    def take(self, after: int) -> SlotItem | None:
        """A consistent copy of the newest state if its ``seq`` is above ``after``, else ``None``."""
        h = self._header
        for _ in range(10_000):
            v0 = int(h[_VERSION])
            if v0 & 1:
                continue
            seq = int(h[_SEQ])
            if seq <= after:
                return None
            head = h[_T_MONO:_STEP + 1].copy()
            data = self._data.copy()
            if int(h[_VERSION]) == v0:
                return SlotItem(seq, int(head[0]), int(head[1]), int(head[2]), int(head[3]),
                                data[: self.n_features], data[self.n_features:])
        return None  # pragma: no cover - a writer rewriting for the whole loop: try again on the next wake


class WakePipe:
    """A pipe whose write end never blocks: ``wake()`` from the session, ``wait(timeout)`` in a worker."""

    def __init__(self) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.w, False)

    def wake(self) -> None:
        try:
            os.write(self.w, b"\0")
        except (BlockingIOError, BrokenPipeError, OSError):
            pass  # full: the worker has news waiting anyway; closed: the worker is gone

    def wait(self, timeout: float) -> None:
        """Block until woken or ``timeout`` s pass; drains pending wake-ups."""
        ready, _, _ = select.select([self.r], [], [], timeout)
        if ready:
            try:
                os.read(self.r, 4096)
            except OSError:
                pass

    def close(self) -> None:
        for fd in (self.r, self.w):
            try:
                os.close(fd)
            except OSError:
                pass
