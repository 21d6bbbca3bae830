"""LiveSession on a toy black box with explainers that sleep known times: the arithmetic of latest-wins."""
from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.live import LiveSession, auto_budget
from xaiframe.live.slot import StateSlot
from xaiframe.run.live_stats import period_error_stats
from xaiframe.run.records import read_run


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


class FailingFit(ExactLinearExplainer):
    name = "toy_failing_fit"

    def _fit(self, black_box, data):
        raise RuntimeError("cannot fit on purpose")


def _states(n: int) -> np.ndarray:
    return np.column_stack([np.linspace(-0.9, 0.9, n), np.zeros(n)])


def _drive(session: LiveSession, states: np.ndarray, period: float) -> list[int]:
    """Submit ``states`` on a wall clock of ``period`` seconds, like a control loop."""
    t0 = time.monotonic()
    seqs = []
    for k, x in enumerate(states):
        delay = t0 + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        seqs.append(session.submit(x, step=k))
    return seqs


def test_latest_wins_arithmetic(tmp_path):
    """A fast explainer explains every state; one 3 periods slow takes every ~3rd, skips the rest, never queues."""
    period, slow = 0.02, 0.06
    n = 60
    s = LiveSession(toy_policy(), ToyCartEnv(), {"fast": Sleepy(), "slow": Sleepy(sleep_s=slow)}, tmp_path / "run",
                    period_s=period)
    seqs = _drive(s, _states(n), period)
    got = s.wait(seqs[-1], timeout=5)
    assert got["fast"] is not None and got["fast"].step == n - 1
    summary = s.close(timeout=5)

    _, traj, records = read_run(tmp_path / "run")
    assert len(traj) == n
    fast, slow_rec = records["fast"], records["slow"]
    # the fast one keeps up (on a loaded machine a state or two may be taken over by a newer one, never queued)
    assert len(fast) >= n - 3 and int(fast["skipped_before"].sum()) + len(fast) == n
    # latest-wins: every state is either explained or counted as skipped before a later explanation
    last = int(slow_rec["step"].max())
    assert int(slow_rec["skipped_before"].sum()) + len(slow_rec) == last + 1
    # a worker busy for 3 periods finds at most ~3 new states when it is free; it never works off a backlog
    assert slow_rec["skipped_before"].iloc[1:].max() <= 4
    assert 0.2 <= len(slow_rec) / n <= 0.45
    # staleness = wait for the worker (at most one explanation) + the explanation itself
    stale = slow_rec["staleness_s"].to_numpy()
    assert (stale >= slow * 0.95).all()
    assert np.median(stale) <= slow + period + 0.02
    assert (slow_rec["staleness_s"] >= slow_rec["latency_s"]).all()
    lv = summary["methods"]["slow"]["live"]
    assert lv["coverage"] == pytest.approx(len(slow_rec) / n)
    assert lv["deadline_miss_rate"] == 1.0  # every explanation takes 3 periods
    assert summary["methods"]["fast"]["live"]["coverage"] >= (n - 3) / n
    assert summary["methods"]["fast"]["live"]["staleness_s"]["p50"] < period
    assert "missing" not in summary["methods"]["slow"]  # skipped steps are not lost rows
    assert summary["live"]["submitted"] == n


def test_records_match_the_explanations_and_results_api(tmp_path):
    seen = []
    s = LiveSession(toy_policy(), ToyCartEnv(), {"exact": ExactLinearExplainer()}, tmp_path / "run",
                    period_s=0.05, on_result=seen.append)
    for k, x in enumerate(_states(10)):  # one state at a time: this test is about the API, not the clock
        assert s.wait(s.submit(x, step=k), timeout=10)["exact"] is not None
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
                    tmp_path / "run", period_s=0.03)
    _drive(s, states, 0.03)
    time.sleep(0.3)
    summary = s.close(timeout=5)
    meta, _, records = read_run(tmp_path / "run")
    rec = records["crashy"]
    lost = rec[rec["step"] == 10].iloc[0]
    assert lost["ok"] == 0 and "died (exit code 7)" in lost["error"]
    after = rec[rec["step"] > 12]
    assert (after["ok"] == 1).all() and len(after) >= 5 and after["step"].max() == 29  # it came back
    assert meta["live"]["workers"]["crashy"]["restarts"] == 1
    assert len(set(rec["worker"])) == 2  # two processes explained its steps
    assert summary["methods"]["crashy"]["live"]["restarts"] == 1
    assert summary["methods"]["ok"]["live"]["coverage"] >= 0.9  # the other method never noticed


def test_worker_that_always_crashes_is_given_up_the_others_go_on(tmp_path):
    class AlwaysCrash(Sleepy):
        def _explain(self, x):
            os._exit(3)

    s = LiveSession(toy_policy(), ToyCartEnv(), {"bad": AlwaysCrash(), "good": Sleepy()}, tmp_path / "run",
                    period_s=0.02, max_restarts=2)
    _drive(s, _states(40), 0.02)
    time.sleep(0.2)
    s.close(timeout=5)
    meta, _, records = read_run(tmp_path / "run")
    w = meta["live"]["workers"]["bad"]
    assert w["restarts"] == 2 and "given up" in w["failed"]
    assert (records["bad"]["ok"] == 0).all() and len(records["bad"]) == 3
    good = records["good"]  # the other method goes on (on a loaded machine it may skip a state or two)
    assert len(good) >= 30 and good["step"].max() == 39 and (good["ok"] == 1).all()


def test_close_under_load_returns_within_its_timeout_and_keeps_what_finished(tmp_path):
    s = LiveSession(toy_policy(), ToyCartEnv(), {"stuck": Sleepy(sleep_s=30.0), "quick": Sleepy()},
                    tmp_path / "run", period_s=0.05)
    _drive(s, _states(5), 0.02)
    time.sleep(0.2)
    t0 = time.monotonic()
    summary = s.close(timeout=0.5)
    assert time.monotonic() - t0 < 2.5
    _, _, records = read_run(tmp_path / "run")
    stuck = records["stuck"]
    assert len(stuck) == 1 and stuck["ok"].iloc[0] == 0 and "stopped by close()" in stuck["error"].iloc[0]
    quick = records["quick"]  # explained what it could, including the last state submitted before close()
    assert quick["step"].max() == 4 and (quick["ok"] == 1).all()
    assert summary["finished"] is True
    assert s.close() == summary  # twice is fine
    with pytest.raises(RuntimeError, match="closed"):
        s.submit(_states(1)[0])


def test_failed_fit_is_reported_and_the_rest_goes_live(tmp_path):
    s = LiveSession(toy_policy(), ToyCartEnv(), {"broken": FailingFit(), "exact": ExactLinearExplainer()},
                    tmp_path / "run", period_s=0.05, log=lambda m: None)
    assert s.methods == ["exact"]
    for k, x in enumerate(_states(3)):
        s.wait(s.submit(x, step=k), timeout=10)
    summary = s.close()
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
        assert s.wait(seq, timeout=5)["exact"].step == 6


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
        got = s.wait(s.submit(_states(1)[0]), timeout=10)
        assert all(r is not None for r in got.values())
        # worker i on cpus[i % len(cpus)] alone
        assert [r.explanation.extras["cpus"] for r in got.values()] == [[cpus[0]], [cpus[1 % len(cpus)]]]
        collector = next(t for t in threading.enumerate() if t.name == "xaiframe-live-collector")
        assert sorted(os.sched_getaffinity(collector.native_id)) == cpus
        assert s.auto_budget_s == auto_budget(0.05, 2, len(cpus))
    finally:
        s.close(timeout=5)
