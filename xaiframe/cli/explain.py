"""``xaiframe explain``: one state explained with one method, given as numbers or as a step of a run folder."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from xaiframe.cli.common import (
    apply_tree,
    check_set_names,
    env_spec,
    explainer_class,
    get_env,
    load_spec_agent,
    make_explainer,
    parse_sets,
    spec_of_run,
)
from xaiframe.core.argtypes import parse_floats, readable_file
from xaiframe.core.errors import UsageError
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe.run.csv_io import RunFolderError
from xaiframe.run.records import read_run


def warn_out_of_range(x: np.ndarray, env) -> None:
    lo, hi = np.asarray(env.state_low, dtype=np.float64), np.asarray(env.state_high, dtype=np.float64)
    out = [f"{f}={v:.4g} (valid {a:.4g} … {b:.4g})" for f, v, a, b in zip(env.feature_names, x, lo, hi)
           if not a <= v <= b]
    if out:
        print("warning: the state lies outside the environment's valid state ranges (explanations there rest on "
              "extrapolation): " + ", ".join(out), file=sys.stderr)


def run_reload_params(run_dir: Path, meta: dict[str, Any], method: str) -> dict[str, Any]:
    """Constructor parameters that reload ``method``'s fitted state saved in the run folder (paths resolved)."""
    info = meta.get("methods", {}).get(method) or {}
    saved = info.get("reload_params")
    if not isinstance(saved, dict):
        return {}
    out: dict[str, Any] = {}
    for k, v in saved.items():
        if isinstance(v, str) and k.endswith("_path"):
            p = (run_dir / v).resolve()
            if run_dir.resolve() not in p.parents:
                raise UsageError(f"{run_dir}/run.json: reload_params.{k} points outside the run folder ({v!r})")
            readable_file(p, f"saved {method} model")
            v = str(p)
        out[k] = v
    return out


def state_from_run(args: argparse.Namespace) -> tuple[Path, dict[str, Any], np.ndarray]:
    run_dir = Path(args.run)
    try:
        meta, traj, _ = read_run(run_dir)
    except (RunFolderError, OSError) as exc:
        raise UsageError(str(exc)) from None
    if args.step is None:
        raise UsageError("--run needs --step N (the step to explain; --episode defaults to 0)")
    if args.episode is None:
        args.episode = 0
    row = traj[(traj["episode"] == args.episode) & (traj["step"] == args.step)] if len(traj) else traj
    if row.empty:
        steps = traj.loc[traj["episode"] == args.episode, "step"] if len(traj) else traj
        have = f"steps {int(steps.min())}–{int(steps.max())}" if len(steps) else "no steps"
        raise UsageError(f"{run_dir} has no step {args.step} in episode {args.episode} ({have})")
    x = row[list(meta["feature_names"])].to_numpy(dtype=np.float64)[0]
    return run_dir, meta, x


def cmd_explain(args: argparse.Namespace) -> int:

    if (args.state is None) == (args.run is None):
        raise UsageError("give either --state V1,V2,... or --run DIR --step N")
    reload: dict[str, Any] = {}
    if args.run is not None:
        run_dir, meta, x = state_from_run(args)
        if args.env is not None and get_env(args.env).name != meta["env"]:
            raise UsageError(f"--env {args.env} but {run_dir} is a run of {meta['env']!r}; leave --env out")
        spec = spec_of_run(meta, args)  # own-agent options only confirm the recorded recipe
        env = spec.make_env()
        if tuple(env.feature_names) != tuple(meta["feature_names"]):
            raise UsageError(f"{run_dir} has features {meta['feature_names']}, but the installed {spec.name} "
                             f"environment has {list(env.feature_names)}")
        seed = int(meta.get("seed", 0)) if args.seed is None else args.seed
        if args.tree is None:
            reload = run_reload_params(run_dir, meta, args.method)
    else:
        spec = env_spec(args)
        env = spec.make_env()
        if args.step is not None or args.episode is not None:
            raise UsageError("--step and --episode go with --run DIR")
        x = np.array(parse_floats(args.state, len(env.feature_names),
                                  f"--state ({', '.join(env.feature_names)})"))
        seed = args.seed or 0
    warn_out_of_range(x, env)
    explainer_class(args.method)
    sets = parse_sets(args.set)
    check_set_names(sets, [args.method], "command")
    apply_tree(sets, args.tree, [args.method])
    params = {**reload, **sets.get(args.method, {})}
    explainer = make_explainer(spec, args.method, params, seed=seed, domain=env)
    agent = load_spec_agent(spec)
    reused = bool(params.get("tree_path"))
    if reused:
        print(f"fitting {args.method} from {'the run folder' if reload else 'the tree file'} ...", file=sys.stderr)
        traj_states = None
    else:
        print(f"fitting {args.method} ({spec.fit_episodes} agent episodes for its data) ...", file=sys.stderr)
        traj_states = rollout_states(env, agent, spec.fit_episodes, seed=seed + 100_000)
    try:
        explainer.fit(agent, FitData(domain=env, trajectory_states=traj_states, env_name=spec.name))
        expl = explainer.explain(x)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(expl.as_dict(), indent=2))
        return 0
    formatter: Callable | None = getattr(type(explainer), "format_explanation", None)
    if formatter is not None:
        print(formatter(expl, env))
        return 0
    print("state: " + ", ".join(f"{f}={v:.4g}" for f, v in zip(env.feature_names, x)))
    if expl.kind == "attribution":
        for o, row, base in zip(expl.output_names, expl.attributions, expl.base_values):
            print(f"{o} (base {base:.4g}): " + ", ".join(f"{f} {v:+.4g}" for f, v in zip(expl.feature_names, row)))
    else:
        print(json.dumps(expl.as_dict(), indent=2))
    return 0
