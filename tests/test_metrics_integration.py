"""Faithfulness metrics through the runner: metrics.csv, summary.json, the CLI table and the report.

Toy runs (tests/toy.py) plus one linear three-feature system whose exact attributions are known, so
the runner's numbers can be checked against what they must be; one short real pendulum comparison
through the command line.
"""
from __future__ import annotations

import json
import math
import sys
import time
import warnings

import numpy as np
import pandas as pd
import pytest
from gymnasium import spaces
from toy import ExactLinearExplainer, FlakyExplainer, ToyCartEnv, toy_policy

from xaiframe import AttributionExplanation, BlackBox, CounterfactualExplanation, ExplainerTags, XaiEnv
from xaiframe.run.faithfulness import FaithfulnessConfig, action_smoothness, draw_perturbations, step_seed
from xaiframe.run.csv_io import TruncatedRowWarning
from xaiframe.run.records import read_metrics
from xaiframe.run.runner import compare, run_explained
from xaiframe.run.summarize import summarize_run

QUIET = {"progress": False, "log": lambda m: None}
FAST = ("correlation", "infidelity", "infidelity_scaled", "deletion_auc")


def _run(out, explainers, env=None, bb=None, **kw):
    kw = {"episodes": 1, "fit_episodes": 0, **QUIET, **kw}
    return run_explained(env or ToyCartEnv(), bb or toy_policy(), explainers, out, **kw)


def _metrics(out):
    return pd.read_csv(out / "metrics.csv", keep_default_na=False, na_values=["nan"])


def _same(a, b):
    """Equal numbers, NaN equal to NaN."""
    return (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)) or a == b


def _nan_equal(x, y, path="summary"):
    if isinstance(x, dict):
        assert set(x) == set(y), f"{path}: keys {set(x) ^ set(y)}"
        for k in x:
            _nan_equal(x[k], y[k], f"{path}.{k}")
    elif isinstance(x, list):
        assert len(x) == len(y), path
        for i, (a, b) in enumerate(zip(x, y)):
            _nan_equal(a, b, f"{path}[{i}]")
    else:
        assert _same(x, y), f"{path}: {x!r} != {y!r}"


# ------------------------------------------------------------------ a linear system with exact attributions
W = np.array([1.5, -2.0, 0.7])


class Linear3Env(XaiEnv):
    """Three features drifting in a box; the action is whatever the (linear) black box says."""

    feature_names = ("a", "b", "c")
    feature_units = ("", "", "")
    action_names = ("u",)
    action_units = ("",)
    action_low = np.array([-5.0])
    action_high = np.array([5.0])
    state_low = -np.ones(3)
    state_high = np.ones(3)
    control_period_s = 0.1

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._s = self.np_random.uniform(-0.9, 0.9, 3)
        self._t = 0
        return self._s.astype(np.float32), {}

    def step(self, action):
        self._s = np.clip(self._s + self.np_random.normal(scale=0.2, size=3), -1, 1)
        self._t += 1
        return self._s.astype(np.float32), 0.0, False, self._t >= 15, {}

    def sample_states(self, n, rng):
        return rng.uniform(self.state_low, self.state_high, size=(n, 3))


def linear_bb(sleep_rows: int | None = None, sleep_s: float = 0.0):
    def f(X):
        if sleep_rows is not None and len(X) >= sleep_rows:
            time.sleep(sleep_s)
        return X @ W[:, None] + 0.3
    return BlackBox.from_callable(f, ("a", "b", "c"), ("u",), name="linear")


class Exact3(ExactLinearExplainer):
    name = "exact3"


class Negated(ExactLinearExplainer):
    """The exact attributions with the sign flipped: unfaithful by construction."""

    name = "negated"

    def _explain(self, x):
        e = super()._explain(x)
        return AttributionExplanation(self.name, x, -e.attributions, e.base_values, e.feature_names, e.output_names,
                                      prediction=e.prediction)


