"""Robot logs in: a generated ~1 GB MCAP log of docking states streamed into states and explained with ``lmt``.

Generates (unless ``--bag`` names an existing one) a plain MCAP file with a docking vessel's topics, as
tests/robot_bags.py lays them out but with full-size messages: ``/berth`` geometry_msgs/PoseStamped (the time
base, 10 Hz), ``/odom`` nav_msgs/Odometry (its 2 x 36 covariances make it 724 bytes), the custom
``/clearance`` harbour_msgs/Clearance and ``/thrusters`` vessel_msgs/ThrusterCommand (the logged action),
ROS 2 message definitions in the file's schemas, chunks of 4 MiB (``--compression`` none, zstd or lz4). The
states are random docking states within the environment's ranges (a block of 10 000 repeated with new
times), the logged actions the shipped agent's. The messages are one rosbags-serialised template per topic
with the numbers written into their bytes (generation is not what is measured). Then, each in a fresh
process (one BLAS/torch thread):

* ``read``: :func:`xaiframe.dataset.read_bag_states` over the whole log: states/s, MB/s, peak RSS (VmHWM)
  and the RSS range while streaming (sampled every 0.2 s);
* ``explain``: ``explain_dataset(BagStates(log, map), lmt, out, batch=True)``, the whole path (the counting
  pass, the second pass, the shards and manifest written): states/s over both passes, the RSS range while
  streaming, VmHWM; the lmt is the docking defaults fitted once beforehand on 2 agent episodes (saved tree,
  loaded by the child: the fit's memory is not the stream's);
* ``explain --per-row`` on the first ``--per-row-states`` states (a log of that many): the row-by-row
  path (the default of explain-dataset, bit for bit the results of an array input), for comparison.

Targets: ``explain`` >= 50 000 states/s; memory flat (the RSS range while streaming) and <= 500 MiB. ::

    python benchmarks/bench_bag_states.py [--size-gb 1.0] [--bag PATH] [--keep] [--compression none]
                                          [--chunk 10000] [--per-row-states 20000] [--json out.json]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
MAP = """\
version: 1
time_base: /berth
max_skew_s: 0.2
features:
  x~: {topic: /berth, field: pose.position.x}
  y~: {topic: /berth, field: pose.position.y}
  psi~: {topic: /berth, field: pose, convert: yaw, scale: -1, wrap: true}
  u: {topic: /odom, field: twist.twist.linear.x}
  v: {topic: /odom, field: twist.twist.linear.y}
  r: {topic: /odom, field: twist.twist.angular.z}
  l: {topic: /clearance, field: contact}
  d_obs: {topic: /clearance, field: distance}
  psi~_obs: {topic: /clearance, field: bearing}
action:
  topic: /thrusters
  max_skew_s: 0.05
  outputs:
    f1: {field: 'force[0]', scale: 0.001}
    f2: {field: 'force[1]', scale: 0.001}
    f3: {field: 'force[2]', scale: 0.001}
    a1: {field: 'azimuth[0]', scale: 57.29577951308232}
    a2: {field: 'azimuth[1]', scale: 57.29577951308232}
types:
  harbour_msgs/msg/Clearance: |
    std_msgs/Header header
    uint8 contact
    float32 distance
    float32 bearing
  vessel_msgs/msg/ThrusterCommand: |
    std_msgs/Header header
    string mode
    float64[] force
    float64[2] azimuth
