"""The one pattern for names that become file names: explainers, environments, run-folder methods.

An explainer's name is used as ``records/<name>.csv`` and in figure file
names, so it must not be able to climb out of a folder (``../x``) or clash
with the file system's own rules. Names are checked when a plugin registers,
when the runner is given explainers, and when a run folder is read back.
"""
from __future__ import annotations

import re
from typing import Any

__all__ = ["NAME_PATTERN", "is_valid_name", "check_name"]

#: lower-case letter, then lower-case letters, digits or underscores; at most 64 characters
NAME_PATTERN = r"[a-z][a-z0-9_]{0,63}"
_NAME_RE = re.compile(NAME_PATTERN)


def is_valid_name(name: Any) -> bool:
    """True when ``name`` is a ``str`` matching :data:`NAME_PATTERN` in full."""
    return isinstance(name, str) and _NAME_RE.fullmatch(name) is not None


def check_name(name: Any, what: str = "name") -> str:
    """``name`` unchanged, or ``ValueError`` naming ``what`` and the pattern."""
    if not is_valid_name(name):
        raise ValueError(f"{what} {name!r} is not a valid name: use lower-case letters, digits and "
                         f"underscores, starting with a letter, at most 64 characters ({NAME_PATTERN})")
    return name
