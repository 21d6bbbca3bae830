"""The shipped docking PPO agent: loads offline from npz + JSON, has the thesis's shape, rolls out reproducibly."""
from __future__ import annotations

import json

import numpy as np
import pytest

from xaiframe_envs.agent import load_policy
from xaiframe_envs.docking import DockingEnv
from xaiframe_envs.docking.spec import DOCKING_AGENT, DOCKING_SPEC
from xaiframe.core.rollout import run_episode


@pytest.fixture(scope="module")
def agent():
    return DOCKING_SPEC.load_agent()


def test_shipped_files_and_metadata():
    assert DOCKING_AGENT.with_suffix(".npz").is_file() and DOCKING_AGENT.with_suffix(".json").is_file()
    meta = json.loads(DOCKING_AGENT.with_suffix(".json").read_text())
    assert meta["layers"] == [[9, 400], [400, 400], [400, 5]]
    assert meta["activation"] == "relu" and meta["squash"] is True and meta["normalize_obs"] is True
    for key in ("command", "seed", "total_timesteps", "wall_time_s", "hyperparameters"):
        assert key in meta, key
    ev = meta["evaluation"]
    assert ev["episodes"] == 100 and 0.0 <= ev["success_rate"] <= 1.0 and 0.0 <= ev["contact_rate"] <= 1.0
    net, _ = load_policy(DOCKING_AGENT)
    assert net.squash and net.normalize


def test_agent_outputs_physical_actions(agent):
    env = DockingEnv()
    X = env.sample_states(200, np.random.default_rng(0))
    A = agent(X)
    assert A.shape == (200, 5) and np.all(np.isfinite(A))
    assert np.all(A >= env.action_low - 1e-6) and np.all(A <= env.action_high + 1e-6)
    assert A.std(axis=0).min() > 0.0  # the policy reacts to the state
    with pytest.raises(ValueError, match="features"):
        agent(np.zeros((1, 8)))


def test_short_seeded_rollout_is_reproducible(agent):
    env = DockingEnv()
    a = run_episode(env, agent, seed=123, max_steps=150)
    b = run_episode(DockingEnv(), DOCKING_SPEC.load_agent(), seed=123, max_steps=150)
    assert a.length == b.length and np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)
    assert np.array_equal(a.rewards, b.rewards)
