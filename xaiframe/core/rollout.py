"""Run a black box in an environment: trajectories for surrogate data and agent evaluation."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import XaiEnv

__all__ = ["Episode", "run_episode", "rollout_states"]


@dataclass
class Episode:
    """One episode: states seen (before each action), physical actions, rewards and the final info."""

    seed: int
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())

    @property
    def length(self) -> int:
        return len(self.rewards)


def run_episode(env: XaiEnv, black_box: BlackBox | Callable[[np.ndarray], np.ndarray], seed: int,
                max_steps: int | None = None) -> Episode:
    """Drive ``env`` from ``reset(seed=seed)`` with ``black_box`` (physical units) until it ends."""
    obs, info = env.reset(seed=int(seed))
    states, actions, rewards = [], [], []
    terminated = truncated = False
    step = 0
    while not (terminated or truncated):
        if max_steps is not None and step >= max_steps:
            break
        x = np.asarray(obs, dtype=np.float64)
        a = np.asarray(black_box(x[None, :]), dtype=np.float64)[0]
        obs, reward, terminated, truncated, info = env.step(env.unscale_action(a).astype(np.float32))
        states.append(x)
        actions.append(a)
        rewards.append(float(reward))
        step += 1
    n_f, n_a = len(env.feature_names), len(env.action_names)
    return Episode(int(seed), np.array(states).reshape(-1, n_f), np.array(actions).reshape(-1, n_a),
                   np.array(rewards), bool(terminated), bool(truncated), dict(info))


def rollout_states(env: XaiEnv, black_box: BlackBox, n_episodes: int, seed: int,
                   max_steps: int | None = None) -> np.ndarray:
    """States the agent visits over ``n_episodes`` seeded episodes (seeds ``seed, seed+1, ...``)."""
    eps = [run_episode(env, black_box, seed + i, max_steps) for i in range(int(n_episodes))]
    return np.concatenate([e.states for e in eps]) if eps else np.zeros((0, len(env.feature_names)))
