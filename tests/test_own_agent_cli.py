"""Your own SB3 agent on a gymnasium task from the command line: compare, then explain --run in a new process."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "xaiframe", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.fixture(scope="module")
def sac_zip(tmp_path_factory):
    from stable_baselines3 import SAC

    path = tmp_path_factory.mktemp("agent") / "sac.zip"
    model = SAC("MlpPolicy", "Pendulum-v1", learning_starts=50, seed=0, verbose=0,
                policy_kwargs={"net_arch": [16, 16]})
    model.learn(120)
    model.save(path)
    return path


def test_compare_on_an_sb3_zip_then_explain_the_run_elsewhere(sac_zip, tmp_path):
    run = tmp_path / "run"
    proc = _cli("compare", "--gym-id", "Pendulum-v1", "--agent", str(sac_zip), "--algo", "sac", "--explainers",
                "lmt,shap_kernel", "--steps", "12", "--out", str(run), "--no-progress", "--metrics", "none",
                "--set", "lmt.max_leaves=16", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((run / "run.json").read_text())
    assert meta["env"] == "gym_pendulum_v1" and "nothing unpickled" in meta["agent"]
    assert meta["own_agent"]["gym_id"] == "Pendulum-v1" and os.path.isabs(meta["own_agent"]["agent"])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 12 and summary["methods"]["lmt"]["n"] == 12
    # a new process in another folder: the environment and agent are rebuilt from run.json's own_agent
    other = tmp_path / "elsewhere"
    other.mkdir()
    proc = _cli("explain", "--run", str(run), "--step", "3", "--method", "shap_kernel", "--json", cwd=other)
    assert proc.returncode == 0, proc.stderr
    expl = json.loads(proc.stdout)
    assert expl["feature_names"] == ["obs0", "obs1", "obs2"] and expl["output_names"] == ["act0"]
    rec_state = [float(v) for v in expl["state"]]
    assert len(rec_state) == 3


def test_env_and_gym_id_together_are_refused(sac_zip, tmp_path):
    proc = _cli("compare", "--env", "pendulum", "--gym-id", "Pendulum-v1", "--agent", str(sac_zip), cwd=tmp_path)
    assert proc.returncode == 2 and "not both" in proc.stderr
    proc = _cli("compare", "--gym-id", "Pendulum-v1", cwd=tmp_path)
    assert proc.returncode == 2 and "--gym-id needs --agent" in proc.stderr


def test_build_tree_for_an_own_agent(sac_zip, tmp_path):
    tree = tmp_path / "tree.json"
    proc = _cli("build-tree", "--gym-id", "Pendulum-v1", "--agent", str(sac_zip), "--algo", "sac", "--leaves", "8",
                "--samples", "3000", "--episodes", "1", "--out", str(tree), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(tree.read_text())
    assert doc["feature_names"] == ["obs0", "obs1", "obs2"] and doc["output_names"] == ["act0"]
