"""Train the small MuJoCo PPO agents the Shapley-estimator benchmark explains (issue 26).

Five tasks give four game sizes: Hopper-v5 (11 observations), HalfCheetah-v5 and Walker2d-v5 (17), Ant-v5 without
contact forces (27) and Ant-v5 with them (105). Each agent is SB3 PPO with a fixed seed, trained on
CPU with one thread until a wall-time cap, then evaluated; a weak agent is fine, since the estimator
benchmark needs a realistic policy network, not a good walker. The zips go to ``benchmarks/agents/``
with a JSON sidecar (task, seed, timesteps, wall time, mean return). Run it in the background::

    OMP_NUM_THREADS=1 nohup nice -n 19 .venv/bin/python benchmarks/bench_mujoco_agents.py > /tmp/agents.log 2>&1 &

Tasks run one at a time; ``--only hopper`` trains one; an existing zip is kept unless ``--force``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

AGENTS_DIR = Path(__file__).resolve().parent / "agents"

# name -> (gymnasium id, make kwargs); the observation size is the game size the estimators face.
TASKS: dict[str, tuple[str, dict[str, Any]]] = {
    "hopper": ("Hopper-v5", {}),
    "halfcheetah": ("HalfCheetah-v5", {}),
    "walker2d": ("Walker2d-v5", {}),
    "ant27": ("Ant-v5", {"include_cfrc_ext_in_observation": False}),
    "ant105": ("Ant-v5", {"include_cfrc_ext_in_observation": True}),
}


class WallClockStop(BaseCallback):
    """Stop learning once ``max_seconds`` of wall time have passed (checked every env step)."""

    def __init__(self, max_seconds: float) -> None:
        super().__init__()
        self.max_seconds = max_seconds
        self.t0 = time.perf_counter()

    def _on_step(self) -> bool:
        return time.perf_counter() - self.t0 < self.max_seconds


def make_env(name: str) -> gym.Env:
    """The task's environment, made with its fixed keyword arguments."""
    gym_id, kwargs = TASKS[name]
    return gym.make(gym_id, **kwargs)


def evaluate(model: PPO, name: str, episodes: int, seed: int) -> float:
    """Mean undiscounted return of the deterministic policy over ``episodes`` seeded episodes."""
    env = make_env(name)
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def train(name: str, max_seconds: float, max_steps: int, seed: int) -> dict[str, Any]:
    """Train one PPO agent, save ``<name>_ppo.zip`` and its JSON sidecar, return the sidecar."""
    torch.set_num_threads(1)
    env = make_env(name)
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=max_steps, callback=WallClockStop(max_seconds))
    wall = time.perf_counter() - t0
    AGENTS_DIR.mkdir(parents=True, exist_ok=True)
    path = AGENTS_DIR / f"{name}_ppo.zip"
    model.save(path)
    gym_id, kwargs = TASKS[name]
    meta = {
        "task": name, "gym_id": gym_id, "make_kwargs": kwargs, "seed": seed,
        "obs_dim": int(env.observation_space.shape[0]), "act_dim": int(env.action_space.shape[0]),
        "timesteps": int(model.num_timesteps), "train_wall_s": round(wall, 1),
        "mean_return_5ep": round(evaluate(model, name, 5, seed=1000), 1),
        "zip_bytes": path.stat().st_size,
    }
    (AGENTS_DIR / f"{name}_ppo.json").write_text(json.dumps(meta, indent=2) + "\n")
    env.close()
    return meta


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=sorted(TASKS), action="append", help="train only these tasks")
    ap.add_argument("--max-seconds", type=float, default=540.0, help="wall-time cap per agent")
    ap.add_argument("--max-steps", type=int, default=1_000_000, help="timestep cap per agent")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--force", action="store_true", help="retrain even if the zip exists")
    args = ap.parse_args()
    for name in args.only or list(TASKS):
        if (AGENTS_DIR / f"{name}_ppo.zip").exists() and not args.force:
            print(f"{name}: exists, kept (use --force to retrain)", flush=True)
            continue
        print(f"{name}: training up to {args.max_seconds:.0f} s ...", flush=True)
        print(json.dumps(train(name, args.max_seconds, args.max_steps, args.seed)), flush=True)


if __name__ == "__main__":
    main()
