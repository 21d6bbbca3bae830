"""Robot logs in (issue 24 part 1): explain-dataset on rosbag2 (sqlite3, MCAP), plain MCAP and ROS 1 bags.

The logs are written in the tests (tests/robot_bags.py) from a docking and a pendulum episode; explained, they
give the same results as the same states from a run folder or an array (bit for bit; float32 message fields and
the quaternion of the docking heading as those fields and that conversion give them back). Also: the skew rule
(skipped states counted), missing topics, custom message types (in the log, or beside the map for a log without
definitions), streaming across blocks and chunks, resuming, the action trust line, map-bag and the map's checks.
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

sys.path.insert(0, str(Path(__file__).parent))

import robot_bags as rb  # noqa: E402

from xaiframe.cli.main import main  # noqa: E402
from xaiframe.cli.map_bag import bag_states, bag_summary_lines, cmd_map_bag  # noqa: E402
from xaiframe.core.errors import UsageError  # noqa: E402
from xaiframe.core.explainer import FitData  # noqa: E402
from xaiframe.core.rollout import rollout_states  # noqa: E402
from xaiframe.dataset import (  # noqa: E402
    TIME_COLUMN,
    BagError,
    BagMap,
    BagMapError,
    BagStates,
    action_trust,
    explain_dataset,
    iter_results,
    load_states,
    read_bag_states,
    read_manifest,
    read_results,
    scaffold_map,
)
from xaiframe.dataset import bag_io  # noqa: E402
from xaiframe.dataset import core as dataset_core  # noqa: E402
from xaiframe.dataset.bag_fields import DecodedFields, TopicFields, parse_path  # noqa: E402
from xaiframe.plugins import get_environment  # noqa: E402

KINDS = ("sqlite3", "mcap", "ros1", "plain-mcap")
VOLATILE = ("latency_s", "worker")


def fitted(env_name: str, params: dict | None = None):
    """``(env, agent, lmt fitted as the CLI fits it but smaller)``."""
    from xaiframe.cli.common import make_explainer

    spec = get_environment(env_name)
    env, agent = spec.make_env(), spec.load_agent()
    explainer = make_explainer(spec, "lmt", params or {}, seed=0, domain=env)
    traj = rollout_states(env, agent, 1 if env_name == "docking" else 2, seed=100_000,
                          max_steps=200 if env_name == "docking" else None)
    explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    return env, agent, explainer


@pytest.fixture(scope="module")
def docking():
    env, agent, explainer = fitted("docking", {"max_leaves": 24, "n_samples": 3000, "on_policy": None})  # no rollouts
    X = rollout_states(env, agent, 1, seed=7, max_steps=30)
    return env, agent, explainer, X, np.asarray(agent(X), dtype=np.float64)


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    """The pendulum agent, its lmt, and a run folder written by compare (its trajectory.csv states)."""
    env, agent, explainer = fitted("pendulum")
    run = tmp_path_factory.mktemp("pendulum") / "run"
    assert main(["compare", "--explainers", "lmt", "--steps", "40", "--out", str(run), "--metrics", "none",
                 "--no-progress"]) == 0
    X, _ = load_states(run, env.feature_names)
    return env, agent, explainer, run, X, np.asarray(agent(X), dtype=np.float64)


def _log(tmp_path: Path, kind: str, messages, name: str = "log", **kw) -> Path:
    return rb.write_bag(tmp_path / f"{name}-{kind}", kind, messages, **kw)


def _map(tmp_path: Path, text: str, name: str = "map.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def stable(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=list(VOLATILE))


def _explain(source, explainer, out: Path, **kw) -> pd.DataFrame:
    explain_dataset(source, explainer, out, chunk=kw.pop("chunk", 7), progress=False, **kw)
    return read_results(out)


# ------------------------------------------------------------------------------------ same results as the states
@pytest.mark.parametrize("kind", KINDS)
def test_a_pendulum_log_gives_the_run_folders_results_bit_for_bit(kind, pendulum, tmp_path):
    env, agent, explainer, run, X, A = pendulum
    bag = _log(tmp_path, kind, rb.pendulum_messages(X, A))
    source = BagStates(bag, _map(tmp_path, rb.PENDULUM_MAP), env.feature_names, env.action_names)
    assert source.n_rows == len(X) and source.extra_columns == (TIME_COLUMN, "logged.torque")
    got = _explain(source, explainer, tmp_path / "bag")
    want = _explain(X, explainer, tmp_path / "run")
    pd.testing.assert_frame_equal(stable(got)[list(stable(want).columns)], stable(want), check_exact=True)
    assert got.columns.tolist()[:3] == ["row", TIME_COLUMN, "logged.torque"]
    np.testing.assert_array_equal(got[TIME_COLUMN], rb.T0 + np.arange(len(X)) * rb.PENDULUM_DT)
    np.testing.assert_array_equal(got["logged.torque"], A[:, 0])
    m = read_manifest(tmp_path / "bag")
    assert m["extra_columns"] == [TIME_COLUMN, "logged.torque"] and m["input"]["map"]["time_base"] == "/joint_states"
    trust = action_trust(iter_results(tmp_path / "bag"), ["torque"], env.action_low, env.action_high)
    assert trust["fraction"] == 1.0 and trust["with_logged_action"] == len(X)
    assert "reproduces the logged action within 5 % (of each output's range) on 100.0 % of states" in trust["line"]


@pytest.mark.parametrize("kind", (*KINDS, "json-mcap"))
def test_a_docking_log_gives_its_states_to_the_float32_of_its_fields(kind, docking, tmp_path):
    env, agent, explainer, X, A = docking
    bag = _log(tmp_path, kind, rb.docking_messages(X, A))
    text = rb.DOCKING_MAP if kind != "json-mcap" else rb.DOCKING_MAP.replace("field: pose, convert",
                                                                             "field: pose.orientation, convert")
    source = BagStates(bag, _map(tmp_path, text), env.feature_names, env.action_names)
    expected = rb.docking_expected(X)
    parts = list(source.chunks(11))
    states = np.concatenate([p[1] for p in parts])
    np.testing.assert_array_equal(states, expected)  # exact: float64 fields as written, float32 ones as float32
    np.testing.assert_allclose(states[:, 2], X[:, 2], rtol=0, atol=1e-15)  # the heading through its quaternion
    logged = np.column_stack([np.concatenate([p[2][f"logged.{o}"] for p in parts]) for o in env.action_names])
    np.testing.assert_allclose(logged, A, rtol=1e-12, atol=1e-9)  # N -> kN, rad -> deg
    if kind == "mcap":
        got = _explain(source, explainer, tmp_path / "bag")
        want = _explain(expected, explainer, tmp_path / "arr")
        pd.testing.assert_frame_equal(stable(got)[list(stable(want).columns)], stable(want), check_exact=True)
        trust = action_trust(got, list(env.action_names), env.action_low, env.action_high)
        assert trust["fraction"] == 1.0


@pytest.mark.parametrize("kind, compression", [("sqlite3", "message"), ("mcap", "message"), ("mcap", "file")])
def test_compressed_rosbag2_logs_and_single_storage_files_give_the_same_states(kind, compression, pendulum,
                                                                              tmp_path):
    env, agent, explainer, run, X, A = pendulum
    msgs = rb.pendulum_messages(X, A)
    m = BagMap.from_text(rb.PENDULUM_MAP)
    bag = rb.write_bag(tmp_path / "zstd", kind, msgs, compression=compression)
    got = np.concatenate([c.states for c in read_bag_states(bag, m, env.feature_names)])
    np.testing.assert_array_equal(got, X)
    one = next(rb.write_bag(tmp_path / "plain", kind, msgs).glob("*.db3" if kind == "sqlite3" else "*.mcap"))
    np.testing.assert_array_equal(np.concatenate([c.states for c in read_bag_states(one, m, env.feature_names)]), X)


def test_batch_mode_gives_the_same_attributions_and_close_predictions(docking, tmp_path):
    env, agent, explainer, X, A = docking
    bag = _log(tmp_path, "mcap", rb.docking_messages(X, A))
    source = BagStates(bag, _map(tmp_path, rb.DOCKING_MAP), env.feature_names, env.action_names)
    one = _explain(source, explainer, tmp_path / "one")
    many = _explain(source, explainer, tmp_path / "many", batch=True)
    attr = [c for c in one.columns if c.startswith(("attr.", "base.", "state.", "logged.")) or c == TIME_COLUMN]
    pd.testing.assert_frame_equal(many[attr], one[attr], check_exact=True)
    pred = [c for c in one.columns if c.startswith("pred.")]
    span = env.action_high - env.action_low  # the agent's float32 forward, batched: sums in another order
    assert (np.abs(many[pred].to_numpy() - one[pred].to_numpy()) <= 1e-5 * span).all()
    assert read_manifest(tmp_path / "many")["batch"] is True and "batch" not in read_manifest(tmp_path / "one")
    with pytest.raises(dataset_core.DatasetFolderError, match="other arguments or input"):
        explain_dataset(source, explainer, tmp_path / "one", chunk=7, progress=False, batch=True)


# ------------------------------------------------------------------------------------ the skew rule
def test_late_and_missing_messages_skip_their_states_and_are_counted(pendulum, tmp_path):
    env, agent, explainer, run, X, A = pendulum
    msgs = rb.pendulum_messages(X, A)
    t = lambda k: rb.T0 + k * rb.PENDULUM_DT  # noqa: E731
    out = []
    for m in msgs:
        k = round((m[2] - rb.T0) / rb.PENDULUM_DT)
        if m[0] == "/tip" and k in (5, 6, 7):
            continue  # no tip for states 5-7: state 5 takes tip 4 (55 ms old > 20 ms), so 5, 6, 7 skipped
        if m[0] == "/tip" and k == 10:
            m = (m[0], m[1], t(10) - 30_000_000, m[3])  # 30 ms old: too old for state 10 (9's is older still)
        if m[0] == "/tip" and k == 0:
            continue  # the first state has no tip yet
        if m[0] == "/torque" and k == 12:
            continue  # no logged action for state 12: kept, NaN
        out.append(m)
    out.sort(key=lambda m: m[2])
    bag = _log(tmp_path, "mcap", out)
    stats: dict = {}
    chunks = list(read_bag_states(bag, BagMap.from_text(rb.PENDULUM_MAP), env.feature_names, env.action_names,
                                  chunk=4, stats=stats))
    times = np.concatenate([c.times_ns for c in chunks])
    skipped = {0, 5, 6, 7, 10}
    keep = [k for k in range(len(X)) if k not in skipped]
    np.testing.assert_array_equal(times, [t(k) for k in keep])
    np.testing.assert_array_equal(np.concatenate([c.states for c in chunks]), X[keep])
    acts = np.concatenate([c.actions for c in chunks])[:, 0]
    assert np.isnan(acts[keep.index(12)]) and np.isfinite(np.delete(acts, keep.index(12))).all()
    assert stats["skipped"] == 5 and stats["states"] == len(keep) and stats["time_base_messages"] == len(X)
    assert stats["skipped_by_topic"]["/tip"] == {"no_message": 1, "too_old": 4, "unreadable": 0}
    assert stats["action"] == {"topic": "/torque", "logged": len(keep) - 1, "missing": 1, "unreadable": 0}
    # explained: the rows are the kept states, their times the column state_time_ns
    df = _explain(BagStates(bag, BagMap.from_text(rb.PENDULUM_MAP), env.feature_names, env.action_names),
                  explainer, tmp_path / "o")
    np.testing.assert_array_equal(df[TIME_COLUMN], [t(k) for k in keep])


def test_a_field_a_message_does_not_hold_or_a_nan_skips_the_state(pendulum, tmp_path):
    env, agent, explainer, run, X, A = pendulum
    msgs = []
    for m in rb.pendulum_messages(X[:10], A[:10]):
        k = round((m[2] - rb.T0) / rb.PENDULUM_DT)
        if m[0] == "/joint_states" and k == 3:
            m = (m[0], m[1], m[2], {**m[3], "name": ["base"], "velocity": [0.0]})  # no 'hinge' in this one
        if m[0] == "/tip" and k == 4:
            m = (m[0], m[1], m[2], {**m[3], "point": {"x": float("nan"), "y": 0.0}})
        msgs.append(m)
    stats: dict = {}
    got = list(read_bag_states(_log(tmp_path, "sqlite3", msgs), BagMap.from_text(rb.PENDULUM_MAP),
                               env.feature_names, stats=stats))
    assert sum(len(c.times_ns) for c in got) == 8
    assert stats["skipped_by_topic"]["/joint_states"]["unreadable"] == 1 and stats["skipped_not_finite"] == {"x": 1}


def test_a_topic_the_log_lacks_is_a_one_line_error_and_a_log_without_states_is_refused(pendulum, tmp_path):
    env, agent, explainer, run, X, A = pendulum
    bag = _log(tmp_path, "sqlite3", [m for m in rb.pendulum_messages(X[:5], A[:5]) if m[0] != "/torque"])
    with pytest.raises(BagError, match=r"no topic /torque .*the log has: /joint_states, /tip"):
        BagStates(bag, BagMap.from_text(rb.PENDULUM_MAP), env.feature_names, env.action_names)
    late = _map(tmp_path, rb.PENDULUM_MAP.replace("max_skew_s: 0.02", "max_skew_s: 0.001").split("action:")[0])
    with pytest.raises(UsageError, match=r"makes no state: 0 states from 5 time-base messages, 5 skipped "
                                         r"\(/tip: 5 too old\)"):
        bag_states(bag, late, env)


# ------------------------------------------------------------------------------------ custom message types
def test_a_custom_type_is_read_from_the_log_or_from_msg_files_beside_the_map(docking, tmp_path):
    env, agent, explainer, X, A = docking
    bag = _log(tmp_path, "sqlite3", rb.docking_messages(X[:6], A[:6]))
    rb.strip_definitions(bag)  # as recorded before ROS 2 Iron: the custom types' definitions are nowhere
    with pytest.raises(BagMapError, match="'harbour_msgs/msg/Clearance' has no definition"):
        BagStates(bag, BagMap.from_text(rb.DOCKING_MAP), env.feature_names, env.action_names)
    msgs = tmp_path / "msgs"
    for name, text in rb.CUSTOM.items():
        pkg, _, typ = name.split("/")
        (msgs / pkg / "msg").mkdir(parents=True, exist_ok=True)
        (msgs / pkg / "msg" / f"{typ}.msg").write_text(text)
    m = _map(tmp_path, rb.DOCKING_MAP + "msg_paths: [msgs]\n")
    states = np.concatenate([c[1] for c in BagStates(bag, m, env.feature_names, env.action_names).chunks(100)])
    np.testing.assert_array_equal(states, rb.docking_expected(X[:6]))
    inline = rb.DOCKING_MAP + "types:\n" + "".join(
        f"  {n}: |\n" + "".join(f"    {line}\n" for line in t.splitlines()) for n, t in rb.CUSTOM.items())
    got = np.concatenate([c.states for c in read_bag_states(bag, BagMap.from_text(inline), env.feature_names)])
    np.testing.assert_array_equal(got, states)


def test_the_byte_reader_agrees_with_full_deserialisation_on_varied_messages(tmp_path):
    """Strings and sequences of varying length shift the fields: the gathered values equal rosbags' decoding."""
    s = rb.store()
    rng = np.random.default_rng(3)
    for ros1 in (False, True):
        st = rb.store(ros1=ros1)
        raws = []
        for i in range(300):
            names = [f"j{k}" * int(rng.integers(1, 4)) for k in range(int(rng.integers(1, 4)))] + ["hinge"]
            msg = rb.build(st, "sensor_msgs/msg/JointState", {
                "header": {"frame_id": "f" * int(rng.integers(0, 9))}, "name": names,
                "position": rng.normal(size=len(names)), "velocity": rng.normal(size=len(names)),
                "effort": rng.normal(size=int(rng.integers(0, 3)))})
            raws.append(bytes(st.serialize_ros1(msg, "sensor_msgs/msg/JointState") if ros1 else
                              st.serialize_cdr(msg, "sensor_msgs/msg/JointState")))
        buf = np.frombuffer(b"".join(raws), dtype=np.uint8)
        lengths = np.array([len(r) for r in raws])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        paths = [parse_path(p) for p in ("velocity[name=hinge]", "position[0]", "header.stamp.sec", "effort[1]")]
        fast = TopicFields(st.fielddefs, "sensor_msgs/msg/JointState", paths, ros1=ros1)
        decode = (lambda r: st.deserialize_ros1(r, "sensor_msgs/msg/JointState")) if ros1 else \
            (lambda r: st.deserialize_cdr(r, "sensor_msgs/msg/JointState"))
        slow = DecodedFields(paths, decode)
        v1, ok1 = fast.extract(buf, starts, lengths)
        v2, ok2 = slow.extract(buf, starts, lengths)
        np.testing.assert_array_equal(ok1, ok2)
        np.testing.assert_array_equal(v1[ok1], v2[ok2])
        assert 0 < ok1.sum() < len(raws)  # effort[1] is there in some messages only
    del s


