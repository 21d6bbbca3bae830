"""Live workers kept in bounds: they die with the process that holds the session, an explanation that hangs is
killed and its worker restarted, a worker that grows past its memory limit is restarted between explanations.

Every test here waits on events (a state handled, a process gone), with generous timeouts that end at once
when the event comes: none measures how fast anything is.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.live import LiveSession
from xaiframe.live.watchdog import DEFAULT_RSS_FLOOR_MB, HANG_BUDGETS, HANG_MIN_S, HANG_UNBUDGETED_S, \
    auto_rss_limit_mb, hang_timeout_for, is_overdue, process_rss_mb
from xaiframe.run.live_stats import live_method_stats
from xaiframe.run.records import read_run

pytestmark = pytest.mark.skipif(not hasattr(os, "fork") or not Path("/proc/self/stat").exists(),
                                reason="live mode forks its workers; the checks read /proc (Linux)")

#: how long any one event may take on a loaded machine before the test gives up (they come in well under 1 s idle)
PATIENCE_S = 60.0


class Hangs(ExactLinearExplainer):
    """Never returns from the state whose first feature is ``hang_at``: sleeps, or spins in Python."""

    name = "toy_hangs"

    def __init__(self, n_background: int = 20, random_state: int | None = 0, hang_at: float = 0.5,
                 how: str = "sleep") -> None:
        super().__init__(n_background, random_state)
        self.hang_at, self.how = hang_at, how

    def _explain(self, x):
        if x[0] == self.hang_at:
            if self.how == "sleep":
                time.sleep(3600)
            while True:  # a busy loop: holds its core and the GIL between bytecodes
                pass
        return super()._explain(x)


class Leaky(ExactLinearExplainer):
    """Keeps ``leak_mb`` of written (resident) memory more on every explanation."""

    name = "toy_leaky"

    def __init__(self, n_background: int = 20, random_state: int | None = 0, leak_mb: int = 50) -> None:
        super().__init__(n_background, random_state)
        self.leak_mb = leak_mb
        self.kept: list = []

    def _explain(self, x):
        self.kept.append(np.ones(self.leak_mb * 2**20 // 8))  # ones: every page written, so resident
        return super()._explain(x)


def _states(n: int) -> np.ndarray:
    return np.column_stack([np.round(np.linspace(-0.9, 0.9, n), 6), np.zeros(n)])


def _submit_each(session: LiveSession, states: np.ndarray) -> None:
    """One state at a time, each handled by every method before the next: no state is skipped."""
    for k, x in enumerate(states):
        got = session.wait(session.submit(x, step=k), timeout=PATIENCE_S)
        assert all(w is not None for w in got.values()), (k, got)


# ------------------------------------------------------------------ the parent dies: so do its workers
_PARENT = """
import json, os, sys, time
sys.path.insert(0, {tests!r})
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy
from xaiframe.live import LiveSession

class Busy(ExactLinearExplainer):
    def _explain(self, x):
        open({entered!r}, "w").close()
        while True:
            pass

s = LiveSession(toy_policy(), ToyCartEnv(), {{"busy": Busy(), "idle": ExactLinearExplainer()}}, period_s=0.05,
                log=lambda m: None)
s.submit([0.1, 0.0])
while not os.path.exists({entered!r}):
    time.sleep(0.01)
