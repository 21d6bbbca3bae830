"""Trust in surrogate explanations: gaps on the explained steps, the verdict, the fallback, and how they show.

Known answers: a hand-made surrogate equals the toy agent for ``p <= p0`` and
adds ``k * (p - p0)`` to its force above it, so its gap on a step is known
from the recorded state alone, and the step is untrusted exactly when
``100 * k * (p - p0) / 4 > 100 * threshold`` (the force range is 4 N).
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

import xaiframe
from xaiframe import AttributionExplanation, Counterfactual, CounterfactualExplanation, Explainer, ExplainerTags
from xaiframe.run.records import read_fallbacks, read_run
from xaiframe.run.runner import run_explained
from xaiframe.run.summarize import summarize_run
from xaiframe.run.trust import assess, check_trust_threshold, gaps, untrusted_label, verdict

SPAN = 4.0  # the toy force range [-2, 2] N


class ZoneSurrogate(Explainer):
    """Agrees with the agent for p <= p0; predicts k * (p - p0) more force above it."""

    name = "zone"
    tags = ExplainerTags(kind="attribution", surrogate=True, needs_background=False)

    def __init__(self, p0: float = 0.0, k: float = 2.0) -> None:
        self.p0 = p0
        self.k = k

    def _fit(self, black_box, data):
        pass

    def _explain(self, x):
        y = self.black_box_(x[None])[0] + self.k * max(0.0, x[0] - self.p0)
        return AttributionExplanation(self.name, x, np.array([[x[0], x[1]]]), np.zeros(1), self.feature_names_,
                                      self.output_names_, prediction=y)


class CountingExact(ExactLinearExplainer):
    """The exact toy attribution, counting its fits and explanations."""

    name = "toy_exact"

    def _fit(self, black_box, data):
        super()._fit(black_box, data)
        type(self).fits += 1

    def _explain(self, x):
        type(self).calls += 1
        return super()._explain(x)


class ToyCounterfactualSurrogate(Explainer):
    """Factual tree prediction = agent + 0.3 (7.5 % of range) for p > 0, else exact; the counterfactual is
    p - 0.5 with the black box's action, and the tree there is 0.4 N (10 %) above it."""

    name = "toycf"
    tags = ExplainerTags(kind="counterfactual", surrogate=True, needs_background=False)

    def _fit(self, black_box, data):
        pass

    def _explain(self, x):
        y = self.black_box_(x[None])[0]
        xc = x.copy()
        xc[0] -= 0.5
        yc = self.black_box_(xc[None])[0]
        cf = Counterfactual(cf_state=xc, cf_action=yc, delta_state=xc - x, delta_action=yc - y, valid=True,
                            surrogate_action=yc + 0.4)
        return CounterfactualExplanation(self.name, x, y, [cf], self.feature_names_, self.output_names_, found=True,
                                         extras={"surrogate_action": (y + (0.3 if x[0] > 0 else 0.0)).tolist()})


def _quiet(msg):
    pass


@pytest.fixture
def zone_run(tmp_path):
    """Two toy episodes, the zone surrogate and the exact method, the exact method as fallback."""
    CountingExact.fits = CountingExact.calls = 0
    out = tmp_path / "run"
    summary = run_explained(ToyCartEnv(), toy_policy(), {"zone": ZoneSurrogate(), "exact": ExactLinearExplainer()},
                            out, episodes=2, seed=5, fit_episodes=0, progress=False, log=_quiet,
                            fallback=CountingExact(), trust_threshold=0.05)
    return out, summary


# --------------------------------------------------------------------------- the definitions
def test_gap_and_verdict_by_hand():
    gap, pct = gaps([1.0, -50.0], [0.5, 40.0], [-2.0, -90.0], [2.0, 90.0])
    assert gap.tolist() == [0.5, -90.0] and pct.tolist() == pytest.approx([12.5, 50.0])
    ok, why = verdict([12.5, 50.0], ["f", "a2"], 0.05)
    assert not ok and why == "a2 off by 50.0 %, f off by 12.5 % of range (threshold 5 %)"  # worst first
    assert verdict([5.0, 4.9], ["f", "a2"], 0.05) == (True, "")  # within the threshold is trusted
    assert verdict([5.0000001, 0.0], ["f", "a2"], 0.05)[0] is False
    ok, why = verdict([np.nan, 0.0], ["f", "a2"], 0.05)
    assert not ok and "no finite surrogate prediction for f" in why
    assert untrusted_label("lmt", "a2", 47.9) == "UNTRUSTED: lmt off by 48 % of range on a2"
    for bad in (0, -0.1, 1.5, float("nan"), True, "0.05", None):
        with pytest.raises(ValueError, match="trust_threshold must be"):
            check_trust_threshold(bad)
    assert check_trust_threshold(1) == 1.0


