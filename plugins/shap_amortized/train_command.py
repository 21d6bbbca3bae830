"""``xaiframe train-amortized``: train the amortized SHAP explainer of an environment's agent and save its
weights. Its options are in :mod:`xaiframe_shap_amortized.cli`, which ``xaiframe --help`` imports; this
module is imported only when the command runs."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.cli.common import check_not_in_package
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.errors import UsageError
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe.plugins import UnknownPluginError, environment_with_agent

from .cli import (
    DEFAULT_EPISODES,
    DEFAULT_HOLDOUT_EPISODES,
    DEFAULT_HOLDOUT_STATES,
    FIT_SEED_OFFSET,
    HOLDOUT_SEED_OFFSET,
)
from .explainer import AmortizedShapExplainer, weights_metadata
from .train import accuracy_report, coalition_targets, predict
from .weights import save_weights

__all__ = ["train_for_env", "run"]


def train_for_env(env_name: str, seed: int = 0, params: dict[str, Any] | None = None,
                  episodes: int = DEFAULT_EPISODES, holdout_episodes: int = DEFAULT_HOLDOUT_EPISODES,
                  holdout_states: int = DEFAULT_HOLDOUT_STATES,
                  progress: bool | None = None) -> tuple[AmortizedShapExplainer, BlackBox]:
    """Train (never load) the explainer for ``env_name``'s agent and measure it on held-out episodes.

    Returns ``(explainer, black box)``; ``explainer.accuracy_`` is the held-out report and
    ``explainer.training_["total_time_s"]`` the whole fit (background, coalition values, training).
    """
    try:
        spec = environment_with_agent(env_name)
    except (UnknownPluginError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    env = spec.make_env()
    kwargs = {**(params or {}), "random_state": int(seed), "use_shipped": False, "n_holdout_states": 0,
              "progress": progress}
    try:
        explainer = AmortizedShapExplainer(**kwargs)
        explainer.validate_params(env)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"bad shap_amortized parameters: {exc}") from None
    agent = spec.load_agent()
    traj = rollout_states(env, agent, episodes, seed=seed + FIT_SEED_OFFSET) if episodes else None
    t0, cpu0 = time.perf_counter(), time.process_time()
    explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    total, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    held = rollout_states(env, agent, holdout_episodes, seed=seed + HOLDOUT_SEED_OFFSET)
    rng = np.random.default_rng(seed + HOLDOUT_SEED_OFFSET)
    held = held[np.sort(rng.choice(len(held), min(holdout_states, len(held)), replace=False))]
    game = explainer.game_
    phi_star, delta = coalition_targets(game, held, progress, "amortized SHAP: held-out values")
    explainer.accuracy_ = accuracy_report(
        predict(explainer.network_, held, delta), phi_star, agent.output_names,
        f"held-out agent-trajectory states: {len(held)} of {holdout_episodes} episodes with seeds "
        f"{seed + HOLDOUT_SEED_OFFSET}..{seed + HOLDOUT_SEED_OFFSET + holdout_episodes - 1} (training episodes "
        f"{seed + FIT_SEED_OFFSET}.. {seed + FIT_SEED_OFFSET + max(episodes, 1) - 1})")
    explainer.training_.update({"total_time_s": total, "total_cpu_s": cpu, "fit_episodes": int(episodes),
                                "machine_load_average": os.getloadavg()[0]})
    return explainer, agent


def run(args: argparse.Namespace) -> int:
    """``xaiframe train-amortized``: train, save ``ENV.npz`` + ``ENV.json``, print the report as JSON."""
    if not args.out.strip():
        raise UsageError("--out: an empty path is not a folder; name the folder for the weights")
    check_not_in_package(args.out, args.force)
    params = {k: v for k, v in (("epochs", args.epochs), ("width", args.width), ("depth", args.depth),
                                ("n_train_states", args.states)) if v is not None}
    explainer, agent = train_for_env(args.env, args.seed, params, args.episodes, args.holdout_episodes,
                                     args.holdout_states, progress=False if args.no_progress else None)
    explainer.training_["command"] = "xaiframe " + " ".join(sys.argv[1:])
    out = Path(args.out) / f"{explainer.env_name_}"
    try:
        js = save_weights(out, explainer.network_, weights_metadata(explainer, agent, explainer.env_name_))
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot write the weights: {exc.strerror or exc}") from None
    print(json.dumps({"weights": str(js), "accuracy": explainer.accuracy_,
                      "training": {k: v for k, v in explainer.training_.items() if k != "epoch_losses"}},
                     indent=2))
    return 0