class Nudge(ExactLinearExplainer):
    """A counterfactual method (no attributions): must get no metrics rows."""

    name = "nudge"
    tags = ExplainerTags(kind="counterfactual", deterministic=True)

    def _explain(self, x):
        return CounterfactualExplanation(self.name, x, self.black_box_(x)[0], [], self.feature_names_,
                                         self.output_names_, found=False)


class FailsOnPerturbed(ExactLinearExplainer):
    """Explains the run's own states, raises when the max-sensitivity metric re-explains a perturbed one."""

    name = "fails_perturbed"

    def _explain(self, x):
        frame = sys._getframe()
        while frame is not None:
            if frame.f_code.co_name == "max_sensitivity":
                raise RuntimeError("cannot explain a state off the trajectory")
            frame = frame.f_back
        return super()._explain(x)


# ------------------------------------------------------------------ tests
def test_rows_on_every_kth_step_for_attribution_methods_only(tmp_path):
    explainers = {"exact": ExactLinearExplainer(), "flaky": FlakyExplainer(), "nudge": Nudge()}
    summary = _run(tmp_path, explainers, episodes=2, metrics_every=3)
    m = _metrics(tmp_path)
    rec_flaky = pd.read_csv(tmp_path / "records" / "flaky.csv")
    ok_flaky = {(e, s) for e, s, ok in rec_flaky[["episode", "step", "ok"]].itertuples(index=False) if ok == 1}
    expected = {(e, s) for e in (0, 1) for s in range(0, 20, 3)}
    assert set(m["method"]) == {"exact", "flaky"}  # no counterfactual rows
    exact = {(e, s) for e, s in m.loc[m["method"] == "exact", ["episode", "step"]].itertuples(index=False)}
    assert exact == expected and (m["method"] == "exact").sum() == len(expected)
    flaky = {(e, s) for e, s in m.loc[m["method"] == "flaky", ["episode", "step"]].itertuples(index=False)}
    assert flaky == expected & ok_flaky and len(flaky) < len(expected)  # a failed step has no attributions to score
    cols = ["episode", "step", "method"]
    for metric in FAST:
        cols += [metric, f"{metric}.force"]
    assert list(m.columns) == cols + ["n_evaluations", "seconds", "seconds_sensitivity", "error"]
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["metrics"]["level"] == "fast" and meta["metrics"]["every"] == 3
    assert len(meta["metrics"]["baseline"]) == 2
    assert summary["methods"]["exact"]["faithfulness"]["steps"] == len(expected)
    assert summary["methods"]["exact"]["faithfulness"]["every"] == 3
    assert "faithfulness" not in summary["methods"]["nudge"] and "action_smoothness" not in summary["methods"]["nudge"]
    # one black-box call for all methods at a step: 1 + 2 subsets + 100 perturbations + 2 methods x 2 deletion states
    both = m.groupby(["episode", "step"]).size()
    step_rows = m.drop_duplicates(["episode", "step"]).set_index(["episode", "step"])["n_evaluations"]
    assert (step_rows == 1 + 2 + 100 + 2 * both.reindex(step_rows.index)).all()