def test_missing_prediction_is_untrusted():
    e = AttributionExplanation("s", np.zeros(2), np.zeros((1, 2)), np.zeros(1), ("p", "v"), ("force",))
    a = assess(e, [0.0], [-2.0], [2.0], ["force"], 0.05)
    assert not a.trusted and "no surrogate prediction" in a.reason and np.isnan(a.gap).all()


# --------------------------------------------------------------------------- the runner's columns
def test_trusted_flips_exactly_at_the_boundary(zone_run):
    out, _ = zone_run
    meta, traj, records = read_run(out)
    rec = records["zone"]
    p = rec["state.p"].to_numpy()
    want_gap = 2.0 * np.maximum(0.0, p)  # k (p - p0)
    assert np.allclose(rec["gap.force"], want_gap, atol=1e-12)
    assert np.allclose(rec["gap_pct.force"], 100 * want_gap / SPAN)
    # untrusted exactly where 100 * 2 p / 4 > 5, i.e. p > 0.1
    want_trusted = (100 * want_gap / SPAN <= 5.0).astype(int)
    assert rec["trusted"].astype(int).tolist() == want_trusted.tolist()
    assert 0 < want_trusted.sum() < len(rec), "the episode must cross the boundary"
    for ep in (0, 1):  # the first untrusted step is the first step with p > 0.1
        e = rec[rec["episode"] == ep]
        above = e["step"][e["state.p"] > 0.1]
        if len(above):
            first_untrusted = e["step"][e["trusted"] == 0].iloc[0]
            assert first_untrusted == above.iloc[0]
    bad = rec[rec["trusted"] == 0].iloc[0]
    assert bad["trust_reason"] == f"force off by {bad['gap_pct.force']:.1f} % of range (threshold 5 %)"
    assert (rec.loc[rec["trusted"] == 1, "trust_reason"] == "").all()
    # non-surrogate methods carry the column, empty
    assert records["exact"]["trusted"].isna().all() and "gap.force" not in records["exact"]
    assert meta["trust_threshold"] == 0.05 and meta["fallback"]["surrogates"] == ["zone"]


def test_a_higher_threshold_moves_the_boundary(tmp_path):
    run_explained(ToyCartEnv(), toy_policy(), {"zone": ZoneSurrogate()}, tmp_path, episodes=2, seed=5,
                  fit_episodes=0, progress=False, log=_quiet, trust_threshold=0.1)
    rec = read_run(tmp_path)[2]["zone"]
    assert rec["trusted"].astype(int).tolist() == (rec["state.p"] <= 0.2).astype(int).tolist()  # 2 p / 4 <= 10 %


def test_episode_fidelity_equals_a_hand_computation(zone_run):
    out, summary = zone_run
    rec = read_run(out)[2]["zone"]
    ef = summary["methods"]["zone"]["episode_fidelity"]
    gap = np.abs(rec["pred.force"].to_numpy() - rec["action.force"].to_numpy())
    assert ef["threshold_pct"] == 5.0 and ef["n"] == 40
    o = ef["outputs"]["force"]
    assert o["mae"] == pytest.approx(gap.mean()) and o["max"] == pytest.approx(gap.max())
    assert o["mae_pct"] == pytest.approx(100 * gap.mean() / SPAN)
    assert o["max_pct"] == pytest.approx(100 * gap.max() / SPAN)
    share = float(np.mean(100 * gap / SPAN > 5.0))
    assert o["untrusted_share"] == pytest.approx(share) and ef["untrusted_share"] == pytest.approx(share)
    assert ef["worst_output"] == "force" and ef["worst_mae_pct"] == pytest.approx(o["mae_pct"])
    assert "episode_fidelity" not in summary["methods"]["exact"]  # not a surrogate


def test_every_new_summary_figure_is_recomputed_from_the_records(zone_run):
    out, summary = zone_run
    on_disk = json.loads((out / "summary.json").read_text())
    again = json.loads(json.dumps(summarize_run(out)))
    for key in ("episode_fidelity", "fallback"):
        assert again["methods"]["zone"][key] == on_disk["methods"]["zone"][key]
    assert again["trust_threshold"] == on_disk["trust_threshold"] == 0.05


