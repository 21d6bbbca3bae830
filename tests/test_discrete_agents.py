"""Discrete-action agents (DQN, PPO/A2C Categorical), sb3-contrib TQC and the refusal of recurrent policies.

The agents are built here (no real training: a few dozen learning steps at most) and loaded through xaiframe's
safe loader; their outputs must equal SB3's own ``q_net`` / ``policy.get_distribution`` / ``predict``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch

from xaiframe import AttributionExplanation
from xaiframe.agents.own_agent import OwnAgentError, resolve
from xaiframe.agents.sb3_safe import UnsupportedAgentError, load_sb3_safe
from xaiframe.run.trust import assess

SB3 = pytest.importorskip("stable_baselines3")
CONTRIB = pytest.importorskip("sb3_contrib")
try:  # LunarLander-v3 needs Box2D (gymnasium[box2d])
    import Box2D  # noqa: F401
    HAVE_BOX2D = True
except ImportError:
    HAVE_BOX2D = False


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "xaiframe", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"}, check=False)


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    """SB3 agents on discrete tasks (and TQC, RecurrentPPO), briefly trained where it costs little, saved."""
    d = tmp_path_factory.mktemp("discrete")
    out = {}
    dqn = SB3.DQN("MlpPolicy", "CartPole-v1", learning_starts=32, train_freq=4, seed=0, verbose=0, device="cpu",
                  policy_kwargs={"net_arch": [32, 32]})
    dqn.learn(150)
    out["dqn"] = (dqn, "CartPole-v1")
    ppo = SB3.PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, n_epochs=1, seed=0, verbose=0, device="cpu",
                  policy_kwargs={"net_arch": [16, 16]})
    ppo.learn(64)
    out["ppo"] = (ppo, "CartPole-v1")
    out["a2c"] = (SB3.A2C("MlpPolicy", "Acrobot-v1", seed=1, verbose=0, device="cpu",
                          policy_kwargs={"net_arch": [24], "activation_fn": torch.nn.ReLU}), "Acrobot-v1")
    if HAVE_BOX2D:
        out["lunar"] = (SB3.PPO("MlpPolicy", "LunarLander-v3", seed=2, verbose=0, device="cpu",
                                policy_kwargs={"net_arch": [16]}), "LunarLander-v3")
    out["tqc"] = (CONTRIB.TQC("MlpPolicy", "Pendulum-v1", seed=0, verbose=0, device="cpu",
                              policy_kwargs={"net_arch": [32, 32], "n_critics": 2}), "Pendulum-v1")
    out["rppo"] = (CONTRIB.RecurrentPPO("MlpLstmPolicy", "CartPole-v1", n_steps=16, seed=0, verbose=0, device="cpu",
                                        policy_kwargs={"lstm_hidden_size": 8, "net_arch": [8]}), "CartPole-v1")
    paths = {}
    for name, (model, _gid) in out.items():
        paths[name] = d / f"{name}.zip"
        model.save(paths[name])
    return {name: (model, gid, paths[name]) for name, (model, gid) in out.items()}


def _states(env, n=400, seed=3):
    """States far and wide (beyond the visited ranges too): the outputs must agree everywhere."""
    low = np.where(np.isfinite(env.observation_space.low), env.observation_space.low, -5.0)
    high = np.where(np.isfinite(env.observation_space.high), env.observation_space.high, 5.0)
    return np.random.default_rng(seed).uniform(low, high, size=(n, len(low))).astype(np.float32)


def test_dqn_explains_each_actions_q_value(agents):
    model, gid, path = agents["dqn"]
    env, bb, _ = resolve(gid, path, register=False)
    assert bb.output_names == ("q.0", "q.1") and env.discrete_output == "q"
    X = _states(env)
    with torch.no_grad():
        want = model.q_net(torch.as_tensor(X)).numpy()
    np.testing.assert_array_equal(bb(X.astype(np.float64)), want.astype(np.float64))
    with pytest.warns(UserWarning, match="unpickles"):  # SB3's own loader gives the same outputs
        _e, trusted, _ = resolve(gid, path, register=False, trust_agent=True)
    assert trusted.output_names == bb.output_names
    np.testing.assert_array_equal(trusted(X.astype(np.float64)), bb(X.astype(np.float64)))
    # the chosen action is the argmax: SB3's own deterministic predict
    np.testing.assert_array_equal(np.argmax(bb(X.astype(np.float64)), axis=1), model.predict(X, deterministic=True)[0])
    # the range the trust threshold is a fraction of: one range for both outputs, holding what the agent gives
    # on its own episodes (the first bounds episode starts from seed 200000)
    lo, hi = env.action_low, env.action_high
    assert lo[0] == lo[1] and hi[0] == hi[1] and lo[0] < hi[0]
    ep = [env.reset(seed=200_000)[0]]
    for _ in range(30):
        obs, _r, term, trunc, _ = env.step(env.unscale_action(bb(ep[-1])[0]))
        if term or trunc:
            break
        ep.append(obs)
    q = bb(np.array(ep, dtype=np.float64))
    assert q.min() >= lo[0] - 1e-12 and q.max() <= hi[0] + 1e-12


@pytest.mark.parametrize("name", ["ppo", "a2c", "lunar"])
@pytest.mark.parametrize("output", ["probs", "logits"])
def test_categorical_policies_explain_probabilities_or_logits(agents, name, output):
    if name not in agents:
        pytest.skip("LunarLander-v3 needs Box2D: pip install box2d")
    model, gid, path = agents[name]
    kwargs = {} if output == "probs" else {"discrete_output": "logits"}
    env, bb, _ = resolve(gid, path, register=False, **kwargs)
    n = env.env.action_space.n
    prefix = "p" if output == "probs" else "logit"
    assert bb.output_names == tuple(f"{prefix}.{i}" for i in range(n))
    X = _states(env)
    with torch.no_grad():
        dist = model.policy.get_distribution(torch.as_tensor(X)).distribution
        want = (dist.probs if output == "probs" else dist.logits).numpy()
    np.testing.assert_array_equal(bb(X.astype(np.float64)), want.astype(np.float64))
    np.testing.assert_array_equal(np.argmax(want, axis=1), model.predict(X, deterministic=True)[0])
    if output == "probs":
        assert env.action_low.tolist() == [0.0] * n and env.action_high.tolist() == [1.0] * n
    else:
        assert env.action_high[0] <= 0.0 + 1e-12 and env.action_low[0] < env.action_high[0]


def test_the_environment_takes_the_argmax(agents):
    _model, gid, path = agents["ppo"]
    env, _bb, _ = resolve(gid, path, register=False)
    ref = gym.make(gid)
    obs, _ = env.reset(seed=5)
    ref_obs, _ = ref.reset(seed=5)
    for i in range(8):  # an episode of CartPole lasts at least 8 steps
        out = np.array([0.2, 0.7]) if i % 3 else np.array([0.9, 0.1])
        obs, *_rest = env.step(env.unscale_action(out))
        ref_obs, *_ = ref.step(int(np.argmax(out)))
        np.testing.assert_array_equal(obs, ref_obs)


def test_discrete_options_are_checked(agents):
    _m, gid, path = agents["dqn"]
    with pytest.raises(OwnAgentError, match="Q-values"):
        resolve(gid, path, register=False, discrete_output="probs")
    with pytest.raises(OwnAgentError, match="Discrete action space"):
        resolve("Pendulum-v1", agents["tqc"][2], register=False, discrete_output="probs")
    with pytest.raises(OwnAgentError, match="say what the agent's 2 outputs are"):
        resolve(gid, lambda X: np.zeros((len(X), 2)), register=False)
    env, bb, _ = resolve(gid, lambda X: np.tile([0.3, 0.7], (len(X), 1)), register=False, discrete_output="probs")
    assert bb.output_names == ("p.0", "p.1")
    env, bb, _ = resolve(gid, path, register=False, actions=["left", "right"])
    assert bb.output_names == ("q.left", "q.right") and env.discrete_actions == ("left", "right")


def test_tqc_is_read_safely_and_acts_as_predict(agents):
    model, gid, path = agents["tqc"]
    env, bb, _ = resolve(gid, path, register=False)
    assert bb.name.startswith("TQC from") and "nothing unpickled" in bb.name
    X = _states(env)
    np.testing.assert_array_equal(bb(X.astype(np.float64)), model.predict(X, deterministic=True)[0].astype(np.float64))


def test_recurrent_policies_are_refused_with_the_reason(agents):
    _m, gid, path = agents["rppo"]
    e = gym.make(gid)
    with pytest.raises(UnsupportedAgentError, match="recurrent .LSTM. policy.*hidden state.*feed-forward"):
        load_sb3_safe(path, e.observation_space, e.action_space)
    with pytest.raises(OwnAgentError, match="recurrent"):  # SB3's own loader would load it; still no function
        resolve(gid, path, register=False, trust_agent=True)


def test_trust_of_a_discrete_agent_needs_the_same_argmax():
    names = ["p.0", "p.1"]

    def expl(pred):
        return AttributionExplanation(method="t", state=np.zeros(2), attributions=np.zeros((2, 2)),
                                      base_values=np.zeros(2), feature_names=("a", "b"), output_names=tuple(names),
                                      prediction=np.array(pred))

    action, low, high = np.array([0.51, 0.49]), np.zeros(2), np.ones(2)
    close_but_other = expl([0.49, 0.51])  # 2 % off on each output: within the 5 % threshold, the other action
    a = assess(close_but_other, action, low, high, names, 0.05, discrete=True)
    assert not a.trusted and "picks p.1, the agent p.0" in a.reason and (a.agent_choice, a.surrogate_choice) == (0, 1)
    assert assess(close_but_other, action, low, high, names, 0.05).trusted  # the continuous check is unchanged
    same = assess(expl([0.53, 0.47]), action, low, high, names, 0.05, discrete=True)
    assert same.trusted and same.reason == ""
    far = assess(expl([0.2, 0.8]), action, low, high, names, 0.05, discrete=True)
    assert not far.trusted and "off by 31.0 % of range" in far.reason and far.reason.endswith("picks p.1, the agent p.0")


def test_compare_explains_a_dqn_and_marks_the_chosen_action(agents, tmp_path):
    _m, gid, path = agents["dqn"]
    run = tmp_path / "run"
    proc = _cli("compare", "--gym-id", gid, "--agent", str(path), "--explainers", "lmt,shap_kernel", "--steps", "15",
                "--fit-episodes", "1", "--out", str(run), "--no-progress", "--metrics", "none",
                "--set", "lmt.max_leaves=8", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((run / "run.json").read_text())
    assert meta["action_names"] == ["q.0", "q.1"] and meta["action_low"][0] == meta["action_low"][1]
    assert meta["own_agent"]["actions"] == ["0", "1"]
    for method in ("lmt", "shap_kernel"):
        df = pd.read_csv(run / "records" / f"{method}.csv")
        assert (df.ok == 1).all() and len(df) > 0
        extras = [json.loads(e) for e in df.extras]
        chosen = np.argmax(df[["action.q.0", "action.q.1"]].to_numpy(), axis=1)
        assert [e["chosen_action"] for e in extras] == [f"q.{i}" for i in chosen]
    df = pd.read_csv(run / "records" / "lmt.csv")
    extras = [json.loads(e) for e in df.extras]
    own = np.argmax(df[["pred.q.0", "pred.q.1"]].to_numpy(), axis=1)
    assert [e["surrogate_choice"] for e in extras] == [f"q.{i}" for i in own]
    agree = np.array([e["choice_agrees"] for e in extras])
    assert (agree == (own == chosen)).all()
    assert (df.trusted[~agree] == 0).all()  # a different argmax is never trusted
    # the run folder exports to the ONNX a robot runs, checked against the agent
    onnx_out = tmp_path / "dqn.onnx"
    proc = _cli("export-agent", str(run), "--onnx", str(onnx_out), "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["outputs"] == ["q.0", "q.1"] and res["check"]["max_rel_diff"] <= 1e-5
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_out), providers=["CPUExecutionProvider"])
    X = _states(gym.make(gid))
    q, act = sess.run(["outputs", "action"], {"obs": X})
    with torch.no_grad():
        want = _m.q_net(torch.as_tensor(X)).numpy()
    assert np.max(np.abs(q - want)) <= 1e-5 * (1 + np.abs(want).max())
    top2 = np.sort(want, axis=1)
    clear = top2[:, 1] - top2[:, 0] > 1e-4
    np.testing.assert_array_equal(act[clear], np.argmax(want, axis=1)[clear])


def test_cfe_runs_on_a_discrete_agent(agents, tmp_path):
    """cfe is not asked 'what makes the agent pick B' here: it searches a change of the outputs, and says so."""
    from xaiframe.plugins import get_explainer
    from xaiframe.run.runner import run_explained

    _m, gid, path = agents["ppo"]
    env, bb, _ = resolve(gid, path, register=False)
    summary = run_explained(env, bb, {"cfe": get_explainer("cfe")(max_leaves=8, max_leaves_searched=8)},
                            str(tmp_path / "cfe"), episodes=1, max_steps=4, fit_episodes=1)
    df = pd.read_csv(tmp_path / "cfe" / "records" / "cfe.csv")
    assert summary["methods"]["cfe"]["n"] == len(df) == 4 and (df.ok == 1).all()
    assert all(json.loads(e)["chosen_action"] in ("p.0", "p.1") for e in df.extras)


# ------------------------------------------------------------------------------ live: the argmax check too
def test_a_live_surrogate_that_picks_another_action_is_untrusted(tmp_path):
    """In a live session of a discrete agent the worker checks the surrogate's argmax, as the offline runner does."""
    import json as _json

    from toy import ToyCartEnv

    from xaiframe import AttributionExplanation, BlackBox, Explainer, ExplainerTags
    from xaiframe.live import LiveSession

    class TwoActions(ToyCartEnv):
        action_names = ("p.left", "p.right")
        action_units = ("", "")
        action_low, action_high = np.zeros(2), np.ones(2)
        discrete_actions = ("left", "right")

    agent = BlackBox.from_callable(lambda X: np.column_stack([0.5 + 0.01 * X[:, 0], 0.5 - 0.01 * X[:, 0]]),
                                   ("p", "v"), ("p.left", "p.right"), name="toy discrete")

    class Swapped(Explainer):
        """A surrogate off by 2 % of the range on each output (trusted by its gaps) whose argmax is always wrong."""

        name = "toy_swapped"
        tags = ExplainerTags(kind="attribution", surrogate=True)

        def _fit(self, black_box, data):
            pass

        def _explain(self, x):
            pred = self.black_box_(x[None])[0][::-1].copy()
            return AttributionExplanation(self.name, x, np.zeros((2, 2)), pred, self.feature_names_,
                                          self.output_names_, prediction=pred)

    s = LiveSession(agent, TwoActions(), {"swapped": Swapped()}, tmp_path / "run", period_s=0.5)
    try:
        got = s.wait(s.submit(np.array([1.0, 0.0])), timeout=60.0)
        assert got["swapped"] is not None and got["swapped"].error == ""
    finally:
        s.close(timeout=60.0)
    import pandas as pd

    rec = pd.read_csv(tmp_path / "run" / "records" / "swapped.csv")
    assert rec["trusted"].tolist() == [0]
    assert rec["trust_reason"].iloc[0] == "picks p.right, the agent p.left"
    assert _json.loads((tmp_path / "run" / "run.json").read_text())["methods"]["swapped"]["kind"] == "attribution"
