"""Docking counterfactual feasibility: d_obs must agree with the pose the counterfactual describes."""
import numpy as np
import pytest

from xaiframe_envs.docking import DockingEnv
from xaiframe_envs.docking.feasibility import OBSTACLE_CONSISTENCY, ObstacleConsistency, pose_from_observation


@pytest.fixture(scope="module")
def env():
    return DockingEnv()


def test_pose_round_trip(env):
    env.reset(seed=3)
    pose = pose_from_observation(env.current_state(), env.berth)
    np.testing.assert_allclose(pose, env.vessel_state[:3], atol=1e-9)


def test_real_observations_are_consistent(env):
    X = env.sample_states(50, np.random.default_rng(0))
    c = OBSTACLE_CONSISTENCY.bind(env.feature_names)
    assert np.all(c.residual(X) == 0.0)


def test_moving_the_vessel_without_changing_d_obs_is_infeasible(env):
    env.reset(seed=4)
    x = env.current_state()
    c = ObstacleConsistency(tolerance_m=1.0).bind(env.feature_names)
    far = x.copy()
    far[:2] *= 0.01  # almost at the berth, right beside the quay, yet d_obs still says far away
    res = c.residual(np.stack([x, far]))
    assert res[0] == 0.0 and res[1] > 1.0
    # projection puts d_obs where the pose says it is
    assert c.residual(c.project(far[None]))[0] == 0.0


def test_wrong_features_named(env):
    with pytest.raises(ValueError, match="needs features"):
        OBSTACLE_CONSISTENCY.bind(("a", "b"))