# ------------------------------------------------------------------------------------ streaming, resuming
def test_small_blocks_and_chunks_and_overlapping_mcap_chunks_give_the_same_states(pendulum, tmp_path, monkeypatch):
    env, agent, explainer, run, X, A = pendulum
    msgs = rb.pendulum_messages(X, A)
    ref = np.concatenate([c.states for c in read_bag_states(_log(tmp_path, "sqlite3", msgs),
                                                            BagMap.from_text(rb.PENDULUM_MAP), env.feature_names)])
    np.testing.assert_array_equal(ref, X)
    monkeypatch.setattr(bag_io, "BLOCK_MESSAGES", 5)
    for kind, kw in (("sqlite3", {}), ("plain-mcap", {"chunk_size": 300}), ("ros1", {})):
        bag = _log(tmp_path, kind, msgs, name="small", **kw)
        got = list(read_bag_states(bag, BagMap.from_text(rb.PENDULUM_MAP), env.feature_names, env.action_names,
                                   chunk=3))
        assert {len(c.times_ns) for c in got[:-1]} == {3}
        np.testing.assert_array_equal(np.concatenate([c.states for c in got]), X)
        np.testing.assert_array_equal(np.concatenate([c.actions for c in got])[:, 0], A[:, 0])
    # an MCAP file's chunks found through its message index, or (an index that does not check out) by their records
    bag = _log(tmp_path, "plain-mcap", msgs, name="indexed", chunk_size=2000)
    first = np.concatenate([c.states for c in read_bag_states(bag, BagMap.from_text(rb.PENDULUM_MAP),
                                                              env.feature_names)])
    monkeypatch.setattr(bag_io, "_indexed", lambda *a: None)
    again = np.concatenate([c.states for c in read_bag_states(bag, BagMap.from_text(rb.PENDULUM_MAP),
                                                              env.feature_names)])
    np.testing.assert_array_equal(first, X)
    np.testing.assert_array_equal(again, X)


