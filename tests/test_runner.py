import json

import numpy as np
import pandas as pd
import pytest
from toy import BrokenFitExplainer, ExactLinearExplainer, FlakyExplainer

from xaiframe.run.csv_io import RunFolderError
from xaiframe.run.records import read_run
from xaiframe.run.runner import run_explained
from xaiframe.run.summarize import summarize_run
from xaiframe.run.summary import action_change, smoothness

SUMMARY_KEYS = {"env", "agent", "episodes", "steps", "control_period_s", "methods"}
METHOD_KEYS = {"kind", "n", "errors", "latency_s", "deadline_miss_rate", "smoothness"}


def test_short_run_writes_records_and_summary(tmp_path, toy_env, toy_bb):
    summary = run_explained(toy_env, toy_bb, {"exact": ExactLinearExplainer()}, tmp_path, episodes=2, seed=3,
                            fit_episodes=1, progress=False, log=lambda m: None)
    assert SUMMARY_KEYS <= set(summary)
    assert summary["episodes"] == 2 and summary["steps"] == 40
    m = summary["methods"]["exact"]
    assert METHOD_KEYS <= set(m)
    assert set(m["latency_s"]) == {"mean", "p50", "p95", "p99", "max"}
    assert m["n"] == 40 and m["errors"] == 0
    assert 0 < m["latency_s"]["p50"] <= m["latency_s"]["p95"] <= m["latency_s"]["max"]
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 40

    meta, traj, records = read_run(tmp_path)
    rec = records["exact"]
    assert meta["finished"] and len(rec) == 40
    assert (rec["wall_end_ns"] >= rec["wall_start_ns"]).all()
    assert np.all(np.diff(rec["wall_start_ns"].to_numpy()) > 0)
    # the recorded action is the black box's action at the recorded state, and the states are the trajectory's
    states = rec[["state.p", "state.v"]].to_numpy()
    assert np.allclose(rec["action.force"], toy_bb(states)[:, 0])
    assert np.allclose(states, traj[["p", "v"]].to_numpy())
    # attributions on disk equal a fresh explanation of the same state
    e = ExactLinearExplainer().fit(toy_bb, __import__("xaiframe").FitData(domain=toy_env))
    assert np.allclose(rec[["attr.force.p", "attr.force.v"]].iloc[5], e.explain(states[5]).attributions[0])
    assert np.allclose(rec["sim_time_s"].iloc[:20], np.arange(20) * 0.1)
    # the agent's own action change per step, within episodes, in fractions of the action range
    a = traj["action.force"].to_numpy()
    same = traj["episode"].to_numpy()[1:] == traj["episode"].to_numpy()[:-1]
    span = meta["action_high"][0] - meta["action_low"][0]
    assert summary["action_change"]["per_action"]["force"] == pytest.approx(np.abs(np.diff(a))[same].mean() / span)


def test_failing_explainer_is_recorded_and_run_goes_on(tmp_path, toy_env, toy_bb):
    explainers = {"flaky": FlakyExplainer(), "broken": BrokenFitExplainer(), "exact": ExactLinearExplainer()}
    summary = run_explained(toy_env, toy_bb, explainers, tmp_path, episodes=1, fit_episodes=0,
                            progress=False, log=lambda m: None)
    flaky = summary["methods"]["flaky"]
    assert flaky["errors"] == 6 and flaky["n"] == 14  # every third of 20 steps raised
    assert "cannot fit on purpose" in summary["methods"]["broken"]["fit_error"]
    assert summary["methods"]["exact"]["n"] == 20
    rec = pd.read_csv(tmp_path / "records" / "flaky.csv", keep_default_na=False)
    assert rec.loc[rec["ok"] == 0, "error"].str.contains("failed on purpose").all()


def test_interrupted_run_keeps_finished_steps(tmp_path, toy_env, toy_bb):
    class Interrupting(ExactLinearExplainer):
        name = "interrupting"

        def _fit(self, bb, data):
            super()._fit(bb, data)
            self.count_ = 0

        def _explain(self, x):
            self.count_ += 1
            if self.count_ == 8:
                raise KeyboardInterrupt
            return super()._explain(x)

    with pytest.raises(KeyboardInterrupt):
        run_explained(toy_env, toy_bb, {"exact": ExactLinearExplainer(), "interrupting": Interrupting()}, tmp_path,
                      fit_episodes=0, progress=False, log=lambda m: None)
    summary = summarize_run(tmp_path)
    assert summary["finished"] is False
    # step 7 was in progress: "exact" had explained it, but it has no trajectory row, so it is not counted
    assert summary["steps"] == 7
    assert summary["methods"]["exact"]["n"] == 7 and summary["methods"]["interrupting"]["n"] == 7
    assert len(read_run(tmp_path)[2]["exact"]) == 8  # the record itself is kept on disk
    assert not (tmp_path / ".lock").exists()  # the lock is released on KeyboardInterrupt too


