"""The ROS 1 bridge (issue 24 part 3): live topics -> states by a MAP.yaml -> a live session -> /xaiframe/... topics.

Without ROS: the node's logic on ROS 1 messages of a docking episode (the same states as the same messages read
from a ROS 1 bag, bit for bit; skew, missing topics, unreadable and non-finite values skipped and counted;
custom types from the connection's definitions), the sink's messages (the MCAP export's JSON bytes, the
attribution arrays, the trust diagnostics) on a fake backend, and the one-line errors. With ROS (a real
``roscore`` on 127.0.0.1, skipped with the reason where it cannot start): a publisher node replays a docking
episode at 10 Hz, the bridge (``xaiframe ros``) explains it with lmt, a listener node checks the attributions
arrive for >= 99 % of the states with the records' and the explainer's values; killing roscore mid-run ends the
bridge cleanly with its records kept.
"""
from __future__ import annotations

import csv
import functools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

sys.path.insert(0, str(Path(__file__).parent))

import robot_bags as rb
import ros_nodes as rn

from xaiframe.cli.main import main
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe.dataset import BagMap, BagMapError, read_bag_states
from xaiframe.export.topics import attribution_topic, trust_topic
from xaiframe.live import LiveSession
from xaiframe.plugins import get_environment
from xaiframe.ros import RosError, RosSink, RosSource, StateAssembler
from xaiframe.ros.messages import ERROR, OK, WARN, attribution_array, trust_diagnostic
from xaiframe.ros.ros1 import master_pid
from xaiframe.ros.sink import BridgeTimings, check_prefix

ROOT = Path(__file__).resolve().parent.parent
NODES = Path(__file__).parent / "ros_nodes.py"
TOPICS = ["/berth", "/odom", "/clearance"]


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def docking(tmp_path_factory):
    """``(env, agent, X, A, tree path, lmt on that tree)``: a docking episode and a small lmt saved as a tree."""
    from xaiframe.cli.common import make_explainer
    from xaiframe_lmt.serialize import save_tree

    spec = get_environment("docking")
    env, agent = spec.make_env(), spec.load_agent()
    small = {"n_samples": 3000, "on_policy": None}  # the environment's own lmt builds for minutes
    fit = make_explainer(spec, "lmt", {"max_leaves": 24, **small}, seed=0, domain=env)
    data = FitData(domain=env, trajectory_states=rollout_states(env, agent, 1, seed=100_000, max_steps=200),
                   env_name=spec.name)
    fit.fit(agent, data)
    tree = save_tree(tmp_path_factory.mktemp("tree") / "tree.json", fit.tree_model_)
    lmt = make_explainer(spec, "lmt", {"tree_path": str(tree), **small}, seed=0, domain=env)
    lmt.fit(agent, data)
    X = rollout_states(env, agent, 1, seed=7, max_steps=100)
    return env, agent, X, np.asarray(agent(X), dtype=np.float64), tree, lmt


class FakeBackend:
    """A backend without ROS: subscriptions kept, publishes recorded."""

    encoding, where = "ros1", "fake"

    def __init__(self, diagnostics: bool = True) -> None:
        self.callbacks: dict = {}
        self.advertised: dict = {}
        self.sent: list = []
        self.diagnostics, self.up = diagnostics, True

    def subscribe(self, topic, callback):
        self.callbacks[topic] = callback

    def advertise(self, topic, kind, latch=False):
        if kind == "diagnostics" and not self.diagnostics:
            raise RosError("diagnostic_msgs is not installed")
        self.advertised[topic] = (kind, latch)

    def publish(self, topic, payload):
        assert topic in self.advertised, topic
        self.sent.append((topic, payload))

    def alive(self):
        return self.up

    def shutdown(self, reason):
        self.up = False


def feed(assembler: StateAssembler, messages) -> list:
    out = []
    for topic, msgtype, definition, raw, t in messages:
        s = assembler.add(topic, msgtype, definition, raw, t)
        if s is not None:
            out.append(s)
    return out


