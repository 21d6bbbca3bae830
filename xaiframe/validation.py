"""Parameter checks shared by explainers' ``_validate_params`` (same messages everywhere)."""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["is_int", "check_random_state"]


def is_int(v: Any) -> bool:
    """An integer that is not a bool (``True`` is an ``int`` to Python, not a count to us)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def check_random_state(value: Any) -> None:
    """``None`` or a non-negative int, else ``ValueError`` naming the parameter."""
    if value is not None and (not is_int(value) or value < 0):
        raise ValueError(f"random_state must be None or a non-negative int, got {value!r}")
