"""``xaiframe build-tree``: build an LMT for an environment's agent, print its fidelity, save it as JSON.

::

    xaiframe build-tree --env pendulum --leaves 220 --out tree.json
    xaiframe build-tree --env docking --ofs "0:x~,y~,psi~;3:d_obs,psi~_obs;6:u,v,r" --seeds 4 --jobs 2
    xaiframe build-tree --env docking --add-states runs/docking-1 --out repaired.json   # trust-driven repair
    xaiframe build-tree --env pendulum --on-policy 'episodes=100,rounds=3' --out tree.json   # on-policy data

With ``--add-states RUN_DIR`` (repeatable) the tree is rebuilt with the run's
untrusted states added to its training data (``xaiframe_lmt.repair``): same
parameters, random states and fit trajectories as the run's tree unless a flag
says otherwise, and the old tree (``RUN_DIR/fitted/lmt.tree.json`` or
``--tree``) and the new one are measured on the run's states and on held-out
states.

The environment's own LMT defaults (``EnvSpec.explainer_defaults["lmt"]``,
e.g. docking's OFS) apply unless overridden by a flag. The saved file records
the environment, the build parameters, a fingerprint of the agent and the
fidelity, so ``xaiframe compare --tree tree.json`` can reuse it.
"""
from __future__ import annotations

import argparse

from xaiframe.agents.options import add_own_agent_options
from xaiframe.core.argtypes import bounded_float, count, parse_float, text
from xaiframe.core.argtypes import seed as seed_type
from xaiframe.core.errors import UsageError
from xaiframe.core.limits import (
    MAX_FIT_EPISODES,
    MAX_ITERATIONS,
    MAX_JOBS,
    MAX_LEAVES,
    MAX_SAMPLES,
    MAX_SEED,
    MAX_TREES,
)
from xaiframe.distributed import add_backend_options

from .explainer import MAX_EXTRA_COPIES
from .on_policy import CHOICE_FIELDS, INTEGER_FIELDS, check_on_policy
from .repair import DEFAULT_EXTRA_COPIES, DEFAULT_EXTRA_RADIUS, DEFAULT_TRUST_THRESHOLD_PCT

__all__ = ["HELP", "configure", "parse_weights", "parse_on_policy"]

HELP = "build a linear model tree of an environment's agent, print its fidelity and save it (JSON)"