def test_overlapping_mcap_chunks_are_merged_in_time_order(pendulum, tmp_path):
    """Two MCAP files of one rosbag2 whose chunks interleave in time: the states come out in time order."""
    env, agent, explainer, run, X, A = pendulum
    msgs = rb.pendulum_messages(X, A)
    bag = tmp_path / "two"
    rb.write_bag(bag, "mcap", msgs[0::2])
    other = rb.write_bag(tmp_path / "other", "mcap", msgs[1::2])
    meta = (bag / "metadata.yaml").read_text()
    own = next(bag.glob("*.mcap")).name
    shutil.copy(next(other.glob("*.mcap")), bag / "second.mcap")
    (bag / "metadata.yaml").write_text(meta.replace(f"  - {own}\n", f"  - {own}\n  - second.mcap\n"))
    with bag_io.open_bag(bag) as r:
        assert r.kind == "rosbag2-mcap" and len(r._mcap) == 2
        blocks = list(r.blocks(["/joint_states", "/tip", "/torque"]))
    times = np.concatenate([b.time for b in blocks])
    assert len(times) == len(msgs) and np.all(np.diff(times) >= 0)


def test_a_failed_shard_is_redone_by_a_rerun_and_another_map_is_refused(pendulum, tmp_path, monkeypatch):
    env, agent, explainer, run, X, A = pendulum
    bag = _log(tmp_path, "mcap", rb.pendulum_messages(X, A))
    m = _map(tmp_path, rb.PENDULUM_MAP)
    real = dataset_core._explain_chunk

    def lost(task, job):
        if task[0] == 2:
            raise ConnectionError("worker lost")
        return real(task, job)

    monkeypatch.setattr(dataset_core, "_explain_chunk", lost)
    manifest = explain_dataset(BagStates(bag, m, env.feature_names, env.action_names), explainer, tmp_path / "o",
                               chunk=7, progress=False, retries=0)
    assert [s["status"] for s in manifest["shards"]].count("failed") == 1
    monkeypatch.setattr(dataset_core, "_explain_chunk", real)
    again = explain_dataset(BagStates(bag, m, env.feature_names, env.action_names), explainer, tmp_path / "o",
                            chunk=7, progress=False)
    assert again["runs"][-1]["shards_run"] == [2]
    want = _explain(X, explainer, tmp_path / "arr")
    pd.testing.assert_frame_equal(stable(read_results(tmp_path / "o"))[list(stable(want).columns)], stable(want))
    other = _map(tmp_path, rb.PENDULUM_MAP.replace("0.02", "0.03"), "other.yaml")
    with pytest.raises(dataset_core.DatasetFolderError, match="input.map.max_skew_s"):
        explain_dataset(BagStates(bag, other, env.feature_names, env.action_names), explainer, tmp_path / "o",
                        chunk=7, progress=False)


