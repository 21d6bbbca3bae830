"""xaiframe.export.mcap: a run folder as MCAP, read back with mcap's own reader.

Every record is present once on each of its topics, its numbers are the CSV's to the last bit (NaN/inf
left out), its log time is the state's time (the documented rule), and every schema is valid JSON Schema
that its messages satisfy (and in the subset Foxglove reads). The run folders are written with the run
library's own writers, so every column kind is covered: error rows, surrogates, a fallback,
counterfactuals, live columns. One real offline run and one real live session check the real folders.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe import AttributionExplanation, Counterfactual, CounterfactualExplanation
from xaiframe.export import ExportError, export_run
from xaiframe.run.csv_io import RunFolderError
from xaiframe.run.folder import base_run_meta
from xaiframe.run.records import RecordWriter, TrajectoryWriter, fallback_path, write_json
from xaiframe.run.trust import Assessment

FEATS, OUTS = ("p", "v~"), ("force", "torque")  # "v~": a name Foxglove must quote, and JSON must keep as it is
PERIOD = 0.1
STEPS = {0: 7, 1: 4, 3: 5}  # episode -> steps (episode 2 is missing: the offsets must skip it)
AWKWARD = [1 / 3, -0.0, 1e300, 5e-324, -2.5e-17, 123456789.123456789]


class _Env:
    feature_names, action_names = FEATS, OUTS
    feature_units, action_units = ("m", "m/s"), ("N", "N m")
    state_low, state_high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    action_low, action_high = np.array([-2.0, -1.0]), np.array([2.0, 1.0])


def _value(rng, i):
    return AWKWARD[i % len(AWKWARD)] if i % 5 == 0 else float(rng.normal())


def _make_run(path: Path, *, live: bool = False, explained=lambda ep, step: True) -> Path:
    """A run folder with every kind of method: ``shap`` (attributions, with an error row and a missing
    prediction), ``lmt`` (a surrogate, with a fallback on its untrusted steps) and ``cfe`` (a counterfactual
    surrogate, one step without a counterfactual). ``live`` writes a live run explaining the steps
    ``explained(ep, step)`` says."""
    rng = np.random.default_rng(4)
    path.mkdir(parents=True)
    meta = base_run_meta(_Env(), env_name="synthetic", agent_name="synthetic agent", seed=1,
                         control_period_s=PERIOD, trust_threshold=0.05)
    meta["started_at"] = "2025-03-04T05:06:07.123456+00:00"
    meta["methods"] = {"shap": {"kind": "attribution", "tags": {"surrogate": False}},
                       "lmt": {"kind": "attribution", "tags": {"surrogate": True}},
                       "cfe": {"kind": "counterfactual", "tags": {"surrogate": True}}}
    meta["fallback"] = {"method": "shap", "in_comparison": True, "surrogates": ["lmt"]}
    if live:
        meta["live"] = {"period_s": 0.05, "speed": 2.0, "workers": {}}
    write_json(path / "run.json", meta)
    traj = TrajectoryWriter(path / "trajectory.csv", FEATS, OUTS)
    rec = path / "records"
    w = {"shap": RecordWriter(rec / "shap.csv", "shap", "attribution", FEATS, OUTS, live=live),
         "lmt": RecordWriter(rec / "lmt.csv", "lmt", "attribution", FEATS, OUTS, surrogate=True, live=live),
         "cfe": RecordWriter(rec / "cfe.csv", "cfe", "counterfactual", FEATS, OUTS, surrogate=True, live=live)}
    fb = RecordWriter(fallback_path(path, "lmt"), "shap", "attribution", FEATS, OUTS, fallback_for="lmt", live=live)
    wall = 1_741_064_767_000_000_000
    i = 0
    for ep, n in STEPS.items():
        for step in range(n):
            i += 1
            x = np.array([_value(rng, i), rng.normal()])
            a = np.array([rng.normal(), _value(rng, i + 1)])
            sim = step * PERIOD
            traj.write(ep, step, sim, float(rng.normal()), x, a)
            if not explained(ep, step):
                continue
            state_ns = wall + i * 50_000_000
            lv = (state_ns, 0.01 * i, i % 3, 4242) if live else None
            attr = np.array([[_value(rng, i + k * 2 + j) for j in range(2)] for k in range(2)])
            pred = None if i % 4 == 0 else a + rng.normal(size=2) * 0.1
            base = np.array([0.5, float("nan") if i % 3 == 0 else -0.25])
            e = AttributionExplanation("shap", x, attr, base, FEATS, OUTS, prediction=pred)
            args = (ep, step, sim, wall + i * 1000, wall + i * 1000 + 777, 7.77e-7 * i, x, a)
            if i % 6 == 0:
                w["shap"].write(*args, None, "shap: failed\non purpose", live=lv)
            else:
                w["shap"].write(*args, e, live=lv)
            trusted = i % 3 != 0
            gap = np.array([0.01, 0.3 if not trusted else 0.02])
            ass = Assessment(gap, np.abs(gap) / np.array([4.0, 2.0]) * 100, trusted,
                             "" if trusted else "torque off by 15.0 % of range (threshold 5 %)")
            w["lmt"].write(*args, e, assessment=ass, live=lv)
            if not trusted:
                fb.write(*args, e, trust_reason=ass.reason, live=lv)
            if i % 7 == 0:
                cf = CounterfactualExplanation("cfe", x, a, [], FEATS, OUTS, found=False, message="none found")
                cass = Assessment(gap, ass.gap_pct, trusted, ass.reason, np.full(2, np.nan), np.full(2, np.nan))
            else:
                best = Counterfactual(x + 0.5, a - 0.25, np.full(2, 0.5), np.full(2, -0.25), valid=i % 2 == 0,
                                      feasible=i % 3 != 1, surrogate_action=a)
                cf = CounterfactualExplanation("cfe", x, a, [best], FEATS, OUTS, found=True,
                                               extras={"leaves_searched": 3 + i})
                cass = Assessment(gap, ass.gap_pct, trusted, ass.reason, np.array([0.1, -0.2]), np.array([2.5, 10.0]))
            w["cfe"].write(*args, cf, assessment=cass, live=lv)
    for x in (traj, fb, *w.values()):
        x.close()
    return path


# --------------------------------------------------------------------------- reading back, independently
def _read_mcap(path: Path):
    """``({topic: [(log, publish, sequence, message dict)]}, {topic: (schema name, schema dict, channel
    metadata)}, [log times in file order], metadata records)``."""
    msgs, schemas, order = {}, {}, []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, m in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            msgs.setdefault(channel.topic, []).append((m.log_time, m.publish_time, m.sequence, json.loads(m.data)))
            schemas[channel.topic] = (schema.name, json.loads(schema.data), dict(channel.metadata))
            order.append(m.log_time)
        metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
        summary = reader.get_summary()  # the index Foxglove seeks with: statistics and chunk indexes
        stats = summary.statistics
        assert stats.message_count == len(order) and summary.chunk_indexes
        by_topic = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
        assert by_topic == {t: len(v) for t, v in msgs.items()}
        if order:
            assert (stats.message_start_time, stats.message_end_time) == (min(order), max(order))
            indexed = [m.log_time for _, _, m in reader.iter_messages(log_time_order=True)]  # through the index
            assert indexed == sorted(order)
    return msgs, schemas, order, metadata


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


_MISSING = object()


def _num(text: str):
    """The CSV text as the message has it: the float, or left out when empty or not finite."""
    if text == "":
        return _MISSING
    v = float(text)
    return v if math.isfinite(v) else _MISSING


def _obj(pairs):
    return {k: v for k, v in pairs if v is not _MISSING}


def _flag(text: str):
    return _MISSING if text == "" else float(text) == 1.0


def _head(r):
    return {"episode": int(r["episode"]), "step": int(r["step"]), "sim_time_s": float(r["sim_time_s"])}


def _record_head(r):
    return {**_head(r), "ok": r["ok"] == "1", "error": r["error"], "latency_s": float(r["latency_s"]),
            "wall_start_ns": int(r["wall_start_ns"]), "wall_end_ns": int(r["wall_end_ns"])}


def _expected_attributions(r, features=FEATS, outputs=OUTS):
    return {**_record_head(r),
            "attributions": {o: _obj((f, _num(r[f"attr.{o}.{f}"])) for f in features) for o in outputs},
            "base": _obj((o, _num(r[f"base.{o}"])) for o in outputs),
            "prediction": _obj((o, _num(r[f"pred.{o}"])) for o in outputs)}


def _expected_counterfactuals(r):
    out = {**_record_head(r), **_obj([("found", _flag(r["found"])), ("valid", _flag(r["valid"])),
                                      ("feasible", _flag(r["feasible"])),
                                      ("leaves_searched", _num(r["leaves_searched"]))]),
           "cf_state": _obj((f, _num(r[f"cf_state.{f}"])) for f in FEATS),
           "cf_action": _obj((o, _num(r[f"cf_action.{o}"])) for o in OUTS)}
    if r["n_counterfactuals"] != "":
        out["n_counterfactuals"] = int(float(r["n_counterfactuals"]))
    return out


def _expected_trust(r, cf):
    out = {**_head(r), **_obj([("trusted", _flag(r["trusted"]))]), "reason": r["trust_reason"]}
    for p in ("gap", "gap_pct") + (("cf_gap", "cf_gap_pct") if cf else ()):
        out[p] = _obj((o, _num(r[f"{p}.{o}"])) for o in OUTS)
    return out


def _expected_staleness(r):
    return {"episode": int(r["episode"]), "step": int(r["step"]), "state_time_ns": int(r["state_time_ns"]),
            "staleness_s": float(r["staleness_s"]), "latency_s": float(r["latency_s"]),
            "skipped_before": int(r["skipped_before"]), "worker": int(r["worker"]), "ok": r["ok"] == "1"}


def _expected_fallback(r):
    e = _expected_attributions(r)
    return {"episode": e.pop("episode"), "method": r["method"], **e, "trust_reason": r["trust_reason"]}


def _expected_state(r):
    return {**_head(r), "reward": float(r["reward"]), "state": {f: float(r[f]) for f in FEATS}}


def _expected_action(r):
    return {**_head(r), "action": {o: float(r[f"action.{o}"]) for o in OUTS}}


def _started_ns(text: str) -> int:
    d = datetime.fromisoformat(text) - datetime(1970, 1, 1, tzinfo=timezone.utc)
    return (d.days * 86400 + d.seconds) * 10**9 + d.microseconds * 1000


def _sim_times(rows, t0: int) -> list[int]:
    """The documented rule, computed here on its own: t0 + earlier episodes' lengths + sim_time_s."""
    offsets, acc = {}, 0
    for ep in sorted(STEPS):
        offsets[ep] = acc
        acc += round(STEPS[ep] * PERIOD * 1e9)
    return [t0 + offsets[int(r["episode"])] + round(float(r["sim_time_s"]) * 1e9) for r in rows]