# ------------------------------------------------------------------------------------ the node's logic, no ROS
def test_live_messages_make_the_states_a_ros1_bag_of_them_makes_bit_for_bit(docking, tmp_path):
    env, agent, X, A, _, _ = docking
    msgs = rn.ros1_messages(X, A, 0.1)
    a = StateAssembler(BagMap.from_text(rb.DOCKING_MAP), env.feature_names)
    states = feed(a, msgs)
    S = np.array([s.state for s in states])
    np.testing.assert_array_equal(S, rb.docking_expected(X))
    bag = rb.write_bag(tmp_path / "log", "ros1", rb.docking_messages(X, A))
    from_bag = np.concatenate([c.states for c in read_bag_states(bag, BagMap.from_text(rb.DOCKING_MAP),
                                                                 env.feature_names)])
    np.testing.assert_array_equal(S, from_bag)
    assert [s.index for s in states] == list(range(len(X)))
    assert a.stats["states"] == len(X) and a.stats["skipped"] == 0
    assert a.stats["messages"] == {"/berth": len(X), "/odom": len(X), "/clearance": len(X)}
    assert a.ignored_action == "/thrusters" and "/thrusters" not in a.topics
    assert all(s.assembled_ns >= 0 for s in states) and [s.t_ns for s in states] == sorted(s.t_ns for s in states)


def test_late_missing_unreadable_and_nan_messages_skip_their_states_and_are_counted(docking):
    env, agent, X, A, _, _ = docking
    text = rb.DOCKING_MAP.replace("max_skew_s: 0.2\n", "max_skew_s: 0.2\ntopics:\n  /clearance: {max_skew_s: 0.5}\n")
    a = StateAssembler(BagMap.from_text(text), env.feature_names)
    by = {m[0]: m for m in rn.ros1_messages(X[:1], A[:1], 1.0)}
    berth, odom, clear = (by[t] for t in TOPICS)

    def at(m, t, raw=None):
        return (m[0], m[1], m[2], m[3] if raw is None else raw, t)

    s = 1_000_000_000
    made = feed(a, [at(berth, 0),  # 0: nothing heard yet: /odom and /clearance have no message
                    at(odom, 1 * s), at(berth, 1 * s + 1),  # 1: /clearance still none
                    at(clear, 2 * s), at(berth, 2 * s + 400_000_000),  # 2: /odom 1.4 s old: too old
                    at(odom, 3 * s), at(berth, 3 * s + 100_000_000),  # 3: /clearance 1.1 s old (its own 0.5 s)
                    at(clear, 4 * s), at(odom, 4 * s), at(berth, 4 * s + 150_000_000),  # 4: made (both in skew)
                    at(odom, 5 * s, raw=odom[3][:40]), at(clear, 5 * s), at(berth, 5 * s),  # 5: /odom truncated
                    at(odom, 6 * s), at(clear, 6 * s, raw=clear[3][:-8] + np.float32(np.nan).tobytes()
                                       + clear[3][-4:]),
                    at(berth, 6 * s)])  # 6: d_obs is NaN
    assert [m.index for m in made] == [4]
    np.testing.assert_array_equal(made[0].state, rb.docking_expected(X[:1])[0])
    st = a.stats
    assert st["time_base_messages"] == 7 and st["states"] == 1 and st["skipped"] == 6
    assert st["skipped_by_topic"]["/odom"] == {"no_message": 1, "too_old": 1, "unreadable": 1}
    assert st["skipped_by_topic"]["/clearance"] == {"no_message": 2, "too_old": 1, "unreadable": 0}
    assert st["skipped_not_finite"] == {"d_obs": 1}


