"""GymAdapter and from_gym: names, bounds, scaling, control period, agents of every kind, end to end."""
from __future__ import annotations

import argparse
import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import xaiframe
from xaiframe import BlackBox
from xaiframe.agents.gym_adapter import BOUNDS_EPISODES, GymAdapter, GymAdapterError
from xaiframe.core.names import is_valid_name
from xaiframe.agents.own_agent import OwnAgentError, from_gym, resolve, spec_name, unregister
from xaiframe.agents.options import add_own_agent_options, resolve_args


@pytest.fixture(autouse=True)
def _forget_registrations():
    """from_gym registers its environment in the process's plugin manager: forget it after each test."""
    yield
    unregister()


class Drift(gym.Env):
    """Unbounded observations, asymmetric 2-D actions, no dt or render_fps; records the actions it gets."""

    metadata = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self.action_space = spaces.Box(np.array([0.0, -3.0], dtype=np.float32), np.array([10.0, 1.0],
                                                                                           dtype=np.float32))
        self.received: list[np.ndarray] = []
        self._x = np.zeros(3)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x = self.np_random.normal(size=3)
        self._t = 0
        return self._x.copy(), {}

    def step(self, action):
        self.received.append(np.array(action))
        self._x = 0.9 * self._x + 0.1 * np.array([action[0] - 5.0, action[1] + 1.0, 0.0])
        self._t += 1
        return self._x.copy(), -float(np.sum(self._x ** 2)), False, self._t >= 40, {}


def drift_policy(X):
    """Physical actions, some beyond the action bounds (the black box clips)."""
    X = np.asarray(X, dtype=np.float64)
    return np.column_stack([5.0 + 8.0 * np.tanh(X[:, 0]), -1.0 + 3.0 * np.tanh(X[:, 1])])


# ------------------------------------------------------------------------------------------ adapter
def test_names_and_bounds_from_the_spaces():
    env = GymAdapter("Pendulum-v1")
    assert env.feature_names == ("obs0", "obs1", "obs2") and env.action_names == ("act0",)
    np.testing.assert_array_equal(env.state_low, [-1, -1, -8])
    np.testing.assert_array_equal(env.action_high, [2.0])
    assert env.action_space == spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    assert (env.control_period_s, env.control_period_source) == (0.05, "env.unwrapped.dt")
    mc = GymAdapter("MountainCarContinuous-v0", feature_names=["position", "velocity"], action_names=["force"])
    assert mc.feature_names == ("position", "velocity") and mc.action_names == ("force",)
    assert mc.control_period_s == pytest.approx(1 / 30) and "render_fps" in mc.control_period_source
    assert GymAdapter("Pendulum-v1", control_period_s=0.02).control_period_s == 0.02  # the argument wins
    with pytest.raises(GymAdapterError, match="3, got 2"):
        GymAdapter("Pendulum-v1", feature_names=["a", "b"])
    with pytest.raises(GymAdapterError, match="named twice"):
        GymAdapter("Pendulum-v1", feature_names=["a", "a", "b"])


def test_control_period_required_and_positive():
    with pytest.raises(GymAdapterError, match="control_period_s=SECONDS"):
        GymAdapter(Drift())
    for bad in (0, -1, float("nan"), float("inf"), "x"):
        with pytest.raises(GymAdapterError, match="control_period_s"):
            GymAdapter(Drift(), control_period_s=bad)
    assert GymAdapter(Drift(), control_period_s=0.1).control_period_source == "argument"


def test_refuses_what_it_cannot_wrap():
    multi = Drift()
    multi.action_space = spaces.MultiDiscrete([2, 3])  # Discrete actions (CartPole-v1) are wrapped since issue 26
    with pytest.raises(GymAdapterError, match="Box or Discrete actions"):
        GymAdapter(multi, control_period_s=0.1)
    with pytest.raises(GymAdapterError, match="state_bounds"):
        GymAdapter("Pendulum-v1", state_bounds="box")


