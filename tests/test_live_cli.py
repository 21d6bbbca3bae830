"""``xaiframe live`` / ``run_live``: a real short live run on the pendulum, read back by summarize_run, the report
and ``explain --run``; option errors; episodes mode; Ctrl-C.

The runs here are real time (``realtime``): they assert what a run wrote and how its figures add up, never how
fast the machine was - coverage, staleness and the loop's period error move with the load, and belong to
``benchmarks/bench_live.py``.
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings

import pandas as pd
import pytest
from test_plugins import run_cli

from xaiframe.cli.main import main
from xaiframe.run.csv_io import RunFolderWarning
from xaiframe.run.folder import RunFolderNotEmptyError
from xaiframe.run.summarize import summarize_run

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="live mode forks its workers")

PERIOD = 0.05 / 4
#: how long a subprocess may take to start, fit and reach its loop on a loaded machine (seconds; ~5 s idle)
PATIENCE_S = 240


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "run"
    proc = run_cli("live", "--env", "pendulum", "--explainers", "lmt,shap_kernel", "--duration", "3", "--speed", "4",
                   "--baseline-seconds", "1", "--out", str(out), "--no-progress")
    return out, proc


@pytest.mark.realtime
def test_live_cli_prints_the_table(live_run):
    _, proc = live_run
    out = proc.stdout
    assert "pendulum live:" in out and "speed 4 (period 12.5 ms)" in out
    assert "lmt" in out and "shap_kernel" in out and "coverage" in out and "stale p50" in out
    assert "loop alone" in out and "explainers attached" in out
    assert "period error p99 with the explainers minus without" in out
    assert "Traceback" not in proc.stderr


@pytest.mark.realtime
def test_live_summary_has_loop_stats_for_both_phases_and_live_entries(live_run):
    out, _ = live_run
    s = json.loads((out / "summary.json").read_text())
    live = s["live"]
    assert live["period_s"] == pytest.approx(PERIOD) and live["speed"] == pytest.approx(4.0)
    loop = live["loop"]
    assert loop["speed"] == pytest.approx(4.0)
    for phase, seconds in (("baseline", 1.0), ("attached", 3.0)):
        ph = loop[phase]
        # ticks at 12.5 ms for that long (a heavily loaded machine may skip a few: overruns)
        assert ph["ticks"] + ph["ticks_skipped"] == pytest.approx(seconds / PERIOD, abs=2)
        for k in ("period_error_s", "lateness_s"):
            assert set(ph[k]) == {"p50", "p99", "max"}
            assert 0 <= ph[k]["p50"] <= ph[k]["p99"] <= ph[k]["max"]
    assert loop["baseline"]["first_seed"] == 200_000 and loop["attached"]["first_seed"] == 0
    assert s["steps"] == loop["attached"]["steps"] == live["submitted"]
    for m in ("lmt", "shap_kernel"):
        e = s["methods"][m]
        lv = e["live"]
        assert 0 < lv["coverage"] <= 1 and lv["coverage"] == pytest.approx(e["n"] / s["steps"])
        assert lv["explained"] == e["n"] + e["errors"] <= s["steps"]
        assert lv["explained"] + lv["skipped"] <= s["steps"]  # latest-wins: explained or skipped, never twice
        st = lv["staleness_s"]
        assert 0 < st["p50"] <= st["p95"] <= st["p99"] <= st["max"]
        assert st["p50"] >= e["latency_s"]["p50"]  # staleness = waiting + explaining
        assert 0 <= lv["deadline_miss_rate"] <= 1 and lv["deadline_s"] == pytest.approx(PERIOD)
        assert lv["restarts"] == 0 and lv["skipped"] >= 0
        assert e["fit_time_s"] > 0  # the fit time is the loop runner's own (it fits before the session)


@pytest.mark.realtime
def test_live_records_staleness_not_below_latency(live_run):
    out, _ = live_run
    for m in ("lmt", "shap_kernel"):
        df = pd.read_csv(out / "records" / f"{m}.csv")
        ok = df[df["ok"] == 1]
        assert len(ok) > 0
        assert (ok["staleness_s"] >= ok["latency_s"]).all()
        assert {"state_time_ns", "skipped_before", "worker"} <= set(df.columns)
    loop = pd.read_csv(out / "loop.csv")
    assert set(loop["phase"]) == {"baseline", "attached"}
    assert (loop["acted_s"] >= loop["scheduled_s"]).all()  # never acted before its tick


@pytest.mark.realtime
def test_summarize_run_reads_a_live_run_without_missing_steps(live_run):
    out, _ = live_run
    with warnings.catch_warnings():
        warnings.simplefilter("error", RunFolderWarning)  # skipped steps are not "missing"
        s = summarize_run(out)
    assert "missing" not in s["methods"]["shap_kernel"]
    assert s["live"]["loop"]["attached"]["ticks"] == s["steps"]


@pytest.fixture(scope="module")
def sparse_run(live_run, tmp_path_factory):
    """The live run with shap_kernel's records of steps 5-9 gone (as if its worker had skipped them)."""
    src, _ = live_run
    out = tmp_path_factory.mktemp("sparse") / "run"
    shutil.copytree(src, out)
    path = out / "records" / "shap_kernel.csv"
    df = pd.read_csv(path, dtype=str, keep_default_na=False)
    keep = ~(df["episode"].astype(int).eq(0) & df["step"].astype(int).between(5, 9))
    df[keep].to_csv(path, index=False)
    (out / "summary.json").unlink()
    return out


