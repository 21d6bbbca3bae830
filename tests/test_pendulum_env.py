"""The Pendulum environment, its gymnasium registration, its plugin and the shipped PPO agent."""
from __future__ import annotations

import json
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from xaiframe import BlackBox, plugins
from xaiframe.core.rollout import run_episode
from xaiframe_envs.pendulum import MAX_EPISODE_STEPS, PendulumEnv
from xaiframe_envs.plugin import PENDULUM_AGENT, PENDULUM_SPEC, load_optional_spec
from xaiframe_envs.registration import DOCKING_ID, PENDULUM_ID, register_gym_envs


@pytest.fixture(scope="module")
def agent():
    return PENDULUM_SPEC.load_agent()


# ----------------------------------------------------------------- environment
def test_gymnasium_env_checker_passes():
    with warnings.catch_warnings():
        warnings.filterwarnings("error")
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(PendulumEnv())


def test_spaces_and_metadata():
    env = PendulumEnv()
    assert env.feature_names == ("x", "y", "theta_dot")
    assert len(env.feature_units) == 3 and env.feature_units[2] == "rad/s"
    assert env.action_names == ("torque",)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    np.testing.assert_array_equal(env.scale_action(np.array([-1.0, 0.0, 0.5, 1.0, 3.0])[:, None]).ravel(),
                                  [-2.0, 0.0, 1.0, 2.0, 2.0])
    assert env.control_period_s == pytest.approx(0.05)
    np.testing.assert_array_equal(env.state_low, [-1, -1, -8])
    np.testing.assert_array_equal(env.state_high, [1, 1, 8])


def test_dynamics_are_gymnasiums_with_scaled_torque():
    ours, ref = PendulumEnv(), gym.make("Pendulum-v1")
    o1, _ = ours.reset(seed=7)
    o2, _ = ref.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    for t in range(MAX_EPISODE_STEPS):
        a = rng.uniform(-1, 1, 1).astype(np.float32)
        o1, r1, term1, trunc1, _ = ours.step(a)
        o2, r2, term2, trunc2, _ = ref.step(2.0 * a)
        np.testing.assert_allclose(o1, o2, rtol=0, atol=1e-6)
        assert r1 == pytest.approx(r2, abs=1e-5)
        assert (term1, trunc1) == (term2, trunc2)
        np.testing.assert_array_equal(ours.current_state(), np.asarray(o1, dtype=np.float64))
    assert trunc1 and t == MAX_EPISODE_STEPS - 1


