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

from xaiframe.core.argtypes import count, text
from xaiframe.core.argtypes import seed as seed_type
from xaiframe.core.limits import MAX_FIT_EPISODES, MAX_SAMPLES

__all__ = ["FIT_SEED_OFFSET", "HELP", "HOLDOUT_SEED_OFFSET", "configure"]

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


