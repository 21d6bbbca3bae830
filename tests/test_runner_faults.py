"""Fault injection through the runner: bad explainers, bad agents, full disks, signals, shared and reused folders."""
import errno
import json
import signal
import socket
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from toy import BrokenFitExplainer, ExactLinearExplainer, FlakyExplainer, ToyCartEnv, toy_policy

import xaiframe.run.runner as runner_mod
from xaiframe import AttributionExplanation, BlackBox, CounterfactualExplanation
from xaiframe.run.records import read_run
from xaiframe.run.lock import LOCK_NAME, RunFolderBusyError
from xaiframe.run.episode import AgentStepError
from xaiframe.run.folder import RunFolderNotEmptyError, RunStorageError
from xaiframe.run.runner import compare, run_explained
from xaiframe.run.summarize import summarize_run

ROOT = Path(__file__).resolve().parents[1]
QUIET = {"progress": False, "log": lambda m: None}


def _run(tmp_path, explainers, **kw):
    kw = {"episodes": 1, "fit_episodes": 0, **QUIET, **kw}
    return run_explained(ToyCartEnv(), toy_policy(), explainers, tmp_path, **kw)


def _records(run_dir, name):
    return pd.read_csv(Path(run_dir) / "records" / f"{name}.csv", keep_default_na=False, na_values=["nan"])


# ------------------------------------------------------------------ explainers that misbehave on every step
class _Bad(ExactLinearExplainer):
    """Overrides ``explain`` itself (as a plugin may), so only the runner stands between it and the records."""

    name = "bad"
    returns = None

    def explain(self, x):
        return type(self).returns(self, x)


def _good(self, x):
    return ExactLinearExplainer._explain(self, np.asarray(x))


def _with(**changes):
    def make(self, x):
        e = _good(self, x)
        for k, v in changes.items():
            setattr(e, k, v)
        return e
    return make


def _raise(self, x):
    raise RuntimeError("explainer exploded")


def _mutate(self, x):
    x[0] = 99.0  # writes into the state it was given
    return _good(self, x)


def _wrong_features(self, x):
    return AttributionExplanation("bad", x, np.zeros((1, 3)), np.zeros(1), ("p", "v", "w"), ("force",))


def _counterfactual(self, x):
    return CounterfactualExplanation("bad", x, np.zeros(1), [], ("p", "v"), ("force",), found=False)


BAD_CASES = {
    "raises": (_raise, "explainer exploded"),
    "none": (lambda self, x: None, "returned NoneType, expected AttributionExplanation"),
    "dict": (lambda self, x: {"attributions": [[1.0, 2.0]]}, "returned dict"),
    "wrong_kind": (_counterfactual, "returned CounterfactualExplanation"),
    "wrong_features": (_wrong_features, "explanation features"),
    "all_nan": (_with(attributions=np.full((1, 2), np.nan)), "non-finite attributions"),
    "inf_base": (_with(base_values=np.array([np.inf])), "non-finite attributions or base values"),
    "wrong_shape": (_with(attributions=np.zeros((2, 2))), "shapes"),
    "unserialisable_extras": (_with(extras={"obj": object()}), "extras cannot be written as JSON"),
    "extras_not_dict": (_with(extras=[1, 2]), "not a dict"),
    "mutates_input": (_mutate, "read-only"),
}


@pytest.fixture(scope="module")
def clean_trajectory(tmp_path_factory):
    d = tmp_path_factory.mktemp("clean")
    _run(d, {"exact": ExactLinearExplainer()})
    return pd.read_csv(d / "trajectory.csv")


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_explanation_becomes_error_record_and_others_go_on(tmp_path, case, clean_trajectory):
    returns, message = BAD_CASES[case]
    bad_cls = type("Bad", (_Bad,), {"returns": returns})
    summary = _run(tmp_path, {"bad": bad_cls(), "exact": ExactLinearExplainer()})
    bad = summary["methods"]["bad"]
    assert bad["n"] == 0 and bad["errors"] == 20
    assert bad["failed"] is True and message in bad["first_error"]
    assert summary["methods"]["exact"]["n"] == 20 and summary["methods"]["exact"]["failed"] is False
    assert summary["methods"]["exact"]["first_error"] is None
    rec = _records(tmp_path, "bad")
    assert len(rec) == 20 and (rec["ok"] == 0).all() and rec["error"].str.contains(message, regex=False).all()
    assert rec["attr.force.p"].isna().all()  # nothing half-written
    # the trajectory and the other explainer's inputs are those of a clean run
    traj = pd.read_csv(tmp_path / "trajectory.csv")
    pd.testing.assert_frame_equal(traj, clean_trajectory)
    exact = _records(tmp_path, "exact")
    assert np.array_equal(exact[["state.p", "state.v"]].to_numpy(), traj[["p", "v"]].to_numpy())
    assert json.loads((tmp_path / "summary.json").read_text())["methods"]["bad"]["failed"] is True


