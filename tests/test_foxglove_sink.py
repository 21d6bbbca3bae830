"""Live: Foxglove (issue 24): a live session's sinks, and FoxgloveSink publishing the MCAP export's channels.

The main test runs the shipped pendulum agent at 20 Hz against the wall clock with lmt and cfe and a
FoxgloveSink on 127.0.0.1, and a client of our own (tests/foxglove_client.py, written from the protocol's
spec) subscribes to every channel before the first step: every record arrives once, with the record's own
numbers, as the same bytes the MCAP export writes of the run folder afterwards, stamped with the state's
time. No timing is asserted (the delay is measured in benchmarks/bench_foxglove.py); waits are generous
(:data:`PATIENCE_S`) and end as soon as what is awaited has arrived.
"""
from __future__ import annotations

import csv
import inspect
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_client import FoxgloveClient
from mcap.reader import make_reader
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.core.explainer import FitData
from xaiframe.export.foxglove import SCENE_TOPIC, FoxgloveError, FoxgloveSink, check_host
from xaiframe.export.mcap import export_run
from xaiframe.live import LiveSession
from xaiframe.live.sinks import MAX_QUEUED_STEPS, LiveStep, check_sinks

pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install foxglove-sdk)")
pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="live mode forks its workers")

#: how long any one awaited event may take on a loaded machine (each comes in well under a second idle)
PATIENCE_S = 60.0
STEPS = 60  # 3 s at 20 Hz
RECORD_TOPICS = ("attributions", "counterfactuals", "trust", "staleness")


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _read_mcap(path: Path) -> tuple[dict[str, list[tuple[int, bytes]]], dict[str, tuple[str, bytes, dict]]]:
    msgs: dict[str, list[tuple[int, bytes]]] = {}
    chans: dict[str, tuple[str, bytes, dict]] = {}
    with open(path, "rb") as fh:
        for schema, channel, m in make_reader(fh).iter_messages(log_time_order=False):
            msgs.setdefault(channel.topic, []).append((m.log_time, bytes(m.data)))
            chans[channel.topic] = (schema.name, bytes(schema.data), dict(channel.metadata))
    return msgs, chans


def test_a_client_subscribing_the_moment_it_connects_gets_every_channel():
    """What Foxglove does with a layout: subscribe as soon as the channels are advertised. (foxglove-sdk 0.30
    refuses that for a channel advertised after the client connected: the sink makes them all first.)"""
    sink = FoxgloveSink(0)
    sink.open({"feature_names": ["p", "v"], "action_names": ["f"], "format": "xaiframe-run", "format_version": 1,
               "env": "e", "agent": "a", "methods": {"m": {"kind": "attribution", "tags": {"surrogate": True}}}})
    clients = [FoxgloveClient(f"ws://127.0.0.1:{sink.port}", eager=True) for _ in range(3)]
    try:
        for c in clients:
            assert c.wait_for(lambda c: len(c.channels) == len(sink.topics), PATIENCE_S)
        deadline = time.monotonic() + PATIENCE_S
        while sink.subscriber_count() < 3 * len(sink.topics) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sink.subscriber_count() == 3 * len(sink.topics)
        assert all(not c.statuses for c in clients)  # no "unknown channel"
    finally:
        sink.close()
        for c in clients:
            c.close()


def _client_for(sink: FoxgloveSink) -> FoxgloveClient:
    """Connected, every advertised channel subscribed, and the server has seen every subscription."""
    client = FoxgloveClient(f"ws://127.0.0.1:{sink.port}")
    n = len(sink.topics)
    assert client.wait_for(lambda c: c.server_info is not None and len(c.channels) == n, PATIENCE_S), client.error
    client.subscribe()
    deadline = time.monotonic() + PATIENCE_S
    while sink.subscriber_count() < n and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sink.subscriber_count() == n
    return client