def test_the_stream_serves_a_task_asked_for_again_and_an_older_one_by_reading_again(pendulum, tmp_path):
    env, agent, explainer, run, X, A = pendulum
    source = BagStates(_log(tmp_path, "sqlite3", rb.pendulum_messages(X, A)), BagMap.from_text(rb.PENDULUM_MAP),
                       env.feature_names)
    shards = [{"rows": [i * 4, min(len(X), i * 4 + 4)]} for i in range(10)]
    tasks = dataset_core.StreamTasks(source, 4, [1, 3, 4, 9], shards, 3, source.extra_columns)
    assert len(tasks) == 4 and tasks[2][0] == 4 and tasks[0][0] == 1 and tasks[3][0] == 9
    np.testing.assert_array_equal(tasks[1][2], X[12:16])
    with pytest.raises(IndexError):
        tasks[4]
    assert [t[0] for t in tasks] == [1, 3, 4, 9]


# ------------------------------------------------------------------------------------ map-bag, the map's checks
def test_map_bag_lists_the_log_and_writes_a_map_that_loads(docking, tmp_path, capsys, monkeypatch):
    env, agent, explainer, X, A = docking
    bag = _log(tmp_path, "mcap", rb.docking_messages(X[:4], A[:4]))
    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(bag=str(bag), out=None, env=None, msg_path=None, max_fields=40, force=False)
    assert cmd_map_bag(args) == 0
    out = capsys.readouterr().out
    assert "/clearance  harbour_msgs/msg/Clearance  4 messages (cdr)" in out and "    distance  float32" in out
    assert "pose.orientation  quaternion" in out
    written = tmp_path / "log-mcap.map.yaml"
    m = BagMap.load(written)
    assert m.time_base in ("/berth", "/odom", "/clearance", "/thrusters")
    assert {"berth.pose.position.x", "berth.pose.orientation.yaw", "clearance.distance"} <= set(m.feature_names)
    assert not any("covariance" in f for f in m.feature_names)
    wide = BagMap.from_text(written.read_text().replace("max_skew_s: 0.1 ", "max_skew_s: 1.5 "))
    states = np.concatenate([c.states for c in read_bag_states(bag, wide)])  # the 1 Hz log needs a wider skew
    assert states.shape == (4 if wide.time_base == "/thrusters" else 3, len(m.feature_names))
    with pytest.raises(UsageError, match="exists; give another --out, or --force"):
        cmd_map_bag(args)
    text = scaffold_map(bag, feature_names=env.feature_names, output_names=env.action_names)
    assert "  x~: {topic: TODO, field: TODO}" in text and "#   {topic: /clearance, field: distance}" in text
    assert "#   topic: /thrusters" in text
    with pytest.raises(BagMapError, match=r"features.x~.topic: expected a topic name"):
        BagMap.from_text(text)


