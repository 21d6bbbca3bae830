"""``xaiframe train-amortized``: train the amortized SHAP explainer of an environment's agent and save it.

::

    xaiframe train-amortized --env docking --out trained-amortized          # -> trained-amortized/docking.npz + .json
    xaiframe train-amortized --env docking --out plugins/shap_amortized/weights --force   # the shipped weights

With the defaults (seed 0, the explainer's default recipe) it reproduces the shipped weights: the same
background as ``shap_kernel``'s with ``random_state=0``, trajectory states from ``--episodes`` agent episodes
with seeds ``seed + 100000 + j`` (the runner's convention for fitting), training seeded by ``--seed`` on one
core. The held-out report is measured on ``--holdout-states`` states of ``--holdout-episodes`` *other*
episodes (seeds ``seed + 900000 + j``) against exact Kernel SHAP of the same game, and stored in the JSON.
Prints the report and the training time as JSON.
"""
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
from xaiframe.core.argtypes import count, text
from xaiframe.core.argtypes import seed as seed_type
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.errors import UsageError
from xaiframe.core.explainer import FitData
from xaiframe.core.limits import MAX_FIT_EPISODES, MAX_SAMPLES
from xaiframe.core.rollout import rollout_states
from xaiframe.plugins import UnknownPluginError, environment_with_agent

from .explainer import AmortizedShapExplainer, weights_metadata
from .train import accuracy_report, coalition_targets, predict
from .weights import save_weights

__all__ = ["FIT_SEED_OFFSET", "HELP", "HOLDOUT_SEED_OFFSET", "configure", "run", "train_for_env"]

HELP = "train the amortized SHAP explainer (FastSHAP) of an environment's agent and save it (npz + JSON)"
#: trajectory episodes for training start at ``seed + FIT_SEED_OFFSET`` (the runner's fit episodes do too)
FIT_SEED_OFFSET = 100_000
#: held-out episodes start at ``seed + HOLDOUT_SEED_OFFSET``: never among the training episodes
HOLDOUT_SEED_OFFSET = 900_000
DEFAULT_EPISODES = 20
DEFAULT_HOLDOUT_EPISODES = 5
DEFAULT_HOLDOUT_STATES = 200


def configure(parser: argparse.ArgumentParser) -> None:
    """The ``train-amortized`` options (argparse)."""
    parser.add_argument("--env", type=text("an environment name"), default="pendulum",
                        help="environment name (default: pendulum)")
    parser.add_argument("--seed", type=seed_type(), default=0, help="random state of the background and the "
                        "training, and the base of the episode seeds (default 0: the shipped weights)")
    parser.add_argument("--epochs", type=count(1, 100_000), help="training epochs (default: the explainer's)")
    parser.add_argument("--width", type=count(1, 4096), help="hidden units per layer (default: the explainer's)")
    parser.add_argument("--depth", type=count(1, 8), help="hidden layers (default: the explainer's)")
    parser.add_argument("--states", type=count(2, MAX_SAMPLES), help="training states (default: the explainer's)")
    parser.add_argument("--episodes", type=count(0, MAX_FIT_EPISODES), default=DEFAULT_EPISODES,
                        help=f"agent episodes for trajectory training states (default {DEFAULT_EPISODES})")
    parser.add_argument("--holdout-episodes", type=count(1, MAX_FIT_EPISODES), default=DEFAULT_HOLDOUT_EPISODES,
                        help=f"other agent episodes for the held-out report (default {DEFAULT_HOLDOUT_EPISODES})")
    parser.add_argument("--holdout-states", type=count(1, MAX_SAMPLES), default=DEFAULT_HOLDOUT_STATES,
                        help=f"held-out states measured (default {DEFAULT_HOLDOUT_STATES})")
    parser.add_argument("--out", type=text("a path"), default="trained-amortized",
                        help="folder for ENV.npz + ENV.json (default trained-amortized); the package's own "
                             "weights/ folder only with --force")
    parser.add_argument("--force", action="store_true", help="allow --out inside the installed package")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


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