# --------------------------------------------------------------------------- the 20 Hz pendulum run
@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    from xaiframe.plugins import get_environment
    from xaiframe.run.runner import build_explainers

    tmp = tmp_path_factory.mktemp("foxglove")
    spec = get_environment("pendulum")
    env, agent = spec.make_env(), spec.load_agent()
    explainers = build_explainers(spec, ["lmt", "cfe"], None, 0)
    for e in explainers.values():
        e.fit(agent, FitData(domain=env, env_name="pendulum"))
    sink = FoxgloveSink(0, scene=spec.scene, scene_shapes=spec.scene_shapes)
    logs: list[str] = []
    session = LiveSession(agent, env, explainers, tmp / "run", sinks=[sink], log=logs.append, env_name="pendulum")
    client = _client_for(sink)
    submitted = []
    try:
        period = env.control_period_s  # 0.05 s: 20 Hz, real time
        obs, _ = env.reset(seed=0)
        t0 = time.monotonic()
        episode, step = 0, 0
        for k in range(STEPS):
            while time.monotonic() < t0 + k * period:
                time.sleep(0.0005)
            t = time.monotonic()
            action = agent(np.asarray(obs, dtype=np.float64)[None, :])[0]
            nxt, reward, terminated, truncated, _ = env.step(env.unscale_action(action).astype(np.float32))
            session.submit(obs, t, action=action, reward=float(reward), episode=episode, step=step)
            submitted.append((episode, step))
            obs, step = nxt, step + 1
            if terminated or truncated:
                obs, _ = env.reset(seed=1)
                episode, step = episode + 1, 0
    finally:
        session.close()
    run = tmp / "run"
    expected = {m: len(_csv_rows(run / "records" / f"{m}.csv")) for m in ("lmt", "cfe")}
    want = {"/xaiframe/state": STEPS, "/xaiframe/action": STEPS,
            **{f"/xaiframe/{m}/{w}": n for m, n in expected.items() for w in RECORD_TOPICS
               if f"/xaiframe/{m}/{w}" in client.topics()}}
    client.wait_for(lambda c: c.closed or all(c.count(t) >= n for t, n in want.items()), PATIENCE_S)
    client.wait_for(lambda c: c.closed, PATIENCE_S)  # the session's close() stopped the server
    export_run(run, tmp / "run.mcap")
    return {"run": run, "client": client, "sink": sink, "mcap": _read_mcap(tmp / "run.mcap"), "logs": logs,
            "submitted": submitted, "want": want}


@pytest.mark.realtime
def test_every_record_arrives_once_as_the_exports_bytes_at_its_states_time(pendulum_run):
    client, (mcap_msgs, _) = pendulum_run["client"], pendulum_run["mcap"]
    run = pendulum_run["run"]
    assert client.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1") and client.error is None
    record_topics = [t for t in mcap_msgs if t.split("/")[-1] in RECORD_TOPICS]
    assert sorted(record_topics) == sorted(f"/xaiframe/{m}/{w}" for m in ("lmt", "cfe")
                                           for w in ("trust", "staleness", "attributions" if m == "lmt"
                                                     else "counterfactuals"))
    for topic in record_topics + ["/xaiframe/state", "/xaiframe/action"]:
        live = client.messages(topic)
        exported = mcap_msgs[topic]
        assert len(live) == len(exported) > 0, topic  # every record (and every step) once
        # the same messages, byte for byte, at the same log times (the export sorts by log time)
        assert sorted((log, data) for log, data, _ in live) == sorted(exported), topic
    for method in ("lmt", "cfe"):  # and independently of the export: the CSV's own numbers, the state's time
        rows = _csv_rows(run / "records" / f"{method}.csv")
        assert len(rows) >= 1 and all(r["ok"] == "1" for r in rows)
        topic = f"/xaiframe/{method}/{'attributions' if method == 'lmt' else 'counterfactuals'}"
        got = {}
        for log, data, _ in client.messages(topic):
            m = json.loads(data)
            got[(m["episode"], m["step"])] = (log, m)
        assert len(got) == len(rows)
        for r in rows:
            log, m = got[(int(r["episode"]), int(r["step"]))]
            assert log == int(r["state_time_ns"])
            if method == "lmt":
                for f in ("x", "y", "theta_dot"):
                    assert m["attributions"]["torque"][f] == float(r[f"attr.torque.{f}"])
                assert m["base"]["torque"] == float(r["base.torque"])
            else:
                assert m["found"] == (r["found"] == "1")
                if m["found"]:
                    assert [m["cf_state"][f] for f in ("x", "y", "theta_dot")] == \
                        [float(r[f"cf_state.{f}"]) for f in ("x", "y", "theta_dot")]
        trust = {json.loads(d)["step"]: json.loads(d) for _, d, _ in client.messages(f"/xaiframe/{method}/trust")}
        for r in rows:
            assert trust[int(r["step"])]["gap"]["torque"] == float(r["gap.torque"])


