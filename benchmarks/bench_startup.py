"""How fast the CLI starts and how much memory a docking comparison takes (issue 15, part 5).

Wall time of ``xaiframe --help``, ``xaiframe plugins`` and ``xaiframe envs`` (fresh processes, median of
``--runs``), beside a bare ``python -c pass`` and ``python -c "import torch"`` measured in the same run (the
interpreter's floor, and what torch alone used to add), with the heavy libraries each listing command
loaded; then the peak resident memory (``ru_maxrss`` of the child) of ``xaiframe compare --env docking``
with every installed explainer on ``--steps`` steps (the fit is what peaks; the records stream to disk).
Children run as an installed package runs: with bytecode caching on (``PYTHONDONTWRITEBYTECODE`` is dropped
from their environment; this machine's shells set it, and then every start compiles some 60 modules from
source, 0.35 s) and after one warm-up run. Targets: ``--help`` ≤ 0.3 s, ``plugins`` ≤ 0.5 s, no torch/pandas/matplotlib/scipy in the listing commands,
docking ``compare`` peak RSS ≤ 500 MiB::

    python benchmarks/bench_startup.py [--runs 7] [--steps 5] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

HEAVY = ("torch", "pandas", "matplotlib", "scipy")
_PROBE = ("import json, sys\nfrom xaiframe.cli.main import main\ntry:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
          "print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r}))), file=sys.stderr)\n")


ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def wall(cmd: list[str], runs: int) -> float:
    """Median wall seconds of ``cmd`` in fresh processes (output discarded), after one warm-up run."""
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, env=ENV)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, env=ENV)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def heavy_loaded(argv: list[str]) -> list[str]:
    out = subprocess.run([sys.executable, "-c", _PROBE.format(argv=argv, heavy=HEAVY)], capture_output=True,
                         text=True, check=True, env=ENV)
    return json.loads(out.stderr.strip().splitlines()[-1])


def peak_rss_mib(cmd: list[str]) -> tuple[float, float]:
    """Peak RSS (MiB) and wall seconds of ``cmd`` run alone as this process's only child."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, env=ENV)
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if peak < before:  # pragma: no cover - ru_maxrss is a maximum over children
        raise RuntimeError("ru_maxrss went down")
    return peak / 1024.0, time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=7, help="fresh processes per timing (median; default 7)")
    p.add_argument("--steps", type=int, default=5, help="docking compare steps for the memory figure (default 5)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    args = p.parse_args(argv)
    exe = [sys.executable, "-m", "xaiframe"]
    res: dict = {"runs": args.runs, "load_1min": os.getloadavg()[0], "cores": os.cpu_count()}
    res["python_s"] = wall([sys.executable, "-c", "pass"], args.runs)
    res["import_torch_s"] = wall([sys.executable, "-c", "import torch"], args.runs)
    for name, cmd in (("help", ["--help"]), ("plugins", ["plugins"]), ("envs", ["envs"])):
        res[f"{name}_s"] = wall(exe + cmd, args.runs)
        res[f"{name}_heavy"] = heavy_loaded(cmd)
    with tempfile.TemporaryDirectory() as tmp:
        # the first peak_rss_mib call: ru_maxrss of the children is this child's own
        res["compare_docking_rss_mib"], res["compare_docking_s"] = peak_rss_mib(
            exe + ["compare", "--env", "docking", "--steps", str(args.steps), "--out", os.path.join(tmp, "run"),
                   "--no-progress"])
    res["targets"] = {"help <= 0.3 s": res["help_s"] <= 0.3, "plugins <= 0.5 s": res["plugins_s"] <= 0.5,
                      "no heavy import": not (res["help_heavy"] or res["plugins_heavy"] or res["envs_heavy"]),
                      "compare docking <= 500 MiB": res["compare_docking_rss_mib"] <= 500}
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"CLI start-up, median of {args.runs} fresh processes; 1-min load {res['load_1min']:.2f} on "
          f"{res['cores']} cores")
    print(f"  python -c pass          {res['python_s']:6.3f} s")
    print(f"  python -c 'import torch'{res['import_torch_s']:6.3f} s   (for scale)")
    for name in ("help", "plugins", "envs"):
        heavy = ", ".join(res[f"{name}_heavy"]) or "none of " + "/".join(HEAVY)
        print(f"  xaiframe {name:<14} {res[f'{name}_s']:6.3f} s   imports {heavy}")
    print(f"  compare --env docking, {args.steps} steps, every explainer: peak RSS "
          f"{res['compare_docking_rss_mib']:.0f} MiB in {res['compare_docking_s']:.1f} s")
    for target, ok in res["targets"].items():
        print(f"  {'PASS' if ok else 'FAIL'}  {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