"""
PERIOD_NS = 100_000_000
T0 = 1_700_000_000_000_000_000


def _mib(key: str) -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


class RssSampler:
    """VmRSS every ``period`` seconds in a thread, between start() and stop()."""

    def __init__(self, period: float = 0.2) -> None:
        self.period, self.samples = period, []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append(_mib("VmRSS"))
            self._stop.wait(self.period)

    def __enter__(self) -> "RssSampler":
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()

    def summary(self) -> dict:
        s = self.samples[len(self.samples) // 10:] or self.samples  # after the first tenth (imports, first blocks)
        return {"rss_min_mib": round(min(s)), "rss_max_mib": round(max(s)), "rss_samples": len(self.samples)}


# ------------------------------------------------------------------------------------------------ generating
def _templates(store, custom_types):
    """One serialised message per topic and the byte offsets of its numbers (found by the library's walker)."""
    sys.path.insert(0, str(HERE.parent / "tests"))
    import robot_bags as rb
    from xaiframe.dataset.bag_fields import TopicFields, parse_path

    def tmpl(msgtype, values, paths):
        raw = bytes(store.serialize_cdr(rb.build(store, msgtype, values), msgtype))
        tf = TopicFields(store.fielddefs, msgtype, [parse_path(p) for p in paths])
        w = tf.walk(np.frombuffer(raw, np.uint8), 0, len(raw))
        return raw, [off for off, _ in w.leaf_at]

    h = {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "vessel"}
    return {
        "/berth": ("geometry_msgs/msg/PoseStamped", *tmpl("geometry_msgs/msg/PoseStamped", {"header": h},
                   ["pose.position.x", "pose.position.y", "pose.orientation.z", "pose.orientation.w"])),
        "/odom": ("nav_msgs/msg/Odometry", *tmpl("nav_msgs/msg/Odometry", {"header": h, "child_frame_id": "base"},
                  ["twist.twist.linear.x", "twist.twist.linear.y", "twist.twist.angular.z"])),
        "/clearance": ("harbour_msgs/msg/Clearance", *tmpl("harbour_msgs/msg/Clearance", {"header": h},
                       ["contact", "distance", "bearing"])),
        "/thrusters": ("vessel_msgs/msg/ThrusterCommand", *tmpl("vessel_msgs/msg/ThrusterCommand", {
            "header": h, "mode": "auto", "force": [0.0, 0.0, 0.0]},
            ["force[0]", "force[1]", "force[2]", "azimuth[0]", "azimuth[1]"])),
    }


def _patch(raw: bytes, offsets: list[int], values: np.ndarray, dtypes: list[str]) -> np.ndarray:
    """``len(values)`` copies of ``raw`` with column j of ``values`` written at ``offsets[j]`` as ``dtypes[j]``."""
    out = np.tile(np.frombuffer(raw, np.uint8), (len(values), 1))
    for j, (off, dt) in enumerate(zip(offsets, dtypes)):
        b = np.ascontiguousarray(values[:, j].astype(dt)).view(np.uint8).reshape(len(values), -1)
        out[:, off:off + b.shape[1]] = b
    return out


def generate(path: Path, size_gb: float, compression: str) -> dict:
    """Write the log; returns its size, states and seconds."""
    sys.path.insert(0, str(HERE.parent / "tests"))
    import robot_bags as rb
    from mcap.writer import CompressionType, Writer
    from xaiframe.plugins import get_environment

    t0 = time.perf_counter()
    spec = get_environment("docking")
    env, agent = spec.make_env(), spec.load_agent()
    rng = np.random.default_rng(0)
    block = 10_000
    X = rng.uniform(env.state_low, env.state_high, size=(block, 9))
    X[:, 6] = (rng.random(block) < 0.02).astype(float)
    A = np.asarray(agent(X), dtype=np.float64)
    s = rb.store()
    tm = _templates(s, rb.CUSTOM)
    cols = {
        "/berth": (np.column_stack([X[:, 0], X[:, 1], np.sin(-X[:, 2] / 2), np.cos(-X[:, 2] / 2)]), ["<f8"] * 4),
        "/odom": (X[:, 3:6], ["<f8"] * 3),
        "/clearance": (X[:, 6:9], ["<u1", "<f4", "<f4"]),
        "/thrusters": (np.column_stack([A[:, :3] * 1000.0, np.radians(A[:, 3:])]), ["<f8"] * 5),
    }
    offsets = {"/odom": -30_000_000, "/clearance": -60_000_000, "/berth": 0, "/thrusters": 20_000_000}
    order = sorted(offsets, key=offsets.get)
    rows = {t: _patch(tm[t][1], tm[t][2], *cols[t]) for t in order}
    per_state = sum(rows[t].shape[1] + 31 + 16 for t in order)
    n_states = int(size_gb * 1e9 / per_state)
    comp = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=4 << 20, compression=comp)
        w.start()
        chans = {}
        for t in order:
            msgtype = tm[t][0]
            sid = w.register_schema(msgtype, "ros2msg", s.generate_msgdef(msgtype, ros_version=2)[0].encode())
            chans[t] = w.register_channel(t, "cdr", sid)
        data = {t: [r.tobytes() for r in rows[t]] for t in order}
        for k in range(n_states):
            i = k % block
            base = T0 + k * PERIOD_NS
            for t in order:
                w.add_message(chans[t], log_time=base + offsets[t], data=data[t][i], publish_time=base + offsets[t])
        w.finish()
    return {"bag_bytes": path.stat().st_size, "states": n_states, "generate_s": round(time.perf_counter() - t0, 1)}