@pytest.mark.realtime
def test_every_step_arrives_with_its_reward_and_the_channels_are_the_exports(pendulum_run):
    client, (_, mcap_chans) = pendulum_run["client"], pendulum_run["mcap"]
    traj = _csv_rows(pendulum_run["run"] / "trajectory.csv")
    assert len(traj) == STEPS
    states = [json.loads(d) for _, d, _ in client.messages("/xaiframe/state")]
    assert [(s["episode"], s["step"]) for s in states] == pendulum_run["submitted"]  # in order, each once
    for s, r in zip(states, traj):
        assert s["reward"] == float(r["reward"]) and s["state"]["theta_dot"] == float(r["theta_dot"])
        assert s["sim_time_s"] == float(r["sim_time_s"])
    actions = [json.loads(d) for _, d, _ in client.messages("/xaiframe/action")]
    assert [a["action"]["torque"] for a in actions] == [float(r["action.torque"]) for r in traj]
    live = client.topics()
    assert set(live) == set(mcap_chans) | {SCENE_TOPIC}
    for topic, (schema_name, schema, metadata) in mcap_chans.items():
        ch = live[topic]
        assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == ("json", "jsonschema", schema_name)
        if topic != "/xaiframe/run":  # run.json's schema is made of run.json, which has grown since the start
            assert ch["schema"].encode("utf-8") == schema, topic
        if topic not in ("/xaiframe/run", "/xaiframe/state", "/xaiframe/action"):  # (their time notes differ)
            assert ch["metadata"] == metadata, topic
    assert live[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"


@pytest.mark.realtime
def test_run_json_the_scene_and_what_the_session_says_about_its_sinks(pendulum_run):
    client, run = pendulum_run["client"], pendulum_run["run"]
    (run_msg,) = [json.loads(d) for _, d, _ in client.messages("/xaiframe/run")]  # sent when the client subscribed
    assert run_msg["env"] == "pendulum" and run_msg["feature_names"] == ["x", "y", "theta_dot"]
    assert set(run_msg["methods"]) == {"lmt", "cfe"} and run_msg["finished"] is False
    n_cf = len(_csv_rows(run / "records" / "cfe.csv"))
    assert client.count(SCENE_TOPIC) == 1 + STEPS + n_cf  # the static scene, each step, each counterfactual
    meta = json.loads((run / "run.json").read_text())
    assert meta["live"]["sinks"] == {"sinks": ["FoxgloveSink"], "errors": {}, "steps_dropped": 0}
    assert not [m for m in pendulum_run["logs"] if "sink" in m]
    assert client.closed and pendulum_run["sink"].app_url() is None  # closed with the session


# --------------------------------------------------------------------------- the sink protocol
class Recorder:
    """A sink that keeps what it is given."""

    def __init__(self) -> None:
        self.meta, self.steps_seen, self.records, self.calls = None, [], [], []

    def open(self, meta):
        self.calls.append("open")
        self.meta = meta

    def steps(self, steps):
        self.calls.append("steps")
        self.steps_seen.extend(steps)

    def write(self, result, record):
        self.calls.append("write")
        self.records.append((result, dict(record)))

    def close(self):
        self.calls.append("close")


class Failing(Recorder):
    def __init__(self, where: str, after: int = 0) -> None:
        super().__init__()
        self.where, self.after = where, after

    def _maybe(self, where):
        if where == self.where:
            if self.after <= 0:
                raise RuntimeError(f"{where} broke on purpose")
            self.after -= 1

    def open(self, meta):
        super().open(meta)
        self._maybe("open")

    def steps(self, steps):
        super().steps(steps)
        self._maybe("steps")

    def write(self, result, record):
        super().write(result, record)
        self._maybe("write")


def _run_toy(out, sinks, n=12, log=None):
    s = LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, out, period_s=0.02, sinks=sinks,
                    log=log or (lambda m: None))
    states = np.column_stack([np.linspace(-0.9, 0.9, n), np.zeros(n)])
    for k, x in enumerate(states):
        s.wait(s.submit(x, step=k, reward=0.5 * k), timeout=PATIENCE_S)  # each one explained: none skipped
    return s, s.close()


