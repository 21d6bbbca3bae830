"""``xaiframe build-tree``: build an LMT for an environment's agent, print its fidelity, save it as JSON.

::

    xaiframe build-tree --env pendulum --leaves 220 --out tree.json
    xaiframe build-tree --env docking --ofs "0:x~,y~,psi~;3:d_obs,psi~_obs;6:u,v,r" --seeds 4 --jobs 2

The environment's own LMT defaults (``EnvSpec.explainer_defaults["lmt"]``,
e.g. docking's OFS) apply unless overridden by a flag. The saved file records
the environment, the build parameters, a fingerprint of the agent and the
fidelity, so ``xaiframe compare --tree tree.json`` can reuse it.
"""
from __future__ import annotations

import argparse
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from xaiframe.cli import positive_int
from xaiframe.cli_errors import UsageError

__all__ = ["HELP", "configure", "run", "build_tree"]

HELP = "build a linear model tree of an environment's agent, print its fidelity and save it (JSON)"



def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="pendulum", help="environment name (default pendulum)")
    parser.add_argument("--leaves", type=positive_int, help="maximum number of leaves N")
    parser.add_argument("--min-samples", type=positive_int, help="minimum samples per leaf M")
    parser.add_argument("--samples", type=positive_int, help="random states sampled for training")
    parser.add_argument("--ofs", help="ordered feature splitting, e.g. '0:x,y;2:theta_dot' (group from that depth on)")
    parser.add_argument("--exclude", help="comma-separated features never used")
    parser.add_argument("--iterations", type=positive_int, help="iterative building rounds (Paper C Algorithm 2)")
    parser.add_argument("--seeds", type=positive_int, help="randomised trees to build; the best on validation is kept")
    parser.add_argument("--jobs", type=int, default=1, help="parallel jobs for --seeds (joblib; default 1)")
    parser.add_argument("--separate", action="store_true", help="one tree per output (sep. H-LMT)")
    parser.add_argument("--seed", type=int, default=0, help="random state (default 0)")
    parser.add_argument("--episodes", type=positive_int,
                        help="agent episodes for trajectory states (default: the environment's fit_episodes)")
    parser.add_argument("--traj-share", type=float, help="share of trajectory states in the training data (0-1)")
    parser.add_argument("--weights", help="output weights in the split loss, e.g. 'a1=4,a2=8' (others weigh 1)")
    parser.add_argument("--no-clip", action="store_true", help="do not clip tree actions to the action range")
    parser.add_argument("--out", help="where to save the tree (JSON); default: do not save")
    parser.add_argument("--rules", action="store_true", help="also print the tree's rules")
    parser.add_argument("--no-progress", action="store_true")


def parse_weights(text: str) -> dict[str, float]:
    """``'a1=4,a2=8'`` -> ``{"a1": 4.0, "a2": 8.0}``; a clear error for anything else."""
    out: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        name, sep, value = part.partition("=")
        try:
            w = float(value)
        except ValueError:
            w = float("nan")
        if not sep or not name.strip() or not w > 0 or w == float("inf"):
            raise UsageError(f"--weights: {part!r} is not OUTPUT=POSITIVE_NUMBER (e.g. 'a1=4,a2=8')")
        out[name.strip()] = w
    if not out:
        raise UsageError("--weights: give at least one OUTPUT=WEIGHT")
    return out


def build_tree(env_name: str, params: dict[str, Any], episodes: int | None, seed: int, progress: bool):
    """Fit an ``LMTExplainer`` (never from the shipped tree) on the environment's agent; returns it and the env."""


    from xaiframe.explainer import FitData
    from xaiframe.plugins import UnknownPluginError, get_environment
    from xaiframe.rollout import rollout_states

    from .explainer import LMTExplainer

    try:
        spec = get_environment(env_name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None
    if spec.load_agent is None:
        raise UsageError(f"environment {spec.name!r} ships no agent to explain")
    env = spec.make_env()
    try:
        agent = spec.load_agent()
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot load the {spec.name} agent: {exc}") from None
    kwargs = {**spec.explainer_defaults.get("lmt", {}), **params, "use_shipped": False, "progress": progress}
    try:
        explainer = LMTExplainer(**kwargs)
    except TypeError as exc:
        raise UsageError(f"bad LMT parameters: {exc}") from None
    episodes = spec.fit_episodes if episodes is None else episodes
    if progress:
        print(f"collecting {episodes} agent episodes on {spec.name} ...", file=sys.stderr)
    traj = rollout_states(env, agent, episodes, seed=seed + 100_000)
    try:
        explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    except ValueError as exc:
        raise UsageError(str(exc)) from None

    return explainer, env, spec, agent


def run(args: argparse.Namespace) -> int:
    from .explainer import agent_fingerprint
    from .fidelity import format_fidelity
    from .rules import export_text
    from .serialize import save_tree

    params: dict[str, Any] = {"random_state": args.seed, "n_jobs": args.jobs}
    for flag, key in (("leaves", "max_leaves"), ("min_samples", "min_samples_leaf"), ("samples", "n_samples"),
                      ("ofs", "ofs"), ("iterations", "iterations"), ("seeds", "n_trees")):
        v = getattr(args, flag)
        if v is not None:
            params[key] = v
    if args.exclude:
        params["exclude_features"] = [s.strip() for s in args.exclude.split(",") if s.strip()]
    if args.separate:
        params["multi_output"] = "separate"
    if args.weights:
        params["output_weights"] = parse_weights(args.weights)
    if args.traj_share is not None:
        if not 0.0 <= args.traj_share < 1.0:
            raise UsageError(f"--traj-share must be in [0, 1), got {args.traj_share}")
        params["trajectory_fraction"] = args.traj_share
    if args.no_clip:
        params["clip_to_action_range"] = False
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and out.is_dir():
        raise UsageError(f"--out {out} is a folder; give a file name such as tree.json")
    t0 = time.perf_counter()
    explainer, env, spec, agent = build_tree(args.env, params, args.episodes, args.seed, not args.no_progress)
    elapsed = time.perf_counter() - t0
    tree = explainer.tree_model_
    print(f"LMT for {spec.name} ({agent.name}): built in {elapsed:.2f} s "
          f"(tree {getattr(tree, 'fit_time_s_', float('nan')):.2f} s) on {explainer.n_train_} states")
    print(format_fidelity(explainer.fidelity_, getattr(env, "action_units", None)))
    if args.rules:
        print(export_text(tree))
    if out is not None:
        from .explainer import _json_roundtrip

        meta = {
            "env": spec.name,
            "agent": agent.name,
            "agent_fingerprint": agent_fingerprint(agent, env),
            "explainer_params": {k: _json_roundtrip(v) for k, v in explainer.get_params().items()},
            "fidelity": explainer.fidelity_,
            "history": explainer.history_,
            "n_train": explainer.n_train_,
            "trajectory_episodes": args.episodes,
            "build_seconds": elapsed,
            "created": datetime.now(timezone.utc).isoformat(),
        }
        try:
            save_tree(out, tree, metadata=meta)
        except OSError as exc:
            raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None
        print(f"saved {out}")
    return 0
