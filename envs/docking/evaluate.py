"""Evaluate a controller (agent or surrogate tree, as a BlackBox in physical units) on seeded docking starts."""
from __future__ import annotations

import argparse
import json
from typing import Any, Callable

import numpy as np

from xaiframe.core.rollout import Episode, run_episode

from ..agent import DOCKING_AGENT, policy_black_box
from .env import DockingEnv

__all__ = ["HELD_OUT_SEED", "episode_metrics", "evaluate_controller", "run_episodes"]

#: first seed of the held-out evaluation starts (training envs use seeds ``seed .. seed + n_envs - 1``)
HELD_OUT_SEED = 1_000_000


def episode_metrics(env: Any, info: dict, terminated: bool, truncated: bool) -> dict[str, Any]:
    """Outcome of one finished docking episode: ``success``, ``contact``, ``out_of_area``, final distance."""
    return {
        "success": bool(info.get("success", False)),
        "contact": bool(info.get("contact", False)),
        "out_of_area": bool(info.get("out_of_area", False)),
        "timeout": bool(truncated and not info.get("success", False)),
        "final_distance_m": float(info.get("distance", np.nan)),
        "final_heading_error_rad": float(info.get("heading_error", np.nan)),
    }


def run_episodes(controller: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int,
                 env: DockingEnv | None = None, progress: bool = False) -> list[tuple[Episode, np.ndarray]]:
    """Drive the vessel from starts ``reset(seed=seed + i)``; returns each episode and its world path ``(T+1, 6)``."""
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = env if env is not None else DockingEnv()
    out = []
    from tqdm import tqdm

    for i in tqdm(range(int(episodes)), desc="docking episodes", disable=not progress, file=None):
        path: list[np.ndarray] = []

        def ctrl(x: np.ndarray) -> np.ndarray:
            path.append(env.vessel_state)
            return controller(x)

        ep = run_episode(env, ctrl, seed=int(seed) + i)
        path.append(env.vessel_state)
        out.append((ep, np.array(path)))
    return out


def evaluate_controller(controller: Callable[[np.ndarray], np.ndarray], episodes: int = 100,
                        seed: int = HELD_OUT_SEED, env: DockingEnv | None = None,
                        progress: bool = False) -> dict[str, Any]:
    """Success rate, contact rate, mean return and episode length over seeded starts ``seed .. seed+episodes-1``."""
    env = env if env is not None else DockingEnv()
    runs = run_episodes(controller, episodes, seed, env=env, progress=progress)
    mets = [episode_metrics(env, ep.info, ep.terminated, ep.truncated) for ep, _ in runs]
    n = len(runs)
    return {
        "episodes": n,
        "seed": int(seed),
        "success_rate": sum(m["success"] for m in mets) / n,
        "contact_rate": sum(m["contact"] for m in mets) / n,
        "out_of_area_rate": sum(m["out_of_area"] for m in mets) / n,
        "timeout_rate": sum(m["timeout"] for m in mets) / n,
        "mean_return": float(np.mean([ep.ret for ep, _ in runs])),
        "mean_length": float(np.mean([ep.length for ep, _ in runs])),
        "mean_final_distance_m": float(np.mean([m["final_distance_m"] for m in mets])),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m xaiframe_envs.docking.evaluate``: the shipped agent on seeded held-out starts, as JSON."""
    import torch

    p = argparse.ArgumentParser(description="evaluate the shipped docking agent on seeded starts")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=HELD_OUT_SEED)
    p.add_argument("--agent", default=None, help="agent files (path without suffix); default: the shipped agent")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    agent = policy_black_box(args.agent or DOCKING_AGENT, DockingEnv(), name="docking PPO")
    print(json.dumps(evaluate_controller(agent, args.episodes, args.seed, progress=not args.no_progress)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