def test_a_failing_sink_is_reported_once_and_dropped_and_the_others_get_everything(tmp_path):
    good, bad_write, bad_open, bad_steps = Recorder(), Failing("write", after=2), Failing("open"), Failing("steps")
    logs: list[str] = []
    _, summary = _run_toy(tmp_path / "run", [bad_open, good, bad_write, bad_steps], log=logs.append)
    rows = _csv_rows(tmp_path / "run" / "records" / "exact.csv")
    assert len(rows) == 12 and summary["methods"]["exact"]["n"] == 12  # the session went on
    assert good.calls[0] == "open" and good.calls[-1] == "close" and good.calls.count("close") == 1
    assert [r for _, r in good.records] == rows  # every record, once, in order: the CSV's own fields
    assert [(s.step, s.reward) for s in good.steps_seen] == [(k, 0.5 * k) for k in range(12)]
    assert all(isinstance(s, LiveStep) and s.time_ns == int(r["state_time_ns"])
               for s, r in zip(good.steps_seen, rows))
    assert good.meta["methods"]["exact"]["kind"] == "attribution" and good.meta["feature_names"] == ["p", "v"]
    assert len(bad_write.records) == 3 and bad_write.calls[-1] == "close"  # dropped at its third write
    assert bad_open.calls == ["open", "close"] and bad_steps.calls == ["open", "steps", "close"]
    warned = [m for m in logs if "sink" in m]
    assert len(warned) == 3 and all("dropped, the session goes on" in m for m in warned)
    report = json.loads((tmp_path / "run" / "run.json").read_text())["live"]["sinks"]
    assert report["sinks"] == ["Failing", "Recorder", "Failing", "Failing"] and report["steps_dropped"] == 0
    assert report["errors"] == {"Failing #0": "open() raised RuntimeError: open broke on purpose",
                                "Failing #2": "write() raised RuntimeError: write broke on purpose",
                                "Failing #3": "steps() raised RuntimeError: steps broke on purpose"}


def test_without_a_run_folder_the_sinks_get_the_same_records_and_a_run_json(tmp_path):
    with_folder, without = Recorder(), Recorder()
    _run_toy(tmp_path / "run", [with_folder])
    _run_toy(None, [without])
    assert without.meta["format"] == "xaiframe-run" and set(without.meta["methods"]) == {"exact"}
    assert len(without.records) == len(with_folder.records) == 12
    skip = {"wall_start_ns", "wall_end_ns", "latency_s", "state_time_ns", "staleness_s", "worker"}
    for (_, a), (_, b) in zip(without.records, with_folder.records):
        assert list(a) == list(b) and {k: v for k, v in a.items() if k not in skip} == \
            {k: v for k, v in b.items() if k not in skip}


def test_a_crashed_workers_lost_step_reaches_the_sinks_without_a_run_folder(tmp_path):
    class Crashy(ExactLinearExplainer):
        name = "toy_crashy"

        def _explain(self, x):
            if x[0] == 0.5:
                os._exit(3)
            return super()._explain(x)

    rec = Recorder()
    s = LiveSession(toy_policy(), ToyCartEnv(), {"crashy": Crashy()}, None, period_s=0.02, sinks=[rec],
                    log=lambda m: None)
    for k, v in enumerate((0.1, 0.5, 0.2)):
        s.wait(s.submit(np.array([v, 0.0]), step=k), timeout=PATIENCE_S)
    s.close()
    by_step = {int(r["step"]): (res, r) for res, r in rec.records}
    assert sorted(by_step) == [0, 1, 2]
    res, r = by_step[1]
    assert not res.ok and r["ok"] == "0" and "died" in r["error"] and r["state.p"] == "0.5"


def test_sinks_are_checked_before_anything_starts():
    with pytest.raises(TypeError, match=r"sinks\[0\] \(object\) lacks open\(\), steps\(\), write\(\), close\(\)"):
        check_sinks([object()])
    with pytest.raises(TypeError, match="sinks must be a list"):
        check_sinks("foxglove")
    r = Recorder()
    with pytest.raises(ValueError, match="the same sink is given twice"):
        check_sinks([r, r])
    assert check_sinks(None) == [] and MAX_QUEUED_STEPS >= 4096
    with pytest.raises(TypeError, match="lacks"):
        LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, None, sinks=[object()])


# --------------------------------------------------------------------------- the Foxglove sink on its own
def test_only_loopback_hosts_are_served_for_there_is_no_authentication():
    assert check_host("127.0.0.1") == "127.0.0.1" and check_host("localhost") == "127.0.0.1"
    assert check_host("::1") == "::1" and check_host("[::1]") == "::1" and check_host("127.0.0.2") == "127.0.0.2"
    for host in ("0.0.0.0", "192.168.1.20", "::", "robot.local", "", None):
        with pytest.raises(FoxgloveError, match="loopback"):
            FoxgloveSink(8765, host)
    with pytest.raises(FoxgloveError, match="no authentication"):
        check_host("0.0.0.0")
    for port in (-1, 65536, "8765", True, 1.5):
        with pytest.raises(FoxgloveError, match="port must be an integer"):
            FoxgloveSink(port)


