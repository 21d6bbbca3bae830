"""explain-dataset on the local backend: chunk independence, row and shard failures, resuming, the CLI's input checks.

The Ray side (same results on Ray, lost workers, a real multi-process cluster) is tests/test_ray_backend.py.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from xaiframe.cli.main import main
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe.dataset import (
    DatasetFolderError,
    explain_dataset,
    read_manifest,
    read_results,
)
from xaiframe.dataset import core as dataset_core
from xaiframe.plugins import get_environment

#: columns that legitimately differ between two runs of the same explanations
VOLATILE = ("latency_s", "worker")


def fitted(method: str, seed: int = 0):
    """``(explainer fitted on the pendulum agent as the CLI fits it, 60 agent states)``."""
    from xaiframe.cli.common import make_explainer

    spec = get_environment("pendulum")
    env, agent = spec.make_env(), spec.load_agent()
    explainer = make_explainer(spec, method, {}, seed=seed, domain=env)
    traj = rollout_states(env, agent, 2, seed=seed + 100_000)
    explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    states = rollout_states(env, agent, 1, seed=7, max_steps=60)
    return explainer, states


@pytest.fixture(scope="module")
def lmt():
    return fitted("lmt")


@pytest.fixture(scope="module")
def shap():
    return fitted("shap_kernel")


@pytest.fixture(scope="module")
def cfe():
    return fitted("cfe")


def stable(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=list(VOLATILE))


class FailOnRow:
    """A fitted explainer that raises on one given state (the others are the wrapped explainer's)."""

    def __init__(self, inner, bad_state: np.ndarray) -> None:
        self.inner, self.bad = inner, np.asarray(bad_state)
        self.name, self.tags, self.black_box_ = inner.name, inner.tags, inner.black_box_

    def get_params(self):
        return self.inner.get_params()

    def explain(self, x):
        if np.array_equal(x, self.bad):
            raise RuntimeError("boom on this state")
        return self.inner.explain(x)


@pytest.mark.parametrize("which", ["lmt", "shap", "cfe"])
def test_results_do_not_depend_on_the_chunk_size(which, request, tmp_path):
    explainer, X = request.getfixturevalue(which)
    m7 = explain_dataset(X, explainer, tmp_path / "c7", chunk=7, progress=False)
    m50 = explain_dataset(X, explainer, tmp_path / "c50", chunk=50, progress=False)
    assert [s["status"] for s in m7["shards"]] == ["done"] * 9 and len(m50["shards"]) == 2
    a, b = read_results(tmp_path / "c7"), read_results(tmp_path / "c50")
    assert len(a) == len(X) and a["ok"].all() and list(a["row"]) == list(range(len(X)))
    pd.testing.assert_frame_equal(stable(a), stable(b), check_exact=True)  # bitwise
    np.testing.assert_array_equal(a[[c for c in a.columns if c.startswith("state.")]].to_numpy(), X)
    # the recorded explanation is the explainer's own for that state, and the prediction the black box's
    r = 13
    expl = explainer.explain(X[r])
    assert a.loc[r, "pred.torque"] == explainer.black_box_(X[r][None])[0, 0]
    if expl.kind == "attribution":
        assert list(a.loc[r, [f"attr.torque.{f}" for f in ("x", "y", "theta_dot")]]) == list(expl.attributions[0])
        assert a.loc[r, "base.torque"] == expl.base_values[0]
    else:
        assert bool(a.loc[r, "cf.found"]) == expl.found
        if expl.best is not None:
            assert a.loc[r, "cf.action.torque"] == expl.best.cf_action[0]
    assert (a["latency_s"] > 0).all() and set(a["worker"]) == {"local"}


def test_a_state_that_raises_is_recorded_and_the_rest_complete(lmt, tmp_path):
    explainer, X = lmt
    m = explain_dataset(X, FailOnRow(explainer, X[11]), tmp_path / "out", chunk=10, progress=False)
    assert all(s["status"] == "done" for s in m["shards"])
    assert m["shards"][1]["n_ok"] == 9 and m["shards"][0]["n_ok"] == 10
    df = read_results(tmp_path / "out")
    bad = df[~df["ok"]]
    assert list(bad["row"]) == [11] and bad["error"].iloc[0] == "RuntimeError: boom on this state"
    assert np.isnan(bad["attr.torque.x"].iloc[0]) and df["error"].drop(index=11).isna().all()
    good = read_results(tmp_path / "out", include_failed_rows=False)
    assert len(good) == len(X) - 1 and good["ok"].all()


def test_a_failing_shard_is_retried_then_failed_and_a_rerun_redoes_only_it(lmt, tmp_path, monkeypatch):
    explainer, X = lmt
    calls: list[int] = []
    real = dataset_core._explain_chunk

    def flaky(task, job):
        calls.append(task[0])
        if task[0] == 2:
            raise OSError("the disk of this worker went away")
        return real(task, job)

    monkeypatch.setattr(dataset_core, "_explain_chunk", flaky)
    out = tmp_path / "out"
    m = explain_dataset(X, explainer, out, chunk=10, retries=2, progress=False)
    assert calls.count(2) == 3 and calls.count(0) == 1  # the failing shard tried 1 + 2 times, the others once
    s2 = m["shards"][2]
    assert s2["status"] == "failed" and s2["attempts"] == 3 and s2["error"] == "OSError: the disk of this worker went away"
    assert [s["status"] for s in m["shards"]].count("done") == 5
    assert not (out / "shards/part-00002.parquet").exists()
    assert set(read_results(out)["row"]) == set(range(60)) - set(range(20, 30))
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()}
    monkeypatch.setattr(dataset_core, "_explain_chunk", real)
    time.sleep(0.01)
    m2 = explain_dataset(X, explainer, out, chunk=10, progress=False)
    assert m2["runs"][-1]["shards_run"] == [2] and len(m2["runs"]) == 2
    assert all(s["status"] == "done" for s in m2["shards"])
    assert {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir() if p.name in mtimes} == mtimes
    whole = explain_dataset(X, explainer, tmp_path / "whole", chunk=60, progress=False)
    assert whole["shards"][0]["status"] == "done"
    pd.testing.assert_frame_equal(stable(read_results(out)), stable(read_results(tmp_path / "whole")),
                                  check_exact=True)


