"""Docking environment: observation geometry, contact and success, checkers, determinism, bad input (issue 5)."""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from xaiframe.core.environment import XaiEnv
from xaiframe_envs.docking import SUCCESS_TOLERANCES, DockingEnv
from xaiframe_envs.docking.harbour import BERTH_CLEARANCE, BERTH_X, BERTH_Y, HULL_OUTLINE, Harbour

HB = float(HULL_OUTLINE[:, 1].max())  # half beam
HL = float(HULL_OUTLINE[:, 0].max())  # half length (bow tip)


def _placed(state, **kw) -> tuple[DockingEnv, np.ndarray]:
    env = DockingEnv(**kw)
    obs, _ = env.reset(seed=0, options={"state": state})
    return env, obs


def test_contract_attributes():
    env = DockingEnv()
    assert isinstance(env, XaiEnv)
    assert env.feature_names == ("x~", "y~", "psi~", "u", "v", "r", "l", "d_obs", "psi~_obs")
    assert len(env.feature_units) == 9 and env.feature_units[0] == "m" and env.feature_units[2] == "rad"
    assert env.action_names == ("f1", "f2", "f3", "a1", "a2")
    assert np.array_equal(env.scale_action(np.array([-1, -1, -1, -1, -1])), [-70, -70, -50, -90, -90])
    assert np.array_equal(env.scale_action(np.array([1, 1, 1, 1, 1])), [100, 100, 50, 90, 90])
    assert env.control_period_s == 1.0
    assert env.action_space.shape == (5,) and env.action_space.low.min() == -1.0


def test_observation_at_the_berth_pose():
    env, obs = _placed([BERTH_X, BERTH_Y, 0.0, 0.0, 0.0, 0.0])
    x = env.current_state()
    assert x[:7] == pytest.approx([0, 0, 0, 0, 0, 0, 0], abs=1e-9)
    # the quay face is BERTH_CLEARANCE off the starboard side, straight to starboard (+90 deg)
    assert x[7] == pytest.approx(BERTH_CLEARANCE)
    assert 0 < x[8] < math.pi  # the closest quay point lies to starboard
    assert obs.dtype == np.float32 and np.allclose(obs, x, atol=1e-4)


def test_observation_is_the_berth_vector_in_the_body_frame():
    # vessel 100 m south and 50 m west of the berth, heading east (psi = +90 deg)
    env, _ = _placed([BERTH_X - 100.0, BERTH_Y - 50.0, math.pi / 2, 1.0, -0.2, 0.003])
    x = env.current_state()
    # world vector to berth (dx north, dy east) = (100, 50); heading east: body x = east, body y = south
    assert x[0] == pytest.approx(50.0) and x[1] == pytest.approx(-100.0)
    assert x[2] == pytest.approx(math.pi / 2)
    assert x[3:6] == pytest.approx([1.0, -0.2, 0.003])
    # heading error wraps into [-pi, pi)
    env, _ = _placed([BERTH_X - 100.0, BERTH_Y - 50.0, 3 * math.pi / 2 + 0.1, 0, 0, 0])
    assert env.current_state()[2] == pytest.approx(-math.pi / 2 + 0.1)


def test_obstacle_distance_and_bearing_by_hand():
    # a single square obstacle: hull at the origin heading north, obstacle 30 m off the starboard side
    h = Harbour(obstacles={"box": np.array([[-10.0, HB + 30.0], [10.0, HB + 30.0], [10.0, HB + 50.0],
                                            [-10.0, HB + 50.0]])}, berth=(0.0, 0.0, 0.0))
    d, qx, qy, contact = h.clearance(0.0, 0.0, 0.0)
    assert d == pytest.approx(30.0) and not contact and qy == pytest.approx(HB + 30.0) and abs(qx) <= 10.0
    # ahead of the bow: 25 m beyond the bow tip
    h2 = Harbour(obstacles={"box": np.array([[HL + 25.0, -5.0], [HL + 45.0, -5.0], [HL + 45.0, 5.0],
                                             [HL + 25.0, 5.0]])}, berth=(0.0, 0.0, 0.0))
    env = DockingEnv(harbour=h2)
    env.reset(seed=0, options={"state": [0, 0, 0, 0, 0, 0]})
    x = env.current_state()
    assert x[7] == pytest.approx(25.0) and x[8] == pytest.approx(0.0, abs=1e-9)
    # turned by 90 deg (bow east), the obstacle (north) is to port: bearing -90 deg
    env.reset(seed=0, options={"state": [0, 0, math.pi / 2, 0, 0, 0]})
    x = env.current_state()
    assert x[8] == pytest.approx(-math.pi / 2, abs=0.15)
    assert x[7] == pytest.approx(HL + 25.0 - HB, abs=1e-6)  # now the port side faces it


def test_contact_is_detected_and_ends_the_episode_with_a_penalty():
    # 1 m off the quay, drifting to starboard at 2 m/s: contact within the first step
    env, obs = _placed([BERTH_X, BERTH_Y + BERTH_CLEARANCE - 1.0, 0.0, 0.0, 2.0, 0.0])
    assert obs[6] == 0.0
    obs, reward, terminated, truncated, info = env.step(np.zeros(5, dtype=np.float32))
    assert terminated and not truncated and info["contact"] and not info["success"]
    assert obs[6] == 1.0 and obs[7] == 0.0 and reward < -40.0
    # overlapping pose: contact already at reset
    env, obs = _placed([BERTH_X, BERTH_Y + BERTH_CLEARANCE + 3.0, 0.0, 0, 0, 0])
    assert obs[6] == 1.0 and obs[7] == 0.0


