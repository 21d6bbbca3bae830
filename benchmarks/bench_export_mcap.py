"""MCAP export rate and memory on a large synthetic run folder (``xaiframe export RUN --mcap OUT.mcap``).

Writes a run folder of ``--steps`` steps (episodes of ``--episode-steps``) with one method. By default the
method is a surrogate attribution method (its attributions, base, prediction and trust/gap columns, like
the LMT's), so every step gives 4 messages: state, action, attributions, trust. The folder is written with
the run library's own writers, so it is in the exact format. Then, each in a fresh process:

* ``read``: the run library's readers alone (:func:`read_run`, :func:`read_fallbacks`): seconds and
  peak RSS, i.e. what holding the run's tables costs;
* ``export``: :func:`xaiframe.export.mcap.export_run`, the whole path: wall and CPU seconds, run-folder rows
  per second (trajectory + records rows in), messages per second out, output size, and peak RSS (``VmHWM``).

CPU seconds (the process's own) move less than wall seconds when other jobs share the cores.

The difference between the two peaks is what the export adds beyond the tables. ::

    python benchmarks/bench_export_mcap.py [--steps 200000] [--shape pendulum|docking] [--live]
                                           [--compression zstd|lz4|none] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SHAPES = {"pendulum": (("x", "y", "theta_dot"), ("torque",)),
          "docking": (("x~", "y~", "psi~", "u", "v", "r", "l", "d_obs", "psi~_obs"), ("f1", "f2", "f3", "a1", "a2"))}


def _mib(key: str) -> float:
    """``VmHWM``/``VmRSS`` of this process in MiB (Linux)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


class _Domain:
    def __init__(self, features, outputs):
        import numpy as np

        self.feature_names, self.action_names = features, outputs
        self.state_low, self.state_high = -np.ones(len(features)), np.ones(len(features))
        self.action_low, self.action_high = -np.ones(len(outputs)), np.ones(len(outputs))


def make_run(path: Path, steps: int, episode_steps: int, shape: str, live: bool) -> float:
    """The synthetic run folder; returns the seconds it took to write."""
    import numpy as np

    from xaiframe import AttributionExplanation
    from xaiframe.run.folder import base_run_meta
    from xaiframe.run.records import RecordWriter, TrajectoryWriter, write_json
    from xaiframe.run.trust import Assessment, verdict

    t0 = time.perf_counter()
    features, outputs = SHAPES[shape]
    nf, no = len(features), len(outputs)
    path.mkdir(parents=True)
    meta = base_run_meta(_Domain(features, outputs), env_name=f"synthetic-{shape}", agent_name="synthetic", seed=0,
                         control_period_s=0.05, trust_threshold=0.05)
    meta["methods"] = {"lmt": {"kind": "attribution", "tags": {"surrogate": True}}}
    if live:
        meta["live"] = {"period_s": 0.05, "speed": 1.0, "workers": {}}
    write_json(path / "run.json", meta)
    traj = TrajectoryWriter(path / "trajectory.csv", features, outputs)
    rec = RecordWriter(path / "records" / "lmt.csv", "lmt", "attribution", features, outputs, surrogate=True,
                       live=live)
    rng = np.random.default_rng(0)
    block = 10_000
    wall = time.time_ns()
    for start in range(0, steps, block):
        n = min(block, steps - start)
        X, A = rng.normal(size=(n, nf)), np.tanh(rng.normal(size=(n, no)))
        ATT, P = rng.normal(size=(n, no, nf)) * 0.1, A + rng.normal(size=(n, no)) * 0.03
        for k in range(n):
            i = start + k
            ep, step = divmod(i, episode_steps)
            sim = step * 0.05
            traj.write(ep, step, sim, float(-X[k, 0] ** 2), X[k], A[k])
            e = AttributionExplanation("lmt", X[k], ATT[k], np.zeros(no), features, outputs, prediction=P[k])
            gap = P[k] - A[k]
            pct = np.abs(gap) / 2.0 * 100
            trusted, reason = verdict(pct, outputs, 0.05)
            w0 = wall + i * 50_000_000
            rec.write(ep, step, sim, w0 + 1000, w0 + 61000, 6e-5, X[k], A[k], e,
                      assessment=Assessment(gap, pct, trusted, reason),
                      live=(w0, 6.1e-5, 0, 1234) if live else None)
    traj.close()
    rec.close()
    return time.perf_counter() - t0