# --------------------------------------------------------------------------- the fallback
def test_fallback_runs_exactly_on_the_untrusted_steps(zone_run):
    out, summary = zone_run
    meta, traj, records = read_run(out)
    rec = records["zone"]
    fb = read_fallbacks(out, meta)["zone"]
    untrusted = rec.loc[rec["trusted"] == 0, ["episode", "step"]].to_numpy().tolist()
    assert fb[["episode", "step"]].to_numpy().tolist() == untrusted
    assert CountingExact.fits == 1 and CountingExact.calls == len(untrusted)  # fitted once, asked only there
    assert (fb["method"] == "toy_exact").all() and (fb["surrogate"] == "zone").all()
    # its rows hold the fallback's own attributions of those states
    ref = ExactLinearExplainer().fit(toy_policy(), xaiframe.FitData(domain=ToyCartEnv()))
    for _, row in fb.iterrows():
        x = np.array([row["state.p"], row["state.v"]])
        assert np.allclose([row["attr.force.p"], row["attr.force.v"]], ref.explain(x).attributions[0])
    reasons = dict(zip(map(tuple, rec[["episode", "step"]].to_numpy().tolist()), rec["trust_reason"]))
    assert all(reasons[(e, s)] == r for e, s, r in zip(fb["episode"], fb["step"], fb["trust_reason"]))
    s = summary["methods"]["zone"]["fallback"]
    assert s["method"] == "toy_exact" and s["runs"] == len(untrusted) and s["share"] == pytest.approx(
        len(untrusted) / 40)
    assert s["latency_s"]["p50"] == pytest.approx(np.percentile(fb["latency_s"], 50))


def test_fallback_in_the_comparison_is_reused_and_asked_once_per_step(tmp_path):
    CountingExact.fits = CountingExact.calls = 0
    explainers = {"zone": ZoneSurrogate(), "zone2": ZoneSurrogate(p0=0.3), "toy_exact": CountingExact()}
    run_explained(ToyCartEnv(), toy_policy(), explainers, tmp_path, episodes=1, seed=5, fit_episodes=0,
                  progress=False, log=_quiet, fallback="toy_exact")
    meta, _, records = read_run(tmp_path)
    fbs = read_fallbacks(tmp_path, meta)
    bad1 = set(records["zone"].loc[records["zone"]["trusted"] == 0, "step"])
    bad2 = set(records["zone2"].loc[records["zone2"]["trusted"] == 0, "step"])
    assert bad2 < bad1 and bad2  # zone2 is untrusted on fewer steps
    assert set(fbs["zone"]["step"]) == bad1 and set(fbs["zone2"]["step"]) == bad2
    assert CountingExact.fits == 1
    assert CountingExact.calls == 20 + len(bad1)  # every step in the comparison, plus once per untrusted step
    assert len(records["toy_exact"]) == 20


@pytest.mark.parametrize("fallback, match", [
    ("nope", "not one of the explainers"),
    (ZoneSurrogate(), "itself a surrogate"),
    (ToyCounterfactualSurrogate(), "must be an attribution method"),
])
def test_bad_fallback_is_refused_before_any_work(tmp_path, fallback, match):
    with pytest.raises(ValueError, match=match):
        run_explained(ToyCartEnv(), toy_policy(), {"zone": ZoneSurrogate(), "exact": ExactLinearExplainer()},
                      tmp_path / "r", fit_episodes=0, progress=False, log=_quiet, fallback=fallback)
    with pytest.raises(ValueError, match="no explainer of the comparison is a surrogate"):
        run_explained(ToyCartEnv(), toy_policy(), {"exact": ExactLinearExplainer()}, tmp_path / "r",
                      fit_episodes=0, progress=False, log=_quiet, fallback="exact")
    with pytest.raises(ValueError, match="trust_threshold must be in"):
        run_explained(ToyCartEnv(), toy_policy(), {"zone": ZoneSurrogate()}, tmp_path / "r", progress=False,
                      log=_quiet, trust_threshold=0.0)
    assert not (tmp_path / "r").exists()