def test_run_folder_errors_are_clear(tmp_path):
    with pytest.raises(RunFolderError, match="run.json is missing"):
        read_run(tmp_path)
    (tmp_path / "run.json").write_text('{"format": "xaiframe-run", "format_version": 99}')
    with pytest.raises(RunFolderError, match="format version 99"):
        read_run(tmp_path)
    (tmp_path / "run.json").write_text('{"format": "xaiframe-run", "format_ver')
    with pytest.raises(RunFolderError, match="corrupt"):
        read_run(tmp_path)


def test_action_change_definition():
    ep = np.array([0, 0, 0, 1, 1])
    a = np.array([[0.0, 10.0], [1.0, 10.0], [0.0, 30.0], [5.0, 0.0], [5.0, 0.0]])
    ac = action_change(ep, a, np.array([-1.0, 0.0]), np.array([1.0, 100.0]))
    # steps 0->1, 1->2 and 3->4 (2->3 crosses an episode): |da| / range = (0.5, 0), (0.5, 0.2), (0, 0)
    np.testing.assert_allclose(ac["per_action"], [1.0 / 3, 0.2 / 3])
    assert ac["mean_abs_change"] == pytest.approx(0.5 * (1.0 / 3 + 0.2 / 3))
    assert np.isnan(action_change(np.array([0]), a[:1], np.zeros(2), np.ones(2))["mean_abs_change"])


def test_smoothness_definitions():
    ep = np.zeros(3)
    states = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    # constant explanations: zero change
    attr = np.tile(np.array([[[1.0, -1.0]]]), (3, 1, 1))
    assert smoothness(ep, states, attr) == {"mean_abs_change": 0.0, "lipschitz_median": 0.0}
    # scale does not matter (L1-normalised); a full sign flip is an L1 change of 2
    attr = np.array([[[1.0, 1.0]], [[10.0, 10.0]], [[-3.0, -3.0]]])
    s = smoothness(ep, states, attr)
    assert s["mean_abs_change"] == pytest.approx(1.0)  # (0 + 2) / 2
    assert s["lipschitz_median"] == pytest.approx(np.sqrt(2) / 2)  # median of 0 and sqrt(2)/1
    # steps across episodes are not compared
    assert np.isnan(smoothness(np.array([0, 1]), states[:2], attr[:2])["mean_abs_change"])


def test_comparison_is_reproducible_from_its_seed(tmp_path):
    """compare() seeds every explainer that takes random_state from the run's seed."""
    from xaiframe.run.runner import compare

    runs = []
    for i, seed in enumerate((7, 7, 8)):
        _, run_dir = compare("pendulum", ["lime"], params={"lime": {"num_samples": 300}}, max_steps=3, seed=seed,
                             out_dir=tmp_path / str(i), fit_episodes=1, progress=False, log=lambda m: None)
        rec = read_run(run_dir)[2]["lime"]
        runs.append(rec[[c for c in rec.columns if c.startswith("attr.")]].to_numpy())
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_extra_meta_goes_into_run_json_and_may_not_overwrite_its_fields(tmp_path):
    from toy import ToyCartEnv, toy_policy

    with pytest.raises(ValueError, match="extra_meta key 'env' is not allowed"):
        run_explained(ToyCartEnv(), toy_policy(), {"e": ExactLinearExplainer()}, tmp_path / "bad",
                      extra_meta={"env": "other"}, progress=False, log=lambda m: None)
    assert not (tmp_path / "bad").exists()  # refused before any work
    run_explained(ToyCartEnv(horizon=3), toy_policy(), {"e": ExactLinearExplainer()}, tmp_path / "ok",
                  extra_meta={"own_agent": {"gym_id": "X-v0", "bounds": (1, 2)}}, fit_episodes=0, progress=False,
                  log=lambda m: None, metrics="none")
    meta = json.loads((tmp_path / "ok" / "run.json").read_text())
    assert meta["own_agent"] == {"gym_id": "X-v0", "bounds": [1, 2]}


def test_smoothness_compares_only_consecutive_steps():
    """A gap (a failed step, or a live run's skipped steps) is not one big change between its neighbours."""
    ep = np.zeros(4)
    attr = np.array([[[1.0, 0.0]], [[1.0, 0.0]], [[0.0, 1.0]], [[0.0, 1.0]]])
    assert smoothness(ep, np.zeros((4, 1)), attr)["mean_abs_change"] == pytest.approx(2 / 3)
    assert smoothness(ep, np.zeros((4, 1)), attr, np.array([0, 1, 5, 6]))["mean_abs_change"] == 0.0
