"""A live run's ``loop.csv``: every tick of the control loop (``phase, tick, scheduled_s, acted_s``), read back
for the report's period-error figure."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from xaiframe.run.csv_io import RunFolderError

#: every tick of both phases, in the run folder
LOOP_FILE = "loop.csv"


LOOP_HEAD = "phase,tick,scheduled_s,acted_s\n"


def read_loop(run_dir: str | Path) -> dict[str, dict[str, np.ndarray]] | None:
    """``{phase: {"scheduled_s": ..., "acted_s": ...}}`` from a live run's ``loop.csv``; ``None`` when there is none.

    A damaged file is a :class:`xaiframe.run.records.RunFolderError`."""
    import pandas as pd

    path = Path(run_dir) / LOOP_FILE
    if not path.is_file():
        return None
    try:
        df = pd.read_csv(path, dtype={"phase": str})
    except (ValueError, OSError) as exc:
        raise RunFolderError(path, None, f"cannot be read: {exc}") from None
    missing = [c for c in ("phase", "tick", "scheduled_s", "acted_s") if c not in df.columns]
    if missing:
        raise RunFolderError(path, None, f"lacks the column(s) {', '.join(missing)}")
    out: dict[str, dict[str, np.ndarray]] = {}
    for phase, g in df.groupby("phase", sort=False):
        try:
            sched = g["scheduled_s"].to_numpy(dtype=np.float64)
            acted = g["acted_s"].to_numpy(dtype=np.float64)
        except (ValueError, TypeError):
            raise RunFolderError(path, str(phase), "holds a time that is not a number") from None
        if not (np.all(np.isfinite(sched)) and np.all(np.isfinite(acted))):
            raise RunFolderError(path, str(phase), "holds a non-finite time")
        out[str(phase)] = {"scheduled_s": sched, "acted_s": acted}
    return out