def _check_topic(msgs, topic, rows, expected, log_times, publish_times=None):
    """Every row once (by episode and step), its message equal to ``expected(row)``, its times as given."""
    got = msgs.pop(topic)
    assert len(got) == len(rows), topic
    by_key = {(m["episode"], m["step"]): (log, pub, seq, m) for log, pub, seq, m in got}
    assert len(by_key) == len(got), f"{topic}: a record twice"
    assert sorted(s for _, _, s, _ in got) == list(range(len(got))), f"{topic}: sequence numbers"
    for i, r in enumerate(rows):
        log, pub, _, m = by_key[(int(r["episode"]), int(r["step"]))]
        assert m == expected(r), f"{topic} episode {r['episode']} step {r['step']}"
        assert log == log_times[i], f"{topic} episode {r['episode']} step {r['step']}: log time"
        if publish_times is not None:
            assert pub == publish_times[i], f"{topic} episode {r['episode']} step {r['step']}: publish time"


def _check_all(run: Path, out: Path, time_of):
    """Every topic of ``run`` against its CSV; ``time_of(rows, file)`` gives the expected log times."""
    msgs, schemas, order, metadata = _read_mcap(out)
    assert order == sorted(order), "messages are written in log-time order"
    meta = json.loads((run / "run.json").read_text())
    (run_msg,) = msgs.pop("/xaiframe/run")
    assert run_msg[3] == meta and run_msg[0] == min(order)
    traj = _csv(run / "trajectory.csv")
    t = time_of(traj, "trajectory")
    _check_topic(msgs, "/xaiframe/state", traj, _expected_state, t, t)
    _check_topic(msgs, "/xaiframe/action", traj, _expected_action, t, t)
    live = "live" in meta
    for method, kind in (("shap", "attributions"), ("lmt", "attributions"), ("cfe", "counterfactuals")):
        rows = _csv(run / "records" / f"{method}.csv")
        t, pub = time_of(rows, method), [int(r["wall_end_ns"]) for r in rows]
        _check_topic(msgs, f"/xaiframe/{method}/{kind}", rows,
                     _expected_attributions if kind == "attributions" else _expected_counterfactuals, t, pub)
        if method != "shap":
            cf = method == "cfe"
            _check_topic(msgs, f"/xaiframe/{method}/trust", rows, lambda r, cf=cf: _expected_trust(r, cf), t, pub)
        if live:
            _check_topic(msgs, f"/xaiframe/{method}/staleness", rows, _expected_staleness, t, pub)
    rows = _csv(fallback_path(run, "lmt"))
    assert rows, "the synthetic run has untrusted steps"
    _check_topic(msgs, "/xaiframe/lmt/fallback", rows, _expected_fallback, time_of(rows, "fallback"),
                 [int(r["wall_end_ns"]) for r in rows])
    assert msgs == {}, f"topics not checked: {sorted(msgs)}"
    assert metadata["xaiframe.export"]["rule"].startswith("log_time = the state's own time")
    return schemas


