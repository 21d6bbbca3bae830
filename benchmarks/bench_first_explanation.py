"""How long a new user waits for the first explanation of their own agent (issue 26 target: <= 60 s).

Runs ``xaiframe compare --gym-id ID --agent ZIP`` (the defaults a user gets, plus any extra arguments) as a
fresh process, and reads from its records when the first explanation of each method ended
(``wall_end_ns`` of its first row) against the moment the process was launched. Printed: seconds to the
first explanation of any method and per method, the fit time of each method (from the run's log), the
whole run's wall time and the machine's load::

    python benchmarks/bench_first_explanation.py [--gym-id Hopper-v5] [--agent benchmarks/agents/hopper_ppo.zip]
        [--steps 200] [-- EXTRA COMPARE ARGS]
"""
from __future__ import annotations

import argparse
import csv
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def first_end_ns(path: Path) -> int | None:
    """``wall_end_ns`` of the first record row of one method's CSV (None when it has none)."""
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            return int(row["wall_end_ns"])
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gym-id", default="Hopper-v5")
    ap.add_argument("--agent", default=str(ROOT / "benchmarks" / "agents" / "hopper_ppo.zip"))
    ap.add_argument("--steps", type=int, default=200, help="steps of the episode (the wait does not depend on it)")
    ap.add_argument("extra", nargs="*", help="more compare arguments (after --)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "xaiframe", "compare", "--gym-id", args.gym_id, "--agent", args.agent,
               "--steps", str(args.steps), "--out", str(out), *args.extra]
        print("$", " ".join(cmd[2:]), flush=True)
        load0 = os.getloadavg()
        t0 = time.time_ns()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        wall = (time.time_ns() - t0) / 1e9
        if proc.returncode != 0:
            sys.exit(f"compare failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
        firsts = {p.stem: first_end_ns(p) for p in sorted((out / "records").glob("*.csv"))}
        log = proc.stdout + proc.stderr
        fits = dict(re.findall(r"^\s+(\S+) fitted in ([0-9.]+) s", log, flags=re.M))
    done = {m: (ns - t0) / 1e9 for m, ns in firsts.items() if ns is not None}
    if not done:
        sys.exit("no method recorded an explanation")
    print(f"load at start {load0[0]:.2f}; whole run {wall:.1f} s")
    print(f"first explanation after {min(done.values()):.1f} s (target <= 60 s: "
          f"{'met' if min(done.values()) <= 60 else 'not met'})")
    for m, s in sorted(done.items(), key=lambda kv: kv[1]):
        print(f"  {m:16s} first explanation at {s:6.1f} s   fit {fits.get(m, '?')} s")


if __name__ == "__main__":
    main()