# --------------------------------------------------------------------------- counterfactual surrogates
def test_counterfactual_surrogate_factual_and_cf_gaps(tmp_path):
    summary = run_explained(ToyCartEnv(), toy_policy(), {"toycf": ToyCounterfactualSurrogate()}, tmp_path,
                            episodes=2, seed=5, fit_episodes=0, progress=False, log=_quiet)
    rec = read_run(tmp_path)[2]["toycf"]
    above = rec["state.p"] > 0
    assert np.allclose(rec["gap.force"], np.where(above, 0.3, 0.0))
    assert np.allclose(rec["cf_gap.force"], 0.4) and np.allclose(rec["cf_gap_pct.force"], 10.0)
    # trusted follows the factual gap only (7.5 % > 5 % above p = 0), not the 10 % cf gap
    assert rec["trusted"].astype(int).tolist() == (~above).astype(int).tolist()
    ef = summary["methods"]["toycf"]["episode_fidelity"]
    assert ef["untrusted_share"] == pytest.approx(above.mean())
    assert ef["outputs"]["force"]["mae_pct"] == pytest.approx(7.5 * above.mean())
    assert ef["counterfactual"]["worst_mae_pct"] == pytest.approx(10.0) and ef["counterfactual"]["n"] == 40


def test_cfe_records_the_trees_prediction_at_the_factual_state(toy_env, toy_bb, toy_data):
    from xaiframe_cfe.explainer import CounterfactualExplainer

    e = CounterfactualExplainer(max_leaves=4, n_samples=400, random_state=0).fit(toy_bb, toy_data)
    for x in ([0.3, -0.2], [-0.9, 0.8], [1.0, 1.0]):
        expl = e.explain(np.array(x))
        want = np.clip(e.tree_.predict(np.array([x])), -2.0, 2.0)[0]
        assert np.allclose(expl.extras["surrogate_action"], want)


# --------------------------------------------------------------------------- old runs
def _strip_trust(run):
    """The run as written before the trust columns: no gap/trusted columns, no threshold, no fallback."""
    for p in (run / "records").glob("*.csv"):
        if p.name.endswith("_fallback.csv"):
            p.unlink()
            continue
        df = pd.read_csv(p, dtype=str, keep_default_na=False)
        drop = [c for c in df.columns if c.split(".")[0] in ("gap", "gap_pct", "cf_gap", "cf_gap_pct")
                or c in ("trusted", "trust_reason")]
        df.drop(columns=drop).to_csv(p, index=False, lineterminator="\r\n")
    meta = json.loads((run / "run.json").read_text())
    meta.pop("trust_threshold")
    meta.pop("fallback", None)
    (run / "run.json").write_text(json.dumps(meta))
    (run / "summary.json").unlink()


def test_old_run_folder_still_summarises_and_reports(zone_run, tmp_path):
    from xaiframe.viz import report_html

    out, summary = zone_run
    old = tmp_path / "old"
    shutil.copytree(out, old)
    _strip_trust(old)
    again = summarize_run(old)
    # the gap is derived from pred - action with the same definition, at the default threshold (5 %)
    assert again["methods"]["zone"]["episode_fidelity"] == summary["methods"]["zone"]["episode_fidelity"]
    assert "fallback" not in again["methods"]["zone"]
    text = report_html(old, dpi=30, animation=False)
    assert "UNTRUSTED" in text and "Surrogate gap over time · zone" in text


# --------------------------------------------------------------------------- views
def _texts(fig):
    from matplotlib.text import Text

    return [t.get_text() for t in fig.findobj(Text) if t.get_visible()]


def test_views_mark_untrusted_steps_in_words(zone_run):
    from xaiframe.viz import developer_view, gap_figure, load_run, operator_view

    out, _ = zone_run
    rv = load_run(out)
    rec = rv.method_rows("zone", 0)
    bad = rec[rec["trusted"] == 0].iloc[0]
    good = int(rec.loc[rec["trusted"] == 1, "step"].iloc[0])
    label = untrusted_label("zone", "force", bad["gap_pct.force"])
    step = int(bad["step"])
    texts = _texts(operator_view(rv, "zone", step, dpi=30))
    assert any(label in t for t in texts) and any("per the fallback toy_exact" in t for t in texts)
    assert not any("UNTRUSTED" in t for t in _texts(operator_view(rv, "zone", good, dpi=30)))
    assert any(label in t for t in _texts(developer_view(rv, cursor_step=step, dpi=30)))
    assert not any(label in t for t in _texts(developer_view(rv, cursor_step=good, dpi=30)))
    fig = gap_figure(rv, "zone", dpi=30)
    assert fig.xai_untrusted_steps.tolist() == rec.loc[rec["trusted"] == 0, "step"].tolist()
    assert "UNTRUSTED on" in fig.axes[0].get_title(loc="left")