def test_custom_types_are_read_from_the_connections_definition(docking):
    env, agent, X, A, _, _ = docking
    msgs = rn.ros1_messages(X[:3], A[:3], 0.1)
    without = [(t, ty, "" if ty.startswith("harbour_msgs") else d, raw, when) for t, ty, d, raw, when in msgs]
    a = StateAssembler(BagMap.from_text(rb.DOCKING_MAP), env.feature_names)
    with pytest.raises(BagMapError, match="harbour_msgs/msg/Clearance"):
        feed(a, without)
    defined = rb.DOCKING_MAP + "types:\n  harbour_msgs/msg/Clearance: |\n" + "".join(
        f"    {line}\n" for line in rb.CUSTOM["harbour_msgs/msg/Clearance"].splitlines())
    b = StateAssembler(BagMap.from_text(defined), env.feature_names)  # the map's own definition does instead
    np.testing.assert_array_equal([s.state for s in feed(b, without)], rb.docking_expected(X[:3]))


def test_a_source_hands_states_on_and_a_field_the_type_lacks_stops_it_with_the_reason(docking):
    env, agent, X, A, _, _ = docking
    backend = FakeBackend()
    src = RosSource(BagMap.from_text(rb.DOCKING_MAP), env.feature_names, backend).start()
    assert list(backend.callbacks) == TOPICS
    for topic, ty, d, raw, _ in rn.ros1_messages(X[:5], A[:5], 0.1):
        if topic in backend.callbacks:
            backend.callbacks[topic](topic, ty, d, raw)
    got = list(src.states(timeout=0.3))
    np.testing.assert_array_equal([s.state for s in got], rb.docking_expected(X[:5]))
    bad = RosSource(BagMap.from_text(rb.DOCKING_MAP.replace("twist.twist.linear.y", "twist.twist.linear.q")),
                    env.feature_names, FakeBackend()).start()
    for topic, ty, d, raw, _ in rn.ros1_messages(X[:2], A[:2], 0.1):
        if topic in bad.backend.callbacks:
            bad.backend.callbacks[topic](topic, ty, d, raw)
    with pytest.raises(RosError, match="has no field 'q'"):
        list(bad.states(timeout=0.3))
    with pytest.raises(BagMapError, match="misses 'r'"):
        RosSource(BagMap.from_text(rb.DOCKING_MAP.replace("  r: {topic: /odom, field: twist.twist.angular.z}\n", "")),
                  env.feature_names, FakeBackend())


def test_the_sink_publishes_the_records_as_the_mcap_export_arrays_and_diagnostics(docking, tmp_path):
    env, agent, X, A, _, lmt = docking
    backend = FakeBackend()
    sink = RosSink(backend, "/robot1/xaiframe")
    with LiveSession(agent, env, {"lmt": lmt}, tmp_path / "run", sinks=[sink], period_s=0.05) as session:
        for k, x in enumerate(rb.docking_expected(X[:8])):
            session.wait(session.submit(x, step=k), timeout=30)
    assert backend.advertised["/robot1/xaiframe/run"] == ("string", True)
    assert backend.advertised["/robot1/xaiframe/lmt/attributions_array"][0] == "float64_array"
    assert backend.advertised["/diagnostics"][0] == "diagnostics"
    with open(tmp_path / "run" / "records" / "lmt.csv", newline="") as fh:
        rows = {int(r["step"]): r for r in csv.DictReader(fh)}
    assert sorted(rows) == list(range(8))
    att = attribution_topic("lmt", env.feature_names, env.action_names)
    trust = trust_topic("lmt", env.action_names)
    by = {}
    for topic, payload in backend.sent:
        by.setdefault(topic, []).append(payload)
    msgs = [json.loads(p.data) for p in by["/robot1/xaiframe/lmt/attributions"]]
    assert [m["step"] for m in msgs] == list(range(8))
    for p, m in zip(by["/robot1/xaiframe/lmt/attributions"], msgs):
        assert p.data.encode() == att.message(rows[m["step"]])  # the MCAP export's bytes
        e = lmt.explain(rb.docking_expected(X[:8])[m["step"]])
        assert [[m["attributions"][o][f] for f in env.feature_names] for o in env.action_names] == \
            e.attributions.tolist()
    for p, k in zip(by["/robot1/xaiframe/lmt/attributions_array"], range(8)):
        assert p.dims == (("output", 5, 45), ("feature", 9, 9))
        assert list(p.data) == [float(rows[k][f"attr.{o}.{f}"]) for o in env.action_names for f in env.feature_names]
    assert [p.data.encode() for p in by["/robot1/xaiframe/lmt/trust"]] == [trust.message(rows[k]) for k in range(8)]
    levels = [p.statuses[0].level for p in by["/diagnostics"]]
    assert levels == [OK if rows[k]["trusted"] == "1" else WARN for k in range(8)]
    assert len(by["/robot1/xaiframe/state"]) == 8 and len(by["/robot1/xaiframe/lmt/staleness"]) == 8
    assert json.loads(by["/robot1/xaiframe/run"][0].data)["feature_names"] == list(env.feature_names)


