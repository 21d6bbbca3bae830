"""``xaiframe evaluate-agent`` and ``xaiframe train-agent``: an environment's agent (or a surrogate) run and trained."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.cli.common import check_not_in_package, env_spec, get_env, load_spec_agent, make_explainer
from xaiframe.core.argtypes import readable_file, writable_dir
from xaiframe.core.errors import UsageError
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states, run_episode


def driver_black_box(spec, env, agent, driver: str, tree: str | None, seed: int):
    """The agent itself, or a surrogate explainer's model (e.g. the LMT) as the controller."""
    if driver == "agent":
        if tree:
            raise UsageError("--tree only makes sense with --driver NAME (e.g. --driver lmt)")
        return agent

    params: dict[str, Any] = {}
    if tree:
        readable_file(tree, "tree file")
        params["tree_path"] = tree
    explainer = make_explainer(spec, driver, params, seed=seed, domain=env)
    if not explainer.tags.surrogate or not hasattr(explainer, "surrogate_black_box"):
        raise UsageError(f"--driver {driver}: that explainer has no surrogate model that could drive the system")
    print(f"fitting {driver} to drive the system ...", file=sys.stderr)
    traj = None if tree else rollout_states(env, agent, spec.fit_episodes, seed=seed + 100_000)
    try:
        explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return explainer.surrogate_black_box()


def cmd_evaluate_agent(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    spec = env_spec(args)
    env = spec.make_env()
    agent = load_spec_agent(spec)
    driver = driver_black_box(spec, env, agent, args.driver, args.tree, args.seed)
    returns, lengths, extra_rows = [], [], []
    for i in tqdm(range(args.episodes), desc=f"evaluating {args.driver} on {spec.name}", file=sys.stderr,
                  disable=args.no_progress, leave=False):
        try:
            ep = run_episode(env, driver, seed=args.seed + i)
        except ValueError as exc:  # e.g. a driver returning a non-finite action
            raise UsageError(f"episode with seed {args.seed + i}: {exc}") from None
        returns.append(ep.ret)
        lengths.append(ep.length)
        if spec.episode_metrics is not None:
            extra_rows.append(spec.episode_metrics(env, ep.info, ep.terminated, ep.truncated))
    result: dict[str, Any] = {
        "env": spec.name,
        "driver": args.driver,
        "episodes": args.episodes,
        "seed": args.seed,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "min_return": float(np.min(returns)),
        "max_return": float(np.max(returns)),
        "mean_length": float(np.mean(lengths)),
    }
    if extra_rows:
        for key in extra_rows[0]:
            vals = [float(r[key]) for r in extra_rows]
            result[f"{key}_rate" if isinstance(extra_rows[0][key], (bool, np.bool_)) else f"mean_{key}"] = float(np.mean(vals))
    if args.json:
        print(json.dumps(result))
    else:
        width = max(len(k) for k in result) + 2
        for k, v in result.items():
            print(f"{k:<{width}}{v:.4g}" if isinstance(v, float) else f"{k:<{width}}{v}")
    return 0


def cmd_train_agent(args: argparse.Namespace) -> int:
    spec = get_env(args.env)
    if spec.train_agent is None:
        raise UsageError(f"environment {spec.name!r} has no training recipe")
    if not args.out.strip():
        raise UsageError("--out: an empty path is not a folder; name the folder for the weights")
    check_not_in_package(args.out, args.force)
    out = writable_dir(Path(args.out), "--out folder")
    result = spec.train_agent(out_dir=out, seed=args.seed, total_timesteps=args.timesteps,
                              progress=not args.no_progress)
    print(json.dumps(result, indent=2, default=str))
    return 0