def configure(parser: argparse.ArgumentParser) -> None:
    """The ``build-tree`` options (argparse)."""
    parser.add_argument("--env", type=text("an environment name"),
                        help="environment name (default: pendulum; with --add-states, the run's)")
    add_own_agent_options(parser)  # --gym-id/--agent: a tree of your own SB3 agent, no plugin needed
    parser.add_argument("--leaves", type=count(1, MAX_LEAVES), help=f"maximum number of leaves N, 1 to {MAX_LEAVES:,} "
                        "(default: the environment's LMT default, else 128)")
    parser.add_argument("--min-samples", type=count(1, MAX_SAMPLES), help="minimum samples per leaf M (default 20)")
    parser.add_argument("--samples", type=count(1, MAX_SAMPLES),
                        help=f"random states sampled for training, 1 to {MAX_SAMPLES:,} (default: the LMT's)")
    parser.add_argument("--ofs", type=text("an OFS spec"),
                        help="ordered feature splitting, e.g. '0:x,y;2:theta_dot' (group from that depth on; "
                                      "default: the environment's, else none)")
    parser.add_argument("--exclude", type=text("feature names"),
                        help="comma-separated features never split on or used (default: none)")
    parser.add_argument("--iterations", type=count(1, MAX_ITERATIONS),
                        help=f"iterative building rounds (Paper C Algorithm 2), 1 to {MAX_ITERATIONS} (default 1)")
    parser.add_argument("--seeds", type=count(1, MAX_TREES),
                        help=f"randomised trees to build, 1 to {MAX_TREES:,}; the best on validation is kept (default 1)")
    parser.add_argument("--jobs", type=count(1, MAX_JOBS), default=1,
                        help="parallel jobs for --seeds on this machine (joblib; with --backend ray the workers "
                             "build them instead)")
    parser.add_argument("--separate", action="store_true", help="one tree per output (sep. H-LMT)")
    parser.add_argument("--seed", type=seed_type(), help=f"random state, 0 to {MAX_SEED:,} (default 0; with "
                        "--add-states, the old tree's, and the run's seed for the fit trajectories)")
    parser.add_argument("--episodes", type=count(0, MAX_FIT_EPISODES),
                        help=f"agent episodes for trajectory states, 0 to {MAX_FIT_EPISODES:,} "
                             "(default: the environment's fit_episodes)")
    parser.add_argument("--traj-share", type=bounded_float(0.0, 1.0),
                        help="share of trajectory states in the training data, 0 to below 1 (default: the LMT's)")
    parser.add_argument("--weights", type=text("output weights"),
                        help="output weights in the split loss, e.g. 'a1=4,a2=8' (others weigh 1; "
                                          "default: the environment's)")
    parser.add_argument("--no-clip", action="store_true", help="do not clip tree actions to the action range")
    pol = parser.add_mutually_exclusive_group()
    pol.add_argument("--on-policy", nargs="?", const="", default=None, type=str, metavar="K=V,...",
                     help="train on the agent's own (and perturbed) rollouts and refine where the tree misses on "
                          "them (xaiframe_lmt.on_policy); optional settings over the environment's, e.g. "
                          "'episodes=200,rounds=4' or 'hybrid_rows=300000' (interventional hybrids, for lmt_shap) "
                          "(default: the environment's, e.g. docking's and the pendulum's; else off)")
    pol.add_argument("--no-on-policy", action="store_true", help="sampled and trajectory states only, even where "
                                                                 "the environment's default is on-policy")
    parser.add_argument("--out", type=text("a path"),
                        help="where to save the tree (JSON; default: do not save); inside the installed "
                                      "package only with --force")
    parser.add_argument("--force", action="store_true", help="allow --out inside the installed package "
                                                             "(rebuilding the shipped tree)")
    parser.add_argument("--rules", action="store_true", help="also print the tree's rules")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_options(parser)  # --backend ray: the --seeds trees of each iteration are Ray tasks
    rep = parser.add_argument_group("trust-driven repair")
    rep.add_argument("--add-states", type=text("a run folder"), action="append", metavar="RUN_DIR",
                     help="rebuild with the untrusted states of this run folder's lmt records added (repeatable; "
                          "default: none, a plain build)")
    rep.add_argument("--trust-threshold", type=bounded_float(0.0, 100.0, low_open=True), metavar="PCT",
                     help="a step is untrusted when the tree is off by more than PCT %% of an action's range, "
                          f"(0, 100] (default: the run's trusted column, else {DEFAULT_TRUST_THRESHOLD_PCT:g})")
    rep.add_argument("--tree", type=text("a tree file"),
                     metavar="OLD.json", help="the tree to repair and compare with (default: "
                                                        "RUN_DIR/fitted/lmt.tree.json of the first run)")
    rep.add_argument("--extra-copies", type=count(1, MAX_EXTRA_COPIES), metavar="K",
                     help=f"each untrusted state counts K times: itself and K-1 neighbours, 1 to "
                          f"{MAX_EXTRA_COPIES:,} (default {DEFAULT_EXTRA_COPIES})")
    rep.add_argument("--extra-radius", type=bounded_float(0.0, 1.0), metavar="R",
                     help="the neighbours' spread in units of each feature's spread over the random training "
                          f"states, 0 (exact copies) to 1 (default {DEFAULT_EXTRA_RADIUS:g})")


def parse_weights(spec: str) -> dict[str, float]:
    """``'a1=4,a2=8'`` -> ``{"a1": 4.0, "a2": 8.0}``; a clear error for anything else (ASCII numbers, each output once)."""
    out: dict[str, float] = {}
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        name, sep, value = part.partition("=")
        w = parse_float(value)
        if not sep or not name.strip() or w is None or not w > 0 or w == float("inf"):
            raise UsageError(f"--weights: {part!r} is not OUTPUT=POSITIVE_NUMBER (e.g. 'a1=4,a2=8')")
        if name.strip() in out:
            raise UsageError(f"--weights names {name.strip()!r} twice")
        out[name.strip()] = w
    if not out:
        raise UsageError("--weights: give at least one OUTPUT=WEIGHT")
    return out




def parse_on_policy(spec: str) -> dict[str, int | float | str]:
    """``'episodes=200,rounds=4'`` -> ``{"episodes": 200, "rounds": 4}`` (the :class:`OnPolicySpec` fields);
    checked there, so an unknown name or a bad value is named."""
    out: dict[str, int | float | str] = {}
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        name, sep, value = part.partition("=")
        name = name.strip()
        if name in CHOICE_FIELDS and sep:
            out[name] = value.strip()
            continue
        if name in INTEGER_FIELDS and value.strip().isdigit():
            out[name] = int(value)
            continue
        v = parse_float(value)
        if not sep or not name or v is None:
            raise UsageError(f"--on-policy: {part!r} is not NAME=NUMBER (e.g. 'episodes=200,rounds=4')")
        out[name] = v
    try:
        check_on_policy(out, "--on-policy")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return out
