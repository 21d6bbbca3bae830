"""Honest defaults for own agents (issue 26 item 3).

- Long work shows progress in a log, not only on a terminal: plain lines at an interval (a fake clock here),
  nothing for work that ends before the first interval, and a stage expected to take over 30 s announced.
- An own agent's default methods leave out the ones that train a model for it first (``shap_amortized``)
  unless their weights are at hand; naming them includes them.
- ``time_budget_s="auto"`` in a live session shares the period among the workers that keep a core busy: a
  ``light`` worker (a tree look-up) is not counted, and more busy workers than cores is said on the log.
- ``live --from-run RUN`` reuses the fitted state a run saved instead of fitting again.
"""
from __future__ import annotations

import argparse
import io
import json

import numpy as np
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.cli.main import main
from xaiframe.cli.runs import run_explainers
from xaiframe.core.explainer import ExplainerTags
from xaiframe.core.explanation import AttributionExplanation
from xaiframe.core.progress import LineProgress, announce, format_duration, progress_bar
from xaiframe.live import LiveSession, auto_budget
from xaiframe.plugins import get_environment

PATIENCE_S = 60.0


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_lines_come_at_the_interval_with_the_time_left_and_a_last_line():
    clock, out = _Clock(), io.StringIO()
    bar = LineProgress(1200, "coalition values", "state", out, every_s=10.0, clock=clock)
    for _ in range(4):  # 4 updates within 9 s: no line yet
        clock.t += 2.25
        bar.update(30)
    assert out.getvalue() == ""
    clock.t += 1.0  # 10 s after the start, 150 of 1,200 done
    bar.update(30)
    bar.set_postfix(loss="0.12")
    clock.t += 5.0
    bar.update(30)  # 5 s after the last line: none
    lines = out.getvalue().splitlines()
    assert lines == ["coalition values: 150/1,200 state (12 %), 10 s elapsed, ~1 min 10 s left"]
    bar.close()
    bar.close()  # once only
    lines = out.getvalue().splitlines()
    assert lines[1] == "coalition values: 180/1,200 state (15 %), 15 s elapsed, done (loss=0.12)"
    assert len(lines) == 2


def test_short_work_leaves_no_line_and_a_terminal_gets_a_bar():
    clock, out = _Clock(), io.StringIO()
    with LineProgress(10, "quick", clock=clock, file=out) as bar:
        for _ in range(10):
            clock.t += 0.5
            bar.update(1)
    assert out.getvalue() == ""
    assert isinstance(progress_bar(5, "x", True, file=io.StringIO()), LineProgress)
    assert isinstance(progress_bar(5, "x", None, file=io.StringIO()), LineProgress)
    off = progress_bar(5, "x", False, file=io.StringIO())
    assert not isinstance(off, LineProgress)
    off.update(3)
    off.close()

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    bar = progress_bar(5, "x", True, file=Tty())
    assert type(bar).__module__.startswith("tqdm")
    bar.close()


def test_long_work_is_announced_with_its_expected_time_and_short_work_is_not():
    out = io.StringIO()
    assert not announce("amortized SHAP: coalition values", 12.0, True, file=out)
    assert not announce("amortized SHAP: coalition values", 600.0, False, file=out)
    assert out.getvalue() == ""
    assert announce("amortized SHAP: coalition values", 854.0, None, file=out)
    assert out.getvalue() == "amortized SHAP: coalition values: expected to take about 14 min 14 s\n"
    assert [format_duration(s) for s in (0.4, 59.6, 61, 3600 * 2 + 125)] == ["0 s", "60 s", "1 min 1 s", "2 h 2 min"]


# ------------------------------------------------------------------------------ default methods of an own agent
def _args(explainers=None, sets=None, own=True) -> argparse.Namespace:
    return argparse.Namespace(explainers=explainers, set=sets, own_agent_meta={"gym_id": "Hopper-v5"} if own else None)