def test_the_payload_helpers_and_the_prefix_check():
    rec = {"attr.a.x": "1.5", "attr.a.y": "", "attr.b.x": "-2", "attr.b.y": "0.25", "ok": "0", "error": "boom",
           "trusted": "", "trust_reason": "", "episode": "0", "step": "3", "gap_pct.a": "", "gap_pct.b": "",
           "state_time_ns": "17"}
    arr = attribution_array(rec, ["x", "y"], ["a", "b"])
    assert arr.dims == (("output", 2, 4), ("feature", 2, 2))
    assert arr.data[0] == 1.5 and np.isnan(arr.data[1]) and arr.data[2:] == (-2.0, 0.25)
    d = trust_diagnostic("lmt", rec, ["a", "b"])
    assert d.stamp_ns == 17 and d.statuses[0].level == ERROR and "boom" in d.statuses[0].message
    assert trust_diagnostic("lmt", {**rec, "ok": "1", "trusted": "0", "trust_reason": "gap"}, ["a"]).statuses[0] \
        .message == "gap"
    t = BridgeTimings(keep=2)
    t.made(1, 1_000)
    t.published(1, 6_000_000, 0.001)  # made -> published 5.999 ms, of which the explainer 1 ms
    t.published(2, 9_000_000, 0.001)  # never made (or forgotten): not counted
    t.made(3, 0)
    t.published(3, 1_000_000, float("nan"))  # no latency: not counted
    assert t.summary()["n"] == 1 and t.summary()["overhead_p95_ms"] == 4.999
    assert t.summary()["end_to_end_p50_ms"] == 5.999
    t.made(4, 0)
    t.made(5, 0)
    assert t.made_at(1) is None and t.made_at(5) == 0  # the last `keep` only
    assert check_prefix("/robot_1/xaiframe") == "/robot_1/xaiframe"
    for bad in ("xaiframe", "/", "/a/", "/1a", "/a b", 3):
        with pytest.raises(ValueError, match="prefix"):
            check_prefix(bad)


def test_without_diagnostic_msgs_the_trust_is_left_out_with_a_warning(docking, tmp_path):
    env, agent, X, A, _, lmt = docking
    said = []
    sink = RosSink(FakeBackend(diagnostics=False), log=said.append)
    sink.open({"feature_names": list(env.feature_names), "action_names": list(env.action_names),
               "methods": {"lmt": {"kind": "attribution", "tags": {"surrogate": True}}}})
    assert "/diagnostics" not in sink.topics and "/xaiframe/lmt/trust" in sink.topics
    assert any("diagnostic_msgs" in s for s in said)


def test_the_ros2_backend_imports_without_rclpy_and_says_so_when_made():
    from xaiframe.ros import ros2

    try:
        import rclpy  # noqa: F401
        pytest.skip("rclpy is installed here")
    except ImportError:
        pass
    with pytest.raises(RosError, match="rclpy.*untested"):
        ros2.Ros2Backend()


