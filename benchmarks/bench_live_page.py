"""The live page on long runs (issue 23 item 3): how fast a 10 000-step and a day-long (864 000 steps at 10 Hz)
single-method run load, and what the server and the page hold.

Each run folder is synthetic but in the run format (pendulum features, one surrogate method ``lmt`` with a
decision path in ``extras``, live fields, 2 % of the steps untrusted), its CSVs written directly (fast), not
by a runner. For each size:

* the server alone: :class:`xaiframe.server.feed.RunFeed` polled until every byte is read (CPU and wall s),
  its log entries, the items it has built, its peak RSS;
* the page: :func:`xaiframe.server.serve_run` and the page's own scripts in node (``tests/page_harness.js``:
  a minimal DOM, the page's fetch and EventSource to the server): seconds to the first step shown, to the
  whole run read with the timeline's history over all of it, to a step in the middle and to the last step
  after seeking there; what the page holds (blocks, steps, records), the items it received, its JS heap
  and node's peak RSS, and the server process's peak RSS.

``--before DIR`` runs the same against another tree (e.g. ``git archive`` of the commit before this work,
unpacked in DIR): its server (``PYTHONPATH=DIR``) and its page (``DIR/xaiframe/server/static``), each size
with ``--before-timeout`` seconds (default 300) to load; a page that did not load in time is said so.

Usage: ``python benchmarks/bench_live_page.py [--steps 10000,864000] [--out DIR] [--before DIR]``. The run
folders stay in ``--out`` (default: a temporary folder) and are reused when they are there. Figures move
with the machine's load: the 1-minute load average is printed with each.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HARNESS = ROOT / "tests" / "page_harness.js"
FEATURES, ACTIONS = ("x", "y", "theta_dot"), ("torque",)

SCENARIO = textwrap.dedent("""
    const out = {};
    await h.wait(() => xai.snapshot().cur >= 0 && xai.renders > 0, LIMIT);
    out.first_step_s = h.elapsed();
    await h.wait(() => !h.text("mode").includes("reading") && h.text("mode").includes("finished"), LIMIT);
    if (xai.held) await h.wait(() => xai.histories > 0 || xai.held().n <= 1500, LIMIT);
    out.read_s = h.elapsed();
    const n = Number(h.text("position").split("/")[1]);
    out.n = n;
    for (const [name, j] of [["middle", Math.floor(n / 2)], ["end", n - 1]]) {
      const t = h.elapsed();
      xai.seek(j);
      await h.wait(() => xai.snapshot().cur === j && h.text("position").startsWith((j + 1) + " /"), LIMIT);
      out["seek_" + name + "_s"] = h.elapsed() - t;
    }
    out.held = xai.held ? xai.held() : null;
    out.items = xai.items; out.windows = xai.windows; out.errors = xai.errors;
    out.heap_mb = h.heap(); out.node_peak_rss_mb = h.maxRss();
    return out;
