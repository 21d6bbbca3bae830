"""Progress of long work: a bar on a terminal (tqdm), nothing when it is turned off."""
from __future__ import annotations

import sys


def progress_bar(total: int | None, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="step", file=sys.stderr, leave=False)
