"""compare's episodes as backend tasks (``--seeds``, ``--backend ray``; :mod:`xaiframe.run.fanout`).

The explainers are fitted once in the driver, each episode runs as a task and the driver writes its rows into
the one run folder in episode order: the files and the summary's figures must be those of an in-process run of
the same seeds (timestamps and latencies aside), on the local backend and on a local Ray with 2 CPUs bound to
127.0.0.1. A failing episode is listed and the others are written. The Ray tests are skipped when the ray extra
is not installed; the rest runs without it.
"""
from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import toy
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.cli.main import main
from xaiframe.cli.common import seed_list
from xaiframe.distributed import LocalBackend, open_backend
from xaiframe.core.limits import MAX_SEED
from xaiframe.run.episode import AgentStepError
from xaiframe.run.runner import run_explained
from xaiframe.run.summarize import summarize_run

#: summary fields that are timings (they differ between any two runs, local or not)
TIMING_KEYS = {"latency_s", "fit_time_s", "deadline_miss_rate", "seconds_per_step"}
#: record and metrics columns that are timings
TIMING_COLUMNS = {"wall_start_ns", "wall_end_ns", "latency_s", "seconds", "seconds_sensitivity"}
DRIVER_PID = os.getpid()


def figures(value):
    """A summary without its timing fields (NaN made comparable)."""
    if isinstance(value, dict):
        return {k: figures(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [figures(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    return value


def run_files(run_dir: Path) -> dict[str, pd.DataFrame]:
    """Every CSV of a run folder as text cells, without the timing columns: equal frames = equal bytes there."""
    out = {}
    for p in sorted([run_dir / "trajectory.csv", run_dir / "metrics.csv", *(run_dir / "records").glob("*.csv")]):
        if p.exists():
            df = pd.read_csv(p, dtype=str, keep_default_na=False)
            out[p.relative_to(run_dir).as_posix()] = df.drop(columns=[c for c in df.columns if c in TIMING_COLUMNS])
    return out


def assert_same_run(a: Path, b: Path) -> None:
    fa, fb = run_files(a), run_files(b)
    assert list(fa) == list(fb)
    for name in fa:
        pd.testing.assert_frame_equal(fa[name], fb[name], obj=name)
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert figures(sa) == figures(sb)


class StopsAtSeed(ToyCartEnv):
    """A toy environment whose step fails on the episode started from ``bad_seed`` (at step ``at``)."""

    def __init__(self, bad_seed: int, at: int = 2, die: bool = False) -> None:
        super().__init__(horizon=6)
        self.bad_seed, self.at, self.die = bad_seed, at, die
        self._seed = None

    def reset(self, *, seed=None, options=None):
        self._seed = seed
        return super().reset(seed=seed, options=options)

    def step(self, action):
        if self._seed == self.bad_seed and self._t == self.at:
            if self.die and os.getpid() != DRIVER_PID:
                os._exit(3)  # the worker process is lost, on every attempt
            raise RuntimeError("the simulator diverged on purpose")
        return super().step(action)


def toy_run(out: Path, env=None, **kw) -> dict:
    env = ToyCartEnv(horizon=6) if env is None else env
    kw.setdefault("fit_episodes", 1)
    return run_explained(env, toy_policy(), {"exact": ExactLinearExplainer()}, out, progress=False,
                         log=lambda m: None, **kw)


# ----------------------------------------------------------------------------- --seeds, the option
def test_seeds_are_a_range_or_a_comma_list():
    assert seed_list("0-3") == [0, 1, 2, 3]
    assert seed_list("7,3, 5") == [7, 3, 5]
    assert seed_list("0-2,10,20-21") == [0, 1, 2, 10, 20, 21]
    assert seed_list(f"{MAX_SEED}") == [MAX_SEED]


@pytest.mark.parametrize("text, message", [
    ("", "empty seed"), ("1,,2", "empty seed"), ("3-1", "range 3-1 runs backwards; write 1-3"),
    ("0-2,2", "seed 2 is given twice"), ("a", "'a' is not a seed"), ("\u0661", "is not a seed"),
    ("-1", "is not a seed"), ("1.5", "is not a seed"), (f"{MAX_SEED + 1}", "is above"),
    ("0-100000", "more than 100,000 seeds"),
])
def test_bad_seeds_are_one_line_errors(text, message, capsys):
    assert main(["compare", "--seeds", text]) == 2
    err = capsys.readouterr().err
    assert "argument --seeds" in err and message in err and err.count("\n") == 1


@pytest.mark.parametrize("other", [["--seed", "0"], ["--episodes", "2"]])
def test_seeds_replace_seed_and_episodes(other, capsys, tmp_path):
    assert main(["compare", "--seeds", "0,1", *other, "--out", str(tmp_path / "run")]) == 2
    assert "--seeds replaces --seed and --episodes" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_episode_seeds_are_checked_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="episode seed 4 is given twice"):
        toy_run(tmp_path / "a", episode_seeds=[4, 5, 4])
    with pytest.raises(ValueError, match="give episodes or episode_seeds, not both"):
        toy_run(tmp_path / "b", episodes=2, episode_seeds=[4, 5, 6])
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# ----------------------------------------------------------------------------- the local backend
def test_local_backend_writes_the_in_process_run(tmp_path):
    toy_run(tmp_path / "inproc", episodes=3, seed=5)
    toy_run(tmp_path / "local", episode_seeds=[5, 6, 7], seed=5, backend=LocalBackend())
    assert_same_run(tmp_path / "inproc", tmp_path / "local")
    meta = json.loads((tmp_path / "local" / "run.json").read_text())
    assert meta["episode_seeds"] == [5, 6, 7] and meta["finished"]
    assert meta["backend"]["name"] == "local" and meta["backend"]["workers"] == 1
    assert [e["episode"] for e in meta["backend"]["episodes"]] == [0, 1, 2]
    assert "backend" not in json.loads((tmp_path / "inproc" / "run.json").read_text())


def test_episode_i_starts_from_the_ith_seed(tmp_path):
    toy_run(tmp_path / "sorted", episodes=3, seed=5)
    toy_run(tmp_path / "shuffled", episode_seeds=[7, 5, 6], seed=5, backend=LocalBackend())
    a = pd.read_csv(tmp_path / "sorted" / "trajectory.csv")
    b = pd.read_csv(tmp_path / "shuffled" / "trajectory.csv")
    for ep_b, ep_a in enumerate([2, 0, 1]):
        rows_a = a[a.episode == ep_a].drop(columns="episode").reset_index(drop=True)
        rows_b = b[b.episode == ep_b].drop(columns="episode").reset_index(drop=True)
        pd.testing.assert_frame_equal(rows_a, rows_b)
    assert list(b.episode) == sorted(b.episode)  # written in episode order


def test_a_failing_episode_is_listed_and_the_others_are_written(tmp_path):
    summary = toy_run(tmp_path / "run", env=StopsAtSeed(bad_seed=6), episode_seeds=[5, 6, 7],
                      backend=LocalBackend())
    (failed,) = summary["failed_episodes"]
    assert failed["episode"] == 1 and failed["seed"] == 6 and failed["steps_written"] == 2
    assert "the environment failed at episode 1, step 2" in failed["error"] and "diverged" in failed["error"]
    traj = pd.read_csv(tmp_path / "run" / "trajectory.csv")
    assert traj.groupby("episode").size().to_dict() == {0: 6, 1: 2, 2: 6}
    assert summary["steps"] == 14 and summary["methods"]["exact"]["n"] == 14
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["finished"] and meta["failed_episodes"] == summary["failed_episodes"]
    assert summarize_run(tmp_path / "run")["failed_episodes"] == summary["failed_episodes"]
    # in-process (no backend) the same failure still stops the run, as before
    with pytest.raises(AgentStepError, match="episode 1, step 2"):
        toy_run(tmp_path / "inproc", env=StopsAtSeed(bad_seed=6), episodes=3, seed=5)


class InterruptsAtSeed(StopsAtSeed):
    """Ctrl-C while the episode from ``bad_seed`` runs."""

    def step(self, action):
        if self._seed == self.bad_seed and self._t == self.at:
            raise KeyboardInterrupt
        return ToyCartEnv.step(self, action)


def test_an_interrupted_fanned_out_run_keeps_the_episodes_written(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        toy_run(tmp_path / "run", env=InterruptsAtSeed(bad_seed=7), episode_seeds=[5, 6, 7, 8],
                backend=LocalBackend())
    summary = summarize_run(tmp_path / "run")
    assert summary["episodes"] == 2 and summary["steps"] == 12 and not summary["finished"]
    assert summary["methods"]["exact"]["n"] == 12 and "missing" not in summary["methods"]["exact"]


# ----------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_backend():
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'xaiframe[ray]')")
    # Ray's own copy of cloudpickle: the cloudpickle package's registry is not the one Ray uses
    from ray import cloudpickle

    # Ray workers cannot import the test modules: their classes travel by value
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    cloudpickle.register_pickle_by_value(toy)
    with open_backend("ray", workers=2) as backend:
        yield backend
    assert not ray.is_initialized()


def test_ray_writes_the_in_process_run(tmp_path, ray_backend):
    toy_run(tmp_path / "inproc", episodes=3, seed=5)
    toy_run(tmp_path / "ray", episode_seeds=[5, 6, 7], seed=5, backend=ray_backend)
    assert_same_run(tmp_path / "inproc", tmp_path / "ray")
    backend = json.loads((tmp_path / "ray" / "run.json").read_text())["backend"]
    assert backend["name"] == "ray" and backend["workers"] == 2
    assert [e["seed"] for e in backend["episodes"]] == [5, 6, 7]
    assert all(e["worker"].count("/") == 1 and e["worker"] != "local" for e in backend["episodes"])


def test_ray_failing_and_lost_episodes(tmp_path, ray_backend):
    summary = toy_run(tmp_path / "raised", env=StopsAtSeed(bad_seed=6), episode_seeds=[5, 6, 7],
                      backend=ray_backend)
    assert [(e["episode"], e["steps_written"]) for e in summary["failed_episodes"]] == [(1, 2)]
    summary = toy_run(tmp_path / "lost", env=StopsAtSeed(bad_seed=6, die=True), episode_seeds=[5, 6, 7],
                      backend=ray_backend)
    (failed,) = summary["failed_episodes"]
    assert failed["episode"] == 1 and failed["steps_written"] == 0 and failed["attempts"] == 2  # retried once
    traj = pd.read_csv(tmp_path / "lost" / "trajectory.csv")
    assert traj.groupby("episode").size().to_dict() == {0: 6, 2: 6}
    assert summary["methods"]["exact"]["n"] == 12 and summary["finished"]


def test_compare_on_ray_equals_local_runs_of_the_same_seeds(tmp_path, ray_backend, capsys):
    """The pendulum with a surrogate (trust columns), a counterfactual method, LIME (BLAS-heavy: a worker with
    other thread counts differs in the last bits) as the fallback of the untrusted steps, and the metrics."""
    common = ["compare", "--explainers", "lmt,cfe,lime", "--fallback", "lime", "--trust-threshold", "1",
              "--steps", "5", "--fit-episodes", "1", "--no-progress"]
    runs = {"episodes": ["--seed", "0", "--episodes", "2"], "local": ["--seeds", "0,1"],
            "ray": ["--seeds", "0-1", "--backend", "ray"]}
    for name, extra in runs.items():
        assert main([*common, *extra, "--out", str(tmp_path / name)]) == 0, capsys.readouterr().err
    fallback = pd.read_csv(tmp_path / "ray" / "records" / "lmt_fallback.csv")
    assert len(fallback) > 0  # the fallback rows are compared too
    assert_same_run(tmp_path / "episodes", tmp_path / "local")
    assert_same_run(tmp_path / "local", tmp_path / "ray")
    meta = json.loads((tmp_path / "ray" / "run.json").read_text())
    assert meta["backend"]["name"] == "ray" and meta["episode_seeds"] == [0, 1] and meta["seed"] == 0
    # the folder reads back as any run: summarize_run gives its summary.json, report writes its page
    stored = json.loads((tmp_path / "ray" / "summary.json").read_text())
    assert figures(summarize_run(tmp_path / "ray")) == figures(stored)
    assert stored["methods"]["lime"]["faithfulness"]["steps"] == 10  # the metrics were measured and compared
    assert np.isfinite(stored["methods"]["lime"]["faithfulness"]["correlation"])
    assert main(["report", str(tmp_path / "ray"), "--no-progress"]) == 0
    assert (tmp_path / "ray" / "report.html").stat().st_size > 1000
