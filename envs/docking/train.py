"""Train, export and evaluate the shipped docking PPO agent (stable-baselines3, fixed seed).

Run as ``xaiframe train-agent --env docking --seed 0`` or, equivalently,
``python -m xaiframe_envs.docking.train --seed 0 --timesteps N``. The result is
``agents/docking.npz`` (actor weights + observation normalisation) and
``agents/docking.json`` (metadata: command, seed, timesteps, hyperparameters,
wall time, held-out evaluation).

Recipe (:data:`HYPERPARAMS`):

* policy: the thesis's actor, 2 x 400 ReLU hidden units and a tanh output layer
  (the Gaussian's mean is ``tanh(linear)``, so the deterministic action is
  squashed to [-1, 1]); a separate 2 x 256 ReLU critic (cheaper; it is not part
  of the shipped agent);
* 8 environments in one process (``DummyVecEnv``), ``VecNormalize`` on
  observations (clip 10) and rewards; rollouts of 8 x 512 steps, minibatch
  512, 5 epochs, gamma 0.99, GAE lambda 0.95, clip 0.2, learning rate 3e-4 decaying linearly
  to 3e-5 over the requested steps (a constant rate made the policy swing between docking
  boldly and hitting the quay in an earlier run);
* exploration by generalised state-dependent noise (gSDE, log std -2, resampled every
  16 steps): a 6000 t vessel low-pass filters white action noise, so smooth noise
  explores better, and the deterministic policy then behaves like the stochastic one
  it was trained as (with white Gaussian noise the mean policy crashed in pilots);
* curriculum on the start distance: starts at most 100 m from the berth at
  first, growing linearly to the full 400 m by 25 % of the requested steps;
* the best checkpoint by success minus contact rate on 50 validation starts (seeds
  :data:`VALIDATION_SEED` onwards, evaluated every ~5 % of training once the
  full start distance is reached) is exported; the shipped figures come
  from 100 further starts (:data:`HELD_OUT_SEED` onwards) never used in training
  or model selection.

Training stops early when it exceeds ``max_wall_minutes`` (75) of wall time, so it fits the
machine budget; one torch thread; deterministic for a given seed on a given machine (apart from
where the wall budget cuts it).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import StateDependentNoiseDistribution
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from tqdm.auto import tqdm

from ..agent import AGENT_DIR, export_sb3_policy, policy_black_box
from .env import DockingEnv
from .evaluate import HELD_OUT_SEED, evaluate_controller

__all__ = ["HYPERPARAMS", "DEFAULT_TIMESTEPS", "DEFAULT_SEED", "VALIDATION_SEED", "TanhMeanPolicy",
           "train_docking_agent", "main"]

DEFAULT_SEED = 0
DEFAULT_TIMESTEPS = 12_000_000
VALIDATION_SEED = 2_000_000
N_VALIDATION = 50
HYPERPARAMS: dict[str, Any] = {
    "n_envs": 8,
    "n_steps": 512,
    "batch_size": 512,
    "n_epochs": 5,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "learning_rate": 3e-4,
    "lr_final_fraction": 0.1,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "actor": [400, 400],
    "critic": [256, 256],
    "activation": "relu",
    "clip_obs": 10.0,
    "use_sde": True,
    "sde_sample_freq": 16,
    "log_std_init": -2.0,
    "curriculum_start_m": 100.0,
    "curriculum_end_fraction": 0.25,
    "max_wall_minutes": 75.0,
}


class TanhMeanPolicy(ActorCriticPolicy):
    """SB3's Gaussian actor-critic with a tanh output layer on the mean (the thesis's squashed outputs)."""

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor):
        mean_actions = torch.tanh(self.action_net(latent_pi))
        if isinstance(self.action_dist, StateDependentNoiseDistribution):
            return self.action_dist.proba_distribution(mean_actions, self.log_std, latent_pi)
        return self.action_dist.proba_distribution(mean_actions, self.log_std)


class _Progress(BaseCallback):
    """Curriculum on the start distance, tqdm progress, periodic validation and best-checkpoint keeping."""

    def __init__(self, total: int, progress: bool, vecnorm: VecNormalize, export_dir: Path,
                 log: list[dict], hp: dict[str, Any]) -> None:
        super().__init__()
        self.total = total
        self.vecnorm = vecnorm
        self.export_dir = export_dir
        self.log = log
        self.hp = hp
        self.bar = tqdm(total=total, desc="training docking PPO", file=sys.stderr, disable=not progress,
                        unit="step", smoothing=0.05)
        self.best = (-1.0, -np.inf)
        self.next_eval = 0
        self.eval_every = max(total // 20, 1)
        self.start_distance = hp["curriculum_start_m"]
        self.t0 = time.time()
        self.stopped_early = False

    def _curriculum(self) -> float:
        frac = min(self.num_timesteps / (self.hp["curriculum_end_fraction"] * self.total), 1.0)
        return self.hp["curriculum_start_m"] + frac * (400.0 - self.hp["curriculum_start_m"])

    def _on_rollout_start(self) -> None:
        self.start_distance = self._curriculum()
        self.training_env.env_method("set_start_distance", self.start_distance)

    def _controller(self):
        model, vecnorm = self.model, self.vecnorm

        def ctrl(x: np.ndarray) -> np.ndarray:
            a, _ = model.predict(vecnorm.normalize_obs(np.asarray(x, dtype=np.float32)), deterministic=True)
            return _SCALE(a)

        return ctrl

    def _on_rollout_end(self) -> None:
        buf = list(self.model.ep_info_buffer)
        row = {"timesteps": int(self.num_timesteps), "wall_s": round(time.time() - self.t0, 1),
               "start_distance_m": round(self.start_distance, 1),
               "ep_return": float(np.mean([e["r"] for e in buf])) if buf else None,
               "ep_length": float(np.mean([e["l"] for e in buf])) if buf else None,
               "train_success": float(np.mean([e.get("is_success", 0.0) for e in buf])) if buf else None,
               "train_contact": float(np.mean([e.get("contact", 0.0) for e in buf])) if buf else None}
        if self.num_timesteps >= self.next_eval and self.start_distance >= 400.0:
            self.next_eval = self.num_timesteps + self.eval_every
            ev = evaluate_controller(self._controller(), N_VALIDATION, VALIDATION_SEED)
            row["val_success"], row["val_contact"], row["val_return"] = (ev["success_rate"], ev["contact_rate"],
                                                                         ev["mean_return"])
            key = (ev["success_rate"] - ev["contact_rate"], ev["mean_return"])
            if key > self.best:
                self.best = key
                row["saved"] = True
                export_sb3_policy(self.model, self.export_dir / "best",
                                  metadata={"squash": True, "timesteps": int(self.num_timesteps),
                                            "validation": ev}, obs_rms=self.vecnorm.obs_rms,
                                  clip_obs=self.hp["clip_obs"])
        self.log.append(row)
        self.bar.set_postfix(d=f"{self.start_distance:.0f}", ret=row["ep_return"], succ=row["train_success"],
                             val=row.get("val_success"))
        print(json.dumps(row), file=sys.stderr, flush=True)
        budget = self.hp.get("max_wall_minutes")
        if budget and time.time() - self.t0 > 60.0 * budget:
            self.stopped_early = True

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return not self.stopped_early

    def _on_training_end(self) -> None:
        self.bar.close()


_SCALE = DockingEnv().scale_action


def _linear_lr(hp: dict[str, Any]):
    """Learning rate decaying linearly from ``learning_rate`` to ``lr_final_fraction`` of it (calms late PPO updates)."""
    lr0, fin = float(hp["learning_rate"]), float(hp["lr_final_fraction"])
    return lambda progress_remaining: lr0 * (fin + (1.0 - fin) * progress_remaining)


def _make_env(rank: int, seed: int):
    def thunk():
        env = Monitor(DockingEnv(), info_keywords=("is_success", "contact"))
        env.reset(seed=seed + rank)
        env.action_space.seed(seed + rank)
        return env

    return thunk


def train_docking_agent(out_dir: str | Path | None = None, seed: int = DEFAULT_SEED,
                        total_timesteps: int | None = None, progress: bool = True,
                        command: str | None = None, hyperparams: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train from ``seed``, export the best validated actor to ``out_dir/docking.{npz,json}``, return its metadata."""
    total = int(total_timesteps or DEFAULT_TIMESTEPS)
    if total < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {total}")
    out = Path(out_dir) if out_dir is not None else AGENT_DIR
    out.mkdir(parents=True, exist_ok=True)
    unknown = set(hyperparams or {}) - set(HYPERPARAMS)
    if unknown:
        raise ValueError(f"unknown hyperparameters {sorted(unknown)}; known: {sorted(HYPERPARAMS)}")
    hp = {**HYPERPARAMS, **(hyperparams or {})}
    torch.set_num_threads(1)
    set_random_seed(seed)
    t0 = time.time()
    venv = DummyVecEnv([_make_env(i, seed) for i in range(hp["n_envs"])])
    venv.seed(seed)
    vecnorm = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=hp["clip_obs"], gamma=hp["gamma"])
    model = PPO(
        TanhMeanPolicy, vecnorm, n_steps=hp["n_steps"], batch_size=hp["batch_size"], n_epochs=hp["n_epochs"],
        gamma=hp["gamma"], gae_lambda=hp["gae_lambda"], learning_rate=_linear_lr(hp),
        clip_range=hp["clip_range"], ent_coef=hp["ent_coef"], vf_coef=hp["vf_coef"],
        max_grad_norm=hp["max_grad_norm"], use_sde=hp["use_sde"], sde_sample_freq=hp["sde_sample_freq"],
        seed=seed, device="cpu", verbose=0,
        policy_kwargs=dict(net_arch=dict(pi=hp["actor"], vf=hp["critic"]), activation_fn=torch.nn.ReLU,
                           log_std_init=hp["log_std_init"]),
    )
    log: list[dict] = []
    # the best validated checkpoint is kept on disk while training runs (inspectable, survives interruption)
    with tempfile.TemporaryDirectory(prefix="docking_ckpt_", dir=out) as tmp:
        cb = _Progress(total, progress, vecnorm, Path(tmp), log, hp)
        model.learn(total_timesteps=total, callback=cb)
        train_s = time.time() - t0
        best = Path(tmp) / "best.npz"
        if not best.exists():  # never reached a validation point (very short runs): export the final policy
            export_sb3_policy(model, Path(tmp) / "best", metadata={"squash": True}, obs_rms=vecnorm.obs_rms,
                              clip_obs=hp["clip_obs"])
        agent = policy_black_box(Path(tmp) / "best", DockingEnv(), name="docking PPO")
        ev = evaluate_controller(agent, 100, HELD_OUT_SEED, progress=progress)
        meta = json.loads((Path(tmp) / "best.json").read_text())
        arrays = dict(np.load(best, allow_pickle=False))
    meta.update({
        "name": "docking PPO",
        "env": "docking",
        "command": command or f"xaiframe train-agent --env docking --seed {seed} --timesteps {total}",
        "seed": int(seed),
        "total_timesteps": int(model.num_timesteps),
        "requested_timesteps": total,
        "stopped_by_wall_budget": bool(cb.stopped_early),
        "wall_time_s": round(train_s, 1),
        "torch_threads": 1,
        "hyperparameters": hp,
        "policy": "PPO (stable-baselines3 %s), actor 2x400 ReLU + tanh output" % __import__("stable_baselines3").__version__,
        "evaluation": {**ev, "held_out_seed": HELD_OUT_SEED},
        "best_validation": {"success_minus_contact": cb.best[0], "mean_return": cb.best[1],
                            "episodes": N_VALIDATION, "seed": VALIDATION_SEED},
        "training_log": log,
    })
    np.savez(out / "docking.npz", **arrays)
    (out / "docking.json").write_text(json.dumps(meta, indent=2, sort_keys=True, default=float) + "\n")
    return {k: meta[k] for k in ("command", "seed", "total_timesteps", "wall_time_s", "evaluation")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--timesteps", type=int, default=DEFAULT_TIMESTEPS)
    p.add_argument("--out", default=None, help="folder for docking.npz/json (default: the package's agents/)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--hp", action="append", default=[], metavar="KEY=JSON",
                   help="override a hyperparameter, e.g. --hp n_epochs=10 (recorded in the metadata)")
    args = p.parse_args(argv)
    hps = {}
    for item in args.hp:
        key, sep, val = item.partition("=")
        if not sep:
            p.error(f"--hp expects KEY=JSON, got {item!r}")
        hps[key] = json.loads(val)
    cmd = "python -m xaiframe_envs.docking.train " + " ".join(sys.argv[1:] if argv is None else argv)
    res = train_docking_agent(args.out, args.seed, args.timesteps, not args.no_progress, command=cmd.strip(),
                              hyperparams=hps)
    print(json.dumps(res, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
