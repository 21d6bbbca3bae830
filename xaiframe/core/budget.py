"""Time budgets for *anytime* explainers: the ``time_budget_s`` parameter and what an explanation says about it.

An explainer with a ``time_budget_s`` parameter accepts ``None`` (no budget:
it does exactly what it did without the parameter), a number of seconds in
``(0, MAX_BUDGET_S]`` or ``"auto"``. The budget is read at explain time, never
baked in at fit: a live engine may ``set_params(time_budget_s=0.02)`` on an
explainer fitted with ``"auto"``. ``"auto"`` outside live mode is the
domain's control period (``control_period_s``, stored at fit as
``control_period_s_``); when the domain does not declare one, ``"auto"``
means no budget.

With a budget in force an explanation's ``extras`` carry
:func:`budget_extras`: ``time_budget_s``, ``elapsed_s`` (the explain call's
own time on the monotonic clock), ``budget_met`` and ``quality`` (a
method-specific dict saying how good the answer is).

Aiming below the period. ``"auto"`` offline resolves to the whole control
period, but the runner's own work on a step (the agent's call, recording the
explanation) is inside the same period, so an explainer that spends all of it
misses the deadline (measured: ``shap_kernel`` on Hopper-v5's 8 ms). An
explainer may therefore *aim* at :func:`aim_budget`: for ``"auto"``
:data:`AUTO_BUDGET_FRACTION` (80 %) of the period, for a number the number
itself (a live engine that sets one has already allowed for its own
overhead). ``time_budget_s`` in the extras stays the budget of
:func:`resolve_budget` (the deadline, against which ``budget_met`` is
judged); an explainer that aims lower says so in its extras
(``shap_kernel``: ``budget_target_s`` and ``budget_auto_fraction``).

Tolerance. A budget is *met* when ``elapsed <= budget * (1 + BUDGET_REL_TOL)
+ BUDGET_ABS_TOL_S`` (10 % + 2 ms). An anytime explainer decides between
batches of work, from the time the batches so far took, whether one more
fits; a batch can overrun its estimate, the last bookkeeping (a small
least-squares solve, building the record) comes after the last decision, and
a loaded 2-core machine preempts a process for a millisecond or more now and
then. 10 % covers the estimate's error on long budgets, 2 ms the fixed costs
and scheduler noise on short ones. Every method also has a minimum amount of
work it does whatever the budget (e.g. Kernel SHAP's singleton coalitions):
a budget below it is reported as not met rather than answered with nothing.
"""
from __future__ import annotations

import math
import time
from typing import Any

from xaiframe.core.validation import short_repr

__all__ = ["MAX_BUDGET_S", "BUDGET_REL_TOL", "BUDGET_ABS_TOL_S", "AUTO_BUDGET_FRACTION", "check_budget_param",
           "resolve_budget", "aim_budget", "control_period_of", "within_budget", "Deadline", "budget_extras"]

#: longest budget accepted, in seconds (an hour: beyond it a "budget" is a typo)
MAX_BUDGET_S = 3600.0
#: relative part of the tolerance of :func:`within_budget`
BUDGET_REL_TOL = 0.10
#: absolute part of the tolerance of :func:`within_budget`, seconds
BUDGET_ABS_TOL_S = 0.002
#: share of the control period :func:`aim_budget` gives an explainer under offline ``"auto"`` (the rest is the
#: runner's: the agent's call and recording the explanation happen inside the same period)
AUTO_BUDGET_FRACTION = 0.8

_clock = time.perf_counter  # monotonic, the finest clock Python has


def check_budget_param(value: Any, name: str = "time_budget_s") -> None:
    """``None``, ``"auto"`` or a finite number of seconds in ``(0, MAX_BUDGET_S]`` (not a bool), else ``ValueError``."""
    if value is None or (isinstance(value, str) and value == "auto"):
        return
    ok = False
    if isinstance(value, (int, float)) and not isinstance(value, bool) or _is_numpy_number(value):
        try:
            v = float(value)
        except (OverflowError, ValueError, TypeError):
            v = float("nan")
        ok = math.isfinite(v) and 0.0 < v <= MAX_BUDGET_S
    if not ok:
        raise ValueError(f"{name} must be None, 'auto' or a number of seconds in (0, {MAX_BUDGET_S:g}], "
                         f"got {short_repr(value)}")


