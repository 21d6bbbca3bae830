"""Live: Foxglove (issue 24): how long a record takes from being written to reaching a Foxglove client.

A 20 Hz pendulum live run (the shipped agent, real time) with ``--explainers`` (default lmt,cfe) and a
:class:`~xaiframe.export.foxglove.FoxgloveSink` on 127.0.0.1; a client of our own
(``tests/foxglove_client.py``, the Foxglove WebSocket protocol) subscribes to every channel before the
first step and stamps each message it receives with the wall clock. For every record:

- **written -> received**: from the moment the session hands the record to the sink (the collector thread
  has just appended its row to ``records/<m>.csv``) to the client having the message (target: p95 within
  50 ms);
- **explained -> received**: from the explanation's end in its worker (``wall_end_ns``): adds the pipe to
  the session and the collector's wake-up;
- **state -> received**: from the state's time (``state_time_ns``): adds waiting for a worker and
  explaining, i.e. the staleness;
- the sink's own time per record in the collector thread (parsing the row, making the JSON, logging), and
  whether every record and step arrived.

Then (unless ``--no-baseline``) the same run without the sink, for the records' staleness with and without
it. Every figure moves with the machine's load (printed): read p95 against the target, not to the
millisecond.

Usage: ``python benchmarks/bench_foxglove.py [--seconds 20] [--explainers lmt,cfe] [--no-baseline]``
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from foxglove_client import FoxgloveClient  # noqa: E402

from xaiframe.core.explainer import FitData  # noqa: E402
from xaiframe.export.foxglove import FoxgloveSink  # noqa: E402
from xaiframe.live import LiveSession  # noqa: E402
from xaiframe.plugins import get_environment  # noqa: E402
from xaiframe.run.records import read_run  # noqa: E402
from xaiframe.run.runner import build_explainers  # noqa: E402

TARGET_P95_S = 0.050


class TimedSink(FoxgloveSink):
    """The Foxglove sink, noting when each record is handed over and how long its write takes."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.handed: dict[tuple[str, int, int], int] = {}
        self.cost_s: list[float] = []

    def write(self, result: Any, record: Any) -> None:
        self.handed[(result.method, result.episode, result.step)] = time.time_ns()
        t0 = time.perf_counter()
        super().write(result, record)
        self.cost_s.append(time.perf_counter() - t0)


def pcts(values: list[float]) -> str:
    if not values:
        return "-"
    a = np.asarray(values) * 1e3
    return (f"p50 {np.percentile(a, 50):7.2f} ms   p95 {np.percentile(a, 95):7.2f} ms   "
            f"p99 {np.percentile(a, 99):7.2f} ms   max {a.max():7.2f} ms   (n={a.size})")


