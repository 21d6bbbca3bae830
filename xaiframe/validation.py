"""Checks shared by the CLI, the runner and explainers' ``_validate_params`` (same messages everywhere)."""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["is_int", "short_repr"]


def is_int(v: Any) -> bool:
    """An integer that is not a bool (``True`` is an ``int`` to Python, not a count to us)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters (a message must not print a megabyte of input)."""
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real problem
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."