def test_without_rospy_the_error_says_what_to_install(monkeypatch, tmp_path):
    from xaiframe.ros import ros1

    monkeypatch.setitem(sys.modules, "rospy", None)  # import rospy fails, as where it is not installed
    monkeypatch.setattr(ros1, "DEBIAN_DIST_PACKAGES", str(tmp_path))
    monkeypatch.delenv(ros1.ROSPY_PATH_ENV, raising=False)
    with pytest.raises(RosError, match="apt-get install ros-core python3-rospy"):
        ros1.import_rospy()


def test_a_bad_map_is_a_one_line_error_before_any_ros(tmp_path, capsys):
    m = tmp_path / "map.yaml"
    m.write_text(rb.DOCKING_MAP.replace("  r: {topic: /odom, field: twist.twist.angular.z}\n", ""))
    assert main(["ros", "--map", str(m), "--env", "docking", "--explainers", "lmt", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "--map" in err and "misses 'r'" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------------ a real roscore
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@functools.lru_cache(maxsize=1)
def _rospy_importable() -> str:
    """Empty when rospy and the message packages the nodes use import as the bridge imports them (in a child:
    this process's sys.path stays as it is), else why not."""
    code = ("from xaiframe.ros.ros1 import import_rospy; import_rospy()\n"
            "import genpy.dynamic, std_msgs.msg, diagnostic_msgs.msg")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    return "" if p.returncode == 0 else (p.stderr.strip().splitlines() or ["?"])[-1] + (
        " (Debian: apt-get install ros-core python3-rospy python3-std-msgs python3-diagnostic-msgs)")


class Roscore:
    def __init__(self, tmp: Path) -> None:
        self.port = _free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        home = tmp / "ros_home"
        home.mkdir()
        self.env = {**os.environ, "ROS_MASTER_URI": self.uri, "ROS_IP": "127.0.0.1", "ROS_HOSTNAME": "127.0.0.1",
                    "ROS_HOME": str(home), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        self.env.pop("ROS_PACKAGE_PATH", None)
        self.log = open(tmp / "roscore.log", "w")
        self.proc = subprocess.Popen(["roscore", "-p", str(self.port)], env=self.env, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def wait(self, timeout: float = 30.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.proc.poll() is None:
            if master_pid(self.uri, 1.0) is not None:
                time.sleep(0.5)  # rosout registered too
                self.children = _descendants(self.proc.pid)  # rosmaster, rosout: process groups of their own
                return True
            time.sleep(0.2)
        return False

    def kill(self, sig: int = signal.SIGINT) -> None:
        """``SIGINT``: roscore stops its nodes; ``SIGKILL``: it and its nodes die at once."""
        pids = [self.proc.pid] + (getattr(self, "children", None) or _descendants(self.proc.pid))
        for pid in pids if sig == signal.SIGKILL else pids[:1]:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        for pid in pids[1:]:  # whatever roscore left behind
            _wait_gone(pid)


def _descendants(pid: int) -> list[int]:
    """The processes under ``pid`` (Linux /proc)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                parent[int(d.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _wait_gone(pid: int, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while "zombie" not in _state(pid):
        if time.monotonic() > end:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                return
            end = time.monotonic() + timeout
        time.sleep(0.1)


def _state(pid: int) -> str:
    try:
        return next((line for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                     if line.startswith("State:")), "").lower()
    except OSError:
        return "zombie"


def _group_alive(pgid: int) -> bool:
    """A process of group ``pgid`` still runs (zombies, which a container's init may never reap, do not count)."""
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                fields = stat[stat.rindex(")") + 2:].split()
            except (OSError, ValueError):
                continue
            if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
                return True
    return False


def _wait_group_gone(pgid: int, timeout: float = 10.0) -> bool:
    """True when group ``pgid`` ended within ``timeout`` s; else it is killed and False."""
    end = time.monotonic() + timeout
    while _group_alive(pgid):
        if time.monotonic() > end:
            try:
                os.killpg(pgid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            time.sleep(0.5)
            return False
        time.sleep(0.1)
    return True


@pytest.fixture
def roscore(tmp_path):
    if shutil.which("roscore") is None:
        pytest.skip("roscore is not installed (Debian: apt-get install ros-core python3-rospy)")
    why = _rospy_importable()
    if why:
        pytest.skip(f"rospy cannot be imported: {why}")
    core = Roscore(tmp_path)
    try:
        if not core.wait():
            core.log.flush()
            tail = (tmp_path / "roscore.log").read_text()[-500:]
            pytest.skip(f"roscore could not start on 127.0.0.1:{core.port}: {tail}")
        yield core
    finally:
        core.kill()
        core.log.close()


class Nodes:
    """The test's processes (each its own process group), stopped at the end whatever happened."""

    def __init__(self, core: Roscore, tmp: Path) -> None:
        self.core, self.tmp, self.procs = core, tmp, []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "w")
        p = subprocess.Popen(args, env=self.core.env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                             start_new_session=True)
        self.procs.append((p, log))
        return p

    def text(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def stop(self) -> None:
        for p, log in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(10)
            _wait_group_gone(p.pid)
            log.close()


def _until(cond, timeout: float, what: str, nodes: Nodes) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            logs = {n: nodes.text(n)[-1500:] for n in ("bridge", "listener", "replay") if (nodes.tmp / f"{n}.log")
                    .exists()}
            raise AssertionError(f"timed out waiting for {what}; logs: {logs}")
        time.sleep(0.1)


def _bridge(nodes: Nodes, tmp: Path, tree: Path, run: Path) -> subprocess.Popen:
    m = tmp / "map.yaml"
    m.write_text(rb.DOCKING_MAP)
    return nodes.start("bridge", [sys.executable, "-m", "xaiframe", "ros", "--map", str(m), "--env", "docking",
                                  "--explainers", "lmt", "--tree", str(tree), "--set", "lmt.n_samples=3000",
                                  "--set", "lmt.on_policy=null", "--fit-episodes", "0", "--period", "0.1",
                                  "--out", str(run)])


def _records(run: Path) -> dict[int, dict[str, str]]:
    p = run / "records" / "lmt.csv"
    if not p.exists():
        return {}
    with open(p, newline="") as fh:
        return {int(r["step"]): r for r in csv.DictReader(fh)}


def test_a_replayed_docking_episode_is_explained_live_and_published(roscore, docking, tmp_path):
    env, agent, X, A, tree, lmt = docking
    np.savez(tmp_path / "episode.npz", X=X, A=A)
    run, out, ready = tmp_path / "run", tmp_path / "heard.jsonl", tmp_path / "ready"
    heard = ["/xaiframe/lmt/attributions", "/xaiframe/lmt/attributions_array", "/diagnostics"]
    nodes = Nodes(roscore, tmp_path)
    try:
        listener = nodes.start("listener", [sys.executable, str(NODES), "listen", str(out), str(ready),
                                            "--topics", *heard])
        bridge = _bridge(nodes, tmp_path, tree, run)
        _until(ready.exists, 180, "the listener to connect to the bridge", nodes)
        replay = nodes.start("replay", [sys.executable, str(NODES), "publish", str(tmp_path / "episode.npz"),
                                        "--rate", "10", "--wait-for", *TOPICS])
        _until(lambda: replay.poll() is not None, 120, "the replay to end", nodes)
        assert replay.returncode == 0, nodes.text("replay")

        def n_heard() -> int:
            return sum(1 for line in out.read_text().splitlines() if '"/xaiframe/lmt/attributions"' in line)

        _until(lambda: n_heard() >= len(X) or bridge.poll() is not None, 30, "the attributions", nodes)
        time.sleep(0.5)
        os.killpg(bridge.pid, signal.SIGINT)
        bridge.wait(60)
        listener_alive = listener.poll() is None
    finally:
        nodes.stop()
    log = nodes.text("bridge")
    assert bridge.returncode == 0, log[-3000:]
    assert listener_alive and "ended (interrupted)" in log
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    raw = [x["msg"] for x in lines if x["topic"] == heard[0]]
    att = [json.loads(x) for x in raw]
    arrays = [x["msg"] for x in lines if x["topic"] == heard[1]]
    diags = [x["msg"] for x in lines if x["topic"] == heard[2]]
    steps = [m["step"] for m in att]
    assert len(set(steps)) >= 0.99 * len(X), f"{len(set(steps))} of {len(X)} states' attributions arrived"
    rows = _records(run)
    meta = json.loads((run / "run.json").read_text())
    assert meta["finished"] and meta["live"]["ros"]["states"]["states"] == len(X)
    topic = attribution_topic("lmt", env.feature_names, env.action_names)
    with open(run / "trajectory.csv", newline="") as fh:
        made = {int(r["step"]): np.array([float(r[f]) for f in env.feature_names]) for r in csv.DictReader(fh)}
    expected = rb.docking_expected(X)
    same = sum(np.array_equal(made[k], expected[k]) for k in made)
    assert same >= 0.99 * len(X), f"{same} of {len(X)} states made as the log's"
    for text, m, a in zip(raw, att, arrays):
        k = m["step"]
        assert text.encode() == topic.message(rows[k])  # the records' numbers, bit for bit
        e = lmt.explain(made[k])  # the explainer's on the state the bridge made
        assert [[m["attributions"][o][f] for f in env.feature_names] for o in env.action_names] == \
            e.attributions.tolist()
        assert a["data"] == e.attributions.ravel().tolist() and a["dims"] == [["output", 5, 45], ["feature", 9, 9]]
    assert len(diags) == len(att)
    assert [d["status"][0]["level"] for d in diags] == [OK if rows[m["step"]]["trusted"] == "1" else WARN
                                                        for m in att]


def test_killing_roscore_mid_run_ends_the_bridge_cleanly_with_its_records_kept(roscore, docking, tmp_path):
    env, agent, X, A, tree, lmt = docking
    np.savez(tmp_path / "episode.npz", X=X, A=A)
    run = tmp_path / "run"
    nodes = Nodes(roscore, tmp_path)
    try:
        bridge = _bridge(nodes, tmp_path, tree, run)
        nodes.start("replay", [sys.executable, str(NODES), "publish", str(tmp_path / "episode.npz"), "--rate", "10",
                               "--repeat", "--wait-for", *TOPICS])
        _until(lambda: len(_records(run)) >= 15, 180, "15 records", nodes)
        before = len(_records(run))
        roscore.kill(signal.SIGKILL)  # the master dies (its process group: rosmaster, rosout)
        bridge.wait(60)
        group_gone = _wait_group_gone(bridge.pid)
    finally:
        nodes.stop()
    log = nodes.text("bridge")
    assert bridge.returncode == 0, log[-3000:]
    assert "ended (master gone)" in log and "stopped answering" in log
    assert group_gone  # the bridge's explainer processes ended with it
    rows = _records(run)
    meta = json.loads((run / "run.json").read_text())
    assert len(rows) >= before and meta["finished"] and (run / "summary.json").exists()
    assert meta["live"]["ros"]["ended_by"] == "master gone"
    assert all(r["ok"] == "1" for r in rows.values())
    assert len(rows) >= meta["live"]["ros"]["submitted"] - 2  # latest wins: at most the newest ones skipped


def test_no_master_is_a_one_line_error_before_any_fitting(tmp_path):
    m = tmp_path / "map.yaml"
    m.write_text(rb.DOCKING_MAP)
    uri = f"http://127.0.0.1:{_free_port()}"  # nobody there
    p = subprocess.run([sys.executable, "-m", "xaiframe", "ros", "--map", str(m), "--env", "docking", "--explainers",
                        "lmt", "--master-uri", uri, "--out", str(tmp_path / "run")], capture_output=True, text=True,
                       timeout=120, cwd=ROOT, env={**os.environ, "ROS_HOME": str(tmp_path)}, check=False)
    assert p.returncode == 2, p.stderr[-2000:]
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("xaiframe: error: ") and (f"no ROS master answers at {uri}" in line or "needs rospy" in line)
    assert "fitting" not in p.stderr