def test_a_port_in_use_is_a_clear_error_and_start_and_close_are_idempotent():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(FoxgloveError, match=rf"cannot serve Foxglove on 127.0.0.1:{port}"):
            FoxgloveSink(port).start()
    sink = FoxgloveSink(0).start()  # the port is reserved, nobody is served yet
    port = sink.port
    assert sink.start() is sink and port > 0 and sink.url == f"ws://127.0.0.1:{port}" and not sink.serving
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    with socket.socket() as other, pytest.raises(OSError):
        other.bind(("127.0.0.1", port))
    sink.open({"feature_names": ["p"], "action_names": ["f"], "methods": {}, "format": "xaiframe-run",
               "format_version": 1, "env": "e", "agent": "a"})
    assert sink.serving and sink.port == port and "ds.url=ws" in sink.app_url()
    sink.close()
    sink.close()
    assert sink.app_url() is None and not sink.serving
    with pytest.raises(FoxgloveError, match="closed"):
        sink.start()
    reserved = FoxgloveSink(0).start()
    port = reserved.port
    reserved.close()  # a sink that never opened frees its port
    with socket.socket() as again:
        again.bind(("127.0.0.1", port))


def test_a_client_that_subscribes_late_gets_run_json_and_the_static_scene_again():
    from xaiframe.plugins import get_environment

    spec = get_environment("docking")
    sink = FoxgloveSink(0, scene=spec.scene, scene_shapes=spec.scene_shapes)
    env = spec.make_env()
    meta = {"feature_names": list(env.feature_names), "action_names": list(env.action_names), "methods": {},
            "format": "xaiframe-run", "format_version": 1, "env": "docking", "agent": "a",
            "started_at": "2026-01-02T03:04:05+00:00"}
    sink.open(meta)
    with pytest.raises(FoxgloveError, match="serves one session already"):
        sink.open(meta)
    try:
        clients = [_client_for(sink), None]
        clients[1] = FoxgloveClient(f"ws://127.0.0.1:{sink.port}")
        assert clients[1].wait_for(lambda c: len(c.channels) == len(sink.topics), PATIENCE_S)
        clients[1].subscribe(["/xaiframe/run", SCENE_TOPIC])
        assert clients[1].wait_for(lambda c: c.count("/xaiframe/run") == 1 and c.count(SCENE_TOPIC) == 1, PATIENCE_S)
        (log, data, _), = clients[1].messages("/xaiframe/run")
        assert json.loads(data)["env"] == "docking" and log == 1767323045 * 10**9  # the run's start
        obs, _ = env.reset(seed=0)
        x = np.asarray(obs, dtype=np.float64)
        sink.steps([LiveStep(0, 0, 0, 0.0, x, np.zeros(len(env.action_names)), float("nan"), 10**18)])
        # the first client: its own run.json and static scene, both again when the second subscribed, the step
        assert clients[0].wait_for(lambda c: c.count("/xaiframe/state") == 1 and c.count(SCENE_TOPIC) == 3,
                                   PATIENCE_S)
        assert clients[0].count("/xaiframe/run") == 2
        (log, data, _), = clients[0].messages("/xaiframe/state")
        assert log == 10**18 and "reward" not in json.loads(data)  # NaN: left out, as in the export
    finally:
        sink.close()
        for c in clients:
            if c is not None:
                c.close()


