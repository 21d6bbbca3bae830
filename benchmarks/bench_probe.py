"""Which speed state the machine is in right now: the median time of a fixed pure-Python loop.

The 2-core VM the benchmark figures come from has a normal and a slow state (1.5-2x, minutes at a time, with
nothing else running); read absolute times only beside this probe's figure, taken just before.

    python benchmarks/bench_probe.py [--rounds 200]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

#: the probe's median in each state on the machine of benchmarks/README.md (µs)
NORMAL_US, SLOW_US = 680, 1350


def loop() -> int:
    s = 0
    for i in range(20_000):
        s += i
    return s


def probe_us(rounds: int = 200) -> float:
    """Median µs of :func:`loop` over ``rounds`` calls."""
    times = []
    for _ in range(rounds):
        t = time.perf_counter_ns()
        loop()
        times.append((time.perf_counter_ns() - t) / 1e3)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=200)
    args = ap.parse_args(argv)
    us = probe_us(args.rounds)
    state = "normal" if us < (NORMAL_US + SLOW_US) / 2 else "slow"
    print(f"probe: {us:.0f} µs a loop -> {state} state (normal ~{NORMAL_US}, slow ~{SLOW_US} µs on the benchmarks' "
          f"machine); load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