def _foxglove_subset(schema, where="$"):
    """What Foxglove's JSON Schema reader accepts: one type per property, objects with their properties."""
    assert isinstance(schema.get("type"), str), f"{where}: one type"
    if schema["type"] == "object":
        assert isinstance(schema.get("properties"), dict), f"{where}: an object lists its properties"
        for k, v in schema["properties"].items():
            _foxglove_subset(v, f"{where}.{k}")
    elif schema["type"] == "array":
        _foxglove_subset(schema["items"], f"{where}[]")
    else:
        assert schema["type"] in ("number", "integer", "boolean", "string"), where


# --------------------------------------------------------------------------- the tests
def test_offline_run_every_record_once_with_the_csv_numbers_at_the_states_times(tmp_path):
    run = _make_run(tmp_path / "run")
    summary = export_run(run, tmp_path / "out.mcap")
    t0 = _started_ns("2025-03-04T05:06:07.123456+00:00")
    assert summary["time_base"] == "run" and summary["t0_ns"] == t0 and summary["start_ns"] == t0
    n = sum(STEPS.values())
    assert summary["topics"]["/xaiframe/state"] == n and summary["messages"] == sum(summary["topics"].values())
    _check_all(run, tmp_path / "out.mcap", lambda rows, _: _sim_times(rows, t0))


