"""The CLI: one-line errors with exit code 2 for bad input, and a real short comparison."""
import json

import pytest
from test_plugins import run_cli

from xaiframe.cli.main import main


@pytest.mark.parametrize("args,message", [
    (["compare", "--env", "nope"], "unknown environment 'nope'; installed:"),
    (["compare", "--explainers", "shap_kernel,nope"], "unknown explainer 'nope'; installed:"),
    (["compare", "--episodes", "0"], "expected an integer from 1 to 100,000, got 0"),
    (["compare", "--steps", "many"], "expected an integer from 1 to 1,000,000, got 'many'"),
    (["compare", "--seed", "1.5"], "--seed: expected an integer from 0 to"),
    (["compare", "--set", "lime"], "--set expects METHOD.PARAM=VALUE"),
    (["compare", "--explainers", "lime", "--set", "lmt.max_leaves=3"], "--set names explainers not in the comparison"),
    (["compare", "--out", "/proc/xaiframe-cannot-write"], "cannot write to run folder"),
    (["compare", "--tree", "/nonexistent/tree.json"], "tree file /nonexistent/tree.json not found"),
    (["evaluate-agent", "--episodes", "-3"], "expected an integer from 1 to"),
    (["explain", "--method", "lime", "--state", "1,2"], "must have 3 values, got 2"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_is_one_line_exit_2(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1, err
    assert message in lines[0]
    assert "Traceback" not in err


def test_bad_input_from_the_real_command_line():
    proc = run_cli("compare", "--env", "nope", check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("xaiframe: error: unknown environment 'nope'")


def test_bad_explainer_parameter_is_one_line(tmp_path):
    proc = run_cli("compare", "--explainers", "lime", "--set", "lime.num_samples=-5", "--steps", "2",
                   "--out", str(tmp_path), "--no-progress", check=False)
    # a value the user typed is checked before any work: one line, exit 2, no run folder written
    assert proc.returncode == 2 and "num_samples" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run.json").exists()


def test_compare_short_run_writes_summary(tmp_path):
    proc = run_cli("compare", "--explainers", "shap_kernel,lime", "--steps", "4", "--out", str(tmp_path),
                   "--set", "lime.num_samples=300", "--set", "shap_kernel.n_background=10", "--no-progress")
    assert "shap_kernel" in proc.stdout and "p95" in proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {"env", "agent", "episodes", "steps", "control_period_s", "methods"} <= set(summary)
    assert summary["env"] == "pendulum" and summary["steps"] == 4
    for name in ("shap_kernel", "lime"):
        m = summary["methods"][name]
        assert m["kind"] == "attribution" and m["n"] == 4 and m["errors"] == 0
        assert {"mean", "p50", "p95", "p99", "max"} == set(m["latency_s"])
        assert 0.0 <= m["deadline_miss_rate"] <= 1.0
        assert {"mean_abs_change", "lipschitz_median"} == set(m["smoothness"])


def test_evaluate_agent_json():
    proc = run_cli("evaluate-agent", "--episodes", "2", "--json", "--no-progress")
    result = json.loads(proc.stdout)
    assert result["episodes"] == 2 and {"mean_return", "std_return"} <= set(result)
    assert result["mean_return"] < 0  # pendulum rewards are never positive
