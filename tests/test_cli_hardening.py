"""The CLI's promise, case by case: bad input is one line on stderr with exit code 2, before any work.

Each case here was seen to print a traceback, hang, or be accepted with exit 0.
Cases run in-process through ``main`` (fast: they fail before fitting anything);
the few that need a run folder share one short pendulum run.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_plugins import run_cli

from xaiframe.cli.parser import build_parser
from xaiframe.cli.main import main

HUGE = "1" + "0" * 30
LONG = "t" * 10_000


def _one_line_error(capsys, args, code=2):
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == code, (args, rc, err)
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1, (args, err)
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def afile(tmp_path):
    p = tmp_path / "afile.txt"
    p.write_text("not a tree\n")
    return p


NUMBER_CASES = [
    (["compare", "--explainers", "lmt", "--steps", "5", "--seed", "-1"], "--seed"),
    (["compare", "--seed", HUGE], "--seed"),
    (["compare", "--episodes", HUGE], "--episodes"),
    (["compare", "--fit-episodes", HUGE], "--fit-episodes"),
    (["compare", "--steps", HUGE], "--steps"),
    (["compare", "--steps", "0"], "--steps"),
    (["compare", "--seed", "1.5"], "--seed"),
    (["compare", "--seed", "١٢"], "--seed"),  # Arabic-Indic digits are not a seed
    (["--threads", HUGE, "envs"], "--threads"),
    (["envs", "--threads", "0"], "--threads"),
    (["evaluate-agent", "--seed", "-1"], "--seed"),
    (["evaluate-agent", "--episodes", HUGE], "--episodes"),
    (["build-tree", "--seeds", HUGE], "--seeds"),
    (["build-tree", "--iterations", HUGE], "--iterations"),
    (["build-tree", "--episodes", HUGE], "--episodes"),
    (["build-tree", "--jobs", "0"], "--jobs"),
    (["build-tree", "--traj-share", "nan"], "--traj-share"),
    (["report", "RUN", "--dpi", "1e30"], "--dpi"),
    (["report", "RUN", "--dpi", "nan"], "--dpi"),
    (["animate", "RUN", "--method", "lmt", "--fps", "inf"], "--fps"),
    (["animate", "RUN", "--method", "lmt", "--fps", "0"], "--fps"),
    (["animate", "RUN", "--method", "lmt", "--max-frames", HUGE], "--max-frames"),
    (["explain", "--method", "lmt", "--run", "RUN", "--step", "-1"], "--step"),
]


@pytest.mark.parametrize("args,flag", NUMBER_CASES)
def test_numbers_are_bounded_before_any_work(args, flag, capsys):
    line = _one_line_error(capsys, args)
    assert flag in line


@pytest.mark.parametrize("args,message", [
    (["compare", "--tree", LONG], "file name is too long"),
    (["explain", "--method", "lmt", "--tree", LONG, "--state", "1,0,0"], "file name is too long"),
    (["compare", "--out", "{afile}/run"], "a file"),
    (["report", "RUN", "--out", "{afile}/r.html"], "a part of the path is a file"),
    (["report", "RUN", "--out", "/tmp/" + "r" * 300 + ".html"], "file name is too long"),
    (["animate", "RUN", "--method", "lmt", "--out", "{afile}/a.gif"], "a part of the path is a file"),
    (["animate", "RUN", "--method", "lmt", "--out", "/tmp/" + "a" * 300 + ".gif"], "file name is too long"),
    (["animate", "RUN", "--method", "../../outside"], "not a method name"),
    (["build-tree", "--out", "/tmp/" + "b" * 300 + ".json"], "file name is too long"),
    (["build-tree", "--out", "{afile}/t.json"], "a part of the path is a file"),
    (["build-tree", "--ofs", "0:x;0:y"], "depth 0 is given twice"),
    (["build-tree", "--exclude", "x,y,theta_dot"], "leaves no feature"),
    (["build-tree", "--exclude", "nosuch"], "unknown feature 'nosuch'"),
    (["train-agent", "--out", ""], "empty string"),
    (["compare", "--out", ""], "empty string"),
    (["explain", "--env", "", "--method", "lmt", "--state", "1,0,0"], "empty string"),
    (["report", "RUN", "--out", ""], "empty string"),
    (["compare", "--explainers", "lmt,lmt"], "named twice"),
    (["build-tree", "--ofs", "١:x"], "not an integer"),
    (["build-tree", "--weights", "torque=١"], "--weights"),
    (["build-tree", "--weights", "torque=1,torque=2"], "twice"),
    (["build-tree", "--exclude", "x,x"], "twice"),
    (["build-tree", "--ofs", "0:x,x"], "twice"),
    (["animate", "RUN", "--method", "lmt", "--fps", "1e-300"], "--fps"),
    (["explain", "--method", "lmt", "--state", "١,٢,٣"], "--state"),
    (["explain", "--method", "lmt", "--state", "nan,0,0"], "finite"),
    (["explain", "--method", "lmt", "--state", "1,0"], "3 values"),
    (["explain", "--method", "lmt", "--set", "nosuch.x=1", "--state", "1,0,0"], "nosuch"),
    (["explain", "--method", "lmt", "--set", "lmt.nosuch=1", "--state", "1,0,0"], "no parameter 'nosuch'"),
    (["explain", "--method", "lmt", "--state", "1,0,0", "--step", "3"], "--step and --episode go with --run"),
    (["compare", "--set", "lmt.max_leaves=3", "--set", "lmt.max_leaves=4", "--explainers", "lmt"], "twice"),
])
def test_paths_and_values_are_checked_before_any_work(args, message, capsys, afile):
    args = [a.replace("{afile}", str(afile)) for a in args]
    assert message in _one_line_error(capsys, args)


def test_train_agent_never_writes_into_the_package_without_force(capsys):
    import xaiframe_envs

    agents = Path(xaiframe_envs.__file__).parent / "agents"
    before = {p.name: p.stat().st_mtime_ns for p in agents.iterdir()}
    line = _one_line_error(capsys, ["train-agent", "--out", str(agents), "--timesteps", "64", "--no-progress"])
    assert "inside the installed package" in line and "--force" in line
    assert {p.name: p.stat().st_mtime_ns for p in agents.iterdir()} == before


def test_build_tree_never_writes_into_the_package_without_force(capsys):
    import xaiframe_lmt

    target = Path(xaiframe_lmt.__file__).parent / "trees" / "pendulum.json"
    line = _one_line_error(capsys, ["build-tree", "--out", str(target)])
    assert "inside the installed package" in line


def test_global_options_after_the_command_and_version(capsys):
    assert main(["envs", "--threads", "2"]) == 0
    assert main(["plugins", "--debug"]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    import xaiframe

    assert capsys.readouterr().out.strip() == f"xaiframe {xaiframe.__version__}"


def test_debug_after_the_command_shows_the_traceback():
    proc = run_cli("compare", "--env", "nope", "--debug", check=False)
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "UsageError" in proc.stderr


def _subparsers(parser):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return {}


def test_every_option_has_help_and_says_its_default():
    import argparse

    parser = build_parser()
    missing = []
    for name, sub in _subparsers(parser).items():
        formatter = sub._get_formatter()
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction) or not action.option_strings:
                continue
            text = formatter._expand_help(action) if action.help else ""
            if not text:
                missing.append(f"{name} {action.option_strings[0]}: no help")
            elif action.default not in (None, False, argparse.SUPPRESS) and "default" not in text.lower():
                missing.append(f"{name} {action.option_strings[0]}: default {action.default!r} not shown")
            elif action.default is None and action.required is False and action.nargs is None \
                    and action.const is None and "default" not in text.lower():
                missing.append(f"{name} {action.option_strings[0]}: does not say what happens by default")
    assert not missing, "\n".join(missing)


def test_plugins_list_is_stable_and_sorted():
    outs = {run_cli("plugins").stdout for _ in range(2)}
    assert len(outs) == 1
    names = [ln.split()[0] for ln in outs.pop().splitlines()[2:]]
    explainers = names[:4]
    assert explainers == sorted(explainers)


def test_tables_widen_for_long_names():
    from xaiframe.run.tables import table_lines

    lines = table_lines(["name", "type"], [["gradient_x_inputexplainer", "explainer"], ["lmt", "explainer"]])
    assert lines[2].split() == ["gradient_x_inputexplainer", "explainer"]
    assert lines[2].index("explainer", len("gradient_x_inputexplainer")) == lines[3].index("explainer")


def test_evaluate_agent_text_output_separates_keys_and_values():
    proc = run_cli("evaluate-agent", "--episodes", "1", "--no-progress")
    for line in proc.stdout.strip().splitlines():
        key, value = line.split(None, 1)
        assert value.strip(), line
    assert any(ln.split()[0] == "mean_final_angle_deg" for ln in proc.stdout.splitlines())


# ------------------------------------------------------------------ flows that need a run folder
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    proc = run_cli("compare", "--explainers", "lmt,cfe", "--steps", "6", "--out", str(out), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    return out


def test_explain_run_needs_a_step(run_dir, capsys):
    line = _one_line_error(capsys, ["explain", "--method", "lmt", "--run", str(run_dir)])
    assert "--step" in line


def test_explain_run_uses_the_runs_environment_and_saved_tree(run_dir):
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["methods"]["lmt"]["reload_params"]["tree_path"].startswith("fitted/")
    proc = run_cli("explain", "--method", "lmt", "--run", str(run_dir), "--step", "3", "--json")
    assert "from the run folder" in proc.stderr
    expl = json.loads(proc.stdout)
    import pandas as pd

    rec = pd.read_csv(run_dir / "records" / "lmt.csv")
    row = rec[rec["step"] == 3].iloc[0]
    cols = [c for c in rec.columns if c.startswith("attr.")]
    assert [float(row[c]) for c in cols] == pytest.approx(sum(expl["attributions"], []), abs=1e-12)


def test_explain_run_rejects_another_environment(run_dir, capsys):
    line = _one_line_error(capsys, ["explain", "--method", "lmt", "--run", str(run_dir), "--step", "1",
                                    "--env", "docking"])
    assert "run of 'pendulum'" in line


def test_explain_run_with_an_empty_trajectory(run_dir, tmp_path, capsys):
    bad = tmp_path / "run"
    shutil.copytree(run_dir, bad)
    (bad / "trajectory.csv").write_text("")
    line = _one_line_error(capsys, ["explain", "--method", "lmt", "--run", str(bad), "--step", "1"])
    assert "trajectory.csv" in line


def test_explain_warns_about_a_state_out_of_range():
    proc = run_cli("explain", "--method", "lmt", "--state", "5,5,100")
    assert "outside the environment's valid state ranges" in proc.stderr and "theta_dot=100" in proc.stderr


@pytest.mark.parametrize("args,message", [
    (["--dpi", "1e30"], "--dpi"),
    (["--step", "999"], "step 999 is not in episode 0"),
    (["--episode", "7"], "episode 7"),
])
def test_report_bad_options(run_dir, args, message, capsys):
    assert message in _one_line_error(capsys, ["report", str(run_dir), "--no-progress", "--no-animation", *args])


def test_report_on_a_read_only_folder(run_dir, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=16k", "none", str(ro)], capture_output=True).returncode:
        pytest.skip("cannot mount a read-only tmpfs here")
    try:
        line = _one_line_error(capsys, ["report", str(run_dir), "--out", str(ro / "r.html"), "--no-progress"])
        assert "read-only" in line
        line = _one_line_error(capsys, ["animate", str(run_dir), "--method", "lmt", "--out", str(ro / "a.gif"),
                                        "--no-progress"])
        assert "read-only" in line
    finally:
        subprocess.run(["umount", str(ro)], capture_output=True)


def test_report_on_a_full_disk_leaves_no_temp_file(run_dir, tmp_path, capsys):
    full = tmp_path / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "none", str(full)], capture_output=True).returncode:
        pytest.skip("cannot mount a tiny tmpfs here")
    try:
        line = _one_line_error(capsys, ["report", str(run_dir), "--out", str(full / "r.html"), "--no-progress",
                                        "--no-animation"])
        assert "space" in line.lower()
        assert list(full.iterdir()) == []
    finally:
        subprocess.run(["umount", str(full)], capture_output=True)


def test_report_step_moves_the_single_step_views(run_dir):
    html = run_cli("report", str(run_dir), "--step", "2", "--no-progress", "--no-animation", "--out",
                   str(run_dir / "r2.html")).stdout
    text = Path(html.strip()).read_text()
    assert "Operator view · lmt · step 2" in text
    assert "found " in text and "valid " in text and "feasible " in text  # one vocabulary with the CLI table


def test_compare_refuses_a_used_run_folder_without_overwrite(run_dir, tmp_path, capsys):
    used = tmp_path / "used"
    shutil.copytree(run_dir, used)
    line = _one_line_error(capsys, ["compare", "--explainers", "lmt", "--steps", "2", "--out", str(used),
                                    "--no-progress"])
    assert "--overwrite" in line or "overwrite" in line


def test_tree_from_build_tree_serves_lmt_and_cfe(tmp_path):
    tree = tmp_path / "t.json"
    run_cli("build-tree", "--env", "pendulum", "--leaves", "64", "--episodes", "3", "--out", str(tree),
            "--no-progress")
    out = tmp_path / "run"
    proc = run_cli("compare", "--tree", str(tree), "--explainers", "lmt,cfe", "--steps", "5", "--out", str(out),
                   "--no-progress", check=False)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"]["cfe"]["n"] == 5 and summary["methods"]["lmt"]["n"] == 5


def test_set_feature_map_none_is_accepted(tmp_path):
    proc = run_cli("compare", "--explainers", "cfe", "--set", "cfe.feature_map=none", "--set", "cfe.max_leaves=32",
                   "--steps", "3", "--out", str(tmp_path / "r"), "--no-progress", "--fit-episodes", "2", check=False)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("value", ["0", "abc", "NaN", "[1]", "-5", "1e400", "true"])
def test_bad_set_values_are_refused_before_any_work(value, tmp_path, capsys):
    out = tmp_path / "r"
    line = _one_line_error(capsys, ["compare", "--explainers", "lmt", "--set", f"lmt.max_leaves={value}",
                                    "--out", str(out), "--no-progress"])
    assert "max_leaves" in line
    assert not (out / "run.json").exists()


def test_a_failing_plugin_gives_exit_3_and_its_first_error(tmp_path):
    plugin = tmp_path / "failing_plugin.py"
    plugin.write_text(
        "import numpy as np\nimport xaiframe\nfrom xaiframe import Explainer\n"
        "class Broken(Explainer):\n    name = 'broken'\n"
        "    def _fit(self, bb, data):\n        pass\n"
        "    def _explain(self, x):\n        raise RuntimeError('sensor model missing')\n"
        "@xaiframe.hookimpl\ndef register_explainers(register):\n    register(Broken)\n")
    code = ("import sys; sys.path.insert(0, %r); import failing_plugin; from xaiframe.plugins import register_plugin; "
            "register_plugin(failing_plugin, 'failing'); from xaiframe.cli.main import main; sys.exit(main(sys.argv[1:]))"
            % str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", code, "compare", "--explainers", "lmt,broken", "--steps", "3",
                           "--out", str(tmp_path / "r"), "--no-progress"], capture_output=True, text=True,
                          timeout=300, env={**os.environ})
    assert proc.returncode == 3, proc.stderr
    assert "sensor model missing" in proc.stdout
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("args", [
    ["report", "RUN", "--out", "{pkg}/r.html"],
    ["animate", "RUN", "--method", "lmt", "--out", "{pkg}/x.gif"],
    ["compare", "--explainers", "lmt", "--steps", "2", "--out", "{pkg}/run"],
])
def test_no_output_lands_in_the_installed_package(args, capsys):
    import xaiframe_envs

    pkg = Path(xaiframe_envs.__file__).parent / "agents"
    before = sorted(p.name for p in pkg.iterdir())
    line = _one_line_error(capsys, [a.replace("{pkg}", str(pkg)) for a in args])
    assert "inside the installed package" in line
    assert sorted(p.name for p in pkg.iterdir()) == before


@pytest.mark.parametrize("setting,message", [
    ('lmt.ofs={"0": ["nope"]}', "unknown feature 'nope'"),
    ('lmt.exclude_features=["x", "y", "theta_dot"]', "leaves no feature"),
    ("lmt.output_weights=[1, 2]", "2 weights for 1 outputs"),
    ('lmt.feature_groups={"g": ["nope"]}', "unknown feature 'nope'"),
    ("lmt.max_leaves=" + "9" * 5000, "max_leaves"),
    ('shap_kernel.l1_reg="num_features(100)"', "more features than there are"),
    ("cfe.target=[1, 2]", "target must have 1 entries"),
])
def test_set_values_naming_features_are_checked_against_the_environment_first(setting, message, tmp_path, capsys):
    method = setting.split(".")[0]
    out = tmp_path / "r"
    line = _one_line_error(capsys, ["compare", "--explainers", method, "--set", setting, "--out", str(out),
                                    "--no-progress"])
    assert message in line and not (out / "run.json").exists()


def test_metrics_set_reaches_the_run_and_is_checked(tmp_path, capsys):
    import json

    out = tmp_path / "r"
    assert main(["compare", "--explainers", "lmt", "--steps", "3", "--out", str(out), "--no-progress",
                 "--metrics-set", "infidelity_perturbation=gaussian", "--metrics-set", "infidelity_sigma=0.2"]) == 0
    params = json.loads((out / "run.json").read_text())["metrics"]["parameters"]
    assert params["infidelity_perturbation"] == "gaussian" and params["infidelity_sigma"] == 0.2
    capsys.readouterr()
    for bad, msg in ((["--metrics-set", "nope=1"], "PARAM one of"), (["--metrics-set", "infidelity_sigma=-1"], "positive"),
                     (["--metrics", "none", "--metrics-set", "n_subsets=5"], "--metrics none")):
        assert msg in _one_line_error(capsys, ["compare", "--explainers", "lmt", *bad])