@pytest.mark.realtime
def test_report_of_a_live_run_has_the_live_figures(live_run, tmp_path, capsys):
    out, _ = live_run
    html_path = tmp_path / "r.html"
    assert main(["report", str(out), "--out", str(html_path), "--no-animation", "--no-progress", "--dpi", "40"]) == 0
    html = html_path.read_text()
    for title in ("Live · staleness over time", "Live · coverage", "Live · control loop period error"):
        assert f">{title}</h3><img src='data:image/png;base64," in html, title
    assert "id='live'" in html and "loop alone" in html and "explainers attached" in html
    assert "Not shown" not in html


@pytest.mark.realtime
def test_report_and_explain_on_steps_without_records(sparse_run, tmp_path, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error", RunFolderWarning)
        s = summarize_run(sparse_run)
    assert "missing" not in s["methods"]["shap_kernel"]
    html_path = tmp_path / "r.html"
    assert main(["report", str(sparse_run), "--out", str(html_path), "--step", "7", "--no-animation",
                 "--no-progress", "--dpi", "40"]) == 0
    html = html_path.read_text()
    # shap_kernel has no record of step 7: its single-step views use the nearest explained step
    rec = pd.read_csv(sparse_run / "records" / "shap_kernel.csv")
    steps = rec.loc[(rec["episode"] == 0) & (rec["ok"] == 1), "step"].to_numpy()
    nearest = int(steps[abs(steps - 7).argmin()])
    assert nearest not in range(5, 10)
    assert f"Operator view · shap_kernel · step {nearest}" in html
    assert "Not shown" not in html
    capsys.readouterr()
    assert main(["explain", "--run", str(sparse_run), "--step", "7", "--method", "lmt", "--json"]) == 0
    expl = json.loads(capsys.readouterr().out)
    assert expl["kind"] == "attribution"


@pytest.mark.parametrize("args,message", [
    (["--episodes", "2", "--duration", "3"], "argument --duration: not allowed with argument --episodes"),
    (["--speed", "0"], "--speed: expected a number in (0, 1000], got '0'"),
    (["--speed", "1e9"], "--speed: expected a number in (0, 1000]"),
    (["--duration", "0"], "--duration: expected a number in (0, 86400]"),
    (["--baseline-seconds", "-1"], "--baseline-seconds: expected a number in [0, 3600]"),
    (["--threads-per-worker", "0"], "--threads-per-worker: expected an integer from 1 to"),
    (["--explainers", "lmt,nope"], "unknown explainer 'nope'"),
    (["--explainers", "lmt", "--set", "lime.num_samples=5"], "--set names explainers not in the live run"),
])
def test_live_option_errors_exit_2_with_one_line(args, message, capsys, tmp_path):
    assert main(["live", "--out", str(tmp_path / "r"), *args]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1 and message in lines[0], err
    assert not (tmp_path / "r" / "run.json").exists()


def test_live_help_lists_every_option(capsys):
    with pytest.raises(SystemExit):
        main(["live", "--help"])
    text = capsys.readouterr().out
    for opt in ("--env", "--explainers", "--set", "--speed", "--episodes", "--duration", "--baseline-seconds",
                "--out", "--overwrite", "--seed", "--trust-threshold", "--threads-per-worker", "--tree",
                "--fit-episodes", "--report", "--no-progress"):
        assert opt in text, opt


@pytest.mark.realtime
def test_run_live_episodes_mode_and_folder_checks(tmp_path):
    from xaiframe.live.loop import run_live

    with pytest.raises(ValueError, match="episodes or duration_s, not both"):
        run_live("pendulum", ["lmt"], episodes=1, duration_s=1.0, out_dir=tmp_path / "a")
    with pytest.raises(ValueError, match="speed must be a number"):
        run_live("pendulum", ["lmt"], speed=0, out_dir=tmp_path / "a")
    with pytest.raises(ValueError, match="hang_timeout_s"):
        run_live("pendulum", ["lmt"], hang_timeout_s=-1, out_dir=tmp_path / "a")
    assert not (tmp_path / "a").exists()  # refused before any work
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    said: list[str] = []
    with pytest.raises(RunFolderNotEmptyError):
        run_live("pendulum", ["lmt"], episodes=1, out_dir=busy, progress=False, log=said.append)
    assert not [m for m in said if "fitting" in m or "trajectories" in m], said  # refused before the fitting
    summary, run_dir = run_live("pendulum", ["lmt"], episodes=1, speed=40, out_dir=tmp_path / "ep", seed=3,
                                progress=False, log=lambda m: None, fit_episodes=1, hang_timeout_s=30.0,
                                max_worker_rss_mb=None)
    workers = json.loads((run_dir / "run.json").read_text())["live"]["workers"]
    assert workers["lmt"]["hang_timeout_s"] == 30.0 and workers["lmt"]["max_worker_rss_mb"] is None
    assert summary["episodes"] == 1 and summary["steps"] == 200  # one whole pendulum episode
    assert summary["live"]["loop"]["attached"]["episodes_finished"] == 1
    assert "baseline" not in summary["live"]["loop"]
    assert summary["methods"]["lmt"]["live"]["coverage"] > 0  # it explained (how much is the machine's load)
    traj = pd.read_csv(run_dir / "trajectory.csv")
    assert traj["reward"].notna().all()  # the step's own reward, as offline


@pytest.mark.realtime
def test_ctrl_c_closes_the_session_and_keeps_the_records(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "xaiframe", "live", "--explainers", "lmt", "--duration", "60",
                             "--fit-episodes", "1", "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + PATIENCE_S
        rec = out / "records" / "lmt.csv"
        while time.monotonic() < deadline and proc.poll() is None:
            if rec.is_file() and rec.stat().st_size > 2000:
                break
            time.sleep(0.2)
        assert rec.is_file() and rec.stat().st_size > 2000, "the live run wrote no records"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=PATIENCE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["live"]["loop"]["interrupted"] is True
    assert s["steps"] > 0 and s["methods"]["lmt"]["n"] > 0
    assert json.loads((out / "run.json").read_text())["finished"] is True


@pytest.mark.realtime
@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs CPU affinity and two CPUs")
def test_loop_cpu_reserves_a_cpu_for_the_loop(tmp_path):
    from xaiframe.live.loop import run_live

    allowed = sorted(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match=r"loop_cpu 4096 is not one of this process's CPUs"):
        run_live("pendulum", ["lmt"], loop_cpu=4096, out_dir=tmp_path / "bad")
    assert not (tmp_path / "bad").exists()  # refused before any work
    summary, run_dir = run_live("pendulum", ["lmt"], duration_s=1.0, speed=4, baseline_seconds=0.5,
                                out_dir=tmp_path / "run", progress=False, log=lambda m: None, fit_episodes=1,
                                loop_cpu=allowed[0])
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["live"]["loop_cpu"] == allowed[0] and meta["live"]["worker_cpus"] == allowed[1:]
    assert summary["methods"]["lmt"]["live"]["coverage"] > 0
    assert sorted(os.sched_getaffinity(0)) == allowed  # given back after the run


def test_loop_cpu_error_is_one_line(capsys, tmp_path):
    assert main(["live", "--out", str(tmp_path / "r"), "--loop-cpu", "4096"]) == 2
    err = capsys.readouterr().err
    assert "loop_cpu 4096 is not one of this process's CPUs" in err and len(err.strip().splitlines()) == 1