@pytest.mark.parametrize("change, message", [
    (lambda t: t.replace("time_base: /joint_states", "time_base: joint_states"), "time_base: expected a topic"),
    (lambda t: t + "extra: 1\n", "unknown key 'extra'"),
    (lambda t: t.replace("  x: /tip point.x\n", "  x: /tip point.x\n  x: /tip point.y\n"), "key 'x' appears twice"),
    (lambda t: t.replace("point.x", "point..x"), "features.x.field: field path"),
    (lambda t: t.replace("align: next", "align: soon"), "'soon' is not 'next' or 'latest'"),
    (lambda t: t.replace("torque: data", "torque: {field: data, scale: 0}"), "scale: 0 would make every value 0"),
    (lambda t: "version: 2\n" + t, "version 2"),
])
def test_a_bad_map_is_a_one_line_error_naming_the_key(change, message):
    with pytest.raises(BagMapError, match=message):
        BagMap.from_text(change(rb.PENDULUM_MAP), where="MAP.yaml")


def test_a_map_must_name_the_environments_features_and_real_fields(pendulum, tmp_path):
    env, agent, explainer, run, X, A = pendulum
    bag = _log(tmp_path, "sqlite3", rb.pendulum_messages(X[:3], A[:3]))
    with pytest.raises(BagMapError, match=r"misses 'theta_dot'; names 'thetadot'"):
        BagStates(bag, BagMap.from_text(rb.PENDULUM_MAP.replace("theta_dot:", "thetadot:")), env.feature_names)
    with pytest.raises(BagMapError, match=r"feature 'y' \(/tip point.z\).*Point has no field 'z'|no field"):
        BagStates(bag, BagMap.from_text(rb.PENDULUM_MAP.replace("point.y", "point.q")), env.feature_names)
    with pytest.raises(BagMapError, match="is not a number"):
        BagStates(bag, BagMap.from_text(rb.PENDULUM_MAP.replace("point.y", "header.frame_id")), env.feature_names)
    with pytest.raises(BagMapError, match="'torq' is not an action"):
        BagStates(bag, BagMap.from_text(rb.PENDULUM_MAP.replace("torque: data", "torq: data")), env.feature_names,
                  env.action_names)