def test_common_random_numbers_identical_explainers_identical_metrics(tmp_path):
    _run(tmp_path, {"one": Exact3(), "two": Exact3(), "neg": Negated()}, env=Linear3Env(), bb=linear_bb(),
         metrics="full")
    m = _metrics(tmp_path)
    one = m[m["method"] == "one"].drop(columns=["method", "seconds_sensitivity"]).reset_index(drop=True)
    two = m[m["method"] == "two"].drop(columns=["method", "seconds_sensitivity"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(one, two)  # the same draws for both: bit-identical values, max-sensitivity too
    assert one["max_sensitivity"].notna().all()
    neg = m[m["method"] == "neg"].reset_index(drop=True)
    assert (neg["correlation"] < one["correlation"]).all()  # and a worse explanation scores worse on the same draws


def test_exact_attributions_of_a_linear_black_box_are_perfectly_faithful(tmp_path):
    seed = 11
    # the explainer's reference = the metrics' baseline: the mean of 2000 states drawn with the run seed
    explainers = {"exact3": Exact3(n_background=2000, random_state=seed), "negated": Negated(n_background=2000,
                                                                                             random_state=seed)}
    summary = _run(tmp_path, explainers, env=Linear3Env(), bb=linear_bb(), seed=seed)
    meta = json.loads((tmp_path / "run.json").read_text())
    rng_mean = Linear3Env().sample_states(2000, np.random.default_rng(seed)).mean(axis=0)
    assert np.allclose(meta["metrics"]["baseline"], rng_mean, rtol=0, atol=0)
    m = _metrics(tmp_path)
    ex = m[m["method"] == "exact3"]
    assert len(ex) == 15
    assert np.allclose(ex["correlation"], 1.0, atol=1e-9)
    assert ex["infidelity"].max() < 1e-20 and ex["infidelity_scaled"].max() < 1e-20
    neg = m[m["method"] == "negated"]
    assert np.allclose(neg["correlation"], -1.0, atol=1e-9) and np.allclose(neg["infidelity_scaled"], 1.0)
    assert np.allclose(neg["deletion_auc"].to_numpy(), -ex["deletion_auc"].to_numpy())
    f = summary["methods"]["exact3"]["faithfulness"]
    assert f["correlation"] == pytest.approx(1.0) and f["infidelity"] < 1e-20 and f["deletion_auc"] > 0.5
    assert f["level"] == "fast" and f["steps"] == 15 and math.isnan(f["max_sensitivity"])
    # the seed of each step is step_seed(run seed, state): the recorded rows are reproducible draw by draw
    traj = pd.read_csv(tmp_path / "trajectory.csv")
    x = traj[["a", "b", "c"]].to_numpy()[4]
    d = draw_perturbations(step_seed(seed, x), 3, FaithfulnessConfig())
    assert d.subsets.shape == (6, 3)  # all proper subsets of three features


def test_summary_recomputed_from_metrics_csv_and_records(tmp_path):
    _run(tmp_path, {"exact": ExactLinearExplainer(), "flaky": FlakyExplainer()}, episodes=2, metrics="full",
         metrics_every=2)
    written = json.loads((tmp_path / "summary.json").read_text())
    _nan_equal(summarize_run(tmp_path), written)
    m = _metrics(tmp_path)
    traj = pd.read_csv(tmp_path / "trajectory.csv")
    meta = json.loads((tmp_path / "run.json").read_text())
    for name in ("exact", "flaky"):
        f = written["methods"][name]["faithfulness"]
        rows = m[m["method"] == name]
        for metric in FAST + ("max_sensitivity",):
            assert f[metric] == pytest.approx(rows[metric].dropna().mean(), rel=1e-12, nan_ok=True)
            assert f["per_output"][metric]["force"] == pytest.approx(rows[f"{metric}.force"].dropna().mean(),
                                                                     rel=1e-12, nan_ok=True)
        assert rows["correlation"].notna().any()
        assert f["steps"] == len(rows) and f["level"] == "full" and f["every"] == 2
        # action smoothness: consecutive successful steps, the trajectory's action, by hand
        rec = pd.read_csv(tmp_path / "records" / f"{name}.csv")
        rec = rec[rec["ok"] == 1].merge(traj[["episode", "step", "action.force"]], on=["episode", "step"],
                                        suffixes=("_rec", ""))
        seg = np.cumsum(np.r_[True, (np.diff(rec["episode"]) != 0) | (np.diff(rec["step"]) != 1)])
        phi = rec[["attr.force.p", "attr.force.v"]].to_numpy()[:, None, :]
        ref = action_smoothness(seg, phi, rec[["action.force"]].to_numpy(), [-2.0], [2.0])
        a = written["methods"][name]["action_smoothness"]
        for k in ("tracking", "change_per_action", "still_change"):
            assert _same(a[k], ref[k]["combined"]) or a[k] == pytest.approx(ref[k]["combined"], rel=1e-12)
        assert a["steps"] == ref["steps"]
        # by hand for the tracking of the exact method: pearson of |Δφ_norm| sums and |Δa|/range over pairs
        if name == "exact":
            pn = phi[:, 0, :] / np.abs(phi[:, 0, :]).sum(axis=1, keepdims=True)
            same = np.diff(seg) == 0
            dphi = np.abs(np.diff(pn, axis=0)).sum(axis=1)[same]
            da = (np.abs(np.diff(rec["action.force"].to_numpy())) / 4.0)[same]
            assert a["tracking"] == pytest.approx(np.corrcoef(dphi, da)[0, 1], rel=1e-9)
    cost = written["metrics"]
    steps = m.drop_duplicates(["episode", "step"])
    assert cost["steps"] == len(steps) == 20
    assert cost["evaluations_per_step"] == pytest.approx(steps["n_evaluations"].mean())
    assert cost["seconds_per_step"] == pytest.approx(steps["seconds"].mean())
    assert meta["metrics"]["parameters"]["n_sensitivity"] == 10


def test_metrics_none_costs_no_black_box_evaluation(tmp_path):
    counts = {}
    for level in ("none", "fast"):
        bb = toy_policy()
        _run(tmp_path / level, {"exact": ExactLinearExplainer()}, bb=bb, metrics=level)
        counts[level] = bb.n_evaluations
    assert not (tmp_path / "none" / "metrics.csv").exists()
    meta = json.loads((tmp_path / "none" / "run.json").read_text())
    assert meta["metrics"] == {"level": "none", "every": 1}
    s = json.loads((tmp_path / "none" / "summary.json").read_text())
    assert s["metrics"]["level"] == "none" and "faithfulness" not in s["methods"]["exact"]
    assert "action_smoothness" in s["methods"]["exact"]  # from the records: no black-box call
    # a run without metrics queries the agent as often as before metrics existed: action + explanations only
    assert counts["none"] == 20 * (1 + 3)
    m = _metrics(tmp_path / "fast")
    assert counts["fast"] - counts["none"] == m["n_evaluations"].sum()


def test_the_metrics_are_outside_the_timed_explanations(tmp_path):
    # the black box sleeps 1 s only on batches of >= 50 rows: only the metrics' batched call has that many, so a
    # latency under the sleep (a 3-feature linear explanation, however busy the machine) shows it was not timed
    bb = linear_bb(sleep_rows=50, sleep_s=1.0)
    _run(tmp_path, {"exact3": Exact3()}, env=Linear3Env(), bb=bb, max_steps=4)
    rec = pd.read_csv(tmp_path / "records" / "exact3.csv")
    assert (rec["latency_s"] < 1.0).all()
    m = _metrics(tmp_path)
    assert len(m) == 4 and (m["seconds"] >= 1.0).all()  # the sleep happened, in the metrics
    # the next step's explanation started after the previous step's metrics ended
    gaps = np.diff(rec["wall_start_ns"].to_numpy()) * 1e-9
    assert (gaps >= 0.2).all()


def test_full_explainer_failing_on_perturbed_states_gives_nan_not_a_stop(tmp_path):
    summary = _run(tmp_path, {"fails": FailsOnPerturbed(), "exact": ExactLinearExplainer()}, metrics="full", max_steps=5)
    m = _metrics(tmp_path)
    bad, good = m[m["method"] == "fails"], m[m["method"] == "exact"]
    assert len(bad) == len(good) == 5
    assert bad["max_sensitivity"].isna().all() and bad["max_sensitivity.force"].isna().all()
    assert bad["error"].str.contains("cannot explain a state off the trajectory").all()
    assert bad["correlation"].notna().all()  # the black-box metrics are there
    assert good["max_sensitivity"].notna().all() and (good["error"] == "").all()
    assert summary["methods"]["fails"]["n"] == 5 and math.isnan(summary["methods"]["fails"]["faithfulness"]
                                                                ["max_sensitivity"])


@pytest.mark.parametrize("kw,match", [
    ({"metrics": "medium"}, "metrics must be one of none, fast, full"),
    ({"metrics": None}, "metrics must be one of"),
    ({"metrics": True}, "metrics must be one of"),
    ({"metrics_every": 0}, "metrics_every must be an integer from 1"),
    ({"metrics_every": 2.5}, "metrics_every must be an integer"),
    ({"metrics_every": 10**7}, "metrics_every must be an integer from 1 to 1,000,000"),
])
def test_bad_metrics_arguments_before_any_work(tmp_path, kw, match):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=match):
        _run(out, {"exact": ExactLinearExplainer()}, **kw)
    assert not out.exists()
    with pytest.raises(ValueError, match=match):
        compare("toycart_does_not_matter", [], out_dir=out, **QUIET, **kw)
    assert not out.exists()


def test_interrupted_run_metrics_read_back(tmp_path):
    _run(tmp_path, {"exact": ExactLinearExplainer()}, max_steps=8)
    path = tmp_path / "metrics.csv"
    text = path.read_bytes()
    path.write_bytes(text[:-25])  # the last row cut mid-write, as by a kill
    meta = json.loads((tmp_path / "run.json").read_text())
    meta["finished"] = False
    (tmp_path / "run.json").write_text(json.dumps(meta))
    with pytest.warns(TruncatedRowWarning, match="metrics.csv"):
        df = read_metrics(tmp_path)
    assert list(df["step"]) == list(range(7))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = summarize_run(tmp_path)
    assert s["methods"]["exact"]["faithfulness"]["steps"] == 7 and s["metrics"]["steps"] == 7
    # metrics of a step with no trajectory row (the step in progress) are left out like its records
    traj = tmp_path / "trajectory.csv"
    lines = traj.read_text().splitlines(keepends=True)
    traj.write_text("".join(lines[:-3]))  # steps 5..7 never finished
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = summarize_run(tmp_path)
    assert s["methods"]["exact"]["faithfulness"]["steps"] == 5


def test_metrics_csv_that_is_damaged_is_a_clear_error(tmp_path):
    from xaiframe.run.csv_io import RunFolderError

    _run(tmp_path, {"exact": ExactLinearExplainer()}, max_steps=3)
    path = tmp_path / "metrics.csv"
    good = path.read_text()
    path.write_text(good.replace("\n0,1,exact,", "\n0,1,ghost,", 1))
    with pytest.raises(RunFolderError, match="'ghost' is not a method of run.json"):
        summarize_run(tmp_path)
    lines = good.splitlines(keepends=True)
    cells = lines[1].split(",")
    cells[3] = "abc"
    path.write_text(lines[0] + ",".join(cells) + "".join(lines[2:]))
    with pytest.raises(RunFolderError, match="correlation: row 1: 'abc' is not a number"):
        summarize_run(tmp_path)


def test_old_run_without_metrics_still_summarises_and_reports(tmp_path):
    from xaiframe.run.tables import format_table
    from xaiframe.viz.report import report_html

    _run(tmp_path, {"exact": ExactLinearExplainer()}, max_steps=6)
    (tmp_path / "metrics.csv").unlink()
    meta = json.loads((tmp_path / "run.json").read_text())
    del meta["metrics"]  # as a run written before the metrics existed
    (tmp_path / "run.json").write_text(json.dumps(meta))
    (tmp_path / "summary.json").unlink()
    s = summarize_run(tmp_path)
    assert s["metrics"]["level"] == "none" and "faithfulness" not in s["methods"]["exact"]
    assert "faithfulness on the black box" not in format_table(s)
    page = report_html(tmp_path, animation=False, dpi=40)
    assert "measured no faithfulness metrics" in page and "Faithfulness over time" not in page


def test_report_has_the_faithfulness_figure_and_table(tmp_path):
    from xaiframe.viz.comparison import faithfulness_figure
    from xaiframe.viz.report import report_html

    _run(tmp_path, {"one": ExactLinearExplainer(), "neg": Negated()}, metrics="full", metrics_every=2)
    fig = faithfulness_figure(tmp_path, dpi=40)
    assert len(fig.axes) == 5  # one panel per metric, max-sensitivity included at level full
    m = _metrics(tmp_path)
    steps, vals = fig.xai_series[("correlation", "neg")]
    assert np.array_equal(steps, m.loc[m["method"] == "neg", "step"].to_numpy())
    assert np.array_equal(vals, m.loc[m["method"] == "neg", "correlation"].to_numpy(), equal_nan=True)
    line = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "neg"][0]
    assert np.allclose(line.get_xdata(), steps * 0.1)
    page = report_html(tmp_path, animation=False, dpi=40)
    assert "Faithfulness over time" in page and "Faithfulness on the black box" in page
    s = json.loads((tmp_path / "summary.json").read_text())
    assert f"{s['methods']['neg']['faithfulness']['correlation']:.3g}" in page