def test_operator_animation_frames_carry_the_label(zone_run, monkeypatch):
    from xaiframe.viz import animate, load_run

    out, _ = zone_run
    rv = load_run(out)
    shown = []
    real = animate.draw_operator_frame

    def spy(fig, rv_, method, episode, step, axes):
        axes = real(fig, rv_, method, episode, step, axes)
        label = getattr(fig, "xai_trust_label", None)
        shown.append((step, label.get_text() if label is not None and label.get_visible() else ""))
        return axes

    monkeypatch.setattr(animate, "draw_operator_frame", spy)
    animate.animate_episode(rv, "zone", out / "a.gif", every=1, dpi=20, progress=False)
    t = rv.trust("zone", 0)
    for step, text in shown:
        trusted, label = t.at(step)
        assert (text.startswith(label) and text) if not trusted else text == ""


def test_report_shows_the_untrusted_marker_and_the_gap_figure(zone_run):
    from xaiframe.viz import report_html

    out, _ = zone_run
    text = report_html(out, dpi=30, animation=False)
    assert "<b class='mark'>UNTRUSTED</b>" in text and "Surrogate gap over time · zone" in text
    assert "(first untrusted step)" in text and "the fallback explained" in text


# --------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("value", ["0", "-1", "100.5", "nan", "abc"])
def test_trust_threshold_bounds(value, capsys):
    from xaiframe.cli.main import main

    assert main(["compare", "--trust-threshold", value, "--steps", "1", "--explainers", "lmt"]) == 2
    assert "--trust-threshold" in capsys.readouterr().err


def test_cli_fallback_must_be_a_plain_attribution_method(tmp_path, capsys):
    from xaiframe.cli.main import main

    assert main(["compare", "--explainers", "lmt", "--fallback", "cfe", "--out", str(tmp_path / "a")]) == 2
    assert "must be an attribution method" in capsys.readouterr().err
    assert main(["compare", "--explainers", "shap_kernel", "--fallback", "lime", "--out", str(tmp_path / "b")]) == 2
    assert "no explainer of the comparison is a surrogate" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_cli_compare_with_threshold_and_fallback(tmp_path, capsys):
    from xaiframe.cli.main import main

    out = tmp_path / "run"
    assert main(["compare", "--explainers", "lmt", "--steps", "40", "--trust-threshold", "1", "--fallback",
                 "shap_kernel", "--set", "shap_kernel.n_background=10", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads((out / "run.json").read_text())["trust_threshold"] == 0.01
    m = summary["methods"]["lmt"]
    ef, fb = m["episode_fidelity"], m["fallback"]
    held = max(v["mae_pct"] for v in m["fidelity"]["outputs"].values())
    peak = ef["outputs"]["torque"]["max_pct"]
    assert (f"lmt fidelity held-out {held:.1f} % (torque) · on this episode {ef['worst_mae_pct']:.1f} % (torque), "
            f"worst step {peak:.1f} % (torque), {ef['untrusted_share']:.0%} of steps untrusted (threshold 1 % of "
            f"range)") in printed
    assert fb["runs"] == round(ef["untrusted_share"] * 40) > 0
    assert f"lmt fallback shap_kernel: ran on {fb['runs']} step(s)" in printed


def test_format_table_trust_lines_by_hand():
    from xaiframe.run.tables import format_table

    lat = {"mean": 1e-4, "p50": 1e-4, "p95": 2e-4, "p99": 3e-4, "max": 4e-4}
    summary = {"env": "e", "episodes": 1, "steps": 10, "control_period_s": 1.0, "methods": {"lmt": {
        "kind": "attribution", "n": 10, "errors": 0, "latency_s": lat, "deadline_miss_rate": 0.0,
        "fidelity": {"outputs": {"a1": {"mae": 1, "mae_pct": 2.49}, "a2": {"mae": 1, "mae_pct": 2.82}},
                     "leaves": 3, "min_depth": 1, "max_depth": 2},
        "episode_fidelity": {"threshold_pct": 5.0, "worst_output": "a2", "worst_mae_pct": 14.1,
                             "untrusted_share": 0.31, "outputs": {"a1": {"max_pct": 10.6}, "a2": {"max_pct": 47.9}}},
        "fallback": {"method": "shap_kernel", "runs": 3, "share": 0.3, "errors": 0,
                     "latency_s": {**lat, "p50": 0.145, "p95": 0.183}}}}}
    text = format_table(summary)
    assert ("lmt fidelity held-out 2.8 % (a2) · on this episode 14.1 % (a2), worst step 47.9 % (a2), 31% of steps "
            "untrusted (threshold 5 % of range)") in text
    assert "lmt fallback shap_kernel: ran on 3 step(s) (30%), p50 145.0 ms, p95 183.0 ms" in text