def test_holding_the_berth_pose_is_success():
    env, _ = _placed([BERTH_X + 1.0, BERTH_Y - 1.0, math.radians(2.0), 0.0, 0.0, 0.0])
    # hold position with zero net thrust (f1 = f2 = 0 kN at 0 deg, f3 = 0): actions in policy units
    hold = env.unscale_action(np.array([0.0, 0.0, 0.0, 0.0, 0.0])).astype(np.float32)
    n = SUCCESS_TOLERANCES["hold_steps"]
    for i in range(n):
        obs, reward, terminated, truncated, info = env.step(hold)
        assert terminated == (i == n - 1)
    assert info["success"] and not info["contact"] and reward > 10.0
    # the same pose but moving too fast never counts
    env, _ = _placed([BERTH_X + 1.0, BERTH_Y - 1.0, 0.0, 0.5, 0.0, 0.0])
    for _ in range(n):
        _, _, terminated, _, info = env.step(hold)
    assert not info["success"]


def test_step_limit_truncates():
    env = DockingEnv(max_steps=5)
    env.reset(seed=3)
    for i in range(5):
        _, _, terminated, truncated, _ = env.step(np.zeros(5, dtype=np.float32))
    assert truncated and not terminated


def test_starts_are_valid_and_seeded():
    env = DockingEnv()
    starts = []
    for s in range(50):
        env.reset(seed=s)
        st = env.vessel_state
        x = env.current_state()
        assert math.hypot(st[0] - BERTH_X, st[1] - BERTH_Y) <= 400.0
        assert abs(x[2]) <= math.pi / 4 and abs(st[3]) <= 0.5 and abs(st[4]) <= 0.05 and abs(st[5]) <= 0.005
        assert x[6] == 0.0 and x[7] >= 25.0
        starts.append(st)
    assert len({tuple(s) for s in starts}) == 50
    env2 = DockingEnv()
    env2.reset(seed=7)
    assert np.array_equal(env2.vessel_state, starts[7])
    env3 = DockingEnv(start_distance_max=50.0)
    for s in range(10):
        env3.reset(seed=s)
        assert math.hypot(env3.vessel_state[0] - BERTH_X, env3.vessel_state[1] - BERTH_Y) <= 50.0
    with pytest.raises(ValueError, match="start distance"):
        DockingEnv(start_distance_max=-1)


def test_sample_states_are_inside_the_valid_ranges():
    env = DockingEnv()
    X = env.sample_states(500, np.random.default_rng(0))
    assert X.shape == (500, 9) and np.all(np.isfinite(X))
    assert np.all(X >= env.state_low - 1e-9) and np.all(X <= env.state_high + 1e-9)
    assert np.all(X[:, 6] == 0.0) and np.all(X[:, 7] > 0.0)
    assert X[:, 0].std() > 100 and X[:, 3].std() > 0.2  # spread over the ranges, not a point
    assert np.array_equal(X, env.sample_states(500, np.random.default_rng(0)))


def test_bad_actions_raise_and_leave_the_state_untouched():
    env = DockingEnv()
    env.reset(seed=1)
    before = env.vessel_state
    for bad in (np.array([0.0, np.nan, 0, 0, 0]), np.zeros(4), np.zeros((1, 5)), [0, 0, 0, 0, np.inf]):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    assert np.array_equal(env.vessel_state, before)
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": [0, 0, 0]})


def test_seeded_rollouts_are_deterministic():
    def run():
        env = DockingEnv()
        obs, _ = env.reset(seed=11)
        rng = np.random.default_rng(5)
        out = [obs]
        for _ in range(200):
            obs, r, te, tr, _ = env.step(rng.uniform(-1, 1, 5).astype(np.float32))
            out.append(np.append(obs, r))
            if te or tr:
                break
        return out

    a, b = run(), run()
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_gymnasium_and_sb3_env_checkers_pass():
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    gym_check(DockingEnv(render_mode="rgb_array"), skip_render_check=False)
    sb3_check(DockingEnv(), warn=True)


def test_registered_with_gymnasium():
    from xaiframe_envs.registration import DOCKING_ID, register_gym_envs

    register_gym_envs()
    env = gym.make(DOCKING_ID)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9,) and isinstance(env.unwrapped, DockingEnv)


def test_render_shows_the_vessel():
    env = DockingEnv(render_mode="rgb_array")
    env.reset(seed=0, options={"state": [BERTH_X - 150, BERTH_Y - 100, 0.5, 0, 0, 0]})
    img0 = env.render()
    env.step(np.ones(5, dtype=np.float32))
    img1 = env.render()
    assert img0.shape == (512, 512, 3) and img0.dtype == np.uint8
    # vessel blue present, and the thruster arrows (vermillion) drawn only once thrust is on
    blue = np.all(img0 == (0, 114, 178), axis=-1).sum()
    assert blue > 50
    verm = lambda im: np.all(im == (213, 94, 0), axis=-1).sum()  # noqa: E731
    assert verm(img1) > verm(img0)
    assert DockingEnv().render() is None