# ------------------------------------------------------------------------------------------------ phases (children)
def phase_read(bag: Path, map_path: Path) -> dict:
    from xaiframe.dataset import read_bag_states
    from xaiframe.plugins import get_environment

    env = get_environment("docking").make_env()
    base = _mib("VmRSS")
    n = 0
    with RssSampler() as rss:
        t0 = time.perf_counter()
        for c in read_bag_states(bag, map_path, env.feature_names, env.action_names, chunk=65_536):
            n += len(c.times_ns)
        dt = time.perf_counter() - t0
    return {"states": n, "seconds": round(dt, 2), "states_per_s": round(n / dt), "mb_per_s": round(
        bag.stat().st_size / 1e6 / dt, 1), "rss_after_imports_mib": round(base), "peak_rss_mib": round(_mib("VmHWM")),
        **rss.summary()}


def phase_explain(bag: Path, map_path: Path, tree: Path, chunk: int, batch: bool) -> dict:
    from xaiframe.cli.common import make_explainer
    from xaiframe.core.explainer import FitData
    from xaiframe.dataset import BagStates, explain_dataset, read_manifest
    from xaiframe.plugins import get_environment

    spec = get_environment("docking")
    env, agent = spec.make_env(), spec.load_agent()
    explainer = make_explainer(spec, "lmt", {"tree_path": str(tree), "n_samples": 2000}, seed=0, domain=env)
    explainer.fit(agent, FitData(domain=env, trajectory_states=None, env_name=spec.name))
    base = _mib("VmRSS")
    with tempfile.TemporaryDirectory() as tmp, RssSampler() as rss:
        t0 = time.perf_counter()
        source = BagStates(bag, map_path, env.feature_names, env.action_names)
        n = source.n_rows
        t_count = time.perf_counter() - t0
        explain_dataset(source, explainer, Path(tmp) / "out", chunk=chunk, progress=False, batch=batch)
        dt = time.perf_counter() - t0
        m = read_manifest(Path(tmp) / "out")
        ok = sum(s["n_ok"] for s in m["shards"])
    return {"states": n, "explained_ok": ok, "seconds": round(dt, 2), "count_pass_s": round(t_count, 2),
            "states_per_s": round(n / dt), "rss_after_fit_mib": round(base), "peak_rss_mib": round(_mib("VmHWM")),
            **rss.summary()}


