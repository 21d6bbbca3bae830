"""Checks shared by the CLI, the runner and explainers' ``_validate_params`` (same messages everywhere)."""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["is_int", "short_repr", "error_text"]


def is_int(v: Any) -> bool:
    """An integer that is not a bool (``True`` is an ``int`` to Python, not a count to us)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def error_text(exc: BaseException) -> str:
    """``"Type: message"`` of an exception on one line, at most 500 characters (what records and logs show)."""
    try:
        text = str(exc)
    except Exception:  # noqa: BLE001 - an exception whose message itself fails must not end the run
        text = "(its message could not be formatted)"
    return f"{type(exc).__name__}: {text}".replace("\n", " ")[:500]


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters (a message must not print a megabyte of input)."""
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real problem
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."