def test_an_own_agents_defaults_leave_out_methods_that_train_unless_their_weights_are_at_hand(capsys):
    spec = get_environment("pendulum")
    everything = run_explainers(_args(own=False), spec)
    assert "shap_amortized" in everything  # an installed environment: its shipped weights, nothing to train
    assert capsys.readouterr().err == ""
    mine = run_explainers(_args(), spec)
    assert mine == [n for n in everything if n != "shap_amortized"]
    err = capsys.readouterr().err
    assert "left out of your agent's default methods" in err and "shap_amortized" in err and "--explainers" in err
    assert run_explainers(_args(explainers=["lmt", "shap_amortized"]), spec) == ["lmt", "shap_amortized"]
    assert run_explainers(_args(sets=["shap_amortized.weights_path=w.npz"]), spec) == everything
    assert run_explainers(_args(), spec, saved=["shap_amortized"]) == everything
    assert capsys.readouterr().err == ""


# ------------------------------------------------------------------------------ auto budgets in a live session
class _Light(ExactLinearExplainer):
    name = "toy_light"
    tags = ExplainerTags(kind="attribution", light=True)


class _Auto(ExactLinearExplainer):
    """Says in its extras the budget its worker gave it."""

    name = "toy_auto"

    def __init__(self, n_background: int = 20, random_state: int | None = 0, time_budget_s="auto") -> None:
        super().__init__(n_background, random_state)
        self.time_budget_s = time_budget_s

    def _explain(self, x) -> AttributionExplanation:
        e = super()._explain(x)
        e.extras["budget"] = self.time_budget_s
        return e


def test_auto_budgets_count_only_the_workers_that_keep_a_core_busy(tmp_path):
    logs: list[str] = []
    explainers = {"light": _Light(), "auto_a": _Auto(), "auto_b": _Auto()}
    s = LiveSession(toy_policy(), ToyCartEnv(), explainers, tmp_path / "run", period_s=0.5, cpus=(0,), log=logs.append)
    try:
        want = auto_budget(0.5, 2, 1)  # two busy workers on one core: 0.8 x 0.5 / 2
        assert s.auto_budget_s == pytest.approx(want) and want == pytest.approx(0.2)
        got = s.wait(s.submit(np.array([0.1, 0.0])), timeout=PATIENCE_S)
        assert got["auto_a"].explanation.extras["budget"] == pytest.approx(want)
        assert got["auto_b"].explanation.extras["budget"] == pytest.approx(want)
    finally:
        s.close(timeout=PATIENCE_S)
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["live"]["busy_workers"] == ["auto_a", "auto_b"] and meta["live"]["light_workers"] == ["light"]
    assert meta["live"]["auto_budget_s"] == pytest.approx(want)
    assert meta["methods"]["auto_a"]["time_budget_s"] == pytest.approx(want)
    warning = [m for m in logs if "busy explainer worker(s)" in m]
    assert len(warning) == 1 and "auto_a, auto_b" in warning[0] and "1 core(s)" in warning[0]


def test_light_workers_alone_on_enough_cores_give_no_warning(tmp_path):
    logs: list[str] = []
    s = LiveSession(toy_policy(), ToyCartEnv(), {"a": _Light(), "b": _Light()}, None, period_s=0.5, cpus=(0,),
                    log=logs.append)
    try:
        assert s.auto_budget_s == pytest.approx(auto_budget(0.5, 1, 1))
    finally:
        s.close(timeout=PATIENCE_S)
    assert not [m for m in logs if "busy explainer worker(s)" in m]


# ------------------------------------------------------------------------------ live --from-run
def test_live_reuses_the_fitted_state_a_run_saved(tmp_path, capsys):
    run = tmp_path / "compare"
    assert main(["compare", "--explainers", "lmt", "--steps", "5", "--out", str(run), "--metrics", "none",
                 "--no-progress"]) == 0
    saved = json.loads((run / "run.json").read_text())["methods"]["lmt"]["reload_params"]
    assert saved["tree_path"].startswith("fitted/")
    capsys.readouterr()
    live = tmp_path / "live"
    assert main(["live", "--from-run", str(run), "--explainers", "lmt", "--episodes", "1", "--speed", "50",
                 "--out", str(live), "--no-progress"]) == 0
    assert f"reusing the fitted state {run} saved for lmt" in capsys.readouterr().err
    params = json.loads((live / "run.json").read_text())["methods"]["lmt"]["params"]
    assert params["tree_path"] == str((run / saved["tree_path"]).resolve())

    assert main(["live", "--from-run", str(run), "--env", "docking", "--explainers", "lmt", "--episodes", "1",
                 "--out", str(tmp_path / "other"), "--no-progress"]) == 2
    assert "is a run of 'pendulum', not of 'docking'" in capsys.readouterr().err