def test_other_arguments_or_input_are_refused_unless_overwrite(lmt, tmp_path):
    explainer, X = lmt
    out = tmp_path / "out"
    explain_dataset(X, explainer, out, chunk=20, parameters={"method": "lmt", "seed": 0}, progress=False)
    with pytest.raises(DatasetFolderError, match=r"other arguments or input \(parameters.seed: 0 in the folder, 1"):
        explain_dataset(X, explainer, out, chunk=20, parameters={"method": "lmt", "seed": 1}, progress=False)
    with pytest.raises(DatasetFolderError, match="chunk"):
        explain_dataset(X, explainer, out, chunk=30, parameters={"method": "lmt", "seed": 0}, progress=False)
    with pytest.raises(DatasetFolderError, match="input"):
        explain_dataset(X[:-1], explainer, out, chunk=20, parameters={"method": "lmt", "seed": 0}, progress=False)
    m = explain_dataset(X[:-1], explainer, out, chunk=20, parameters={"method": "lmt", "seed": 0}, overwrite=True,
                        progress=False)
    assert m["n_rows"] == 59 and len(m["runs"]) == 1 and len(read_results(out)) == 59
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetFolderError, match="not empty and holds no explain-dataset run"):
        explain_dataset(X, explainer, tmp_path / "foreign", progress=False)


def test_a_tampered_shard_is_redone_and_read_results_refuses_it(lmt, tmp_path):
    explainer, X = lmt
    out = tmp_path / "out"
    explain_dataset(X, explainer, out, chunk=30, progress=False)
    (out / "shards/part-00001.parquet").write_bytes(b"not parquet")
    with pytest.raises(DatasetFolderError, match="part-00001.parquet: missing or not the file"):
        read_results(out)
    m = explain_dataset(X, explainer, out, chunk=30, progress=False)
    assert m["runs"][-1]["shards_run"] == [1] and len(read_results(out)) == 60


# ----------------------------------------------------------------------------------------------- the command line
def _write_states(tmp_path: Path, X: np.ndarray, name: str = "states.csv", extra: bool = True) -> Path:
    df = pd.DataFrame(X, columns=["x", "y", "theta_dot"])
    if extra:
        df.insert(0, "note", "logged")  # extra columns are ignored
    path = tmp_path / name
    df.to_parquet(path) if name.endswith(".parquet") else df.to_csv(path, index=False)
    return path