def test_action_scaling_round_trips_and_step_takes_policy_units():
    inner = Drift()
    env = GymAdapter(inner, control_period_s=0.1)
    np.testing.assert_array_equal(env.action_low, [0.0, -3.0])
    np.testing.assert_array_equal(env.action_high, [10.0, 1.0])
    np.testing.assert_allclose(env.scale_action([-1, -1]), [0.0, -3.0])
    np.testing.assert_allclose(env.scale_action([1, 1]), [10.0, 1.0])
    np.testing.assert_allclose(env.scale_action([5, -5]), [10.0, -3.0])  # clipped first
    rng = np.random.default_rng(0)
    phys = rng.uniform(env.action_low, env.action_high, size=(100, 2))
    np.testing.assert_allclose(env.scale_action(env.unscale_action(phys)), phys, atol=1e-12)
    env.reset(seed=0)
    env.step(np.array([0.0, 0.5], dtype=np.float32))
    np.testing.assert_allclose(inner.received[-1], [5.0, 0.0])
    assert inner.received[-1].dtype == np.float32  # the wrapped env's own action dtype
    # the runner's convention: the black box reports physical units, the env gets them unscaled
    a = np.array([7.5, -2.0])
    env.step(env.unscale_action(a).astype(np.float32))
    np.testing.assert_allclose(inner.received[-1], a, rtol=1e-6)
    with pytest.raises(ValueError, match="2 entries"):
        env.step(np.zeros(3))


def test_state_bounds_from_rollouts_are_seeded_and_documented():
    env = GymAdapter(Drift(), control_period_s=0.1)
    assert env.needs_state_bounds
    with pytest.raises(GymAdapterError, match="fit_state_bounds"):
        env.sample_states(5, np.random.default_rng(0))
    bb = BlackBox.from_callable(lambda X: np.clip(drift_policy(X), env.action_low, env.action_high),
                                env.feature_names, env.action_names)
    info = env.fit_state_bounds(bb, seed=3)
    assert info["episodes"] == BOUNDS_EPISODES and info["steps"] == BOUNDS_EPISODES * 40
    assert info["percentiles"] == [0.5, 99.5] and info["features"] == ["obs0", "obs1", "obs2"]
    assert not env.needs_state_bounds and (env.state_high > env.state_low).all()
    again = GymAdapter(Drift(), control_period_s=0.1)
    again.fit_state_bounds(bb, seed=3)
    np.testing.assert_array_equal(env.state_low, again.state_low)
    assert env.bounds_source[0].startswith("rollout percentiles")

    # "space" keeps finite space bounds; "rollouts" takes percentiles everywhere, inside the space
    pend = GymAdapter("Pendulum-v1", state_bounds="rollouts")
    assert pend.needs_state_bounds
    zero = BlackBox.from_callable(lambda X: np.zeros((len(X), 1)), pend.feature_names, pend.action_names)
    pend.fit_state_bounds(zero, seed=0, episodes=2)
    assert (pend.state_low >= -8).all() and (pend.state_high <= 8).all()
    assert pend.state_high[2] - pend.state_low[2] < 16