def test_live_run_is_stamped_with_state_time_ns_and_its_steps_interpolated(tmp_path):
    """Live: records at their state_time_ns; a trajectory row at its step's records' time, an unexplained
    step interpolated between its explained neighbours, and extrapolated at live.period_s past the last."""
    run = _make_run(tmp_path / "run", live=True, explained=lambda ep, step: ep != 1 and step % 3 != 2)
    summary = export_run(run, tmp_path / "out.mcap")
    assert summary["time_base"] == "state" and summary["t0_ns"] is None
    traj = _csv(run / "trajectory.csv")
    known = {}
    for method in ("shap", "lmt", "cfe"):
        for r in _csv(run / "records" / f"{method}.csv"):
            known.setdefault((r["episode"], r["step"]), int(r["state_time_ns"]))
    keys = [(r["episode"], r["step"]) for r in traj]  # written in (episode, step) order
    pos = [i for i, k in enumerate(keys) if k in known]
    expected_traj = []
    for i, k in enumerate(keys):
        if k in known:
            expected_traj.append(known[k])
        elif i > pos[-1]:
            expected_traj.append(known[keys[pos[-1]]] + round((i - pos[-1]) * 0.05e9))
        else:
            lo = max(p for p in pos if p < i)
            hi = min(p for p in pos if p > i)
            t_lo, t_hi = known[keys[lo]], known[keys[hi]]
            expected_traj.append(t_lo + round((t_hi - t_lo) * (i - lo) / (hi - lo)))
    assert summary["interpolated_steps"] == len(keys) - len(pos) > 0

    def time_of(rows, what):
        return expected_traj if what == "trajectory" else [int(r["state_time_ns"]) for r in rows]

    _check_all(run, tmp_path / "out.mcap", time_of)


