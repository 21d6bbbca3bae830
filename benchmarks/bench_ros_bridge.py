"""The ROS 1 bridge's overhead (issue 24): state made -> explanation published, beyond the explainer's own latency.

A real ``roscore`` on 127.0.0.1 (or ``--master-uri``), a publisher node replaying a docking episode at ``--rate``
Hz (default 20; ``tests/ros_nodes.py``: /berth, /odom, /clearance and /thrusters as ROS 1 messages, custom types
included) and, in this process, the bridge (:class:`~xaiframe.ros.RosBridge` on rospy) explaining each state with
a small lmt and publishing it, plus a subscriber of ``/xaiframe/lmt/attributions`` stamping what it receives.
For every record:

- **made -> published, less latency** (the target, p95 <= 5 ms): from the state made on the time base (the
  assembler's clock) to its attributions handed to rospy (String and Float64MultiArray), less the record's
  ``latency_s`` (the explainer's own time): submitting to the session, a worker waking, the pipe back, the
  record written to records/lmt.csv, the sink making and publishing the messages;
- **made -> received, less latency**: to a subscriber on this machine having the message (adds rospy's
  publisher thread and TCPROS over the loopback);
- the explainer's own latency, and the assembly (message received -> state made) for scale.

The peer, measured first in the same run: the same bridge, session and sink on a backend without ROS (the same
messages handed to the bridge by a thread of this process at the same rate, the publishes dropped), so the ROS
share (rospy, TCPROS, its threads) and the session's own share under this machine's load can be told apart.
Every figure moves with the machine's load (printed before and after): read p95 against the target.

Usage: ``python benchmarks/bench_ros_bridge.py [--seconds 30] [--rate 20] [--master-uri URI]``
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import robot_bags as rb
import ros_nodes as rn

from xaiframe.cli.common import make_explainer
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe.dataset import BagMap
from xaiframe.plugins import get_environment
from xaiframe.ros import RosBridge
from xaiframe.ros.ros1 import Ros1Backend, master_pid


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def _line(name: str, ms) -> str:
    ms = np.asarray(ms, dtype=np.float64)
    return (f"  {name:<56} n={len(ms):>5}  p50 {_pct(ms, 50):7.3f} ms  p95 {_pct(ms, 95):7.3f} ms  "
            f"max {ms.max() if len(ms) else float('nan'):8.3f} ms")


class NullBackend:
    """The peer's backend: the episode's messages handed over by a thread at the rate, every publish dropped."""

    encoding, where = "ros1", "no ROS (peer)"

    def __init__(self, episode: Path, rate: float) -> None:
        ep = np.load(episode)
        self.msgs = rn.ros1_messages(ep["X"], ep["A"], 1.0 / rate)
        self.span = (self.msgs[-1][4] - self.msgs[0][4]) / 1e9 + 1.0 / rate
        self.callbacks: dict = {}
        self.stop = threading.Event()

    def subscribe(self, topic, callback):
        self.callbacks[topic] = callback

    def advertise(self, topic, kind, latch=False):
        pass

    def publish(self, topic, payload):
        pass

    def alive(self):
        return True

    def shutdown(self, reason):
        self.stop.set()

    def replay(self) -> None:
        base, rounds = time.monotonic(), 0
        while not self.stop.is_set():
            for topic, msgtype, definition, raw, t in self.msgs:
                delay = base + rounds * self.span + t / 1e9 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if self.stop.is_set():
                    return
                cb = self.callbacks.get(topic)
                if cb is not None:
                    cb(topic, msgtype, definition, raw)
            rounds += 1


def measure(backend, agent, env, lmt, out: Path, args, start_feed, stop_feed, subscribe: bool) -> dict:
    """Run one bridge for ``args.seconds`` of states; its figures."""
    bridge = RosBridge(backend, BagMap.from_text(rb.DOCKING_MAP), agent, env, {"lmt": lmt}, out,
                       period_s=1.0 / args.rate, control_period_s=1.0 / args.rate, log=lambda m: None,
                       worker_nice=args.worker_nice)
    received: list[tuple[int, int]] = []
    sink_in: list[float] = []  # explanation end (wall) -> the sink's write called (the session's side)
    sink_own: list[float] = []  # the sink's own time per record (messages made and handed over)
    submit_ms: list[float] = []  # the session's submit: the state checked, the agent's action, shared memory
    write, submit = bridge.sink.write, bridge.session.submit

    def timed_write(result, record) -> None:
        t0 = time.time_ns()
        sink_in.append((t0 - int(record["wall_end_ns"])) / 1e6)
        write(result, record)
        sink_own.append((time.time_ns() - t0) / 1e6)

    def timed_submit(*a, **kw):
        t0 = time.perf_counter_ns()
        try:
            return submit(*a, **kw)
        finally:
            submit_ms.append((time.perf_counter_ns() - t0) / 1e6)

    bridge.sink.write, bridge.session.submit = timed_write, timed_submit
    if subscribe:
        def heard(topic, msgtype, definition, data) -> None:
            received.append((json.loads(data[4:])["step"], time.monotonic_ns()))

        backend.subscribe("/xaiframe/lmt/attributions", heard)
    bridge.start()
    start_feed()
    end = time.monotonic() + 120
    while bridge.submitted == 0:
        if time.monotonic() > end:
            raise SystemExit("no state arrived")
        time.sleep(0.05)
    time.sleep(args.seconds)
    stop_feed()
    time.sleep(1.0)
    made = {s: bridge.timings.made_at(s) for s, _ in received}
    bridge.close()
    with open(out / "records" / "lmt.csv", newline="") as fh:
        rows = {int(r["step"]): r for r in csv.DictReader(fh)}
    lat = {k: float(r["latency_s"]) * 1e3 for k, r in rows.items()}
    return {"report": bridge.report(), "rows": len(rows), "received": len(received), "latency": list(lat.values()),
            "e2e": np.asarray(list(bridge.timings.end_to_end_ns)) / 1e6,
            "over": np.asarray(list(bridge.timings.overhead_ns)) / 1e6,
            "recv": [(r - made[s]) / 1e6 - lat[s] for s, r in received if made.get(s) is not None and s in lat],
            "wait": [float(r["staleness_s"]) * 1e3 - lat[k] for k, r in rows.items()],
            "submit": submit_ms, "sink_in": sink_in, "sink_own": sink_own}


def show(title: str, m: dict) -> None:
    st = m["report"]["states"]
    print(f"{title}: {st['states']:,} states made from {st['time_base_messages']:,} time-base messages, "
          f"{st['skipped']:,} skipped; {m['rows']:,} records" +
          (f", {m['received']:,} attributions received by the subscriber" if m["received"] else ""))
    print(_line("explainer's own latency (latency_s)", m["latency"]))
    print(_line("made -> published (whole way)", m["e2e"]))
    print(_line("made -> published, less latency  [target]", m["over"]))
    if m["received"]:
        print(_line("made -> received by a subscriber, less latency", m["recv"]))
    print("  of which:")
    print(_line("  submit (state checked, agent's action, trajectory row)", m["submit"]))
    print(_line("  received -> explained, less latency (staleness_s)", m["wait"]))
    print(_line("  explained -> the sink called (pipe, collector, CSV)", m["sink_in"]))
    print(_line("  the sink's own time (JSON, array, publish)", m["sink_own"]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=30.0, help="how long the states come, per phase (s)")
    p.add_argument("--rate", type=float, default=20.0, help="states per second on the time base")
    p.add_argument("--master-uri", default=None, help="an existing master (default: start roscore on a free port)")
    p.add_argument("--worker-nice", type=int, default=10, help="the explainer process's nice value (the session's "
                                                                "default 10 keeps it behind the robot's own)")
    p.add_argument("--no-peer", action="store_true", help="leave out the peer without ROS")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-ros-"))
    core = replay = None
    os.environ.update({"ROS_IP": "127.0.0.1", "ROS_HOSTNAME": "127.0.0.1", "ROS_HOME": str(tmp / "ros_home")})
    try:
        print(f"load before: {os.getloadavg()}; {os.cpu_count()} CPUs; {args.rate:g} Hz for {args.seconds:g} s per "
              f"phase, worker nice {args.worker_nice}", flush=True)
        spec = get_environment("docking")
        env, agent = spec.make_env(), spec.load_agent()
        lmt = make_explainer(spec, "lmt", {"max_leaves": 24, "n_samples": 3000, "on_policy": None}, seed=0,
                             domain=env)
        lmt.fit(agent, FitData(domain=env, trajectory_states=rollout_states(env, agent, 1, seed=100_000,
                                                                            max_steps=200), env_name=spec.name))
        X = rollout_states(env, agent, 1, seed=7, max_steps=200)
        np.savez(tmp / "episode.npz", X=X, A=np.asarray(agent(X), dtype=np.float64))
        results = {}
        if not args.no_peer:
            null = NullBackend(tmp / "episode.npz", args.rate)
            feeder = threading.Thread(target=null.replay, daemon=True)
            results["peer (no ROS)"] = measure(null, agent, env, lmt, tmp / "peer", args, feeder.start, null.stop.set,
                                               subscribe=False)
        if args.master_uri:
            uri = args.master_uri
        else:
            if shutil.which("roscore") is None:
                raise SystemExit("roscore is not installed (Debian: apt-get install ros-core python3-rospy)")
            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                port = sock.getsockname()[1]
            uri = f"http://127.0.0.1:{port}"
            with open(tmp / "roscore.log", "w") as log:
                core = subprocess.Popen(["roscore", "-p", str(port)], env={**os.environ, "ROS_MASTER_URI": uri},
                                        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            end = time.monotonic() + 60
            while master_pid(uri) is None:
                if time.monotonic() > end or core.poll() is not None:
                    raise SystemExit(f"roscore did not start: {(tmp / 'roscore.log').read_text()[-500:]}")
                time.sleep(0.2)
        os.environ["ROS_MASTER_URI"] = uri
        backend = Ros1Backend(uri, "xaiframe_bench")

        def start_replay() -> None:
            nonlocal replay
            with open(tmp / "replay.log", "w") as log:
                replay = subprocess.Popen([sys.executable, str(ROOT / "tests" / "ros_nodes.py"), "publish",
                                           str(tmp / "episode.npz"), "--rate", str(args.rate), "--repeat",
                                           "--wait-for", "/berth", "/odom", "/clearance"],
                                          stdout=subprocess.DEVNULL, stderr=log, start_new_session=True)

        def stop_replay() -> None:
            os.killpg(replay.pid, signal.SIGTERM)
            replay.wait(20)

        results[f"ROS 1 (rospy, roscore at {uri})"] = measure(backend, agent, env, lmt, tmp / "run", args,
                                                              start_replay, stop_replay, subscribe=True)
        load_after = os.getloadavg()
    finally:
        if replay is not None and replay.poll() is None:
            os.killpg(replay.pid, signal.SIGKILL)
        if core is not None:
            os.killpg(core.pid, signal.SIGINT)
            core.wait(20)
    for title, m in results.items():
        show(title, m)
    ros = next(m for t, m in results.items() if t.startswith("ROS"))
    p95 = _pct(ros["over"], 95)
    peer = results.get("peer (no ROS)")
    ratio = f"; the peer without ROS: p95 {_pct(peer['over'], 95):.3f} ms" if peer else ""
    print(f"bridge overhead p95 {p95:.3f} ms (target <= 5 ms: {'met' if p95 <= 5.0 else 'NOT met'}){ratio}; "
          f"load after: {load_after}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