def run(seconds: float, names: list[str], out: Path, with_sink: bool) -> dict[str, Any]:
    spec = get_environment("pendulum")
    env, agent = spec.make_env(), spec.load_agent()
    explainers = build_explainers(spec, names, None, 0)
    for e in explainers.values():
        e.fit(agent, FitData(domain=env, env_name="pendulum"))
    sink = TimedSink(0, scene=spec.scene, scene_shapes=spec.scene_shapes) if with_sink else None
    session = LiveSession(agent, env, explainers, out, sinks=[sink] if sink else None, env_name="pendulum",
                          log=lambda m: print(f"    [{m}]", file=sys.stderr))
    client = None
    if sink is not None:
        client = FoxgloveClient(f"ws://127.0.0.1:{sink.port}")
        client.wait_for(lambda c: len(c.channels) == len(sink.topics), 30)
        client.subscribe()
        end = time.monotonic() + 30
        while sink.subscriber_count() < len(sink.topics) and time.monotonic() < end:
            time.sleep(0.01)
    period = env.control_period_s
    steps = int(seconds / period)
    load = os.getloadavg()[0]
    obs, _ = env.reset(seed=0)
    episode, step = 0, 0
    t0 = time.monotonic()
    try:
        for k in range(steps):
            target = t0 + k * period
            while True:  # sleep to 0.2 ms before the tick, then spin (as xaiframe.live.loop does)
                left = target - time.monotonic()
                if left <= 0.0002:
                    break
                time.sleep(left - 0.0002)
            while time.monotonic() < target:
                pass
            t = time.monotonic()
            action = agent(np.asarray(obs, dtype=np.float64)[None, :])[0]
            nxt, reward, terminated, truncated, _ = env.step(env.unscale_action(action).astype(np.float32))
            session.submit(obs, t, action=action, reward=float(reward), episode=episode, step=step)
            obs, step = nxt, step + 1
            if terminated or truncated:
                obs, _ = env.reset(seed=episode + 1)
                episode, step = episode + 1, 0
    finally:
        session.close()
    meta, traj, records = read_run(out)
    info: dict[str, Any] = {"load": load, "steps": steps, "records": {m: len(df) for m, df in records.items()},
                            "staleness": [float(v) for df in records.values() for v in df["staleness_s"]]}
    if client is None:
        return info
    want = {m: f"/xaiframe/{m}/{'attributions' if meta['methods'][m]['kind'] == 'attribution' else 'counterfactuals'}"
            for m in records}
    client.wait_for(lambda c: all(c.count(t) >= len(records[m]) for m, t in want.items())
                    and c.count("/xaiframe/state") >= steps, 30)
    written, explained, state, missing = [], [], [], 0
    for m, topic in want.items():
        got = {}
        for log, data, recv in client.messages(topic):
            msg = json.loads(data)
            got[(msg["episode"], msg["step"])] = (recv, msg["wall_end_ns"], log)
        for ep, st in zip(records[m]["episode"].tolist(), records[m]["step"].tolist()):
            if (ep, st) not in got:
                missing += 1
                continue
            recv, wall_end, log = got[(ep, st)]
            written.append((recv - sink.handed[(m, ep, st)]) * 1e-9)
            explained.append((recv - wall_end) * 1e-9)
            state.append((recv - log) * 1e-9)
    info.update(written=written, explained=explained, state=state, missing=missing, cost=sink.cost_s,
                states_received=client.count("/xaiframe/state"), trajectory=len(traj))
    client.close()
    return info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="wall-clock seconds of each run (default 20)")
    ap.add_argument("--explainers", default="lmt,cfe", help="comma-separated methods (default lmt,cfe)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the run without the sink")
    ap.add_argument("--out", default=None, help="folder for the run folders (default: a temporary one)")
    args = ap.parse_args()
    names = [n for n in args.explainers.split(",") if n]
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-foxglove-"))
    print(f"pendulum at 20 Hz, real time, {args.seconds:g} s, explainers {', '.join(names)}, nproc "
          f"{len(os.sched_getaffinity(0))}")
    r = run(args.seconds, names, base / "with-sink", True)
    print(f"\nwith FoxgloveSink (load {r['load']:.2f}): {r['steps']} steps, records "
          f"{', '.join(f'{m} {n}' for m, n in r['records'].items())}")
    print(f"  received: {sum(r['records'].values()) - r['missing']} of {sum(r['records'].values())} records, "
          f"{r['states_received']} of {r['trajectory']} steps")
    print(f"  written   -> received  {pcts(r['written'])}")
    print(f"  explained -> received  {pcts(r['explained'])}")
    print(f"  state     -> received  {pcts(r['state'])}")
    print(f"  sink.write per record  {pcts(r['cost'])}")
    print(f"  staleness with sink    {pcts(r['staleness'])}")
    if not args.no_baseline:
        b = run(args.seconds, names, base / "without-sink", False)
        print(f"\nwithout the sink (load {b['load']:.2f}):")
        print(f"  staleness              {pcts(b['staleness'])}")
    if not args.out:
        shutil.rmtree(base, ignore_errors=True)
    p95 = float(np.percentile(r["written"], 95)) if r["written"] else float("inf")
    ok = p95 <= TARGET_P95_S and r["missing"] == 0
    print(f"\n{'PASS' if ok else 'FAIL'}: written -> received p95 {p95 * 1e3:.2f} ms (target <= "
          f"{TARGET_P95_S * 1e3:.0f} ms), {r['missing']} record(s) missing")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
