"""Progress of a run: a bar on a terminal, plain lines in a log file (:mod:`xaiframe.core.progress`), or nothing."""
from __future__ import annotations

from typing import Any

from xaiframe.core.progress import progress_bar as core_progress_bar


def progress_bar(total: int | None, enabled: bool, desc: str) -> Any:
    """The run's steps: a tqdm bar on a terminal, a line every 10 s when stderr is a log, nothing when off."""
    return core_progress_bar(total, desc, bool(enabled), "step")