@pytest.mark.parametrize("live", [False, True])
def test_schemas_are_valid_json_schema_every_message_satisfies_them_and_foxglove_reads_them(tmp_path, live):
    run = _make_run(tmp_path / "run", live=live)
    export_run(run, tmp_path / "out.mcap")
    msgs, schemas, _, _ = _read_mcap(tmp_path / "out.mcap")
    assert len(schemas) == (12 if live else 9)  # run, state, action, 3 methods + 2 trust + fallback (+ 3 staleness)
    for topic, (name, schema, channel_meta) in schemas.items():
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["title"] == name and name.startswith("xaiframe.")
        _foxglove_subset(schema, topic)
        validator = jsonschema.Draft202012Validator(schema)
        for _, _, _, m in msgs[topic]:
            validator.validate(m)
        assert "time" in channel_meta
    units = json.loads(schemas["/xaiframe/state"][2]["units"])
    assert units == {"p": "m", "v~": "m/s"}
    assert schemas["/xaiframe/lmt/attributions"][2]["method"] == "lmt"


def test_time_bases_sim_and_an_explicit_t0_and_the_refusals(tmp_path):
    run = _make_run(tmp_path / "run")
    s = export_run(run, tmp_path / "sim.mcap", time_base="sim")
    assert s["time_base"] == "sim" and s["t0_ns"] == 0 and s["start_ns"] == 0
    t0 = 1_700_000_000_123_456_789
    s = export_run(run, tmp_path / "t0.mcap", time_base=t0)
    assert s["time_base"] == "t0" and s["start_ns"] == t0
    rows = _csv(run / "records" / "cfe.csv")
    got = sorted(log for log, *_ in _read_mcap(tmp_path / "t0.mcap")[0]["/xaiframe/cfe/trust"])
    assert got == sorted(_sim_times(rows, t0))
    with pytest.raises(ExportError, match="needs the states' own recorded times"):
        export_run(run, tmp_path / "x.mcap", time_base="state")
    for bad in ("wall", -1, 2**64, True, 1.5):
        with pytest.raises(ValueError, match="time_base"):
            export_run(run, tmp_path / "x.mcap", time_base=bad)
    assert not (tmp_path / "x.mcap").exists()


def test_bad_run_folder_and_bad_outputs_are_clear_errors_and_leave_no_file(tmp_path):
    run = _make_run(tmp_path / "run")
    with pytest.raises(RunFolderError, match="no such directory"):
        export_run(tmp_path / "nope", tmp_path / "a.mcap")
    with open(run / "records" / "shap.csv", "a", encoding="utf-8") as fh:
        fh.write("shap,9,9,0.0,1,2,not-a-number" + ",0" * 20 + "\r\n")
    with pytest.raises(RunFolderError, match="shap.csv"):
        export_run(run, tmp_path / "a.mcap")
    assert not (tmp_path / "a.mcap").exists()
    run = _make_run(tmp_path / "run2")
    out = tmp_path / "a.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(ExportError, match="exists"):
        export_run(run, out)
    assert out.read_bytes() == b"keep me"
    export_run(run, out, overwrite=True)
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"
    (tmp_path / "afile").write_text("")
    with pytest.raises(ExportError, match="cannot write"):
        export_run(run, tmp_path / "afile" / "b.mcap")
    with pytest.raises(ExportError, match="is a folder"):
        export_run(run, tmp_path)
    if os.geteuid() != 0:  # root writes into a read-only folder anyway
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(ExportError, match="cannot write"):
                export_run(run, ro / "c.mcap")
        finally:
            ro.chmod(0o700)
    assert not [p for p in tmp_path.rglob("*.partial")]