# --------------------------------------------------------------------------- the command line
def test_the_foxglove_options_parse_and_refuse_what_cannot_be_served(tmp_path, capsys):
    from xaiframe.cli.main import main
    from xaiframe.cli.parser import build_parser

    p = build_parser()
    assert p.parse_args(["live"]).foxglove is None
    assert p.parse_args(["live", "--foxglove"]).foxglove == 8765
    assert p.parse_args(["live", "--foxglove", "0", "--duration", "1"]).foxglove == 0
    assert not hasattr(p.parse_args(["live", "--foxglove"]), "foxglove_host")
    assert main(["live", "--out", str(tmp_path / "r"), "--foxglove-host", "127.0.0.1"]) == 2
    assert "--foxglove-host goes with --foxglove" in capsys.readouterr().err
    assert main(["live", "--out", str(tmp_path / "r"), "--foxglove", "--foxglove-host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert "--foxglove: '0.0.0.0' is not a loopback address" in err and "no authentication" in err
    assert not (tmp_path / "r").exists()  # refused before any work


def _run_live_takes_sinks() -> bool:
    from xaiframe.live.loop import run_live

    return "sinks" in inspect.signature(run_live).parameters


@pytest.mark.realtime
@pytest.mark.skipif(not _run_live_takes_sinks(), reason="xaiframe.live.loop.run_live has no sinks= yet: "
                                                        "xaiframe live --foxglove needs it (issue 24)")
def test_xaiframe_live_foxglove_serves_the_run(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "xaiframe", "live", "--env", "pendulum", "--explainers", "lmt",
                             "--duration", "4", "--fit-episodes", "0", "--foxglove", "0", "--out", str(out),
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        url = None
        for line in proc.stderr:  # the port is reserved before the fitting: its URL comes first
            if line.startswith("Foxglove: ws://127.0.0.1:"):
                url = line.split()[1]
                break
        assert url is not None
        deadline = time.monotonic() + PATIENCE_S * 4
        while client is None:  # refused until the session opens the sink (after the fitting): try again, as
            try:                # Foxglove does, and subscribe to everything the moment it is advertised
                client = FoxgloveClient(url, eager=True)
            except OSError:
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.05)
        assert proc.wait(PATIENCE_S * 4) == 0
        client.wait_for(lambda c: c.closed, PATIENCE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        if client is not None:
            client.close()
    rows = {(int(r["episode"]), int(r["step"])): r for r in _csv_rows(out / "records" / "lmt.csv")}
    got = [json.loads(d) for _, d, _ in client.messages("/xaiframe/lmt/attributions")]
    assert got and len({(m["episode"], m["step"]) for m in got}) == len(got)  # a step at most once
    for m in got:  # from the moment the client subscribed: each with the record's own numbers
        r = rows[(m["episode"], m["step"])]
        assert m["attributions"]["torque"]["x"] == float(r["attr.torque.x"])


# --------------------------------------------------------------------------- one row's message = the table's
def test_one_rows_message_is_the_tables_byte_for_byte_nan_inf_and_blanks_included():
    from xaiframe.export.topics import attribution_topic, counterfactual_topic, staleness_topic, trust_topic

    rng = np.random.default_rng(7)
    feats, outs = ["x", "y~", "θ"], ["f1", "f2"]
    topics = [attribution_topic("m", feats, outs), counterfactual_topic("m", feats, outs),
              trust_topic("m", outs, counterfactual=True), staleness_topic("m")]
    specials = [float("nan"), float("inf"), -float("inf"), -0.0, 0.0, 1e-300, 5e-324, 1.7976931348623157e308]
    for topic in topics:
        n = 200
        kinds = {c: f.kind for f in topic.fields for c in f.columns}
        table, texts = {}, [dict() for _ in range(n)]
        for c, kind in kinds.items():
            if kind in ("int", "bool"):
                vals = rng.integers(0, 2 if kind == "bool" else 2**62, n)
                table[c] = vals
                for i, v in enumerate(vals.tolist()):
                    texts[i][c] = str(v)
            elif kind == "text":
                vals = np.array([rng.choice(["", "a, \"quoted\"", "é"]) for _ in range(n)], dtype=object)
                table[c] = vals
                for i, v in enumerate(vals.tolist()):
                    texts[i][c] = v
            else:
                vals = rng.normal(size=n) * 10.0 ** rng.integers(-8, 8, n)
                pick = rng.random(n) < 0.3
                vals[pick] = rng.choice(specials, pick.sum())
                if kind in ("count", "flag"):  # a whole number (0, 1, 2) or empty
                    vals = np.where(rng.random(n) < 0.5, rng.integers(0, 3, n).astype(float), np.nan)
                table[c] = vals
                for i, v in enumerate(vals.tolist()):  # as the CSV writes it (repr; an empty flag is "")
                    texts[i][c] = ("" if kind in ("count", "flag") else "nan") if v != v else repr(v)
        whole = topic.messages(table)
        assert [topic.message(t) for t in texts] == whole
        assert [topic.message({c: table[c][i] for c in table}) for i in range(n)] == whole  # numbers too