""")


def write_run(root: Path, n: int, period: float = 0.1) -> float:
    """A finished live-format pendulum run of ``n`` steps (one episode) in ``root``; returns the seconds taken."""
    from xaiframe.run.folder import base_run_meta
    from xaiframe.run.records import RecordWriter, TrajectoryWriter, write_json

    class Domain:
        feature_names, action_names = FEATURES, ACTIONS
        feature_units, action_units = ("m", "m", "rad/s"), ("N·m",)
        state_low, state_high = np.array([-1.0, -1.0, -8.0]), np.array([1.0, 1.0, 8.0])
        action_low, action_high = np.array([-2.0]), np.array([2.0])

    t0 = time.monotonic()
    root.mkdir(parents=True, exist_ok=True)
    meta = base_run_meta(Domain(), env_name="pendulum", agent_name="synthetic", seed=0, control_period_s=period,
                         trust_threshold=0.05)
    meta["methods"] = {"lmt": {"kind": "attribution", "tags": {"kind": "attribution", "surrogate": True}}}
    meta["live"] = {"period_s": period, "speed": 1.0}
    TrajectoryWriter(root / "trajectory.csv", FEATURES, ACTIONS).close()
    RecordWriter(root / "records" / "lmt.csv", "lmt", "attribution", FEATURES, ACTIONS, surrogate=True,
                 live=True).close()
    rng = np.random.default_rng(0)
    start_ns = time.time_ns()
    with open(root / "trajectory.csv", "a") as ft, open(root / "records" / "lmt.csv", "a") as fr:
        for c0 in range(0, n, 100_000):
            m = min(n, c0 + 100_000) - c0
            idx = np.arange(c0, c0 + m)
            th = 0.1 * idx
            x, y, v = np.cos(th).tolist(), np.sin(th).tolist(), rng.normal(size=m).tolist()
            a = np.clip(np.sin(0.3 * idx) * 2, -2, 2).tolist()
            lat = rng.uniform(1e-4, 3e-4, size=m).tolist()
            att = rng.normal(size=(m, 3)).tolist()
            untrusted = (rng.uniform(size=m) < 0.02).tolist()
            traj, recs = [], []
            for k in range(m):
                s = c0 + k
                xs = f"{x[k]!r},{y[k]!r},{v[k]!r}"
                traj.append(f"0,{s},{s * period!r},{-1.0 - x[k]!r},{xs},{a[k]!r}\n")
                ws = start_ns + s * 100_000_000
                pred = a[k] + (0.5 if untrusted[k] else 0.01)
                gap = pred - a[k]
                extras = ('"{""leaf"":%d,""path"":[{""node"":0,""feature"":""theta_dot"",""feature_index"":2,'
                          '""threshold"":%r,""went_left"":false},{""node"":1,""feature"":""x"",""feature_index"":0,'
                          '""threshold"":0.25,""went_left"":true}],""coef"":[[0.1,0.2,0.3]],""intercept"":[0.5]}"'
                          ) % (s % 300, v[k] / 3)
                reason = '"torque off by 12.5 % of range, threshold 5 %"' if untrusted[k] else ""
                recs.append(f"lmt,0,{s},{s * period!r},{ws},{ws + 200000},{lat[k]!r},1,,{xs},{a[k]!r},"
                            f"{att[k][0]!r},{att[k][1]!r},{att[k][2]!r},0.0,{pred!r},{gap!r},{abs(gap) * 25!r},"
                            f"{ws},0.004,0,4242,{0 if untrusted[k] else 1},{reason},{extras}\n")
            ft.write("".join(traj))
            fr.write("".join(recs))
    meta["finished"] = True
    write_json(root / "run.json", meta)
    return time.monotonic() - t0


SERVER_CHILD = textwrap.dedent("""
    import json, resource, subprocess, sys, time
    root, harness, static, scenario, timeout = sys.argv[1:6]
    from xaiframe.server import serve_run
    from xaiframe.server.feed import RunFeed
    import xaiframe
    out = {"xaiframe": xaiframe.__file__}
    t, c = time.monotonic(), time.process_time()
    feed = RunFeed(root)
    deadline = time.monotonic() + float(timeout)
    while time.monotonic() < deadline:
        feed.poll()
        tails = [feed._traj] + [getattr(r, "tail", r) for r in feed._recs.values()] if feed._traj else []
        if tails and all(tl.offset >= tl.path.stat().st_size for tl in tails) and feed.n_steps and \\
                not any(len(getattr(r, "pending", [])) for r in feed._recs.values()) and \\
                not getattr(feed, "_pending", None):
            break
    out["server_read_s"], out["server_read_cpu_s"] = time.monotonic() - t, time.process_time() - c
    out["server_steps"], out["server_log"] = feed.n_steps, len(feed)
    built = getattr(feed, "_cache", None)
    out["server_items_built"] = len(built) if built is not None else len(feed)
    out["server_rss_after_read_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    del feed
    t = time.monotonic()
    with serve_run(root) as h:  # `xaiframe view RUN`: serving starts after the folder's first read
        out["serve_s"] = time.monotonic() - t
        r = subprocess.run(["node", "--expose-gc", harness, h.url, static, scenario], capture_output=True,
                           text=True, timeout=float(timeout) + 60)
    out["page_rc"] = r.returncode
    out["page"] = json.loads(r.stdout) if r.returncode == 0 else r.stderr[-600:]
    out["server_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))
""")


def measure(root: Path, src: Path, timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        scen = Path(tmp) / "scenario.js"
        scen.write_text(SCENARIO.replace("LIMIT", str(timeout)))
        env = dict(os.environ, PYTHONPATH=str(src))
        try:
            r = subprocess.run([sys.executable, "-c", SERVER_CHILD, str(root), str(HARNESS),
                                str(src / "xaiframe" / "server" / "static"), str(scen), str(timeout)],
                               capture_output=True, text=True, env=env, timeout=3 * timeout + 120,
                               cwd=tmp)  # not this checkout's folder: `python -c` puts the cwd first on sys.path
        except subprocess.TimeoutExpired:
            return {"error": f"did not finish in {3 * timeout + 120:.0f} s"}
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def show(label: str, m: dict) -> None:
    load = os.getloadavg()[0]
    if "error" in m:
        print(f"  {label}: {m['error']} (load {load:.1f})")
        return
    print(f"  {label} (load {load:.1f}):")
    print(f"    server alone: read {m['server_steps']:,} steps in {m['server_read_s']:.2f} s "
          f"({m['server_read_cpu_s']:.2f} s CPU), {m['server_log']:,} log entries, {m['server_items_built']:,} items "
          f"built, peak RSS {m['server_rss_after_read_mb']:.0f} MB")
    p = m["page"]
    if not isinstance(p, dict):
        print(f"    page: did not load ({p.strip().splitlines()[0][:200] if p.strip() else m['page_rc']})")
    else:
        held = p.get("held") or {}
        s0 = m["serve_s"]  # from `view` starting: serving begins after the folder's first read
        print(f"    page (seconds from the server's start): first step shown {s0 + p['first_step_s']:.2f} s, whole "
              f"run read, timeline over all of it {s0 + p['read_s']:.2f} s; then seek to the middle "
              f"{p['seek_middle_s']:.2f} s, to the end {p['seek_end_s']:.2f} s")
        print(f"    page holds {held.get('blocks', '-')} blocks, {held.get('steps', 'all')} steps, "
              f"{held.get('recs', '-')} records; received {p['items']:,} items ({p.get('windows', '-')} windows); "
              f"JS heap {p['heap_mb']:.1f} MB, node peak RSS {p['node_peak_rss_mb']:.0f} MB; "
              f"server peak RSS {m['server_peak_rss_mb']:.0f} MB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", default="10000,864000")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--before", type=Path, default=None)
    ap.add_argument("--before-timeout", type=float, default=300.0)
    ap.add_argument("--timeout", type=float, default=300.0)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-live-page-"))
    sys.path.insert(0, str(ROOT))
    print(f"run folders in {out}; nproc {os.cpu_count()}")
    for n in (int(x) for x in args.steps.split(",")):
        root = out / f"run-{n}"
        if not (root / "run.json").is_file():
            print(f"writing {n:,} steps ... {write_run(root, n):.1f} s")
        size = sum(p.stat().st_size for p in root.rglob("*.csv")) / 1e6
        print(f"{n:,} steps ({size:.0f} MB of CSV):")
        show("now", measure(root, ROOT, args.timeout))
        if args.before is not None:
            show(f"before ({args.before})", measure(root, args.before, args.before_timeout))


if __name__ == "__main__":
    main()