def test_an_interrupted_run_exports_the_rows_it_kept(tmp_path):
    run = _make_run(tmp_path / "run")
    with open(run / "records" / "lmt.csv", "a", encoding="utf-8") as fh:
        fh.write("lmt,3,5,0.5,1")  # the run was killed while writing this row
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = export_run(run, tmp_path / "out.mcap")
    assert any("incomplete last row" in str(w.message) for w in caught)
    assert s["topics"]["/xaiframe/lmt/attributions"] == len(_csv(run / "records" / "lmt.csv")) - 1


def test_chunk_boundaries_and_compression_change_nothing_but_the_bytes(tmp_path):
    """Messages are made ``chunk_rows`` rows at a time: any chunking gives the same messages, in the same order."""
    run = _make_run(tmp_path / "run", live=True, explained=lambda ep, step: step % 2 == 0)
    export_run(run, tmp_path / "a.mcap")
    export_run(run, tmp_path / "b.mcap", chunk_rows=3, compression="lz4")
    export_run(run, tmp_path / "c.mcap", chunk_rows=1, compression="none")

    def stream(path):
        with open(path, "rb") as fh:
            return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                    for _, c, m in make_reader(fh).iter_messages(log_time_order=False)]

    a = stream(tmp_path / "a.mcap")
    assert a == stream(tmp_path / "b.mcap") == stream(tmp_path / "c.mcap")
    for bad in ({"compression": "gzip"}, {"chunk_rows": 0}):
        with pytest.raises(ValueError, match="compression|chunk_rows"):
            export_run(run, tmp_path / "d.mcap", **bad)


def test_a_run_without_steps_and_a_method_that_failed_to_fit(tmp_path):
    """A run stopped before its first step: run.json at the run's start, empty topics; a method whose fit failed
    (no records file) has no topics."""
    path = tmp_path / "run"
    path.mkdir()
    meta = base_run_meta(_Env(), env_name="synthetic", agent_name="a", seed=1, control_period_s=PERIOD,
                         trust_threshold=0.05)
    meta["started_at"] = "2025-03-04T05:06:07+00:00"
    meta["methods"] = {"shap": {"kind": "attribution"}, "broken": {"kind": "attribution", "fit_error": "no"}}
    write_json(path / "run.json", meta)
    TrajectoryWriter(path / "trajectory.csv", FEATS, OUTS).close()
    RecordWriter(path / "records" / "shap.csv", "shap", "attribution", FEATS, OUTS).close()
    s = export_run(path, tmp_path / "out.mcap")
    assert s["topics"] == {"/xaiframe/run": 1, "/xaiframe/state": 0, "/xaiframe/action": 0,
                           "/xaiframe/shap/attributions": 0}
    msgs, *_ = _read_mcap(tmp_path / "out.mcap")
    assert msgs["/xaiframe/run"][0][0] == _started_ns("2025-03-04T05:06:07+00:00")


def test_a_real_offline_run(tmp_path):
    from xaiframe.run.runner import run_explained

    run_explained(ToyCartEnv(horizon=6), toy_policy(), {"exact": ExactLinearExplainer()}, tmp_path / "run",
                  episodes=2, seed=3, fit_episodes=0, progress=False)
    s = export_run(tmp_path / "run", tmp_path / "out.mcap")
    msgs, *_ = _read_mcap(tmp_path / "out.mcap")
    rows = _csv(tmp_path / "run" / "records" / "exact.csv")
    assert s["topics"] == {"/xaiframe/run": 1, "/xaiframe/state": 12, "/xaiframe/action": 12,
                           "/xaiframe/exact/attributions": 12}
    start = _started_ns(json.loads((tmp_path / "run" / "run.json").read_text())["started_at"])
    got = {(m["episode"], m["step"]): (log, m) for log, _, _, m in msgs["/xaiframe/exact/attributions"]}
    for r in rows:
        log, m = got[(int(r["episode"]), int(r["step"]))]
        assert m == _expected_attributions(r, ("p", "v"), ("force",))
        assert log == start + int(r["episode"]) * 6 * 100_000_000 + round(float(r["sim_time_s"]) * 1e9)