def test_the_cli_summary_names_the_skips_and_the_trust_line(pendulum, tmp_path):
    env, agent, explainer, run, X, A = pendulum
    A2 = A.copy()
    A2[::4, 0] += 1.0  # a quarter of the logged torques 1 N·m (25 % of the range) off the agent's
    bag = _log(tmp_path, "mcap", rb.pendulum_messages(X, A2))
    source = bag_states(bag, _map(tmp_path, rb.PENDULUM_MAP), env)
    explain_dataset(source, explainer, tmp_path / "o", chunk=9, progress=False)
    lines = bag_summary_lines(source, tmp_path / "o", env)
    assert lines[0].endswith(f"{len(X)} states from {len(X)} time-base messages, 0 skipped; logged action "
                             f"(/torque) for {len(X)}, missing for 0")
    n_off = len(range(0, len(X), 4))
    frac = (len(X) - n_off) / len(X) * 100
    assert lines[1] == (f"the agent reproduces the logged action within 5 % (of each output's range) on {frac:.1f} % "
                        f"of states ({len(X) - n_off} of {len(X)} with a logged action)")


def test_the_cli_explains_a_log_when_the_parser_takes_map(pendulum, tmp_path, capsys):
    """The command line end to end."""
    env, agent, explainer, run, X, A = pendulum
    bag = _log(tmp_path, "mcap", rb.pendulum_messages(X, A))
    m = _map(tmp_path, rb.PENDULUM_MAP)
    assert main(["explain-dataset", str(bag), "--map", str(m), "--method", "lmt", "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "reproduces the logged action" in err
    df = read_results(tmp_path / "o")
    np.testing.assert_array_equal(df[[f"state.{f}" for f in env.feature_names]].to_numpy(), X)
    assert math.isfinite(df[TIME_COLUMN].iloc[0])
    shutil.rmtree(tmp_path / "o")