def test_each_explainer_gets_its_own_read_only_copy(tmp_path):
    seen = []

    class Recorder(ExactLinearExplainer):
        name = "recorder"

        def explain(self, x):
            seen.append(x)
            return super().explain(x)

    _run(tmp_path, {"a": Recorder(), "b": Recorder()}, max_steps=2)
    assert len(seen) == 4 and all(not x.flags.writeable for x in seen)
    assert not np.shares_memory(seen[0], seen[1])


def test_flaky_and_broken_fit_first_error_and_failed(tmp_path):
    summary = _run(tmp_path, {"flaky": FlakyExplainer(), "broken": BrokenFitExplainer()})
    flaky, broken = summary["methods"]["flaky"], summary["methods"]["broken"]
    assert flaky["failed"] is False and "failed on purpose" in flaky["first_error"] and flaky["errors"] == 6
    assert broken["failed"] is True and "cannot fit on purpose" in broken["first_error"]
    assert broken["first_error"] == broken["fit_error"]


def test_writer_value_error_becomes_error_record(tmp_path, monkeypatch):
    original = runner_mod.RecordWriter.write
    calls = {"n": 0}

    def picky(self, *args):
        calls["n"] += 1
        if calls["n"] == 3 and args[-2] is not None:  # the third row, with its explanation
            raise ValueError("row has 7 values, expected 9")
        return original(self, *args)

    monkeypatch.setattr(runner_mod.RecordWriter, "write", picky)
    summary = _run(tmp_path, {"exact": ExactLinearExplainer()})
    m = summary["methods"]["exact"]
    assert m["n"] == 19 and m["errors"] == 1 and "record could not be written" in m["first_error"]
    assert "expected 9" in m["first_error"]


def test_unserialisable_summary_extras_do_not_abort(tmp_path):
    class OddExtras(ExactLinearExplainer):
        def summary_extras(self):
            return {"when": object()}

    summary = _run(tmp_path, {"odd": OddExtras()})
    assert "cannot be written as JSON" in summary["methods"]["odd"]["summary_error"]
    assert summary["methods"]["odd"]["n"] == 20


# ------------------------------------------------------------------ agent and environment failures
def test_agent_returning_nan_stops_the_run_naming_the_step(tmp_path):
    calls = {"n": 0}

    def policy(X):
        calls["n"] += 1
        out = 2.0 * np.tanh(-1.5 * X[:, :1] - X[:, 1:2])
        return out * np.nan if calls["n"] == 6 else out

    bb = BlackBox.from_callable(policy, ("p", "v"), ("force",), name="nan_agent")
    with pytest.raises(AgentStepError, match=r"nan_agent\) failed at episode 0, step 5: .*non-finite value"):
        run_explained(ToyCartEnv(), bb, {}, tmp_path, fit_episodes=0, **QUIET)
    assert len(pd.read_csv(tmp_path / "trajectory.csv")) == 5
    assert not (tmp_path / LOCK_NAME).exists()
    assert summarize_run(tmp_path)["steps"] == 5


def test_huge_states_stop_the_run_cleanly(tmp_path):
    class HugeEnv(ToyCartEnv):
        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self._s = np.array([1e308, -1e308])
            return self._s.copy(), {}

    def linear(X):
        with np.errstate(over="ignore"):
            return X[:, :1] * 10.0

    bb = BlackBox.from_callable(linear, ("p", "v"), ("force",), name="linear")
    with pytest.raises(AgentStepError, match=r"step 0: .*non-finite value \(inf\) for output 'force' at row 0"):
        run_explained(HugeEnv(), bb, {}, tmp_path, fit_episodes=0, **QUIET)