def test_a_real_live_session(tmp_path):
    from xaiframe.live import LiveSession

    states = np.column_stack([np.linspace(-0.9, 0.9, 12), np.zeros(12)])
    s = LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, tmp_path / "run", period_s=0.02)
    for k, x in enumerate(states):
        seq = s.submit(x, step=k)
        if k % 4 == 0:  # the others may be skipped (latest wins): their steps are interpolated
            s.wait(seq, timeout=10)
        time.sleep(0.002)
    s.close()
    summary = export_run(tmp_path / "run", tmp_path / "out.mcap")
    assert summary["time_base"] == "state"
    msgs, *_ = _read_mcap(tmp_path / "out.mcap")
    rows = _csv(tmp_path / "run" / "records" / "exact.csv")
    stamped = {(m["episode"], m["step"]): log for log, _, _, m in msgs["/xaiframe/exact/attributions"]}
    assert stamped == {(int(r["episode"]), int(r["step"])): int(r["state_time_ns"]) for r in rows}
    staleness = {m["step"]: log for log, _, _, m in msgs["/xaiframe/exact/staleness"]}
    assert staleness == {step: t for (_, step), t in stamped.items()}
    traj = {m["step"]: log for log, _, _, m in msgs["/xaiframe/state"]}
    assert sorted(traj) == list(range(12))
    assert all(traj[step] == t for (_, step), t in stamped.items())
    assert [traj[k] for k in range(12)] == sorted(traj.values())  # the loop's states, in order


def test_cmd_export_prints_one_line_and_refuses_to_overwrite(tmp_path, capsys):
    from xaiframe.cli.export import cmd_export
    from xaiframe.core.errors import UsageError

    run = _make_run(tmp_path / "run")
    out = tmp_path / "sub" / "out.mcap"
    args = argparse.Namespace(run_dir=str(run), mcap=str(out), overwrite=False, time_base="auto")
    assert cmd_export(args) == 0
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and str(out) in line and "/xaiframe/state 16" in line and "/xaiframe/lmt/trust 16" in line
    with pytest.raises(UsageError, match="exists.*--overwrite"):
        cmd_export(args)
    args.overwrite, args.time_base = True, "sim"
    assert cmd_export(args) == 0
    with pytest.raises(UsageError, match=r"\.mcap"):
        cmd_export(argparse.Namespace(run_dir=str(run), mcap=str(tmp_path / "out.txt"), overwrite=False))
    with pytest.raises(UsageError, match="time-base"):
        cmd_export(argparse.Namespace(run_dir=str(run), mcap=str(tmp_path / "o.mcap"), overwrite=False,
                                      time_base="yesterday"))
    with pytest.raises(UsageError, match="no such directory"):
        cmd_export(argparse.Namespace(run_dir=str(tmp_path / "nope"), mcap=str(tmp_path / "o.mcap"), overwrite=False))


def test_the_export_command_is_wired_into_the_cli(tmp_path, capsys):
    """``xaiframe export RUN --mcap OUT`` through the real parser and dispatch; bad input is exit 2."""
    from xaiframe.cli.main import main

    run = _make_run(tmp_path / "run")
    out = tmp_path / "out.mcap"
    assert main(["export", str(run), "--mcap", str(out)]) == 0
    assert out.is_file() and "/xaiframe/state" in capsys.readouterr().out
    assert main(["export", str(run), "--mcap", str(out)]) == 2  # exists, no --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert main(["export", str(run), "--mcap", str(out), "--overwrite", "--time-base", "sim"]) == 0
