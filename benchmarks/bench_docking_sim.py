"""Docking simulation speed: environment steps per second, single-threaded (issue 5 target: >= 5000).

Runs the bare ``DockingEnv`` and the ``gymnasium.make`` version (with its
checker/order wrappers) under random actions, resetting at episode ends, and
prints steps/s for each; also the cost of ``sample_states``.

    OMP_NUM_THREADS=1 python benchmarks/bench_docking_sim.py [--steps 50000]
"""
from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

from xaiframe_envs.docking import DockingEnv
from xaiframe_envs.registration import DOCKING_ID, register_gym_envs


def _rate(env, actions: np.ndarray, seed: int) -> float:
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        _, _, te, tr, _ = env.step(a)
        if te or tr:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    register_gym_envs()
    acts = np.random.default_rng(0).uniform(-1, 1, (args.steps, 5)).astype(np.float32)
    bare = max(_rate(DockingEnv(), acts, 0) for _ in range(args.repeats))
    made = max(_rate(gym.make(DOCKING_ID), acts, 0) for _ in range(args.repeats))
    env = DockingEnv()
    t0 = time.perf_counter()
    env.sample_states(5000, np.random.default_rng(0))
    sample = 5000 / (time.perf_counter() - t0)
    res = {"env_steps_per_s": round(bare), "gym_make_steps_per_s": round(made),
           "sample_states_per_s": round(sample), "steps": args.steps, "target_steps_per_s": 5000}
    print(f"DockingEnv.step:           {bare:10.0f} steps/s (target >= 5000)")
    print(f"gym.make(DOCKING_ID).step: {made:10.0f} steps/s")
    print(f"sample_states:             {sample:10.0f} states/s")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