# ------------------------------------------------------------------ arguments checked before any work
@pytest.mark.parametrize("kw,match", [
    ({"episodes": 0}, "episodes"), ({"episodes": 10**30}, "episodes"), ({"episodes": 1.5}, "episodes"),
    ({"max_steps": 0}, "max_steps"), ({"fit_episodes": -1}, "fit_episodes"), ({"seed": -1}, "seed"),
    ({"seed": 2**40}, "seed"),
])
def test_counts_are_checked_before_any_work(tmp_path, kw, match):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=match):
        run_explained(ToyCartEnv(), toy_policy(), {"exact": ExactLinearExplainer()}, out, **{**QUIET, **kw})
    with pytest.raises(ValueError, match=match):
        compare("toycart_does_not_matter", [], out_dir=out, **{**QUIET, **kw})
    assert not out.exists()


@pytest.mark.parametrize("name", ["../../escaped", "a/b", "Upper", "", "x" * 65])
def test_bad_explainer_names_rejected_before_any_work(tmp_path, name):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="not a valid name"):
        run_explained(ToyCartEnv(), toy_policy(), {name: ExactLinearExplainer()}, out, **QUIET)
    assert not out.exists() and not (tmp_path.parent / "escaped.csv").exists()


def test_explainer_of_unknown_kind_rejected_before_any_work(tmp_path):
    from xaiframe import ExplainerTags

    class Saliency(ExactLinearExplainer):
        tags = ExplainerTags(kind="saliency")

    out = tmp_path / "run"
    with pytest.raises(ValueError, match="kind 'saliency'"):
        run_explained(ToyCartEnv(), toy_policy(), {"sal": Saliency()}, out, **QUIET)
    assert not out.exists()


# ------------------------------------------------------------------ the run folder
def test_non_empty_folder_refused_and_overwrite_only_clears_run_folders(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    with pytest.raises(RunFolderNotEmptyError, match="not empty .*thesis.tex"):
        _run(other, {"exact": ExactLinearExplainer()})
    with pytest.raises(RunFolderNotEmptyError, match="not an xaiframe run folder"):
        _run(other, {"exact": ExactLinearExplainer()}, overwrite=True)
    assert sorted(p.name for p in other.iterdir()) == ["thesis.tex"]
    assert (other / "thesis.tex").read_text() == "precious"
    # a folder with a run.json of another format is not a run folder either
    (other / "run.json").write_text('{"format": "something-else"}')
    with pytest.raises(RunFolderNotEmptyError, match="not an xaiframe run folder"):
        _run(other, {"exact": ExactLinearExplainer()}, overwrite=True)
    assert (other / "thesis.tex").exists()

    run = tmp_path / "run"
    run.mkdir()  # an empty folder is fine
    _run(run, {"exact": ExactLinearExplainer(), "flaky": FlakyExplainer()}, max_steps=5)
    (run / "report.html").write_text("old report")
    with pytest.raises(RunFolderNotEmptyError, match="overwrite"):
        _run(run, {"exact": ExactLinearExplainer()})
    summary = _run(run, {"exact": ExactLinearExplainer()}, overwrite=True)
    assert set(summary["methods"]) == {"exact"} and summary["steps"] == 20
    assert not (run / "report.html").exists() and not (run / "records" / "flaky.csv").exists()
    assert sorted(p.name for p in run.iterdir()) == ["metrics.csv", "records", "run.json", "summary.json",
                                                     "trajectory.csv"]


def test_overwrite_never_deletes_what_xaiframe_did_not_write(tmp_path):
    # a forged run.json with only the two header fields is not a run folder
    forged = tmp_path / "forged"
    forged.mkdir()
    (forged / "run.json").write_text('{"format": "xaiframe-run", "format_version": 1}')
    (forged / "thesis.tex").write_text("precious")
    with pytest.raises(RunFolderNotEmptyError, match="not an xaiframe run folder"):
        _run(forged, {"exact": ExactLinearExplainer()}, overwrite=True)
    assert (forged / "thesis.tex").read_text() == "precious"

    run = tmp_path / "run"
    _run(run, {"exact": ExactLinearExplainer()}, max_steps=3)
    # a user's own files beside a real run, or inside its subfolders, stop the overwrite
    for extra in (run / "my_notes.txt", run / "records" / "notes.md"):
        extra.write_text("mine")
        with pytest.raises(RunFolderNotEmptyError, match="did not write .*" + extra.name):
            _run(run, {"exact": ExactLinearExplainer()}, overwrite=True)
        assert extra.read_text() == "mine"
        extra.unlink()
    (run / "sub").mkdir()
    with pytest.raises(RunFolderNotEmptyError, match="sub/"):
        _run(run, {"exact": ExactLinearExplainer()}, overwrite=True)
    (run / "sub").rmdir()

    # a run.json that is a link to another run's is not this folder's run
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "run.json").symlink_to(run / "run.json")
    (linked / "important.txt").write_text("keep")
    with pytest.raises(RunFolderNotEmptyError, match="not an xaiframe run folder"):
        _run(linked, {"exact": ExactLinearExplainer()}, overwrite=True)
    assert (linked / "important.txt").read_text() == "keep" and (run / "run.json").is_file()