def test_reset_is_seeded_and_step_rejects_bad_actions():
    env = PendulumEnv()
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([0.1, 0.2], dtype=np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(RuntimeError, match="reset"):
        PendulumEnv().step(np.zeros(1, dtype=np.float32))
    with pytest.raises(ValueError, match="render_mode"):
        PendulumEnv(render_mode="ascii")


def test_sample_states_feasible_in_range_and_seeded():
    env = PendulumEnv()
    X = env.sample_states(4000, np.random.default_rng(0))
    assert X.shape == (4000, 3) and X.dtype == np.float64
    assert np.all(X >= env.state_low) and np.all(X <= env.state_high)
    np.testing.assert_allclose(X[:, 0] ** 2 + X[:, 1] ** 2, 1.0, atol=1e-12)  # on the circle: feasible
    theta = np.arctan2(X[:, 1], X[:, 0])
    # uniform angle and velocity: every quadrant and both speed extremes are covered
    assert np.histogram(theta, bins=4, range=(-np.pi, np.pi))[0].min() > 800
    assert X[:, 2].min() < -7.9 and X[:, 2].max() > 7.9
    np.testing.assert_array_equal(X, env.sample_states(4000, np.random.default_rng(0)))
    assert env.sample_states(0, np.random.default_rng(0)).shape == (0, 3)
    with pytest.raises(ValueError, match="n must be"):
        env.sample_states(-1, np.random.default_rng(0))


def test_rgb_array_render_passes_through():
    pytest.importorskip("pygame")
    env = PendulumEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (500, 500, 3) and frame.dtype == np.uint8


# ---------------------------------------------------------------- registration
def test_gym_ids_registered_idempotently():
    register_gym_envs()
    with warnings.catch_warnings():
        warnings.filterwarnings("error")
        assert register_gym_envs() == []
    assert gym.spec(DOCKING_ID).entry_point == "xaiframe_envs.docking:DockingEnv"
    env = gym.make(PENDULUM_ID)
    assert isinstance(env.unwrapped, PendulumEnv)
    obs, _ = env.reset(seed=1)
    steps, done = 0, False
    while not done:
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        done, steps = term or trunc, steps + 1
    assert steps == MAX_EPISODE_STEPS


def test_environment_plugin_discovered_through_entry_points():
    plugins.reset_plugin_manager()
    envs = plugins.environments()
    assert "pendulum" in envs and envs["pendulum"].plugin == "envs"
    assert plugins.get_environment(PENDULUM_ID) is envs["pendulum"].obj
    assert not [e for e in plugins.plugin_errors() if "'envs'" in e]
    spec = envs["pendulum"].obj
    assert isinstance(spec.make_env(), PendulumEnv) and spec.train_agent is not None
    assert sorted(f for group in spec.feature_groups.values() for f in group) == ["theta_dot", "x", "y"]
    assert callable(spec.draw_scene)


def test_optional_spec_skips_only_its_own_missing_module(tmp_path, monkeypatch):
    assert load_optional_spec("xaiframe_envs.no_such_env.spec", "SPEC") is None
    assert load_optional_spec("no_such_package_xyz.spec", "SPEC") is None
    (tmp_path / "broken_env_spec_mod.py").write_text("import no_such_dependency_xyz\nSPEC = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError, match="no_such_dependency_xyz"):
        load_optional_spec("broken_env_spec_mod", "SPEC")
    (tmp_path / "spec_without_attr_mod.py").write_text("OTHER = 1\n")
    with pytest.raises(AttributeError):
        load_optional_spec("spec_without_attr_mod", "SPEC")
    sys.modules.pop("broken_env_spec_mod", None)
    sys.modules.pop("spec_without_attr_mod", None)


# ----------------------------------------------------------------------- agent
def test_agent_loads_offline_as_black_box(agent):
    assert isinstance(agent, BlackBox)
    assert agent.feature_names == ("x", "y", "theta_dot") and agent.output_names == ("torque",)
    X = PendulumEnv().sample_states(2000, np.random.default_rng(1))
    a = agent(X)
    assert a.shape == (2000, 1) and np.all(np.abs(a) <= 2.0)
    assert a.std() > 0.5  # a real controller, not a constant
    meta = json.loads(PENDULUM_AGENT.with_suffix(".json").read_text())
    assert meta["format"] == "xaiframe-policy" and meta["command"].startswith("xaiframe train-agent --env pendulum")
    assert meta["layers"] == [[3, 64], [64, 64], [64, 1]] and meta["activation"] == "tanh"


def test_seeded_rollout_is_reproducible(agent):
    env = PendulumEnv()
    e1, e2 = run_episode(env, agent, seed=123), run_episode(env, agent, seed=123)
    np.testing.assert_array_equal(e1.states, e2.states)
    np.testing.assert_array_equal(e1.actions, e2.actions)
    assert e1.length == MAX_EPISODE_STEPS and e1.truncated


def test_shipped_agent_reproduces_its_recorded_quality(agent):
    """The 20 evaluation returns stored with the weights are what these weights score now, and clear the bar."""
    from xaiframe_envs.train_pendulum import MIN_MEAN_RETURN, evaluate_pendulum_agent

    meta = json.loads(PENDULUM_AGENT.with_suffix(".json").read_text())
    ev = meta["evaluation"]
    again = evaluate_pendulum_agent(agent, ev["n_episodes"], ev["episode_seeds"][0])
    np.testing.assert_allclose(again["returns"], ev["returns"], atol=1e-3)
    assert again["mean_return"] >= MIN_MEAN_RETURN
    assert meta["meets_bar"] and meta["export_max_abs_action_gap"] < 1e-5


def test_agent_swings_up_from_every_start(agent):
    """No stall against gravity (a -1500 return) on 50 further episodes (the failure the 200k-step agent had)."""
    env = PendulumEnv()
    returns = np.array([run_episode(env, agent, seed=20_000 + i).ret for i in range(50)])
    assert returns.min() > -600, np.sort(returns)[:5]


@pytest.mark.slow
def test_training_is_seeded_and_exports_loadable_agent(tmp_path):
    from xaiframe_envs.agent import load_policy
    from xaiframe_envs.train_pendulum import train_pendulum_agent

    metas = [train_pendulum_agent(tmp_path / f"run{i}", seed=5, total_timesteps=4096, progress=False,
                                  n_eval_episodes=2) for i in range(2)]
    (net0, m0), (net1, _) = (load_policy(tmp_path / f"run{i}" / "pendulum") for i in range(2))
    for p0, p1 in zip(net0.state_dict().values(), net1.state_dict().values()):
        assert np.array_equal(p0.numpy(), p1.numpy())
    assert metas[0]["evaluation"]["returns"] == metas[1]["evaluation"]["returns"]
    assert m0["seed"] == 5 and m0["total_timesteps"] == 4096 and m0["export_max_abs_action_gap"] < 1e-5
    assert m0["command"] == "xaiframe train-agent --env pendulum --seed 5 --timesteps 4096"
    assert not list(tmp_path.rglob("*.zip")) and not list(tmp_path.rglob("*.pkl"))


@pytest.mark.parametrize("kwargs, match", [({"seed": -1}, "seed"), ({"total_timesteps": 0}, "total_timesteps"),
                                           ({"total_timesteps": 1.5}, "total_timesteps")])
def test_training_rejects_bad_arguments(tmp_path, kwargs, match):
    from xaiframe_envs.train_pendulum import train_pendulum_agent

    with pytest.raises(ValueError, match=match):
        train_pendulum_agent(tmp_path, progress=False, **kwargs)
