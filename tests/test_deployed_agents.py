"""Deployed formats as agents (ONNX through onnxruntime, TorchScript) and ``export-agent``'s ONNX round trip."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from xaiframe.agents.deployed import SIDECAR_FORMAT, read_sidecar, sidecar_path
from xaiframe.agents.export_agent import export_agent
from xaiframe.agents.onnx_export import run_onnx
from xaiframe.agents.own_agent import OwnAgentError, resolve
from xaiframe.plugins import environments

SB3 = pytest.importorskip("stable_baselines3")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")
SHIPPED = Path(__file__).resolve().parents[1] / "envs" / "agents"


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    """An SB3 PPO on Pendulum-v1 (Gaussian: the mean, clipped), a SAC with VecNormalize-like statistics and a
    DQN on CartPole-v1, untrained (the weights are random; equality does not need a good agent)."""
    d = tmp_path_factory.mktemp("deployed")
    ppo = SB3.PPO("MlpPolicy", "Pendulum-v1", seed=0, verbose=0, device="cpu", policy_kwargs={"net_arch": [32, 32]})
    sac = SB3.SAC("MlpPolicy", "Pendulum-v1", seed=1, verbose=0, device="cpu", policy_kwargs={"net_arch": [24]})
    dqn = SB3.DQN("MlpPolicy", "CartPole-v1", seed=0, verbose=0, device="cpu", policy_kwargs={"net_arch": [16]})
    for name, m in (("ppo", ppo), ("sac", sac), ("dqn", dqn)):
        m.save(d / f"{name}.zip")
    np.savez(d / "norm.npz", mean=np.array([0.1, -0.2, 0.5]), var=np.array([0.5, 2.0, 9.0]), clip_obs=5.0)
    return {"dir": d, "ppo": (ppo, d / "ppo.zip"), "sac": (sac, d / "sac.zip"), "dqn": (dqn, d / "dqn.zip")}


def _states(n, low, high, seed=0):
    return np.random.default_rng(seed).uniform(low, high, size=(n, len(low))).astype(np.float32)


def test_export_of_an_sb3_zip_acts_as_predict_and_loads_back(zips, tmp_path):
    model, path = zips["ppo"]
    out = tmp_path / "ppo.onnx"
    res = export_agent(path, out, gym_id="Pendulum-v1")
    assert res["check"]["states"] == 2000 and res["check"]["max_rel_diff"] <= 1e-5
    X = _states(1000, [-3, -3, -10], [3, 3, 10])  # beyond the valid ranges too: the clip is in the graph
    got = run_onnx(out, X)
    want = model.predict(X, deterministic=True)[0]
    assert got.dtype == np.float32 and np.max(np.abs(got - want)) / 4.0 <= 1e-6  # Pendulum's torque: [-2, 2]
    sc = read_sidecar(sidecar_path(out))
    assert (sc.obs_shape, sc.action_type, sc.action_shape, sc.units) == ((3,), "box", (1,), "physical")
    assert sc.action_low.tolist() == [-2.0] and sc.source["kind"] == "agent file"
    # the ONNX as an agent: the same black box as the zip's (float32 rounding apart)
    _e, zip_bb, _ = resolve("Pendulum-v1", path, register=False)
    env, onnx_bb, _ = resolve("Pendulum-v1", out, register=False)
    assert onnx_bb.name.startswith("ONNX ppo.onnx") and onnx_bb.output_names == ("act0",)
    Xs = env.sample_states(300, np.random.default_rng(1))
    assert np.max(np.abs(onnx_bb(Xs) - zip_bb(Xs))) <= 4e-6


def test_export_with_observation_statistics(zips, tmp_path):
    """A squashed SAC actor behind VecNormalize statistics: normalisation, clip, tanh and rescale in the graph."""
    _model, path = zips["sac"]
    norm = zips["dir"] / "norm.npz"
    out = tmp_path / "sac.onnx"
    export_agent(path, out, gym_id="Pendulum-v1", obs_norm=norm)
    _env, bb, _ = resolve("Pendulum-v1", path, register=False, obs_norm=norm)
    X = _states(1000, [-20, -20, -40], [20, 20, 40])  # far enough for the normalised values to be clipped
    assert np.max(np.abs(run_onnx(out, X) - bb(X.astype(np.float64)))) / 4.0 <= 1e-6


def test_export_of_a_dqn_gives_q_values_and_the_argmax(zips, tmp_path):
    model, path = zips["dqn"]
    out = tmp_path / "dqn.onnx"
    export_agent(path, out, gym_id="CartPole-v1", actions=["left", "right"])
    X = _states(1000, [-4.8, -5, -0.42, -5], [4.8, 5, 0.42, 5])
    with torch.no_grad():
        want = model.q_net(torch.as_tensor(X)).numpy()
    q, act = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]).run(["outputs", "action"], {"obs": X})
    assert np.max(np.abs(q - want)) <= 1e-5 * (1 + np.abs(want).max())
    assert act.dtype == np.int64 and (act == np.argmax(q, axis=1)).all()
    sc = read_sidecar(sidecar_path(out))
    assert (sc.action_type, sc.n_discrete, sc.outputs, sc.action_names) == ("discrete", 2, "q", ["left", "right"])
    env, bb, _ = resolve("CartPole-v1", out, register=False)  # the sidecar names the actions and the outputs
    assert bb.output_names == ("q.left", "q.right") and env.discrete_actions == ("left", "right")


@pytest.mark.parametrize("name", ["docking", "pendulum"])
def test_export_of_the_shipped_agents_equals_them(name, tmp_path):
    out = tmp_path / f"{name}.onnx"
    res = export_agent(SHIPPED / f"{name}.json", out, env_name=name)
    spec = environments()[name].obj
    env, shipped = spec.make_env(), spec.load_agent()
    X = env.sample_states(2000, np.random.default_rng(7))
    span = env.action_high - env.action_low
    diff = np.max(np.abs(run_onnx(out, X) - shipped(X)) / span)
    assert diff <= 1e-5, f"{name}: ONNX differs from the shipped agent by {diff:.3g} of the action range"
    assert res["outputs"] == list(env.action_names)
    assert read_sidecar(sidecar_path(out)).feature_names == list(env.feature_names)


def test_export_agent_cli(zips, tmp_path, capsys):
    _model, path = zips["ppo"]
    out = tmp_path / "robot" / "policy.onnx"
    cmd = [sys.executable, "-m", "xaiframe", "export-agent", str(path), "--gym-id", "Pendulum-v1", "--onnx", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "equal to the source's on 2000 states" in proc.stdout and out.is_file()
    assert json.loads(sidecar_path(out).read_text())["format"] == SIDECAR_FORMAT
    from xaiframe.cli.main import main

    assert main(cmd[3:]) == 2 and "give --overwrite" in capsys.readouterr().err
    assert main(cmd[3:5] + ["--onnx", str(tmp_path / "x.onnx")]) == 2
    assert "give the gymnasium environment it acts in (--gym-id ID)" in capsys.readouterr().err


def test_torchscript_needs_trust_and_then_equals_the_source(zips, tmp_path):
    model, _path = zips["ppo"]
    actor = torch.nn.Sequential(model.policy.mlp_extractor.policy_net, model.policy.action_net).eval()
    ts = tmp_path / "actor.pt"
    torch.jit.trace(actor, torch.zeros(1, 3)).save(str(ts))
    with pytest.raises(OwnAgentError, match="TorchScript program: torch.jit.load runs the code"):
        resolve("Pendulum-v1", ts, register=False)
    env, bb, _ = resolve("Pendulum-v1", ts, register=False, trust_agent=True)
    assert "trusted: runs its code" in bb.name
    X = env.sample_states(500, np.random.default_rng(2))
    want = model.predict(X.astype(np.float32), deterministic=True)[0]
    assert np.max(np.abs(bb(X) - want)) <= 1e-6


def test_bad_deployed_files_are_refused_clearly(zips, tmp_path):
    _model, path = zips["ppo"]
    good = tmp_path / "good.onnx"
    export_agent(path, good, gym_id="Pendulum-v1")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 3])
    with pytest.raises(OwnAgentError, match="corrupt.onnx: not an ONNX model"):
        resolve("Pendulum-v1", corrupt, register=False)
    # the model without its sidecar on an environment of another width
    bare = tmp_path / "bare.onnx"
    shutil.copy(good, bare)
    with pytest.raises(OwnAgentError, match=r"input 'obs' has shape \['batch', 3\].*2 observations"):
        resolve("MountainCarContinuous-v0", bare, register=False)
    # a sidecar that disagrees with the environment, or of an unknown version
    sc = json.loads(sidecar_path(good).read_text())
    sc["action"]["high"] = [3.0]
    sidecar_path(bare).write_text(json.dumps(sc))
    with pytest.raises(OwnAgentError, match=r"bare.onnx.json: action bounds \[-2.0\]..\[3.0\] are not the environment"):
        resolve("Pendulum-v1", bare, register=False)
    sc["format_version"] = 99
    sidecar_path(bare).write_text(json.dumps(sc))
    with pytest.raises(OwnAgentError, match="format_version"):
        resolve("Pendulum-v1", bare, register=False)
    # a discrete model without a sidecar: its outputs cannot be told apart
    dqn_onnx = tmp_path / "dqn.onnx"
    export_agent(zips["dqn"][1], dqn_onnx, gym_id="CartPole-v1")
    sidecar_path(dqn_onnx).unlink()
    with pytest.raises(OwnAgentError, match="say which in its sidecar dqn.onnx.json"):
        resolve("CartPole-v1", dqn_onnx, register=False)
    # weights kept in a file outside the model's folder are refused before onnxruntime reads them
    m = onnx.load(str(good))
    w = m.graph.initializer[0]
    w.ClearField("raw_data")
    w.ClearField("float_data")
    w.data_location = onnx.TensorProto.EXTERNAL
    w.external_data.add(key="location", value="../../etc/passwd")
    outside = tmp_path / "outside.onnx"
    outside.write_bytes(m.SerializeToString())
    with pytest.raises(OwnAgentError, match="outside the model's folder"):
        resolve("Pendulum-v1", outside, register=False)
    # exports that cannot be: an ONNX source, a run folder of a shipped agent
    with pytest.raises(OwnAgentError, match="already an ONNX model"):
        export_agent(good, tmp_path / "again.onnx", gym_id="Pendulum-v1")
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"env": "docking"}))
    with pytest.raises(OwnAgentError, match="export-agent AGENT.json --env docking"):
        export_agent(run, tmp_path / "d.onnx")
