"""Two runs' summary.json compared figure by figure, clock readings left out (latency, times, miss rates, costs).

Behaviour is unchanged when every other figure is equal: used to check a refactoring against the tree before it
(the same command, e.g. ``xaiframe compare --env docking``, run in both)::

    python benchmarks/compare_summaries.py BEFORE/summary.json AFTER/summary.json
"""
from __future__ import annotations

import json
import math
import sys
from typing import Any

#: path parts that mark a clock reading (or a figure derived from one)
CLOCK = ("latency", "fit_time", "wall", "started_at", "finished_at", "cost", "budget", "seconds")
CLOCK_LEAVES = ("mean", "p50", "p95", "p99", "max", "min", "std", "miss_rate", "misses", "deadline_miss_rate",
                "run_dir")


def is_clock(path: str) -> bool:
    return any(c in path for c in CLOCK) or path.split(".")[-1] in CLOCK_LEAVES


def differences(a: Any, b: Any, path: str = "") -> tuple[int, list[tuple[str, Any, Any]]]:
    """``(equal figures, [(path, a, b), ...])`` over the non-clock leaves of two JSON values."""
    if isinstance(a, dict) and isinstance(b, dict):
        same, diff = 0, []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                diff.append((f"{path}.{k}", a.get(k, "<missing>"), b.get(k, "<missing>")))
                continue
            s, d = differences(a[k], b[k], f"{path}.{k}")
            same, diff = same + s, diff + d
        return same, diff
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        same, diff = 0, []
        for i, (x, y) in enumerate(zip(a, b)):
            s, d = differences(x, y, f"{path}[{i}]")
            same, diff = same + s, diff + d
        return same, diff
    if is_clock(path):
        return 0, []
    if a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
        return 1, []
    return 0, [(path, a, b)]


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    a, b = (json.load(open(p)) for p in argv)
    same, diff = differences(a, b)
    print(f"{same} figures equal, {len(diff)} differ (clock readings left out)")
    for d in diff:
        print("  ", *d)
    return 0 if not diff else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