def test_out_dir_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        _run(f, {})


def test_stale_lock_is_taken_over_and_live_lock_refused(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started": "x"}))
    said = []
    _run(tmp_path, {"exact": ExactLinearExplainer()}, log=said.append)
    assert any("stale lock" in m and str(dead.pid) in m for m in said)
    assert not (tmp_path / LOCK_NAME).exists()

    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        d = tmp_path / "live"
        d.mkdir()
        (d / LOCK_NAME).write_text(json.dumps({"pid": live.pid, "host": socket.gethostname()}))
        with pytest.raises(RunFolderBusyError, match=f"pid {live.pid}"):
            _run(d, {"exact": ExactLinearExplainer()})
        assert sorted(p.name for p in d.iterdir()) == [LOCK_NAME]  # nothing touched, the lock left alone
        (d / LOCK_NAME).write_text(json.dumps({"pid": live.pid, "host": "elsewhere.example"}))
        with pytest.raises(RunFolderBusyError, match="another host"):
            _run(d, {"exact": ExactLinearExplainer()})
    finally:
        live.kill()
        live.wait()


def test_save_fitted_params_stored_relative_to_the_run(tmp_path):
    class Saving(ExactLinearExplainer):
        def save_fitted(self, path_prefix):
            path = Path(f"{path_prefix}.ref.json")
            path.write_text(json.dumps(self.reference_.tolist()))
            return {"reference_path": str(path.resolve()), "n_background": 7, "elsewhere": "/etc/hosts"}

    class Failing(ExactLinearExplainer):
        def save_fitted(self, path_prefix):
            raise OSError("cannot save")

    class NotSaving(ExactLinearExplainer):
        def save_fitted(self, path_prefix):
            return None

    said = []
    summary = _run(tmp_path, {"saving": Saving(), "failing": Failing(), "not_saving": NotSaving()}, log=said.append)
    assert all(summary["methods"][m]["n"] == 20 for m in ("saving", "failing", "not_saving"))
    methods = json.loads((tmp_path / "run.json").read_text())["methods"]
    assert methods["saving"]["reload_params"] == {"reference_path": "fitted/saving.ref.json", "n_background": 7,
                                                  "elsewhere": "/etc/hosts"}
    assert (tmp_path / "fitted" / "saving.ref.json").is_file()
    assert "cannot save" in methods["failing"]["save_fitted_error"] and "reload_params" not in methods["failing"]
    assert "reload_params" not in methods["not_saving"]
    assert any("could not be saved" in m for m in said)


# ------------------------------------------------------------------ write failures
def test_write_failure_stops_the_run_with_one_clean_error(tmp_path, monkeypatch):
    original = runner_mod.TrajectoryWriter.write
    calls = {"n": 0}

    def filling(self, *args):
        calls["n"] += 1
        if calls["n"] == 8:
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, *args)

    closed = []
    original_close = runner_mod.RecordWriter.close

    def failing_close(self):
        closed.append(self.method)
        original_close(self)
        raise OSError(errno.ENOSPC, "No space left on device")  # a secondary error: must be suppressed

    monkeypatch.setattr(runner_mod.TrajectoryWriter, "write", filling)
    monkeypatch.setattr(runner_mod.RecordWriter, "close", failing_close)
    with pytest.raises(RunStorageError) as info:
        _run(tmp_path, {"exact": ExactLinearExplainer(), "flaky": FlakyExplainer()})
    err = info.value
    assert isinstance(err, OSError) and err.errno == errno.ENOSPC
    assert str(err) == (f"cannot write to run folder {tmp_path}: No space left on device (at episode 0, step 7); "
                        f"the 7 steps written before are kept")
    assert err.__suppress_context__ or err.__cause__ is not None
    assert sorted(closed) == ["exact", "flaky"]
    assert not (tmp_path / LOCK_NAME).exists()
    monkeypatch.undo()
    summary = summarize_run(tmp_path)
    assert summary["steps"] == 7 and summary["finished"] is False
    assert all(m["n"] + m["errors"] == 7 for m in summary["methods"].values())


