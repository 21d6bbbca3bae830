"""The checks of :meth:`LiveSession.submit <xaiframe.live.LiveSession.submit>`'s arguments besides the state.

Each either returns the value as the session stores it or raises, before
anything is published: ``TypeError`` for a value of the wrong kind (a bool
where a number or an integer is meant - ``True`` is an ``int`` to Python, not
a step to us - a string, ``None``), ``ValueError`` for one of the right kind
out of range (a negative step, a non-finite or future time, an action of the
wrong length). Nothing overflows on the way in: a time is refused before it
is turned into nanoseconds, a step beyond :data:`MAX_LABEL` before it meets
the shared memory's int64.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from xaiframe.core.validation import is_int, short_repr
from xaiframe.live.watchdog import is_real_number

__all__ = ["MAX_LABEL", "FUTURE_SLACK_S", "check_label", "state_time_ns", "check_reward", "check_action"]

#: largest episode or step number (the largest a run folder's records are read back with)
MAX_LABEL = 10**12
#: how far after ``submit`` was called a state's time ``t`` may lie (the rounding of a ``time.monotonic()``
#: value read just before, even as a float32 after weeks of uptime): a later one is another clock's
#: (``time.time()`` is ~1.7e9 s, ``time.monotonic()`` the seconds since boot) or a typo
FUTURE_SLACK_S = 1.0


def check_label(value: Any, name: str) -> int:
    """``episode`` or ``step``: an integer (not a bool) from 0 to :data:`MAX_LABEL`."""
    if not is_int(value):
        raise TypeError(f"{name} must be an integer (not a bool), got {short_repr(value)} "
                        f"({type(value).__name__})")
    if not 0 <= value <= MAX_LABEL:
        raise ValueError(f"{name} must be from 0 to {MAX_LABEL:,}, got {short_repr(value)}")
    return int(value)


def state_time_ns(t: Any, now_ns: int) -> int:
    """``t`` (``time.monotonic()`` seconds; ``None``: now) as nanoseconds: finite, not negative, not after now."""
    if t is None:
        return now_ns
    if not is_real_number(t):
        raise TypeError(f"t must be a time.monotonic() value in seconds (a real number, not a bool), got "
                        f"{short_repr(t)} ({type(t).__name__})")
    v = float(t)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"t must be a finite, non-negative time.monotonic() value in seconds, got {short_repr(t)}")
    if v > now_ns * 1e-9 + FUTURE_SLACK_S:
        raise ValueError(f"t={short_repr(t)} lies after now (time.monotonic() = {now_ns * 1e-9:.3f}): a state's time "
                         f"is a time.monotonic() value from before submit (time.time() is another clock)")
    return int(round(v * 1e9))


def check_reward(reward: Any) -> float:
    """``reward``: a real number, not a bool (NaN: unknown, the default)."""
    if not is_real_number(reward):
        raise TypeError(f"reward must be a real number (not a bool), got {short_repr(reward)} "
                        f"({type(reward).__name__})")
    return float(reward)


def check_action(action: Any, names: Sequence[str]) -> np.ndarray:
    """``action``: ``len(names)`` finite real numbers (physical units), as a float64 vector."""
    n = len(names)
    want = f"action must be {n} finite number{'s' if n != 1 else ''} ({', '.join(names)})"
    try:
        arr = np.asarray(action)
    except (TypeError, ValueError, OverflowError) as exc:  # ragged nested lists, ints beyond int64
        raise ValueError(f"{want}, got {type(action).__name__}: {exc}") from None
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{want}, got {short_repr(action)} of dtype {arr.dtype}")
    try:
        a = arr.astype(np.float64).reshape(-1)
    except OverflowError as exc:
        raise ValueError(f"{want}, got {short_repr(action)}: {exc}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{want}, got {short_repr(action)} of shape {np.shape(action)}")
    return a
