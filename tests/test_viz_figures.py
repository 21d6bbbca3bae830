"""Comparison figures, animations, the HTML report and the report commands, drawn from short real runs
(tests/viz_runs.py); every figure is checked for drawing exactly the recorded numbers."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from xaiframe.run.runner import run_explained

matplotlib = pytest.importorskip("matplotlib")
from viz_runs import (  # noqa: F401  (module fixtures and helpers: tests/viz_runs.py)
    NudgeCounterfactual, OcclusionExplainer, TinyTreeExplainer, assert_image, attr_row, dock, dock_dir,
    docking_controller, make_docking_run, make_pendulum_run, pend, pend_dir, run,
)


# --------------------------------------------------------------------------- comparison figures
def test_latency_figure_medians_and_control_period(run):
    from xaiframe.viz import latency_figure

    fig = latency_figure(run, dpi=50)
    assert_image(fig)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    assert any(np.allclose(ln.get_xdata(), run.control_period_s) for ln in ax.lines)
    from xaiframe.viz.style import POSITIVE

    medians = sorted(ln.get_xdata()[0] for ln in ax.lines
                     if matplotlib.colors.to_hex(ln.get_color()) == POSITIVE.lower() and ln.get_linewidth() == 2)
    want = sorted(float(np.median(run.records[m]["latency_s"])) for m in run.methods())
    assert np.allclose(medians, want)
    assert sum("p50" in t.get_text() for t in ax.texts) == len(run.methods())


def test_smoothness_means_equal_summary(run):
    from xaiframe.viz import smoothness_figure

    fig = smoothness_figure(run, dpi=50)
    assert_image(fig)
    for m, mean in fig.xai_means.items():
        assert mean == pytest.approx(run.summary["methods"][m]["smoothness"]["mean_abs_change"], rel=1e-9)


def test_fidelity_figure_bars(run):
    from xaiframe.viz import fidelity_figure

    fig = fidelity_figure(run, dpi=50)
    assert_image(fig)
    ax = fig.axes[0]
    df = run.method_rows("tinytree")
    act = df[[f"action.{a}" for a in run.action_names]].to_numpy()
    pred = df[[f"pred.{a}" for a in run.action_names]].to_numpy()
    want = 100 * np.abs(act - pred).mean(axis=0) / (run.action_high - run.action_low)
    n = len(run.action_names)
    assert np.allclose([p.get_height() for p in ax.patches[:n]], want)
    held = run.meta["methods"]["tinytree"]["extras"]["fidelity"]["outputs"]
    assert np.allclose([p.get_height() for p in ax.patches[n:2 * n]], [held[a]["mae_pct"] for a in run.action_names])


def test_fidelity_needs_a_surrogate(pend_dir, tmp_path):
    from xaiframe.viz import fidelity_figure, load_run

    rv = load_run(pend_dir)
    rv.records = {"occlusion": rv.records["occlusion"]}
    with pytest.raises(ValueError, match="no surrogate"):
        fidelity_figure(rv)


# --------------------------------------------------------------------------- animation
@pytest.mark.parametrize("view", ["operator", "developer"])
def test_animation_frames(pend, tmp_path, view):
    from PIL import Image

    from xaiframe.viz import animate_episode

    out = animate_episode(pend, "tinytree", tmp_path / f"{view}.gif", view=view, every=6, dpi=30, progress=False)
    n_steps = len(pend.method_rows("tinytree"))
    with Image.open(out) as im:
        assert im.n_frames == math.ceil(n_steps / 6)
        assert im.size[0] > 100 and im.size[1] > 50
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), dtype=np.int16))
    assert any(np.abs(frames[0] - f).sum() > 0 for f in frames[1:]), "the explanation must move"


def test_animation_bad_input(pend, tmp_path):
    from xaiframe.viz import animate_episode

    with pytest.raises(ValueError, match="view must be"):
        animate_episode(pend, "tinytree", tmp_path / "a.gif", view="captain")
    with pytest.raises(ValueError, match=".gif"):
        animate_episode(pend, "tinytree", tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="no records"):
        animate_episode(pend, "lmt_missing", tmp_path / "a.gif")


# --------------------------------------------------------------------------- report and commands
def test_report_is_self_contained(dock, tmp_path):
    import base64
    import io
    import re

    from PIL import Image

    from xaiframe.viz import write_report

    path = write_report(dock, tmp_path / "r.html", dpi=40, progress=False)
    text = path.read_text()
    srcs = re.findall(r"<img src='([^']*)'", text)
    assert len(srcs) >= 8
    gifs = 0
    for s in srcs:
        assert s.startswith(("data:image/png;base64,", "data:image/gif;base64,"))
        with Image.open(io.BytesIO(base64.b64decode(s.split(",", 1)[1]))) as im:
            assert im.size[0] > 0 and im.size[1] > 0
            gifs += im.format == "GIF" and im.n_frames > 1
    assert gifs == 1  # the episode's animation
    assert not re.search(r"(src|href)=['\"]https?:", text)
    assert "tinytree" in text and "Decision path" in text and "Counterfactual · nudge" in text
    assert f"seed {dock.meta['seed']}" in text
    moved = dock.summary["action_change"]["mean_abs_change"]
    assert f"The agent's own action moved {100 * moved:.1f} % of its range per step" in text


def test_cli_report_and_animate(pend_dir, tmp_path, capsys):
    from xaiframe.cli.main import main

    run = tmp_path / "copy"
    shutil.copytree(pend_dir, run)
    assert main(["report", str(run), "--dpi", "30", "--no-animation", "--no-progress"]) == 0  # RUN_DIR/report.html
    assert (run / "report.html").stat().st_size > 10_000
    assert main(["animate", str(run), "--method", "tinytree", "--every", "8", "--dpi", "30",
                 "--out", str(tmp_path / "e.gif"), "--no-progress"]) == 0
    assert (tmp_path / "e.gif").is_file()
    capsys.readouterr()
    assert main(["animate", str(run), "--method", "nope", "--out", str(tmp_path / "e.gif")]) == 2
    assert "method 'nope' has no records" in capsys.readouterr().err


def test_compare_report_writes_the_report(tmp_path, capsys):
    from xaiframe.cli.main import main

    out = tmp_path / "run"
    assert main(["compare", "--explainers", "shap_kernel", "--steps", "4", "--set", "shap_kernel.n_background=10",
                 "--out", str(out), "--report", "--no-progress"]) == 0
    text = (out / "report.html").read_text()
    assert "shap_kernel" in text and text.count("<img ") >= 4


def test_interrupted_run_is_reported(pend_dir, tmp_path):
    from xaiframe.viz import load_run, report_html

    run = tmp_path / "cut"
    shutil.copytree(pend_dir, run)
    (run / "summary.json").unlink()
    meta = json.loads((run / "run.json").read_text())
    meta["finished"] = False
    (run / "run.json").write_text(json.dumps(meta))
    rv = load_run(run)
    assert rv.summary["methods"]["occlusion"]["n"] == len(rv.records["occlusion"])  # summarised from the records
    assert "interrupted run" in report_html(rv, dpi=20, animation=False)


def test_report_with_failed_steps_and_failed_fit(tmp_path):
    from toy import BrokenFitExplainer, FlakyExplainer, ToyCartEnv, toy_policy

    from xaiframe.viz import developer_view, report_html

    run = tmp_path / "toy"
    run_explained(ToyCartEnv(horizon=22), toy_policy(), {"flaky": FlakyExplainer(), "broken": BrokenFitExplainer()},
                  run, progress=False, log=lambda m: None)
    html = report_html(run, dpi=30, animation=False)
    # step 11 (the middle) failed for 'flaky': the views use the nearest explained step instead
    assert "Operator view · flaky · step 10" in html and "step 11" not in html
    assert "failed: RuntimeError: cannot fit on purpose" in html
    fig = developer_view(run, dpi=30)
    line = [ln for ln in fig.axes[0].lines if ln.get_label() == "p"][0]
    assert 11 * 0.1 not in np.round(line.get_xdata(), 9)  # error rows are not drawn


def test_views_read_the_real_plugins_records(tmp_path):
    """The contract with the LMT and counterfactual plugins: their recorded extras draw as the views expect."""
    from xaiframe.plugins import explainers, get_explainer
    from xaiframe.viz import counterfactual_view, load_run, operator_view, tree_path_view
    from xaiframe_envs.plugin import PENDULUM_SPEC

    missing = {"lmt", "cfe"} - set(explainers())
    if missing:
        pytest.skip(f"plugins not installed: {sorted(missing)}")
    made = {n: get_explainer(n)(**PENDULUM_SPEC.explainer_defaults.get(n, {})) for n in ("lmt", "cfe")}
    run_explained(PENDULUM_SPEC.make_env(), PENDULUM_SPEC.load_agent(), made, tmp_path / "run", max_steps=6, seed=2,
                  fit_episodes=1, env_name="pendulum", progress=False, log=lambda m: None)
    rv = load_run(tmp_path / "run")
    ex = rv.extras("lmt", 0, 3)
    fig = tree_path_view(rv, "lmt", 3, dpi=30)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert sum(t.startswith("node ") for t in texts) == len(ex["path"]) > 0
    assert any(t.startswith(f"leaf {ex['leaf']}") for t in texts)
    assert_image(operator_view(rv, "lmt", 3, dpi=30))
    df = rv.method_rows("cfe")
    assert (df["found"].astype(float) > 0).any()
    fig = counterfactual_view(rv, "cfe", dpi=30)  # the first step with a counterfactual
    assert fig.xai_sentence.startswith("If ")
    assert [ln for ln in fig.axes[0].lines if ln.get_label() == "counterfactual"]


# --------------------------------------------------------------------------- broken run folders
def _broken(src: Path, tmp: Path, how: str) -> Path:
    dst = tmp / how
    shutil.copytree(src, dst)
    if how == "no_trajectory":
        (dst / "trajectory.csv").unlink()
    elif how == "no_records":
        (dst / "records" / "occlusion.csv").unlink()
    elif how == "version":
        meta = json.loads((dst / "run.json").read_text())
        meta["format_version"] = 99
        (dst / "run.json").write_text(json.dumps(meta))
    elif how == "no_run_json":
        (dst / "run.json").unlink()
    elif how == "bad_trajectory":
        (dst / "trajectory.csv").write_text("episode,step\n0,0\n")
    return dst


@pytest.mark.parametrize("how, message", [
    ("no_trajectory", "trajectory.csv is missing"),
    ("no_records", "records/occlusion.csv is missing"),
    ("version", "format version 99"),
    ("no_run_json", "run.json is missing"),
    ("bad_trajectory", "trajectory.csv: lacks columns"),
])
def test_broken_run_folders_fail_clearly(pend_dir, tmp_path, capsys, how, message):
    from xaiframe.cli.main import main
    from xaiframe.viz import RunFolderError, developer_view

    bad = _broken(pend_dir, tmp_path, how)
    with pytest.raises(RunFolderError, match=message):
        developer_view(bad)
    assert main(["report", str(bad)]) == 2
    assert message in capsys.readouterr().err


def test_bad_steps_and_methods(pend):
    from xaiframe.viz import attribution_bars, operator_view

    with pytest.raises(ValueError, match="step 999 is not in episode 0"):
        operator_view(pend, "occlusion", 999)
    with pytest.raises(ValueError, match="episode 5 is not in"):
        operator_view(pend, "occlusion", 1, episode=5)
    with pytest.raises(ValueError, match="gives counterfactual explanations"):
        attribution_bars(pend, "nudge", 1)
