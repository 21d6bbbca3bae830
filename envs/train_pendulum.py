"""Train, export and evaluate the shipped Pendulum PPO agent (stable-baselines3, fixed seed).

Run as ``xaiframe train-agent --env pendulum --seed 0`` (or, equivalently,
``python -m xaiframe_envs.train_pendulum --seed 0``). The result is
``agents/pendulum.npz`` (actor weights) + ``agents/pendulum.json`` (metadata:
command, seed, timesteps, hyperparameters, wall time, evaluation).

Hyperparameters (:data:`HYPERPARAMS`) are the well-known PPO recipe for
Pendulum: 4 parallel environments, rollouts of 1024 steps each, GAE λ = 0.95,
γ = 0.9 (the swing-up reward is dense, so a short horizon learns faster), 10
epochs per rollout, minibatch 64, no entropy bonus, learning rate 1e-3, clip
0.2 and generalised state-dependent exploration (gSDE, noise matrix resampled
every 4 steps), which explores smoothly enough for a torque-limited swing-up.
The policy is SB3's default for PPO: separate 2×64 tanh actor and critic. The
shipped (deterministic) agent is the actor's mean action clipped to [-1, 1].

400k steps rather than the recipe's 1–2e5: after 200k steps (seed 0) the
deterministic policy scored -178 on the 20 evaluation episodes but failed to
swing up at all in 3–10 % of 100-episode checks (returns near -1500: it
stalls against gravity at full torque); after 400k it swung up in all 300.

Training uses one torch thread and is deterministic for a given seed on a given
machine; evaluation uses episode seeds (:data:`EVAL_SEED` onwards) that
training never used.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import set_random_seed
from tqdm.auto import tqdm

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.rollout import run_episode

from .agent import AGENT_DIR, export_sb3_policy, policy_black_box
from .pendulum import PendulumEnv

__all__ = ["HYPERPARAMS", "DEFAULT_TIMESTEPS", "DEFAULT_SEED", "EVAL_SEED", "N_EVAL_EPISODES",
           "MIN_MEAN_RETURN", "train_pendulum_agent", "evaluate_pendulum_agent", "main"]

HYPERPARAMS: dict[str, Any] = {
    "n_envs": 4,
    "n_steps": 1024,
    "batch_size": 64,
    "gae_lambda": 0.95,
    "gamma": 0.9,
    "n_epochs": 10,
    "ent_coef": 0.0,
    "learning_rate": 1e-3,
    "clip_range": 0.2,
    "use_sde": True,
    "sde_sample_freq": 4,
    "net_arch": [64, 64],
    "activation": "tanh",
}
DEFAULT_TIMESTEPS = 400_000
DEFAULT_SEED = 0
#: evaluation episodes use seeds EVAL_SEED, EVAL_SEED + 1, ...; training envs use seed .. seed + n_envs - 1
EVAL_SEED = 10_000
N_EVAL_EPISODES = 20
#: the quality bar of the shipped agent (mean return over the evaluation episodes)
MIN_MEAN_RETURN = -250.0


def evaluate_pendulum_agent(black_box: BlackBox, n_episodes: int = N_EVAL_EPISODES,
                            seed: int = EVAL_SEED) -> dict[str, Any]:
    """Mean ± std of the return over ``n_episodes`` seeded 200-step episodes (seeds ``seed, seed+1, ...``)."""
    if not (isinstance(n_episodes, (int, np.integer)) and n_episodes > 0):
        raise ValueError(f"n_episodes must be a positive int, got {n_episodes!r}")
    env = PendulumEnv()
    returns = [run_episode(env, black_box, seed + i).ret for i in range(int(n_episodes))]
    env.close()
    r = np.asarray(returns)
    return {
        "n_episodes": int(n_episodes),
        "episode_seeds": [int(seed), int(seed + n_episodes - 1)],
        "mean_return": float(r.mean()),
        "std_return": float(r.std()),
        "min_return": float(r.min()),
        "max_return": float(r.max()),
        "returns": [round(float(x), 4) for x in r],
    }


class _TqdmCallback(BaseCallback):
    """Shows timesteps and the recent mean episode return with tqdm on stderr."""

    def __init__(self, total: int, disable: bool) -> None:
        super().__init__()
        self.total, self.disable = total, disable

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, desc="train pendulum PPO", unit="step", file=sys.stderr,
                        disable=self.disable, dynamic_ncols=True)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.ep_info_buffer
        if buf:
            self.bar.set_postfix(mean_return=f"{np.mean([e['r'] for e in buf]):.1f}")

    def _on_training_end(self) -> None:
        self.bar.close()


def train_pendulum_agent(out_dir: str | Path | None = None, seed: int = DEFAULT_SEED,
                         total_timesteps: int | None = None, progress: bool = True,
                         n_eval_episodes: int = N_EVAL_EPISODES) -> dict[str, Any]:
    """Train PPO from ``seed``, export to ``out_dir/pendulum.{npz,json}``, evaluate; returns the metadata.

    The evaluation is done on the *exported* agent loaded back from disk, so the
    figure describes exactly what ships. Raises nothing when the agent misses
    :data:`MIN_MEAN_RETURN`; the metadata's ``meets_bar`` says whether it did.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    total_timesteps = DEFAULT_TIMESTEPS if total_timesteps is None else total_timesteps
    if isinstance(total_timesteps, bool) or not isinstance(total_timesteps, (int, np.integer)) or total_timesteps <= 0:
        raise ValueError(f"total_timesteps must be a positive int, got {total_timesteps!r}")
    out_dir = Path(AGENT_DIR if out_dir is None else out_dir)
    hp = HYPERPARAMS

    torch.set_num_threads(1)
    set_random_seed(int(seed))
    venv = make_vec_env(PendulumEnv, n_envs=hp["n_envs"], seed=int(seed))
    model = PPO(
        "MlpPolicy", venv,
        n_steps=hp["n_steps"], batch_size=hp["batch_size"], gae_lambda=hp["gae_lambda"], gamma=hp["gamma"],
        n_epochs=hp["n_epochs"], ent_coef=hp["ent_coef"], learning_rate=hp["learning_rate"],
        clip_range=hp["clip_range"], use_sde=hp["use_sde"], sde_sample_freq=hp["sde_sample_freq"],
        policy_kwargs=dict(net_arch=dict(pi=list(hp["net_arch"]), vf=list(hp["net_arch"])),
                           activation_fn=torch.nn.Tanh),
        seed=int(seed), device="cpu", verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=int(total_timesteps), callback=_TqdmCallback(int(total_timesteps), not progress))
    wall = time.perf_counter() - t0
    venv.close()

    env = PendulumEnv()
    meta: dict[str, Any] = {
        "name": "pendulum-ppo",
        "env": "pendulum",
        "gym_id": "xaiframe/Pendulum-v1",
        "feature_names": list(env.feature_names),
        "action_names": list(env.action_names),
        "command": f"xaiframe train-agent --env pendulum --seed {int(seed)}"
                   + ("" if total_timesteps == DEFAULT_TIMESTEPS else f" --timesteps {int(total_timesteps)}"),
        "command_without_cli": f"python -m xaiframe_envs.train_pendulum --seed {int(seed)} --timesteps {int(total_timesteps)}",
        "seed": int(seed),
        "total_timesteps": int(model.num_timesteps),
        "algorithm": "stable-baselines3 PPO",
        "hyperparameters": dict(hp),
        "train_wall_time_s": round(wall, 1),
        "torch_threads": 1,
        "versions": _versions(),
    }
    npz = export_sb3_policy(model, out_dir / "pendulum", metadata=meta)
    black_box = policy_black_box(npz, env)

    # the exported actor must act like the SB3 model it came from
    rng = np.random.default_rng(int(seed))
    X = env.sample_states(1000, rng)
    sb3_action, _ = model.predict(X.astype(np.float32), deterministic=True)
    export_gap = float(np.max(np.abs(env.scale_action(sb3_action) - black_box(X))))

    evaluation = evaluate_pendulum_agent(black_box, n_eval_episodes)
    meta["evaluation"] = evaluation
    meta["export_max_abs_action_gap"] = export_gap
    meta["meets_bar"] = bool(evaluation["mean_return"] >= MIN_MEAN_RETURN)
    meta["quality_bar_mean_return"] = MIN_MEAN_RETURN
    js = npz.with_suffix(".json")
    full = json.loads(js.read_text())
    full.update(meta)
    js.write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
    print(f"pendulum agent: mean return {evaluation['mean_return']:.1f} ± {evaluation['std_return']:.1f} "
          f"over {evaluation['n_episodes']} episodes; trained {wall:.0f} s; saved {npz}", file=sys.stderr)
    return full


def _versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3

    return {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
            "gymnasium": gymnasium.__version__, "numpy": np.__version__}


def main(argv: list[str] | None = None) -> int:
    """``python -m xaiframe_envs.train_pendulum [--seed S] [--timesteps N] [--out-dir DIR] [--no-progress]``."""
    p = argparse.ArgumentParser(prog="python -m xaiframe_envs.train_pendulum", description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--timesteps", type=int, default=DEFAULT_TIMESTEPS)
    p.add_argument("--out-dir", type=Path, default=AGENT_DIR)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    meta = train_pendulum_agent(args.out_dir, args.seed, args.timesteps, not args.no_progress)
    return 0 if meta["meets_bar"] else 1


if __name__ == "__main__":
    sys.exit(main())