def _is_numpy_number(value: Any) -> bool:
    try:
        import numpy as np
    except ImportError:  # pragma: no cover - numpy is a dependency
        return False
    return isinstance(value, (np.integer, np.floating)) and not isinstance(value, np.bool_)


def control_period_of(domain: Any) -> float | None:
    """The domain's ``control_period_s`` when it is a finite positive number, else ``None`` (unknown)."""
    cp = getattr(domain, "control_period_s", None)
    try:
        v = float(cp) if cp is not None and not isinstance(cp, bool) else float("nan")
    except (TypeError, ValueError, OverflowError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def resolve_budget(value: Any, control_period_s: float | None) -> float | None:
    """The budget in seconds for ``time_budget_s=value``, or ``None`` for no budget.

    ``"auto"`` is ``control_period_s`` (``None`` when that is unknown); the
    value is checked again here because a live engine sets it with
    ``set_params``, which does not validate.
    """
    if value is None:
        return None
    check_budget_param(value)
    if isinstance(value, str):
        return None if control_period_s is None else float(control_period_s)
    return float(value)


def aim_budget(value: Any, control_period_s: float | None, fraction: float = AUTO_BUDGET_FRACTION) -> float | None:
    """The seconds an explainer should aim at for ``time_budget_s=value``, or ``None`` for no budget.

    ``"auto"`` is ``fraction`` (default :data:`AUTO_BUDGET_FRACTION`, 80 %) of ``control_period_s``
    (``None`` when that is unknown); a number is itself; ``None`` is ``None``. The deadline an explanation
    reports and is judged against stays :func:`resolve_budget`'s.
    """
    budget = resolve_budget(value, control_period_s)
    if budget is None or not isinstance(value, str):
        return budget
    if not (isinstance(fraction, (int, float)) and 0.0 < float(fraction) <= 1.0):
        raise ValueError(f"fraction must be a number in (0, 1], got {short_repr(fraction)}")
    return float(fraction) * budget


def within_budget(budget_s: float, elapsed_s: float) -> bool:
    """``elapsed_s <= budget_s * (1 + BUDGET_REL_TOL) + BUDGET_ABS_TOL_S``: the budget counts as met."""
    return elapsed_s <= budget_s * (1.0 + BUDGET_REL_TOL) + BUDGET_ABS_TOL_S


class Deadline:
    """A budget running from construction on the monotonic clock; ``budget_s=None`` never expires."""

    __slots__ = ("budget_s", "start")

    def __init__(self, budget_s: float | None, start: float | None = None) -> None:
        self.budget_s = budget_s
        self.start = _clock() if start is None else float(start)

    def elapsed(self) -> float:
        """Seconds since the start."""
        return _clock() - self.start

    def remaining(self) -> float:
        """Seconds left (negative once over, ``inf`` without a budget)."""
        if self.budget_s is None:
            return math.inf
        return self.budget_s - (_clock() - self.start)

    def expired(self) -> bool:
        """Whether the budget is used up."""
        return self.remaining() <= 0.0

    def met(self) -> bool:
        """Whether the time so far is within the budget's tolerance (:func:`within_budget`); ``True`` without one."""
        return self.budget_s is None or within_budget(self.budget_s, self.elapsed())


def budget_extras(budget: float, elapsed: float, met: bool, quality: dict[str, Any]) -> dict[str, Any]:
    """The extras every budgeted explanation carries (JSON-serialisable: plain floats, bools and the dict)."""
    return {"time_budget_s": float(budget), "elapsed_s": float(elapsed), "budget_met": bool(met),
            "quality": dict(quality)}