print("ready", flush=True)
time.sleep(3600)
"""


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper that may never come is as good as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def test_workers_exit_when_the_sessions_process_is_killed(tmp_path):
    entered = tmp_path / "entered"
    code = _PARENT.format(tests=str(Path(__file__).parent), entered=str(entered))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers: list[int] = []
    try:
        line = proc.stdout.readline()  # fitting, forking and the busy worker entering its explanation
        assert line.strip() == "ready", proc.stderr.read() if proc.poll() is not None else line
        workers = _children(proc.pid)
        assert len(workers) >= 2, workers  # one per explainer
        assert all(_alive(p) for p in workers)
        os.kill(proc.pid, signal.SIGKILL)  # no close(), no atexit, no finalizer
        proc.wait(PATIENCE_S)
        deadline = time.monotonic() + PATIENCE_S
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.05)
        assert not [p for p in workers if _alive(p)], "workers outlived the process holding their session"
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in workers:  # what the feature under test did not do: do not leave it spinning
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass


# ------------------------------------------------------------------ a hung explanation
@pytest.mark.parametrize("how", ["sleep", "spin"])
def test_hung_explanation_is_killed_recorded_and_its_worker_restarted(tmp_path, how):
    states = _states(12)
    hang_at = float(states[4, 0])
    s = LiveSession(toy_policy(), ToyCartEnv(), {"hangs": Hangs(hang_at=hang_at, how=how), "ok": ExactLinearExplainer()},
                    tmp_path / "run", period_s=0.05, hang_timeout_s=0.5, log=lambda m: None)
    try:
        _submit_each(s, states)  # the hung step is handled too: by the watchdog's error record
        assert s.restarts == {"hangs": 1, "ok": 0}
    finally:
        summary = s.close(timeout=PATIENCE_S)
    meta, _, records = read_run(tmp_path / "run")
    rec = records["hangs"].set_index("step")
    lost = rec.loc[4]
    assert lost["ok"] == 0 and "hang_timeout_s" in lost["error"] and "restarted" in lost["error"]
    assert (rec.loc[[k for k in range(12) if k != 4], "ok"] == 1).all()  # before, and again after the restart
    assert rec.loc[5, "worker"] != rec.loc[3, "worker"]  # a new process
    w = meta["live"]["workers"]["hangs"]
    assert w["restarts"] == 1 and w["restart_reasons"] == {"hang": 1}
    assert w["hang_timeout_s"] == 0.5 and "hang_timeout_s" in w["crashes"][0]
    assert meta["live"]["workers"]["ok"]["restarts"] == 0
    lv = summary["methods"]["hangs"]["live"]
    assert lv["restarts"] == 1 and lv["restart_reasons"] == {"hang": 1}  # the summary says why
    assert summary["methods"]["hangs"]["errors"] == 1 and "hang_timeout_s" in summary["methods"]["hangs"]["first_error"]
    assert summary["methods"]["ok"]["live"]["coverage"] == 1.0  # the other method never noticed
    # so do the live table and the live page (its status item lists the restarted worker with the run's problems)
    from xaiframe.run.tables import format_live_table
    from xaiframe.server.feed import RunFeed, worker_restart_lines

    assert "hangs: its worker was restarted 1 time(s) (hang 1)" in format_live_table(summary)
    assert worker_restart_lines(meta) == [("hangs", "hangs: its worker was restarted 1 time(s) (hang 1)")]
    import json

    feed = RunFeed(tmp_path / "run")
    feed.poll()
    status = [json.loads(t) for t in feed.current() if '"type":"status"' in t]
    assert status and "hangs: its worker was restarted 1 time(s) (hang 1)" in status[-1]["problems"]


def test_a_hang_past_max_restarts_gives_the_method_up(tmp_path):
    class AlwaysHangs(Hangs):
        def _explain(self, x):
            time.sleep(3600)

    s = LiveSession(toy_policy(), ToyCartEnv(), {"stuck": AlwaysHangs(), "ok": ExactLinearExplainer()},
                    tmp_path / "run", period_s=0.05, hang_timeout_s=0.3, max_restarts=1, log=lambda m: None)
    try:
        _submit_each(s, _states(2))  # two hangs: one restart, then given up
        got = s.wait(s.submit(_states(3)[2], step=2), timeout=PATIENCE_S)
        assert got["stuck"] is None and got["ok"] is not None
    finally:
        s.close(timeout=PATIENCE_S)
    meta, _, records = read_run(tmp_path / "run")
    w = meta["live"]["workers"]["stuck"]
    assert w["restarts"] == 1 and w["restart_reasons"] == {"hang": 1} and "given up" in w["failed"]
    assert len(records["stuck"]) == 2 and (records["stuck"]["ok"] == 0).all()


# ------------------------------------------------------------------ a leaking explainer
def test_worker_over_its_memory_limit_is_restarted_between_explanations(tmp_path):
    # a forked worker starts below this process's RSS, by how much depends on what this process has loaded:
    # a first session without a limit says where a worker starts; 3 leaks of 50 MB take one over start + 120 MB
    probe = LiveSession(toy_policy(), ToyCartEnv(), {"leaky": Leaky(leak_mb=50)}, tmp_path / "probe", period_s=0.05,
                        max_worker_rss_mb=None, log=lambda m: None)
    start = probe.meta["live"]["workers"]["leaky"]["start_rss_mb"]
    probe.close(timeout=PATIENCE_S)
    assert 0 < start <= process_rss_mb(os.getpid())
    limit = start + 120.0
    s = LiveSession(toy_policy(), ToyCartEnv(), {"leaky": Leaky(leak_mb=50), "ok": ExactLinearExplainer()},
                    tmp_path / "run", period_s=0.05, max_worker_rss_mb=limit, log=lambda m: None)
    try:
        _submit_each(s, _states(12))
    finally:
        summary = s.close(timeout=PATIENCE_S)
    meta, _, records = read_run(tmp_path / "run")
    w = meta["live"]["workers"]["leaky"]
    assert w["restarts"] >= 1 and w["restart_reasons"] == {"memory": w["restarts"]}
    assert w["max_worker_rss_mb"] == pytest.approx(limit) and "failed" not in w
    assert all("MB" in c and "max_worker_rss_mb" in c for c in w["memory_restarts"])
    rec = records["leaky"]
    assert (rec["ok"] == 1).all() and len(rec) == 12  # no step lost: it is restarted after sending its record
    assert rec["worker"].nunique() == w["restarts"] + 1
    # no worker explained much more than the limit allows: 3 leaks (150 MB) take it over, 4 for a worker that
    # started a little lower
    assert rec.groupby("worker").size().max() <= 4 and w["restarts"] >= 2
    assert summary["methods"]["leaky"]["live"]["restarts"] == w["restarts"]
    assert meta["live"]["workers"]["ok"]["restarts"] == 0


def test_no_memory_limit_and_no_restart_without_a_leak(tmp_path):
    s = LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, tmp_path / "run", period_s=0.05,
                    max_worker_rss_mb=None, log=lambda m: None)
    try:
        _submit_each(s, _states(5))
    finally:
        s.close(timeout=PATIENCE_S)
    w = json.loads((tmp_path / "run" / "run.json").read_text())["live"]["workers"]["exact"]
    assert w["restarts"] == 0 and w["max_worker_rss_mb"] is None and w["restart_reasons"] == {}


def test_default_memory_limit_is_recorded(tmp_path):
    s = LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, tmp_path / "run", period_s=0.05,
                    log=lambda m: None)
    try:
        _submit_each(s, _states(2))
    finally:
        s.close(timeout=PATIENCE_S)
    w = json.loads((tmp_path / "run" / "run.json").read_text())["live"]["workers"]["exact"]
    assert w["max_worker_rss_mb"] >= DEFAULT_RSS_FLOOR_MB and w["start_rss_mb"] > 0
    assert w["max_worker_rss_mb"] == pytest.approx(auto_rss_limit_mb(w["start_rss_mb"]))
    assert w["hang_timeout_s"] == HANG_UNBUDGETED_S  # no time budget, a short period


# ------------------------------------------------------------------ the rules, on numbers (no clock)
def test_hang_timeout_defaults():
    assert hang_timeout_for("auto", budget_s=None, period_s=0.05) == HANG_UNBUDGETED_S
    assert hang_timeout_for("auto", budget_s=None, period_s=2.0) == 20 * 2.0  # a slow loop: 20 periods
    assert hang_timeout_for("auto", budget_s=0.04, period_s=0.1) == HANG_MIN_S  # 20 x 40 ms is below the floor
    assert hang_timeout_for("auto", budget_s=1.0, period_s=0.1) == HANG_BUDGETS * 1.0
    assert hang_timeout_for(0.25, budget_s=1.0, period_s=0.1) == 0.25  # given: as given
    assert hang_timeout_for(None, budget_s=1.0, period_s=0.1) is None  # no watchdog
    assert auto_rss_limit_mb(100.0) == DEFAULT_RSS_FLOOR_MB and auto_rss_limit_mb(900.0) == 1800.0


def test_overdue_arithmetic_on_a_fake_clock():
    s = 1_000_000_000  # ns
    assert not is_overdue(-1, 0, 100 * s, 1.0)  # idle
    assert not is_overdue(7, 10 * s, 10 * s + s, 1.0)  # exactly at the timeout: not yet
    assert is_overdue(7, 10 * s, 10 * s + s + 1, 1.0)
    assert not is_overdue(7, 10 * s, 99 * s, None)  # no watchdog


def test_session_options_are_checked():
    for kw, msg in (({"hang_timeout_s": 0}, "hang_timeout_s"), ({"hang_timeout_s": float("nan")}, "hang_timeout_s"),
                    ({"hang_timeout_s": True}, "hang_timeout_s"), ({"max_worker_rss_mb": -5}, "max_worker_rss_mb"),
                    ({"max_worker_rss_mb": "lots"}, "max_worker_rss_mb")):
        with pytest.raises((ValueError, TypeError), match=msg):
            LiveSession(toy_policy(), ToyCartEnv(), {"e": ExactLinearExplainer()}, period_s=0.05, **kw)


def test_live_stats_reports_restart_reasons_from_the_workers_entry():
    import pandas as pd

    rec = pd.DataFrame({"ok": [1, 0, 1], "staleness_s": [0.01, 0.5, 0.02], "skipped_before": [0, 0, 1],
                        "extras": ["", "", ""]})
    worker = {"restarts": 3, "restart_reasons": {"hang": 1, "memory": 2}, "crashes": ["pid 5: ..."]}
    lv = live_method_stats(rec, 4, 0.05, worker)
    assert lv["restarts"] == 3 and lv["restart_reasons"] == {"hang": 1, "memory": 2}
    assert lv["coverage"] == 0.5  # 2 successful of 4 steps
    assert live_method_stats(rec, 4, 0.05, 2)["restarts"] == 2  # a bare count, as before
    failed = live_method_stats(rec, 4, 0.05, {"restarts": 5, "failed": "given up"})
    assert failed["failed"] == "given up"


def test_script_of_the_parent_test_is_valid_python():
    compile(textwrap.dedent(_PARENT.format(tests="t", entered="e")), "parent", "exec")