def test_sample_states_uniform_inside_bounds_and_seeded():
    env = GymAdapter("MountainCarContinuous-v0")
    a = env.sample_states(500, np.random.default_rng(7))
    b = env.sample_states(500, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (500, 2) and (a >= env.state_low).all() and (a <= env.state_high).all()
    assert env.sample_states(0, np.random.default_rng(0)).shape == (0, 2)
    with pytest.raises(ValueError):
        env.sample_states(-1, np.random.default_rng(0))


@pytest.mark.parametrize("gym_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_check_env_passes(gym_id):
    env = GymAdapter(gym_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no gymnasium warning either
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(env.current_state(), np.asarray(obs, dtype=np.float64))
    assert env.current_state().dtype == np.float64


def test_check_env_on_a_custom_env():
    env = GymAdapter(Drift(), control_period_s=0.1, state_low=[-5, -5, -5], state_high=[5, 5, 5])
    assert not env.needs_state_bounds and env.bounds_source == ["given"] * 3
    check_env(env, skip_render_check=True)


# ------------------------------------------------------------------------------------------ from_gym
def test_callable_agent_spec_and_registration():
    from xaiframe.plugins import environment_name_of, get_environment

    env, bb, spec = resolve(Drift(), drift_policy, control_period_s=0.1, features="x,y,z", actions=["u", "v"])
    assert spec.name == "gym_drift" and is_valid_name(spec.name)
    assert env.feature_names == ("x", "y", "z") and bb.output_names == ("u", "v")
    out = bb(np.array([[10.0, 10.0, 0.0], [-10.0, -10.0, 0.0]]))
    np.testing.assert_allclose(out, [[10.0, 1.0], [0.0, -3.0]], atol=1e-6)  # clipped to the action space
    assert environment_name_of(env) == "gym_drift" and type(env).__name__ == "gym_drift"
    assert type(env).control_period_s == 0.1 and type(env).feature_names == ("x", "y", "z")
    assert get_environment("gym_drift") is spec and spec.load_agent() is bb
    fresh = spec.make_env()
    np.testing.assert_array_equal(fresh.state_low, env.state_low)  # the fitted ranges travel with the spec
    assert "agent episodes" in spec.description
    assert unregister("gym_drift") == ["gym_drift"]
    from xaiframe.plugins import environments

    assert "gym_drift" not in environments() and environment_name_of(env) is None


@pytest.mark.parametrize("gym_id,name", [("Pendulum-v1", "gym_pendulum_v1"),
                                         ("MountainCarContinuous-v0", "gym_mountaincarcontinuous_v0"),
                                         ("ALE/Pong-v5", "gym_ale_pong_v5"), ("x" * 100, "gym_" + "x" * 60)])
def test_spec_names(gym_id, name):
    assert spec_name(gym_id) == name and is_valid_name(name)


def test_torch_state_dict_agent(tmp_path):
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ELU(), torch.nn.Linear(8, 1))
    torch.save(net.state_dict(), tmp_path / "actor.pt")
    (tmp_path / "actor.json").write_text(json.dumps({
        "format": "xaiframe-torch-policy", "format_version": 1, "weights": "actor.pt",
        "activation": "elu", "output": "tanh", "units": "policy"}))
    for agent in (tmp_path / "actor.json", tmp_path / "actor.pt"):
        env, bb = from_gym("Pendulum-v1", agent, register=False)
        X = env.sample_states(50, np.random.default_rng(0))
        with torch.no_grad():
            ref = 2.0 * torch.tanh(net(torch.as_tensor(X, dtype=torch.float32))).double().numpy()
        np.testing.assert_allclose(bb(X), ref, rtol=1e-6, atol=1e-6)
        assert "torch MLP" in bb.name and "ELU" in bb.name
    (tmp_path / "bad.json").write_text(json.dumps({"format": "xaiframe-torch-policy", "format_version": 1,
                                                   "weights": "actor.pt", "activation": "swish"}))
    with pytest.raises(OwnAgentError, match="activation"):
        from_gym("Pendulum-v1", tmp_path / "bad.json", register=False)
    with pytest.raises(OwnAgentError, match="chain|outputs"):
        from_gym("MountainCarContinuous-v0", tmp_path / "actor.json", register=False)


def test_module_function_agent(tmp_path, monkeypatch):
    (tmp_path / "my_agents_mod.py").write_text(
        "import numpy as np\n"
        "def make():\n    return lambda X: np.full((len(X), 1), 0.5)\n"
        "def policy(X):\n    return -np.asarray(X)[:, :1]\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    env, bb = from_gym("Pendulum-v1", "my_agents_mod:make", register=False)
    np.testing.assert_allclose(bb(np.zeros((2, 3))), 0.5)
    env, bb = from_gym("Pendulum-v1", "my_agents_mod:policy", register=False)
    np.testing.assert_allclose(bb(np.array([[0.3, 0, 0]])), [[-0.3]])
    assert bb.name.startswith("my_agents_mod:policy")
    with pytest.raises(OwnAgentError, match="cannot import"):
        from_gym("Pendulum-v1", "no_such_module_xyz:f", register=False)
    with pytest.raises(OwnAgentError, match="not found"):
        from_gym("Pendulum-v1", tmp_path / "missing.zip", register=False)


def test_cli_options_and_checks(tmp_path):
    from xaiframe.core.errors import UsageError

    p = add_own_agent_options(argparse.ArgumentParser())
    args = p.parse_args(["--gym-id", "Pendulum-v1", "--agent", "tests_missing.zip", "--algo", "sac",
                         "--features", "x,y,w", "--control-period", "0.05", "--state-bounds", "rollouts"])
    assert (args.gym_id, args.algo, args.features, args.control_period, args.state_bounds, args.trust_agent) == \
        ("Pendulum-v1", "sac", ["x", "y", "w"], 0.05, "rollouts", False)
    with pytest.raises(UsageError, match="not found"):
        resolve_args(args)
    with pytest.raises(UsageError, match="needs --gym-id"):
        resolve_args(p.parse_args(["--agent", "a.zip"]))
    with pytest.raises(UsageError, match="--algo needs"):
        resolve_args(p.parse_args(["--algo", "td3"]))
    for bad in (["--control-period", "0"], ["--control-period", "nan"], ["--algo", "qrdqn"],
                ["--state-bounds", "box"], ["--features", "a,,b"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)


# ------------------------------------------------------------------------------------------ end to end
@pytest.mark.slow
def test_run_explained_on_a_from_gym_sac_agent(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    from xaiframe_lmt.explainer import LMTExplainer

    from xaiframe.plugins import get_explainer
    from xaiframe.run.runner import run_explained

    torch.manual_seed(0)
    model = sb3.SAC("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", learning_starts=50, batch_size=32,
                    policy_kwargs=dict(net_arch=[32, 32]))
    model.learn(200)
    model.save(tmp_path / "sac")
    env, bb = xaiframe.from_gym("Pendulum-v1", tmp_path / "sac.zip", algo="sac")
    X = env.sample_states(1000, np.random.default_rng(1))
    np.testing.assert_allclose(bb(X), model.predict(X.astype(np.float32), deterministic=True)[0],
                               rtol=1e-6, atol=1e-6)
    explainers = {"lmt": LMTExplainer(max_leaves=8, n_samples=4000),
                  "shap_kernel": get_explainer("shap_kernel")(n_background=10, n_background_states=200)}
    summary = run_explained(env, bb, explainers, tmp_path / "run", max_steps=5, fit_episodes=1, progress=False,
                            log=lambda m: None, metrics="none")
    assert summary["env"] == "gym_pendulum_v1" and summary["steps"] == 5
    for m in ("lmt", "shap_kernel"):
        assert summary["methods"][m]["n"] == 5 and summary["methods"][m]["errors"] == 0
    assert summary["methods"]["lmt"]["episode_fidelity"]["n"] == 5
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["env"] == "gym_pendulum_v1"
    assert meta["agent"].startswith("SAC from sac.zip") and "nothing unpickled" in meta["agent"]
    assert meta["control_period_s"] == 0.05
    # registered for compare(), which makes its own environment from the spec
    from xaiframe.run.runner import compare

    summary2, run_dir = compare("gym_pendulum_v1", ["lmt"], params={"lmt": {"max_leaves": 8, "n_samples": 4000}},
                                max_steps=3, fit_episodes=0, out_dir=tmp_path / "cmp", progress=False,
                                log=lambda m: None, metrics="none")
    assert summary2["env"] == "gym_pendulum_v1" and summary2["methods"]["lmt"]["n"] == 3
    args = env.own_agent_args
    assert json.loads(json.dumps(args)) == args and args["gym_id"] == "Pendulum-v1" and args["algo"] == "sac"
    # with SB3's own loader (trusted), the same actions
    with pytest.warns(UserWarning, match="unpickles"):
        env2, bb2 = xaiframe.from_gym("Pendulum-v1", tmp_path / "sac.zip", trust_agent=True, register=False)
    np.testing.assert_allclose(bb2(X), bb(X), rtol=1e-6, atol=1e-6)
    assert "trusted" in bb2.name
