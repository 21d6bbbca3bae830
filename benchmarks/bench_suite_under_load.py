"""The test suite (or a part of it) run while the CPUs are kept busy: does it still pass, and how long does it take?

Tests assert behaviour, not speed (issue 23 item 5), so they must pass on a machine that something else keeps
busy, as CI's 2-core machine often is. This script shows it: it starts a CPU load, runs pytest on the chosen
tests, and prints pass/fail, pytest's summary line, the wall time and the load average measured while the
tests ran; with ``--idle-first`` it runs the same tests without load first, for the comparison.

The load (``--load``):

* ``stress-ng`` (the default when it is installed, ``apt-get install stress-ng``): ``stress-ng --cpu N``,
  N = ``--hogs`` (default 2 x the CPUs this process may use: load ~4 on top of the tests on a 2-core machine);
* ``python``: N processes spinning in a pure-Python loop (what ``stress-ng --cpu`` does, without it);
* ``copies``: N - 1 more copies of the same pytest command at the same time (the suite against itself), each
  in its own temporary directory; every copy's result is printed;
* ``none``: no load.

The hogs run at the default priority (nice 0), like the tests: nothing is held back in the tests' favour.
They are this script's own children, stopped when it ends (also on Ctrl-C).

Usage::

    python benchmarks/bench_suite_under_load.py                       # the live tests under stress-ng --cpu 4
    python benchmarks/bench_suite_under_load.py --idle-first          # the same, first without load
    python benchmarks/bench_suite_under_load.py --load copies --hogs 2 tests/test_live_session.py
    python benchmarks/bench_suite_under_load.py --all                 # the whole suite (slow: ~15-30 min loaded)
    python benchmarks/bench_suite_under_load.py --json out.json -- -m "not realtime" tests/

Arguments after the options (or after ``--``) go to pytest as they are; without any, the live tests
(:data:`LIVE_TESTS`). Exit status: 0 when every run passed, 1 otherwise. Not run by CI.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: what runs without test arguments: every test file of live mode
LIVE_TESTS = ["tests/test_live_session.py", "tests/test_live_watchdog.py", "tests/test_live_cli.py",
              "tests/test_live_page_browser.py"]


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _spin() -> None:  # a CPU hog: the busy loop stress-ng --cpu would run
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF


class Load:
    """The CPU load of one run: started on entry, stopped (its processes only) on exit."""

    def __init__(self, kind: str, hogs: int) -> None:
        self.kind, self.hogs = kind, hogs
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "Load":
        if self.kind == "stress-ng":
            self.procs.append(subprocess.Popen(["stress-ng", "--cpu", str(self.hogs), "--quiet"],
                                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                               start_new_session=True))
        elif self.kind == "python":
            code = f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); " \
                   f"from bench_suite_under_load import _spin; _spin()"
            for _ in range(self.hogs):
                self.procs.append(subprocess.Popen([sys.executable, "-c", code], start_new_session=True))
        time.sleep(1.0 if self.procs else 0.0)  # let the hogs get going
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)  # its own session: stress-ng's workers are in it too
                except OSError:
                    p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except OSError:
                    p.kill()
                p.wait(10)


class LoadSampler(threading.Thread):
    """The 1-minute load average every few seconds while the tests run."""

    def __init__(self, every_s: float = 5.0) -> None:
        super().__init__(daemon=True)
        self.every_s, self.samples = every_s, []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(self.every_s):
            try:
                self.samples.append(os.getloadavg()[0])
            except OSError:
                pass


def _summary_line(out: str) -> str:
    for line in reversed(out.strip().splitlines()):
        if (" passed" in line or " failed" in line or " error" in line) and " in " in line:
            return line.strip("= ").strip()
    return "(no pytest summary line)"


def run_tests(pytest_args: list[str], load: str, hogs: int, timeout_s: float) -> list[dict]:
    """One run of ``pytest pytest_args`` under ``load``; a result per pytest process (several for ``copies``)."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *pytest_args]
    copies = max(1, hogs + 1) if load == "copies" else 1
    sampler = LoadSampler()
    with Load(load if load != "copies" else "none", hogs), tempfile.TemporaryDirectory() as tmp:
        load0 = os.getloadavg()[0]
        sampler.start()
        t0 = time.monotonic()
        procs = []
        for i in range(copies):  # each copy its own pytest temporary folders
            env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
            base = Path(tmp) / f"copy{i}"
            base.mkdir()
            procs.append(subprocess.Popen([*cmd, f"--basetemp={base / 'pytest'}"], cwd=ROOT, env=env, text=True,
                                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
        results = []
        for i, p in enumerate(procs):
            try:
                out, _ = p.communicate(timeout=max(1.0, timeout_s - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
                out += f"\n(timed out after {timeout_s:g} s)"
            results.append({"copy": i, "returncode": p.returncode, "wall_s": time.monotonic() - t0,
                            "summary": _summary_line(out), "output_tail": out.strip().splitlines()[-40:]})
        sampler.stop.set()
        samples = sampler.samples or [os.getloadavg()[0]]
        for r in results:
            r.update(load=load, hogs=hogs if load != "none" else 0, cpus=_cpus(), loadavg_start=load0,
                     loadavg_mean=sum(samples) / len(samples), loadavg_max=max(samples), passed=r["returncode"] == 0,
                     command=" ".join(cmd[2:]))
        return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--load", choices=["auto", "stress-ng", "python", "copies", "none"], default="auto",
                    help="what keeps the CPUs busy (default: stress-ng when installed, else python)")
    ap.add_argument("--hogs", type=int, default=None,
                    help="CPU hogs (stress-ng --cpu N / python processes), or extra pytest copies for --load copies "
                         "(default: 2 x the CPUs, 1 extra copy)")
    ap.add_argument("--idle-first", action="store_true", help="run the same tests without load first")
    ap.add_argument("--all", action="store_true", help="the whole suite (tests/) instead of the live tests")
    ap.add_argument("--timeout", type=float, default=3600.0, help="give up on a run after this many seconds")
    ap.add_argument("--json", type=Path, default=None, help="also write the results to this file")
    args, pytest_args = ap.parse_known_args(argv)
    pytest_args = [a for a in pytest_args if a != "--"] or (["tests"] if args.all else list(LIVE_TESTS))
    load = args.load
    if load == "auto":
        load = "stress-ng" if shutil.which("stress-ng") else "python"
    if load == "stress-ng" and not shutil.which("stress-ng"):
        ap.error("stress-ng is not installed (apt-get install stress-ng), use --load python")
    hogs = args.hogs if args.hogs is not None else (1 if load == "copies" else 2 * _cpus())

    print(f"{_cpus()} CPUs; load now {os.getloadavg()[0]:.2f}; pytest {' '.join(pytest_args)}", flush=True)
    plan = ([("none", 0)] if args.idle_first else []) + [(load, hogs)]
    results: list[dict] = []
    for kind, n in plan:
        what = "no load" if kind == "none" else ("%d extra pytest cop%s" % (n, "y" if n == 1 else "ies")
                                                if kind == "copies" else f"{kind} --cpu {n}")
        print(f"\n== {what} ...", flush=True)
        for r in run_tests(pytest_args, kind, n, args.timeout):
            r["what"] = what
            results.append(r)
            print(f"   {'PASS' if r['passed'] else 'FAIL'}  copy {r['copy']}  wall {r['wall_s']:.0f} s  load avg "
                  f"{r['loadavg_mean']:.1f} (max {r['loadavg_max']:.1f})  {r['summary']}", flush=True)
            if not r["passed"]:
                print("      " + "\n      ".join(r["output_tail"][-25:]))

    print("\n| load | copy | load avg mean (max) | wall | result |")
    print("| --- | --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['what']} | {r['copy']} | {r['loadavg_mean']:.1f} ({r['loadavg_max']:.1f}) | {r['wall_s']:.0f} s "
              f"| {'PASS' if r['passed'] else 'FAIL'}: {r['summary']} |")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0 if all(r["passed"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
