"""LiveSession on a toy black box: the arithmetic of latest-wins, records, restarts and argument checks.

No test here asserts a rate or a latency: states are handed over one at a time (``wait``), or explainers are
held at a gate the test opens, so what each worker takes is decided by the test, not by how busy the machine
is. Waits are generous (:data:`PATIENCE_S`) and end as soon as the awaited event comes. The one test that needs
the wall clock (``close`` against its timeout) is marked ``realtime`` and bounds nothing tightly.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import time

import numpy as np
import pandas as pd
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.live import LiveSession, auto_budget
from xaiframe.live.slot import StateSlot
from xaiframe.run.live_stats import live_method_stats, period_error_stats
from xaiframe.run.records import read_run

#: how long any one awaited event may take on a loaded machine (each comes in well under a second idle)
PATIENCE_S = 60.0


class Sleepy(ExactLinearExplainer):
    """Sleeps ``sleep_s`` per explanation; exits its process on a state whose first feature is ``crash_at``."""

    name = "toy_sleepy"

    def __init__(self, n_background: int = 20, random_state: int | None = 0, sleep_s: float = 0.0,
                 crash_at: float | None = None) -> None:
        super().__init__(n_background, random_state)
        self.sleep_s = sleep_s
        self.crash_at = crash_at

    def _explain(self, x):
        if self.crash_at is not None and x[0] == self.crash_at:
            os._exit(7)  # a hard crash: no exception, no cleanup
        time.sleep(self.sleep_s)
        return super()._explain(x)


class Gated(ExactLinearExplainer):
    """Says when it starts an explanation (``entered``) and finishes it only when the test opens the gate once."""

    name = "toy_gated"

    def gate_with(self, ctx) -> "Gated":
        self.entered, self.gate = ctx.Semaphore(0), ctx.Semaphore(0)  # fork: shared with the worker
        return self

    def _explain(self, x):
        self.entered.release()
        if not self.gate.acquire(timeout=PATIENCE_S):
            raise RuntimeError("the test never opened the gate")
        return super()._explain(x)


class FailingFit(ExactLinearExplainer):
    name = "toy_failing_fit"

    def _fit(self, black_box, data):
        raise RuntimeError("cannot fit on purpose")


def _states(n: int) -> np.ndarray:
    return np.column_stack([np.linspace(-0.9, 0.9, n), np.zeros(n)])


def _submit_each(session: LiveSession, states: np.ndarray) -> list[int]:
    """Submit ``states`` one at a time, each handled by every live method before the next (none skipped)."""
    seqs = []
    for k, x in enumerate(states):
        seqs.append(session.submit(x, step=k))
        session.wait(seqs[-1], timeout=PATIENCE_S)
    return seqs


def _wait_for_method(session: LiveSession, method: str, seq: int) -> None:
    """Until ``method`` has explained state ``seq`` (the others may still be busy)."""
    deadline = time.monotonic() + PATIENCE_S
    while time.monotonic() < deadline:
        latest = session.latest(method)
        if latest is not None and latest.seq >= seq:
            return
        time.sleep(0.005)
    raise AssertionError(f"{method} did not explain state {seq} within {PATIENCE_S:g} s")


def test_latest_wins_arithmetic(tmp_path):
    """A worker busy while states arrive takes the newest when it is free, counts the ones it skipped, and never
    works off a backlog; a free worker takes every state."""
    gated = Gated().gate_with(mp.get_context("fork"))
    s = LiveSession(toy_policy(), ToyCartEnv(), {"fast": ExactLinearExplainer(), "slow": gated}, tmp_path / "run",
                    period_s=0.02, hang_timeout_s=None)
    states = _states(8)
    try:
        _wait_for_method(s, "fast", s.submit(states[0], step=0))
        assert gated.entered.acquire(timeout=PATIENCE_S)  # slow is explaining state 0 ...
        for k in range(1, 5):  # ... while 1-4 arrive; fast takes each as it comes
            _wait_for_method(s, "fast", s.submit(states[k], step=k))
        gated.gate.release()  # slow finishes 0, and the newest state is 4: it skips 1-3
        assert gated.entered.acquire(timeout=PATIENCE_S)
        gated.gate.release()
        got = s.wait(4, timeout=PATIENCE_S)
        assert got["slow"] is not None and got["slow"].step == 4 and got["slow"].skipped_before == 3
        assert got["fast"].step == 4 and got["fast"].skipped_before == 0
        for k in range(5, 8):  # one at a time again: slow takes each
            seq = s.submit(states[k], step=k)
            assert gated.entered.acquire(timeout=PATIENCE_S)
            gated.gate.release()
            assert s.wait(seq, timeout=PATIENCE_S)["slow"].skipped_before == 0
    finally:
        for _ in range(3):
            gated.gate.release()
        summary = s.close(timeout=PATIENCE_S)

    _, traj, records = read_run(tmp_path / "run")
    assert len(traj) == 8
    fast, slow = records["fast"], records["slow"]
    assert fast["step"].tolist() == list(range(8)) and (fast["skipped_before"] == 0).all()
    assert slow["step"].tolist() == [0, 4, 5, 6, 7] and slow["skipped_before"].tolist() == [0, 3, 0, 0, 0]
    # latest-wins: every state is either explained or counted as skipped before a later explanation
    assert int(slow["skipped_before"].sum()) + len(slow) == 8
    # staleness = waiting for the worker + explaining: never below the explanation's own time
    assert (slow["staleness_s"] >= slow["latency_s"]).all() and (fast["staleness_s"] >= fast["latency_s"]).all()
    lv = summary["methods"]["slow"]["live"]
    assert lv["coverage"] == pytest.approx(5 / 8) and lv["explained"] == 5 and lv["skipped"] == 3
    assert summary["methods"]["fast"]["live"]["coverage"] == 1.0
    assert "missing" not in summary["methods"]["slow"]  # skipped steps are not lost rows
    assert summary["live"]["submitted"] == 8


def test_live_figures_arithmetic_on_a_fake_clock():
    """coverage, staleness percentiles, deadline misses and skips from records whose times are made up."""
    period = 0.05
    stale = [0.01, 0.02, 0.04, 0.06, 0.20]  # two over one period
    rec = pd.DataFrame({"ok": [1, 1, 1, 1, 1, 0], "staleness_s": stale + [9.0], "skipped_before": [0, 2, 0, 1, 0, 0],
                        "extras": [""] * 6})
    lv = live_method_stats(rec, 10, period, 1)
    assert lv["coverage"] == 0.5  # 5 successful of 10 steps; the error record does not count
    assert lv["explained"] == 6 and lv["skipped"] == 3 and lv["restarts"] == 1
    assert lv["deadline_miss_rate"] == pytest.approx(2 / 5) and lv["deadline_s"] == period
    assert lv["staleness_s"]["n"] == 5 and lv["staleness_s"]["max"] == 0.20  # the error's 9 s is left out
    assert lv["staleness_s"]["p50"] == pytest.approx(np.percentile(stale, 50))
    assert np.isnan(live_method_stats(rec.iloc[:0], 0, period)["coverage"])
    ticks = 0.1 * np.arange(6) + np.array([0, 0, 0.003, 0, 0.02, 0])  # ticks 2 and 4 late
    st = period_error_stats(ticks, 0.1)
    assert st["lateness_s"]["max"] == pytest.approx(0.02) and st["period_error_s"]["max"] == pytest.approx(0.02)
    assert st["ticks"] == 6


def test_records_match_the_explanations_and_results_api(tmp_path):
    seen = []
    s = LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, tmp_path / "run",
                    period_s=0.05, on_result=seen.append)
    for k, x in enumerate(_states(10)):  # one state at a time: this test is about the API, not the clock
        assert s.wait(s.submit(x, step=k), timeout=PATIENCE_S)["exact"] is not None
    latest = s.latest("exact")
    assert latest is not None and latest.ok and latest.age_s >= latest.staleness_s
    with pytest.raises(KeyError, match="not a live method"):
        s.latest("nope")
    s.close()
    items = list(s.results(timeout=0.5))
    assert [r.step for r in items] == [r.step for r in seen] == list(range(10))
    _, _, records = read_run(tmp_path / "run")
    rec = records["exact"]
    ref = ExactLinearExplainer().fit(toy_policy(), __import__("xaiframe").FitData(domain=ToyCartEnv()))
    for r in items:  # the numbers written are the explanation the worker made, and the one handed back
        e = ref.explain(_states(10)[r.step])
        np.testing.assert_allclose(r.explanation.attributions, e.attributions, rtol=0, atol=1e-12)
        row = rec[rec["step"] == r.step].iloc[0]
        assert row["attr.force.p"] == pytest.approx(e.attributions[0, 0], abs=1e-12)
        assert row["worker"] == r.worker and row["worker"] != os.getpid()


def test_crashing_worker_is_restarted_and_its_step_recorded(tmp_path):
    states = _states(30)
    crash_x = states[10, 0]
    s = LiveSession(toy_policy(), ToyCartEnv(), {"crashy": Sleepy(crash_at=crash_x), "ok": Sleepy()},
                    tmp_path / "run", period_s=0.03, log=lambda m: None)
    _submit_each(s, states)  # every state reaches both: step 10 is explained, so it crashes
    summary = s.close(timeout=PATIENCE_S)
    meta, _, records = read_run(tmp_path / "run")
    rec = records["crashy"]
    lost = rec[rec["step"] == 10].iloc[0]
    assert lost["ok"] == 0 and "died (exit code 7)" in lost["error"]
    after = rec[rec["step"] > 10]
    assert (after["ok"] == 1).all() and after["step"].tolist() == list(range(11, 30))  # it came back
    assert meta["live"]["workers"]["crashy"]["restarts"] == 1
    assert meta["live"]["workers"]["crashy"]["restart_reasons"] == {"crash": 1}
    assert len(set(rec["worker"])) == 2  # two processes explained its steps
    assert summary["methods"]["crashy"]["live"]["restarts"] == 1
    assert summary["methods"]["ok"]["live"]["coverage"] == 1.0  # the other method never noticed


def test_worker_that_always_crashes_is_given_up_the_others_go_on(tmp_path):
    class AlwaysCrash(Sleepy):
        def _explain(self, x):
            os._exit(3)

    s = LiveSession(toy_policy(), ToyCartEnv(), {"bad": AlwaysCrash(), "good": Sleepy()}, tmp_path / "run",
                    period_s=0.02, max_restarts=2, log=lambda m: None)
    _submit_each(s, _states(10))
    s.close(timeout=PATIENCE_S)
    meta, _, records = read_run(tmp_path / "run")
    w = meta["live"]["workers"]["bad"]
    assert w["restarts"] == 2 and "given up" in w["failed"]
    assert (records["bad"]["ok"] == 0).all() and records["bad"]["step"].tolist() == [0, 1, 2]  # three crashes
    good = records["good"]  # the other method goes on
    assert good["step"].tolist() == list(range(10)) and (good["ok"] == 1).all()


@pytest.mark.realtime
def test_close_returns_at_its_timeout_and_keeps_what_finished(tmp_path):
    """An explanation that would take an hour is killed by ``close`` at its timeout; the rest is written."""
    s = LiveSession(toy_policy(), ToyCartEnv(), {"stuck": Sleepy(sleep_s=3600.0), "quick": Sleepy()},
                    tmp_path / "run", period_s=0.05, hang_timeout_s=None, log=lambda m: None)
    for k, x in enumerate(_states(5)):
        s.submit(x, step=k)
    t0 = time.monotonic()
    summary = s.close(timeout=0.5)
    # the hour is not waited for: close takes its timeout, about a second of grace to kill, and the summary;
    # this bound is only there to tell "killed" from "waited" on however busy a machine
    assert time.monotonic() - t0 < 120
    _, _, records = read_run(tmp_path / "run")
    stuck = records["stuck"]
    assert len(stuck) == 1 and stuck["ok"].iloc[0] == 0 and "stopped by close()" in stuck["error"].iloc[0]
    quick = records["quick"]  # explained what it could, including the last state submitted before close()
    assert quick["step"].max() == 4 and (quick["ok"] == 1).all()
    assert summary["finished"] is True and summary["live"]["submitted"] == 5
    assert s.close() == summary  # twice is fine
    with pytest.raises(RuntimeError, match="closed"):
        s.submit(_states(1)[0])


def test_failed_fit_is_reported_and_the_rest_goes_live(tmp_path):
    s = LiveSession(toy_policy(), ToyCartEnv(), {"broken": FailingFit(), "exact": ExactLinearExplainer()},
                    tmp_path / "run", period_s=0.05, log=lambda m: None)
    assert s.methods == ["exact"]
    _submit_each(s, _states(3))
    summary = s.close(timeout=PATIENCE_S)
    assert summary["methods"]["broken"]["failed"] and "cannot fit" in summary["methods"]["broken"]["fit_error"]
    assert summary["methods"]["exact"]["n"] == 3
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["methods"]["exact"]["live"]["coverage"] == 1


def test_bad_submissions_are_refused_before_anything_is_published(tmp_path):
    with LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, period_s=0.05) as s:
        with pytest.raises(ValueError, match="non-finite value \\(nan\\) in feature .p."):
            s.submit([np.nan, 0.0])
        with pytest.raises(ValueError, match="shape"):
            s.submit([[0.0, 0.0], [0.1, 0.1]])
        with pytest.raises(ValueError, match="action must be 1 finite"):
            s.submit([0.0, 0.0], action=[1.0, 2.0])
        s.submit([0.0, 0.0], step=5)
        with pytest.raises(ValueError, match="does not come after"):
            s.submit([0.0, 0.0], step=5)
        seq = s.submit([0.1, 0.0], step=6)
        assert seq == 1  # the refused ones took no sequence number
        assert s.wait(seq, timeout=PATIENCE_S)["exact"].step == 6


# what submit refuses besides the state (issue 23): the kind of a value -> TypeError, its range -> ValueError;
# never OverflowError, never a bool taken for a number
_FUTURE = 1e7  # seconds after now: a time.time() value, or a typo
BAD_SUBMIT = [
    ({"t": float("inf")}, ValueError, "finite"),
    ({"t": -float("inf")}, ValueError, "finite"),
    ({"t": 1e300}, ValueError, "after now"),
    ({"t": float("nan")}, ValueError, "finite"),
    ({"t": -1.0}, ValueError, "non-negative"),
    ({"t": "5"}, TypeError, "t must be"),
    ({"t": True}, TypeError, "not a bool"),
    ({"t": np.bool_(False)}, TypeError, "not a bool"),
    ({"t": 1 + 2j}, TypeError, "t must be"),
    ({"step": True}, TypeError, "step must be an integer"),
    ({"step": np.bool_(True)}, TypeError, "step must be an integer"),
    ({"step": 7.0}, TypeError, "step must be an integer"),
    ({"step": "7"}, TypeError, "step must be an integer"),
    ({"step": -1}, ValueError, "step must be from 0"),
    ({"step": 2**70}, ValueError, "step must be from 0"),
    ({"step": np.int64(-3)}, ValueError, "step must be from 0"),
    ({"episode": True}, TypeError, "episode must be an integer"),
    ({"episode": False}, TypeError, "episode must be an integer"),
    ({"episode": 1.5}, TypeError, "episode must be an integer"),
    ({"episode": -2}, ValueError, "episode must be from 0"),
    ({"episode": 10**13}, ValueError, "episode must be from 0"),
    ({"reward": True}, TypeError, "reward must be"),
    ({"reward": "1"}, TypeError, "reward must be"),
    ({"reward": None}, TypeError, "reward must be"),
    ({"action": [True]}, ValueError, "action must be 1 finite"),
    ({"action": ["1.0"]}, ValueError, "action must be 1 finite"),
    ({"action": [10**400]}, ValueError, "action must be 1 finite"),
    ({"action": [np.inf]}, ValueError, "action must be 1 finite"),
    ({"action": [1j]}, ValueError, "action must be 1 finite"),
]


def test_submit_refuses_bad_times_labels_rewards_and_actions_with_the_documented_errors():
    with LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, period_s=0.05,
                     log=lambda m: None) as s:
        for kw, error, message in BAD_SUBMIT:
            with pytest.raises(error, match=message):
                s.submit([0.1, 0.0], **kw)
        with pytest.raises(ValueError, match="after now"):
            s.submit([0.1, 0.0], time.monotonic() + _FUTURE)
        with pytest.raises(ValueError, match="after now"):
            s.submit([0.1, 0.0], time.time())  # another clock
        # the right kinds, NumPy's included, are taken; none of the refused ones took a sequence number
        assert s.submit(np.float32([0.1, 0.0]), np.float64(time.monotonic()), episode=np.int64(0),
                        step=np.int32(2), reward=np.float32(-1.5), action=np.array([0.5], dtype=np.float32)) == 0
        assert s.submit([0.1, 0.0], time.monotonic() - 5.0, episode=1, step=0, reward=float("nan")) == 1
        assert s.submit([0.2, 0.0], int(time.monotonic()), episode=1, step=1) == 2
        got = s.wait(2, timeout=PATIENCE_S)["exact"]
        assert got is not None and (got.episode, got.step) == (1, 1)


def test_session_arguments_are_checked():
    with pytest.raises(ValueError, match="period_s"):
        LiveSession(toy_policy(), ToyCartEnv(), {"e": ExactLinearExplainer()}, period_s=0)
    with pytest.raises(ValueError, match="non-empty"):
        LiveSession(toy_policy(), ToyCartEnv(), {})
    with pytest.raises(ValueError, match="threads_per_worker"):
        LiveSession(toy_policy(), ToyCartEnv(), {"e": ExactLinearExplainer()}, threads_per_worker=0)


def test_slot_is_consistent_and_latest_wins():
    slot = StateSlot(2, 1)
    assert slot.take(-1) is None
    slot.publish(0, 10, 20, 0, 0, np.array([1.0, 2.0]), np.array([3.0]))
    slot.publish(1, 11, 21, 0, 1, np.array([4.0, 5.0]), np.array([6.0]))
    item = slot.take(-1)
    assert item.seq == 1 and item.step == 1 and list(item.state) == [4.0, 5.0] and list(item.action) == [6.0]
    assert slot.take(1) is None  # nothing newer


def test_auto_budget_and_period_error():
    assert auto_budget(0.1, 4, 2) == pytest.approx(0.04)  # 2 workers per core share 80 % of a period
    assert auto_budget(0.05, 2, 2) == pytest.approx(0.04)
    ticks = np.array([0.0, 0.1, 0.2, 0.31, 0.4])
    st = period_error_stats(ticks, 0.1)
    assert st["period_error_s"]["max"] == pytest.approx(0.01)
    assert st["lateness_s"]["max"] == pytest.approx(0.01)


class WhereAmI(ExactLinearExplainer):
    """Reports the CPUs its process may run on (in ``extras``)."""

    name = "toy_where"

    def _explain(self, x):
        e = super()._explain(x)
        e.extras["cpus"] = sorted(os.sched_getaffinity(0))
        return e


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs CPU affinity and two CPUs")
def test_pinned_workers_and_collector_stay_on_their_cpus(tmp_path):
    """``cpus`` pins every worker and the collector thread there; ``auto`` budgets count those CPUs only."""
    import threading

    cpus = sorted(os.sched_getaffinity(0))[1:]
    s = LiveSession(toy_policy(), ToyCartEnv(), {"a": WhereAmI(), "b": WhereAmI()}, tmp_path / "run", period_s=0.05,
                    cpus=tuple(cpus))
    try:
        got = s.wait(s.submit(_states(1)[0]), timeout=PATIENCE_S)
        assert all(r is not None for r in got.values())
        # worker i on cpus[i % len(cpus)] alone
        assert [r.explanation.extras["cpus"] for r in got.values()] == [[cpus[0]], [cpus[1 % len(cpus)]]]
        collector = next(t for t in threading.enumerate() if t.name == "xaiframe-live-collector")
        assert sorted(os.sched_getaffinity(collector.native_id)) == cpus
        assert s.auto_budget_s == auto_budget(0.05, 2, len(cpus))
    finally:
        s.close(timeout=PATIENCE_S)