FSIZE_SCRIPT = textwrap.dedent("""
    import json, resource, signal, sys
    sys.path.insert(0, {tests!r})
    from toy import ExactLinearExplainer, ToyCartEnv, toy_policy
    from xaiframe.run.runner import RunStorageError, run_explained
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))
    try:
        run_explained(ToyCartEnv(), toy_policy(), {{"exact": ExactLinearExplainer()}}, {out!r}, episodes=100,
                      fit_episodes=0, progress=False, log=lambda m: None)
    except RunStorageError as exc:
        print(json.dumps({{"type": type(exc).__name__, "oserror": isinstance(exc, OSError), "msg": str(exc)}}))
    else:
        print(json.dumps({{"type": None}}))
""")


def test_real_file_size_limit_gives_run_storage_error(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-c", FSIZE_SCRIPT.format(tests=str(ROOT / "tests"), out=str(out))],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["type"] == "RunStorageError" and result["oserror"]
    msg = result["msg"]
    assert msg.startswith(f"cannot write to run folder {out}: File too large (at episode ")
    kept = int(msg.rsplit("; the ", 1)[1].split()[0])
    assert kept > 20
    assert not (out / LOCK_NAME).exists()
    # the rows written before are readable (a cut-off last row is dropped or flagged by the reader)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, traj, records = read_run(out)
    assert len(traj) >= kept
    assert traj[["p", "v", "action.force"]].iloc[:kept].notna().all().all()
    assert np.array_equal(traj["step"].iloc[:kept].to_numpy(), np.arange(kept) % 20)


# ------------------------------------------------------------------ signals and concurrent runs (real processes)
def _start_compare(out, episodes=100):
    return subprocess.Popen([sys.executable, "-m", "xaiframe", "compare", "--explainers", "lmt", "--steps", "200",
                             "--episodes", str(episodes), "--fit-episodes", "0", "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_rows(proc, path, rows=20, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file() and path.read_bytes().count(b"\n") > rows:
            return
        if proc.poll() is not None:
            pytest.fail(f"run ended before it could be interrupted: {proc.communicate()}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail("no records appeared")


def _check_consistent(out):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summary = summarize_run(out)
    assert summary["finished"] is False and summary["steps"] > 0
    lmt = summary["methods"]["lmt"]
    assert summary["steps"] == lmt["n"] + lmt["errors"]
    assert b"\0" not in (out / "trajectory.csv").read_bytes()
    return summary


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGKILL, -9)])
def test_interrupted_compare_keeps_a_consistent_run(tmp_path, sig, code):
    out = tmp_path / "run"
    proc = _start_compare(out)
    _wait_for_rows(proc, out / "records" / "lmt.csv")
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code, stderr
    if sig != signal.SIGKILL:
        assert "Traceback" not in stderr and not (out / LOCK_NAME).exists()
    _check_consistent(out)
    rep = subprocess.run([sys.executable, "-m", "xaiframe", "report", str(out), "--no-animation"],
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    if sig == signal.SIGKILL:  # the killed run's lock is left behind, stale: the next run takes it over
        assert (out / LOCK_NAME).exists()
        said = []
        summary = _run(out, {"exact": ExactLinearExplainer()}, overwrite=True, log=said.append)
        assert summary["steps"] == 20 and any("stale lock" in m for m in said)
        assert not (out / LOCK_NAME).exists()


def test_second_run_into_a_busy_folder_is_refused(tmp_path):
    out = tmp_path / "run"
    first = _start_compare(out)
    try:
        _wait_for_rows(first, out / "records" / "lmt.csv")
        with pytest.raises(RunFolderBusyError, match=f"in use by another xaiframe run \\(pid {first.pid} on"):
            _run(out, {"exact": ExactLinearExplainer()}, overwrite=True)
        second = subprocess.run([sys.executable, "-m", "xaiframe", "compare", "--explainers", "lmt", "--steps", "5",
                                 "--fit-episodes", "0", "--out", str(out), "--no-progress", "--overwrite"],
                                capture_output=True, text=True, timeout=120)
        assert second.returncode != 0 and f"pid {first.pid}" in second.stderr
        assert first.poll() is None  # the first run was not disturbed
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert first.returncode == 130
    summary = _check_consistent(out)
    traj = pd.read_csv(out / "trajectory.csv")
    assert traj["episode"].is_monotonic_increasing and len(traj) == summary["steps"]
    assert not (out / "records" / "exact.csv").exists()


def test_agent_failing_while_collecting_fit_trajectories(tmp_path):
    bb = BlackBox.from_callable(lambda X: X[:, :1] * np.nan, ("p", "v"), ("force",), name="nan_agent")
    with pytest.raises(AgentStepError, match="nan_agent.*fit trajectories.*non-finite"):
        run_explained(ToyCartEnv(), bb, {"exact": ExactLinearExplainer()}, tmp_path, fit_episodes=1, **QUIET)
    assert not (tmp_path / LOCK_NAME).exists()


def test_compare_refuses_a_used_folder_unless_overwrite(tmp_path):
    kw = {"max_steps": 2, "fit_episodes": 0, "out_dir": tmp_path, **QUIET}
    compare("pendulum", ["lmt"], **kw)
    with pytest.raises(RunFolderNotEmptyError):
        compare("pendulum", ["lmt"], **kw)
    summary, run_dir = compare("pendulum", ["lmt"], overwrite=True, **{**kw, "max_steps": 3})
    assert run_dir == tmp_path and summary["steps"] == 3 and summary["methods"]["lmt"]["n"] == 3


def test_environment_returning_nan_state_stops_the_run(tmp_path):
    class NanEnv(ToyCartEnv):
        def step(self, action):
            obs, *rest = super().step(action)
            return (obs * np.nan if self._t == 3 else obs), *rest

    with pytest.raises(AgentStepError, match=r"episode 0, step 3: .*observation contains a non-finite value \(nan\)"):
        run_explained(NanEnv(), toy_policy(), {"exact": ExactLinearExplainer()}, tmp_path, fit_episodes=0, **QUIET)
    summary = summarize_run(tmp_path)
    assert summary["steps"] == 3 and summary["methods"]["exact"]["n"] == 3


def test_run_interrupted_while_fitting_still_reads_back(tmp_path):
    class InterruptFit(ExactLinearExplainer):
        def _fit(self, black_box, data):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, {"exact": ExactLinearExplainer(), "stop": InterruptFit()})
    summary = summarize_run(tmp_path)
    assert summary["steps"] == 0 and set(summary["methods"]) == {"exact"}
    assert summary["methods"]["exact"]["n"] == 0 and summary["methods"]["exact"]["failed"] is False
    assert not (tmp_path / LOCK_NAME).exists()


def test_a_records_file_cut_short_reports_its_missing_steps(tmp_path):
    from xaiframe.run.csv_io import RunFolderWarning

    run = tmp_path / "run"
    _run(run, {"exact": ExactLinearExplainer()}, max_steps=20)
    rec = run / "records" / "exact.csv"
    data = rec.read_bytes()
    rec.write_bytes(data[: len(data) // 2])  # a damaged copy: half the rows are gone, the last one cut
    with pytest.warns(RunFolderWarning, match="have no record"):
        summary = summarize_run(run)
    m = summary["methods"]["exact"]
    assert summary["steps"] == 20 and 0 < m["n"] < 20
    assert m["missing"] == 20 - m["n"] - m["errors"]


def test_duplicated_rows_and_non_finite_trajectory_values_are_refused(tmp_path):
    from xaiframe.run.csv_io import RunFolderError

    run = tmp_path / "run"
    _run(run, {"exact": ExactLinearExplainer()}, max_steps=5)
    rec = run / "records" / "exact.csv"
    good = rec.read_text()
    rec.write_text(good + good.splitlines(keepends=True)[-1])  # the last row appended twice
    with pytest.raises(RunFolderError, match="records/exact.csv: episode 0 step 4 has more than one row"):
        summarize_run(run)
    rec.write_text(good)
    traj = run / "trajectory.csv"
    lines = traj.read_text().splitlines(keepends=True)
    cells = lines[2].split(",")
    cells[4] = "nan"  # the first state feature of step 1
    traj.write_text("".join(lines[:2] + [",".join(cells)] + lines[3:]))
    with pytest.raises(RunFolderError, match="trajectory.csv.*row 2: nan is not a finite number"):
        summarize_run(run)