def child(mode: str, run_dir: str, out: str, compression: str) -> None:
    """One measurement in this (fresh) process; prints a JSON line."""
    from xaiframe.export.mcap import export_run
    from xaiframe.run.records import read_fallbacks, read_run

    base = _mib("VmRSS")
    t0, c0 = time.perf_counter(), time.process_time()
    result: dict = {}
    if mode == "read":
        meta, traj, records = read_run(run_dir)
        read_fallbacks(run_dir, meta)
        result["rows"] = len(traj) + sum(len(df) for df in records.values())
    else:
        result = export_run(run_dir, out, overwrite=True, compression=compression)
    result.update(mode=mode, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0,
                  rss_after_imports_mib=base, peak_rss_mib=_mib("VmHWM"))
    print(json.dumps(result))


def _run_child(mode: str, run_dir: Path, out: Path, compression: str = "zstd") -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", mode, str(run_dir), str(out), compression],
                          capture_output=True,
                          text=True, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--episode-steps", type=int, default=1000)
    ap.add_argument("--shape", choices=sorted(SHAPES), default="pendulum",
                    help="feature/output names: pendulum (3 features, 1 output), docking (9 features, 5 outputs)")
    ap.add_argument("--live", action="store_true", help="a live run (state_time_ns; adds the staleness topic)")
    ap.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                    help="the MCAP chunks' compression (export_run's compression)")
    ap.add_argument("--keep", help="write the run folder and the .mcap here and keep them (default: a temp dir)")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    with tempfile.TemporaryDirectory(prefix="bench-export-") as tmp:
        where = Path(args.keep) if args.keep else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        run_dir, out = where / "run", where / "run.mcap"
        gen_s = make_run(run_dir, args.steps, args.episode_steps, args.shape, args.live)
        csv_mb = sum(p.stat().st_size for p in run_dir.rglob("*.csv")) / 1e6
        read = _run_child("read", run_dir, out)
        exp = _run_child("export", run_dir, out, args.compression)
        rows = read["rows"]
        figures = {
            "steps": args.steps, "shape": args.shape, "live": args.live, "compression": args.compression,
            "csv_mb": round(csv_mb, 1),
            "generate_s": round(gen_s, 1), "rows_in": rows, "messages_out": exp["messages"],
            "topics": exp["topics"], "mcap_mb": round(exp["bytes"] / 1e6, 1),
            "read_s": round(read["wall_s"], 2), "read_cpu_s": round(read["cpu_s"], 2),
            "export_s": round(exp["wall_s"], 2), "export_cpu_s": round(exp["cpu_s"], 2),
            "rows_per_s": round(rows / exp["wall_s"]), "messages_per_s": round(exp["messages"] / exp["wall_s"]),
            "rows_per_cpu_s": round(rows / exp["cpu_s"]), "messages_per_cpu_s": round(exp["messages"] / exp["cpu_s"]),
            "messages_per_cpu_s_writing": round(exp["messages"] / max(1e-9, exp["cpu_s"] - read["cpu_s"])),
            "rss_after_imports_mib": round(exp["rss_after_imports_mib"]),
            "peak_rss_read_only_mib": round(read["peak_rss_mib"]), "peak_rss_export_mib": round(exp["peak_rss_mib"]),
            "export_adds_mib": round(exp["peak_rss_mib"] - read["peak_rss_mib"]),
        }
    print(f"synthetic {args.shape} run{' (live)' if args.live else ''}: {args.steps:,} steps, {rows:,} CSV rows "
          f"({figures['csv_mb']} MB; written in {figures['generate_s']} s)")
    print(f"  read only : {figures['read_s']:.2f} s ({figures['read_cpu_s']:.2f} CPU s), peak RSS "
          f"{figures['peak_rss_read_only_mib']} MiB (after imports {figures['rss_after_imports_mib']} MiB)")
    print(f"  export    : {figures['export_s']:.2f} s ({figures['export_cpu_s']:.2f} CPU s) -> "
          f"{figures['messages_out']:,} messages, {figures['mcap_mb']} MB MCAP ({args.compression})")
    print(f"  rate      : {figures['rows_per_s']:,} rows/s, {figures['messages_per_s']:,} messages/s wall; per CPU s "
          f"{figures['rows_per_cpu_s']:,} rows, {figures['messages_per_cpu_s']:,} messages "
          f"({figures['messages_per_cpu_s_writing']:,} messages excluding the read)")
    print(f"  peak RSS  : {figures['peak_rss_export_mib']} MiB ({figures['export_adds_mib']:+} MiB beyond the "
          f"readers' own peak)")
    print("  topics    : " + ", ".join(f"{k} {v:,}" for k, v in figures["topics"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
