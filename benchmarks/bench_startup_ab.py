"""CLI start-up of this tree against another checkout, interleaved in fresh processes (median of ``--runs``).

``--before DIR``: a folder whose entries are the other tree's packages under their import names (``xaiframe``,
``xaiframe_lmt``, ...: symbolic links into its ``xaiframe/``, ``plugins/*`` and ``envs/``); it goes first on
``PYTHONPATH``, so the same interpreter and installed libraries run both. Interleaving keeps a busy machine's
drift out of the ratio::

    python benchmarks/bench_startup_ab.py --before /tmp/origpath [--runs 21]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}  # as an install runs: bytecode cached
COMMANDS = (["--help"], ["plugins"], ["envs"], ["compare", "--help"])


def once(argv: list[str], before: str | None) -> float:
    env = dict(ENV, **({"PYTHONPATH": before} if before else {}))
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "xaiframe", *argv], env=env, cwd="/tmp", stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, help="the other tree's packages under their import names")
    p.add_argument("--runs", type=int, default=21)
    args = p.parse_args()
    for argv in COMMANDS:
        once(argv, None), once(argv, args.before)  # warm-up: caches and bytecode of both
        after, before = [], []
        for _ in range(args.runs):
            after.append(once(argv, None))
            before.append(once(argv, args.before))
        a, b = statistics.median(after), statistics.median(before)
        print(f"xaiframe {' '.join(argv):14s} before {b * 1e3:6.0f} ms  after {a * 1e3:6.0f} ms  ratio {a / b:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