def test_cli_table_and_metrics_options(tmp_path, capsys):
    from xaiframe.cli.main import main

    for args, message in ((["--metrics", "some"], "invalid choice: 'some'"),
                          (["--metrics-every", "0"], "expected an integer from 1 to 1,000,000, got 0")):
        assert main(["compare", *args, "--out", str(tmp_path / "bad")]) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()
    assert main(["compare", "--explainers", "lmt", "--steps", "3", "--fit-episodes", "0", "--out",
                 str(tmp_path / "none"), "--metrics", "none", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "faithfulness on the black box" not in out and "corr" not in out
    assert not (tmp_path / "none" / "metrics.csv").exists()


def test_cli_end_to_end_on_the_pendulum(tmp_path):
    from test_plugins import run_cli

    proc = run_cli("compare", "--steps", "5", "--out", str(tmp_path), "--no-progress", "--metrics-every", "2",
                   "--set", "lime.num_samples=300", "--set", "shap_kernel.n_background=10")
    out = proc.stdout
    assert "faithfulness on the black box (fast, every 2 steps: 3 steps)" in out
    assert "metrics cost per measured step: 122 black-box rows" in out
    block = out[out.index("faithfulness on the black box"):].split("\n\n")[0].splitlines()
    head = block[1].split()
    assert head == ["method", "p50", "Δφ", "mean", "corr", "infid", "infid~", "del", "maxsens", "track", "still"]
    rows = {ln.split()[0]: ln for ln in block[3:8]}
    assert set(rows) == {"lime", "lmt", "lmt_shap", "shap_amortized", "shap_kernel"}  # attribution methods, not cfe
    assert max(len(ln) for ln in block) <= 100
    assert "p95" in out.splitlines()[1]  # the first table keeps its columns
    s = json.loads((tmp_path / "summary.json").read_text())
    m = _metrics(tmp_path)
    assert sorted(m["step"].unique()) == [0, 2, 4] and set(m["method"]) == {"lime", "lmt", "lmt_shap",
                                                                            "shap_amortized", "shap_kernel"}
    # pendulum: 1 + 6 subsets + 100 perturbations + 5 methods x 3 deletion states
    assert (m["n_evaluations"] == 122).all()
    assert f"{s['methods']['shap_kernel']['faithfulness']['correlation']:.3f}" in rows["shap_kernel"]
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["metrics"]["level"] == "fast" and meta["metrics"]["every"] == 2