def test_cli_parquet_and_csv_inputs_give_the_same_results(lmt, tmp_path, capsys):
    _, X = lmt
    csv, pq = _write_states(tmp_path, X), _write_states(tmp_path, X, "states.parquet")
    assert main(["explain-dataset", str(csv), "--env", "pendulum", "--method", "lmt", "--out", str(tmp_path / "a"),
                 "--chunk", "25", "--no-progress"]) == 0
    assert "60 of 60 states explained in 3 of 3 shards" in capsys.readouterr().out
    assert main(["explain-dataset", str(pq), "--method", "lmt", "--out", str(tmp_path / "b"), "--chunk", "8",
                 "--no-progress"]) == 0
    a, b = read_results(tmp_path / "a"), read_results(tmp_path / "b")
    pd.testing.assert_frame_equal(stable(a), stable(b), check_exact=True)
    man = read_manifest(tmp_path / "a")
    assert man["parameters"]["method"] == "lmt" and man["parameters"]["env"] == "pendulum"
    assert man["input"]["size"] == csv.stat().st_size and len(man["input"]["sha256"]) == 64
    # a rerun with the same arguments does nothing new; other arguments are refused in one line, exit 2
    assert main(["explain-dataset", str(csv), "--method", "lmt", "--out", str(tmp_path / "a"), "--chunk", "25",
                 "--no-progress"]) == 0
    assert read_manifest(tmp_path / "a")["runs"][-1]["shards_run"] == []
    capsys.readouterr()
    assert main(["explain-dataset", str(csv), "--method", "lmt", "--out", str(tmp_path / "a"), "--chunk", "25",
                 "--seed", "3", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "other arguments or input" in err and "--overwrite" in err and err.count("\n") == 1


def test_cli_exit_3_when_a_shard_failed_and_a_rerun_finishes_it(lmt, tmp_path, capsys, monkeypatch):
    _, X = lmt
    csv = _write_states(tmp_path, X)
    real = dataset_core._explain_chunk

    def lost(task, job):
        if task[0] == 1:
            raise ConnectionError("worker lost")
        return real(task, job)

    monkeypatch.setattr(dataset_core, "_explain_chunk", lost)
    args = ["explain-dataset", str(csv), "--method", "lmt", "--out", str(tmp_path / "o"), "--chunk", "30",
            "--retries", "0", "--no-progress"]
    assert main(args) == 3
    captured = capsys.readouterr()
    assert "30 of 60 states explained in 1 of 2 shards" in captured.out
    assert "1 shard(s) failed after 1 attempt(s), e.g. shard 1: ConnectionError: worker lost" in captured.err
    monkeypatch.setattr(dataset_core, "_explain_chunk", real)
    assert main(args) == 0
    assert read_manifest(tmp_path / "o")["runs"][-1]["shards_run"] == [1]


@pytest.mark.parametrize("mutate, message", [
    (lambda df: df.drop(columns=["y"]), "column 'y' is missing"),
    (lambda df: df.assign(y=df["y"].where(df.index != 4, np.nan)), "column 'y', row 4 (0-based, header not counted) is empty or NaN"),
    (lambda df: df.assign(theta_dot=df["theta_dot"].astype(object).where(df.index != 2, "fast")),
     "column 'theta_dot', row 2 (0-based, header not counted) is 'fast', not a number"),
    (lambda df: df.assign(x=df["x"].where(df.index != 0, np.inf)), "column 'x', row 0"),
    (lambda df: df.iloc[:0], "no states"),
])
def test_cli_bad_states_are_one_line_errors_naming_file_column_and_row(mutate, message, lmt, tmp_path, capsys):
    _, X = lmt
    df = mutate(pd.DataFrame(X[:6], columns=["x", "y", "theta_dot"]))
    path = tmp_path / "bad.csv"
    df.to_csv(path, index=False)
    assert main(["explain-dataset", str(path), "--method", "lmt", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and message in err and err.count("\n") == 1
    assert not (tmp_path / "o" / "manifest.json").exists()


def test_cli_a_run_folder_is_explained_from_its_trajectory(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["compare", "--explainers", "lmt", "--steps", "12", "--out", str(run), "--metrics", "none",
                 "--no-progress"]) == 0
    assert main(["explain-dataset", str(run), "--method", "lmt", "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    df = read_results(tmp_path / "o")
    traj = pd.read_csv(run / "trajectory.csv")
    np.testing.assert_array_equal(df[["state.x", "state.y", "state.theta_dot"]].to_numpy(),
                                  traj[["x", "y", "theta_dot"]].to_numpy())
    assert read_manifest(tmp_path / "o")["input_path"] == str((run / "trajectory.csv").resolve())
    assert main(["explain-dataset", str(run), "--env", "docking", "--method", "lmt", "--out",
                 str(tmp_path / "o2"), "--no-progress"]) == 2
    assert "is a run of 'pendulum'" in capsys.readouterr().err


@pytest.mark.slow
def _stop_after(cmd: list[str], out: Path, n_done: int, sig: int) -> subprocess.Popen:
    """Start ``cmd`` and send ``sig`` once the manifest lists ``n_done`` shards done."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            done = [s for s in json.loads((out / "manifest.json").read_text())["shards"] if s["status"] == "done"]
        except (OSError, ValueError):
            done = []
        if len(done) >= n_done:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"the run ended before it could be stopped: {proc.stderr.read().decode()[-500:]}"
    os.kill(proc.pid, sig)
    proc.wait(timeout=60)
    return proc


@pytest.mark.slow
def test_a_run_killed_or_interrupted_is_finished_by_a_rerun_without_recomputing_shards(lmt, tmp_path):
    _, X = lmt
    path = _write_states(tmp_path, np.tile(X, (5, 1)))  # 300 states, LIME ~15 ms each: a few seconds of shards
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "xaiframe", "explain-dataset", str(path), "--method", "lime", "--out", str(out),
           "--chunk", "10", "--no-progress"]
    _stop_after(cmd, out, 3, signal.SIGKILL)  # killed: no chance to clean up
    finished = {s["index"]: s for s in read_manifest(out)["shards"] if s["status"] == "done"}
    assert 3 <= len(finished) < 30
    mtimes = {i: (out / s["file"]).stat().st_mtime_ns for i, s in finished.items()}
    proc = _stop_after(cmd, out, len(finished) + 2, signal.SIGINT)  # Ctrl-C: finished shards are kept
    assert proc.returncode == 130 and "interrupted (everything already written is kept)" in proc.stderr.read().decode()
    man = read_manifest(out)
    second = set(man["runs"][1]["shards_run"])
    assert len(man["runs"]) == 2 and len(second) >= 2 and not second & set(finished)
    assert {i: (out / man["shards"][i]["file"]).stat().st_mtime_ns for i in finished} == mtimes
    rc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)
    assert rc.returncode == 0, rc.stderr[-500:]
    man = read_manifest(out)
    assert all(s["status"] == "done" for s in man["shards"]) and len(man["runs"]) == 3
    third = set(man["runs"][2]["shards_run"])
    assert not third & (set(finished) | second) and third | second | set(finished) == set(range(30))
    assert {i: (out / man["shards"][i]["file"]).stat().st_mtime_ns for i in finished} == mtimes
    assert not list((out / "shards").glob(".*.tmp"))
    df = read_results(out)
    assert list(df["row"]) == list(range(300)) and df["ok"].all()
    # the same states (rows r and r + 60 are equal) got the same explanation, before and after the stops
    a, b = df.iloc[:60].reset_index(drop=True), df.iloc[240:].reset_index(drop=True)
    pd.testing.assert_frame_equal(stable(a).drop(columns="row"), stable(b).drop(columns="row"), check_exact=True)


# ------------------------------------------------------- inputs whose columns cannot be told apart (issue 23, item 4)
def _raw(text: str):
    return lambda path: path.write_text(text)


def _parquet_with(names: list[str]):
    def write(path: Path) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.Table.from_arrays([pa.array([0.1, 0.2]) for _ in names], names=names), path)
    return write


@pytest.mark.parametrize("name, write, message", [
    # pandas took the first two of five values as an index and explained (0.5, 9, 9)
    ("ragged.csv", _raw("x,y,theta_dot\n0.7,0.1,0.5,9,9\n0.2,0.3,0.1,9,9\n"),
     "line 2 (counted from 1) holds 5 values but the header names 3 columns"),
    ("longer.csv", _raw("x,y,theta_dot\n0.7,0.1,0.5\n0.2,0.3,0.1,4\n"), "line 3 (counted from 1) holds 4 values"),
    ("shorter.csv", _raw("x,y,theta_dot,note\n0.7,0.1,0.5,a\n\n0.2,0.3,0.1\n"),
     "line 4 (counted from 1) holds 3 values but the header names 4 columns"),
    ("dup.csv", _raw("x,y,theta_dot,x\n0.7,0.1,0.5,0.9\n0.2,0.3,0.1,0.4\n"),  # pandas renamed the second x.1
     "the header names column 'x' more than once"),
    ("dupextra.csv", _raw("note,x,y,theta_dot,note\na,0.7,0.1,0.5,b\n"), "names column 'note' more than once"),
    ("dup.parquet", _parquet_with(["x", "y", "theta_dot", "x"]), "column 'x' appears more than once"),
    ("inf.csv", _raw("x,y,theta_dot\n0.7,0.1,0.5\n0.2,0.3,1e400\n"), ("column 'theta_dot', row 1 (0-based, header "
                                                                      "not counted) is inf (states must be finite)")),
])
def test_cli_states_whose_columns_cannot_be_told_apart_are_exit_2(name, write, message, tmp_path, capsys):
    path = tmp_path / name
    write(path)
    assert main(["explain-dataset", str(path), "--method", "lmt", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_a_valid_csv_with_quotes_blank_lines_and_a_bom_is_read_as_pandas_reads_it(tmp_path):
    from xaiframe.dataset import load_states

    path = tmp_path / "s.csv"
    path.write_text('\ufeffnote,x,y,theta_dot\n"a, b",0.1,0.2,0.3\n\n"multi\nline",0.4,0.5,0.6\r\n', encoding="utf-8")
    X, source = load_states(path, ("x", "y", "theta_dot"))
    assert source == path and X.tolist() == [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]


# ------------------------------------------------------------------------ a manifest trusted too far (issue 23, item 4)
@pytest.fixture(scope="module")
def finished(lmt, tmp_path_factory):
    """``(a finished folder of 60 states in 3 shards of 20, its states CSV)``, to be copied, not changed."""
    _, X = lmt
    root = tmp_path_factory.mktemp("finished")
    csv = _write_states(root, X)
    assert main(["explain-dataset", str(csv), "--method", "lmt", "--out", str(root / "out"), "--chunk", "20",
                 "--no-progress"]) == 0
    return root / "out", csv


def _copy(finished, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(finished[0], tmp_path / "out"))


def _edit(out: Path, change) -> None:
    man = json.loads((out / "manifest.json").read_text())
    change(man)
    (out / "manifest.json").write_text(json.dumps(man))


def _rerun(finished, out: Path, *extra: str) -> int:
    return main(["explain-dataset", str(finished[1]), "--method", "lmt", "--out", str(out), "--chunk", "20",
                 "--no-progress", *extra])


@pytest.mark.parametrize("change, message", [
    (lambda m: m.update(shards={"a": 1}), """'shards' is {"a": 1}, not a list of its 3 shard entries"""),
    (lambda m: m["shards"][0].update(file="../../../../etc/passwd"),
     """shard entry 0's 'file' is "../../../../etc/passwd", expected "shards/part-00000.parquet\""""),
    (lambda m: m["shards"].__setitem__(2, dict(m["shards"][1])), "shard entry 2's 'index' is 1, expected 2"),
    (lambda m: m["shards"].append(dict(m["shards"][1])), "'shards' is a list of 4, not a list of its 3 shard"),
    (lambda m: m["shards"][1].update(rows=[0, 40]), "shard entry 1's 'rows' is [0, 40], expected [20, 40]"),
    (lambda m: m["shards"][1].update(sha256=None), "shard entry 1 is done but its 'sha256' is not a SHA-256"),
    (lambda m: m["shards"][1].update(n_ok="20"), "shard entry 1 is done but its 'n_ok' is not a row count"),
    (lambda m: m.update(runs={}), "'runs' is not a list of run entries"),
    (lambda m: m.update(chunk=20.0), "'chunk' is 20.0, not a positive integer"),
    (lambda m: m.update(columns=m["columns"][:-1]), "'columns' are not the shard columns"),
    (lambda m: m.update(kind=None), "'kind' is null"),
])
def test_a_damaged_manifest_is_one_line_exit_2_and_a_clear_read_results_error(change, message, finished, tmp_path,
                                                                              capsys):
    out = _copy(finished, tmp_path)
    _edit(out, change)
    with pytest.raises(DatasetFolderError, match="damaged or edited: ") as info:
        read_results(out)
    assert message in str(info.value) and str(out / "manifest.json") in str(info.value)
    capsys.readouterr()
    assert _rerun(finished, out) == 2
    err = capsys.readouterr().err
    assert message in err and "--overwrite" in err and err.count("\n") == 1, err  # refused before the fit
    assert _rerun(finished, out, "--overwrite") == 0  # an explain-dataset folder all the same: started again
    pd.testing.assert_frame_equal(stable(read_results(out)), stable(read_results(finished[0])), check_exact=True)


def _swap_in(out: Path, i: int, raw: bytes) -> None:
    """Shard ``i``'s file replaced by ``raw``, and the manifest's checksum made to match it."""
    import hashlib

    (out / f"shards/part-{i:05d}.parquet").write_bytes(raw)
    _edit(out, lambda m: m["shards"][i].update(sha256=hashlib.sha256(raw).hexdigest()))


def _bytes(out: Path, i: int) -> bytes:
    return (out / f"shards/part-{i:05d}.parquet").read_bytes()


def _foreign_columns(out: Path, i: int) -> bytes:
    import io

    import pyarrow.parquet as pq

    table = pq.read_table(out / f"shards/part-{i:05d}.parquet").drop_columns(["latency_s"])
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()


@pytest.mark.parametrize("tamper, message", [
    # another shard's file with its checksum: read_results returned rows 20-39 twice and 0-19 not at all
    (lambda out: _swap_in(out, 0, _bytes(out, 1)), ("part-00000.parquet: holds rows 20 to 39, not shard 0's rows "
                                                    "0 to 19")),
    (lambda out: _swap_in(out, 1, b"PAR1 not really"), "part-00001.parquet: cannot be read as parquet"),
    (lambda out: _swap_in(out, 2, _foreign_columns(out, 2)), ("part-00002.parquet: holds other columns than the "
                                                             "manifest's (missing 'latency_s')")),
])
def test_a_shard_file_with_a_matching_checksum_but_not_its_rows_is_refused_and_redone(tamper, message, finished,
                                                                                       tmp_path):
    out = _copy(finished, tmp_path)
    tamper(out)
    with pytest.raises(DatasetFolderError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_results(out)
    assert _rerun(finished, out) == 0  # the rerun redoes that shard only
    man = read_manifest(out)
    assert len(man["runs"][-1]["shards_run"]) == 1
    pd.testing.assert_frame_equal(stable(read_results(out)), stable(read_results(finished[0])), check_exact=True)


def test_a_shard_file_linked_out_of_the_folder_is_not_read_and_is_replaced(finished, tmp_path):
    out = _copy(finished, tmp_path)
    outside = tmp_path / "elsewhere.parquet"
    outside.write_bytes(_bytes(out, 0))  # even with the recorded checksum
    (out / "shards/part-00000.parquet").unlink()
    (out / "shards/part-00000.parquet").symlink_to(outside)
    with pytest.raises(DatasetFolderError, match=r"part-00000.parquet: resolves to .*elsewhere.parquet, outside the "
                                                 r"folder"):
        read_results(out)
    before = outside.read_bytes()
    assert _rerun(finished, out) == 0
    assert read_manifest(out)["runs"][-1]["shards_run"] == [0]
    assert not (out / "shards/part-00000.parquet").is_symlink() and outside.read_bytes() == before
    pd.testing.assert_frame_equal(stable(read_results(out)), stable(read_results(finished[0])), check_exact=True)


def test_a_shards_folder_linked_elsewhere_is_refused_and_nothing_there_is_touched(finished, tmp_path, capsys):
    out = _copy(finished, tmp_path)
    elsewhere = tmp_path / "elsewhere"
    (out / "shards").rename(elsewhere)
    (out / "shards").symlink_to(elsewhere)
    (elsewhere / ".mine.tmp").write_text("not a run's temporary file")  # a resume deleted .*.tmp in shards/
    with pytest.raises(DatasetFolderError, match="outside the folder"):
        read_results(out)
    capsys.readouterr()
    for extra in ((), ("--overwrite",)):
        assert _rerun(finished, out, *extra) == 2
        err = capsys.readouterr().err
        assert "shards is a symbolic link" in err and err.count("\n") == 1, err
    assert (elsewhere / ".mine.tmp").exists() and len(list(elsewhere.glob("*.parquet"))) == 3