def _child(*argv: str) -> dict:
    proc = subprocess.run([sys.executable, __file__, *argv], capture_output=True, text=True, check=False)
    if proc.returncode:
        raise SystemExit(f"child {argv[:2]} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def fit_tree(path: Path) -> None:
    from xaiframe.cli.common import make_explainer
    from xaiframe.core.explainer import FitData
    from xaiframe.core.rollout import rollout_states
    from xaiframe.plugins import get_environment
    from xaiframe_lmt.serialize import save_tree

    spec = get_environment("docking")
    env, agent = spec.make_env(), spec.load_agent()
    explainer = make_explainer(spec, "lmt", {"n_samples": 30_000}, seed=0, domain=env)
    traj = rollout_states(env, agent, 2, seed=100_000)
    explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    save_tree(path, explainer.tree_model_)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size-gb", type=float, default=1.0)
    ap.add_argument("--bag", type=Path, default=None, help="an existing log of this script's (default: generate one)")
    ap.add_argument("--keep", action="store_true", help="keep the generated log (its path is printed)")
    ap.add_argument("--compression", choices=("none", "zstd", "lz4"), default="none")
    ap.add_argument("--chunk", type=int, default=10_000, help="states per shard")
    ap.add_argument("--per-row-states", type=int, default=20_000, help="states of the row-by-row run (0: none)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--phase", choices=("read", "explain", "explain-per-row"), help=argparse.SUPPRESS)
    ap.add_argument("--map", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--tree", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.phase == "read":
        print(json.dumps(phase_read(a.bag, a.map)))
        return
    if a.phase:
        print(json.dumps(phase_explain(a.bag, a.map, a.tree, a.chunk, a.phase == "explain")))
        return
    work = Path(tempfile.mkdtemp(prefix="bench-bag-"))
    out: dict = {"load_average": os.getloadavg()[0]}
    map_path = work / "docking.map.yaml"
    map_path.write_text(MAP)
    bag = a.bag
    if bag is None:
        bag = work / "docking.mcap"
        out["generate"] = generate(bag, a.size_gb, a.compression)
        print(f"generated {bag}: {out['generate']['bag_bytes'] / 1e9:.2f} GB, {out['generate']['states']:,} states "
              f"({a.compression}) in {out['generate']['generate_s']} s", flush=True)
    tree = work / "docking-lmt.json"
    fit_tree(tree)
    out["read"] = r = _child("--phase", "read", "--bag", str(bag), "--map", str(map_path))
    print(f"read:    {r['states']:,} states in {r['seconds']} s = {r['states_per_s']:,} states/s "
          f"({r['mb_per_s']} MB/s); RSS while streaming {r['rss_min_mib']}-{r['rss_max_mib']} MiB, "
          f"peak {r['peak_rss_mib']} MiB", flush=True)
    out["explain"] = e = _child("--phase", "explain", "--bag", str(bag), "--map", str(map_path), "--tree", str(tree),
                                "--chunk", str(a.chunk))
    print(f"explain: {e['states']:,} states ({e['explained_ok']:,} ok) in {e['seconds']} s (count pass "
          f"{e['count_pass_s']} s) = {e['states_per_s']:,} states/s, lmt, batch; RSS while streaming "
          f"{e['rss_min_mib']}-{e['rss_max_mib']} MiB (after the fit {e['rss_after_fit_mib']}), peak "
          f"{e['peak_rss_mib']} MiB", flush=True)
    if a.per_row_states:
        small = work / "small.mcap"
        size = a.per_row_states * (out.get("generate", {}).get("bag_bytes", 1e9) / max(
            out.get("generate", {}).get("states", 1), 1)) / 1e9
        generate(small, size, a.compression)
        out["per_row"] = p = _child("--phase", "explain-per-row", "--bag", str(small), "--map", str(map_path),
                                    "--tree", str(tree), "--chunk", str(min(a.chunk, 1000)))
        print(f"per row: {p['states']:,} states in {p['seconds']} s = {p['states_per_s']:,} states/s (the default, "
              f"bit for bit an array's results)", flush=True)
    ok_rate = e["states_per_s"] >= 50_000
    ok_mem = e["rss_max_mib"] <= 500 and e["peak_rss_mib"] <= 500
    print(f"{'PASS' if ok_rate else 'FAIL'}: explain >= 50 000 states/s ({e['states_per_s']:,})")
    print(f"{'PASS' if ok_mem else 'FAIL'}: memory <= 500 MiB while streaming ({e['rss_max_mib']} MiB, peak "
          f"{e['peak_rss_mib']} MiB) [load average at start {out['load_average']:.1f}]")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    if a.keep:
        print(f"kept {work}")
    else:
        import shutil

        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
