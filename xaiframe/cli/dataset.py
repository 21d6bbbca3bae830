"""``xaiframe explain-dataset``: its options and the command (wired into the parser by :mod:`xaiframe.cli.parser`).

The explainer is built and fitted exactly as ``compare`` and ``explain`` do
(the environment's defaults under ``--set``, ``random_state`` from
``--seed``, fit trajectories from the agent's episodes seeded ``seed +
100000``), once, in this process; the backend then ships it to the workers.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from xaiframe.cli.common import (
    EXIT_OK,
    EXIT_PLUGIN_FAILED,
    apply_tree,
    check_not_in_package,
    check_set_names,
    env_spec,
    explainer_class,
    get_env,
    load_spec_agent,
    make_explainer,
    parse_sets,
    spec_of_run,
)
from xaiframe.cli.export import check_mcap_out, export_dataset_folder
from xaiframe.cli.map_bag import bag_states, bag_summary_lines
from xaiframe.cli.runs import checked_config
from xaiframe.core.budget import control_period_of
from xaiframe.core.errors import UsageError
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe.dataset.core import DatasetFolderError, check_out_dir, explain_dataset
from xaiframe.dataset.states import StatesError, file_fingerprint, load_states
from xaiframe.distributed import open_backend
from xaiframe.run.csv_io import RunFolderError
from xaiframe.run.fitted import params_json
from xaiframe.run.records import load_run_json

__all__ = ["run"]


def _spec_and_states(args: argparse.Namespace) -> tuple[Any, Any, Any, Path]:
    """The environment (from the options, or the run folder's) and the checked states with their file."""
    path = Path(args.states)
    if args.map is not None:  # a robot log: the environment from the options, the states from the map
        spec = env_spec(args)
        env = spec.make_env()
        return spec, env, bag_states(path, args.map, env), path
    # a run folder's environment, unless --env or a whole own agent (--gym-id and --agent) replaces it; own-agent
    # options short of that confirm what its recorded recipe may not do alone (spec_of_run)
    own = args.gym_id is not None and args.agent is not None
    if path.is_dir() and args.env is None and not own:
        try:
            meta = load_run_json(path)
        except (RunFolderError, OSError) as exc:
            raise UsageError(f"{path} is a folder but not a run folder: {exc}") from None
        args.own_agent_meta = meta.get("own_agent") if isinstance(meta.get("own_agent"), dict) else None
        spec = spec_of_run(meta, args)
    else:
        spec = env_spec(args)
        meta = _run_meta(path) if path.is_dir() else None
        if meta is not None and args.env is not None and get_env(args.env).name != meta.get("env"):
            raise UsageError(f"--env {args.env} but {path} is a run of {meta.get('env')!r}; leave --env out")
    env = spec.make_env()
    try:
        X, source = load_states(path, tuple(env.feature_names))
    except StatesError as exc:
        raise UsageError(str(exc)) from None
    return spec, env, X, source


def _run_meta(path: Path) -> dict[str, Any] | None:
    try:
        return load_run_json(path)
    except (RunFolderError, OSError):
        return None  # load_states says what is wrong with the folder


def run(args: argparse.Namespace) -> int:
    """Fit the explainer once, explain every state on the backend (then ``--mcap``), exit 3 when a shard failed."""

    check_not_in_package(args.out, False)
    mcap = None if args.mcap is None else check_mcap_out(args.mcap, bool(args.overwrite))  # before any work
    spec, env, X, source = _spec_and_states(args)
    explainer_class(args.method)
    sets = parse_sets(args.set)
    check_set_names(sets, [args.method], "command")
    apply_tree(sets, args.tree, [args.method])
    params = sets.get(args.method, {})
    explainer = make_explainer(spec, args.method, params, seed=args.seed, domain=env)
    fit_episodes = spec.fit_episodes if args.fit_episodes is None else args.fit_episodes
    agent = load_spec_agent(spec)
    parameters = {"env": spec.name, "own_agent": getattr(args, "own_agent_meta", None),
                  "agent": getattr(agent, "name", None), "method": args.method,
                  "params": params_json(explainer), "seed": int(args.seed), "fit_episodes": int(fit_episodes)}
    bag = args.map is not None
    fingerprint = X.fingerprint() if bag else file_fingerprint(source)
    n_rows = X.n_rows if bag else len(X)
    try:  # a rerun that would be refused is refused before the fit
        check_out_dir(args.out, {"parameters": parameters, "input": fingerprint, "chunk": args.chunk,
                                 "n_rows": n_rows, **({"batch": True} if args.batch else {})}, args.overwrite)
    except DatasetFolderError as exc:
        raise UsageError(str(exc)) from None
    with open_backend(args.backend, address=args.address, workers=args.workers) as backend:
        reused = bool(params.get("tree_path"))
        print(f"fitting {args.method} " + ("from the tree file ..." if reused else
                                           f"({fit_episodes} agent episodes for its data) ..."), file=sys.stderr)
        traj = None if reused or not fit_episodes else rollout_states(env, agent, fit_episodes,
                                                                        seed=args.seed + 100_000)
        try:
            explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        try:
            config = checked_config(backend=backend, overwrite=args.overwrite, progress=not args.no_progress)
            manifest = explain_dataset(X, explainer, args.out, config, chunk=args.chunk, retries=args.retries,
                                       parameters=parameters, input_fingerprint=fingerprint,
                                       input_path=str(source.resolve()), batch=args.batch,
                                       input_report=X.report() if bag else None)
        except ValueError as exc:  # the folder, or an explainer that cannot be shipped
            raise UsageError(str(exc)) from None
    if bag:  # the states made and skipped, and the action trust line
        for line in bag_summary_lines(X, args.out, env):
            print(line, file=sys.stderr)
    shards = manifest["shards"]
    failed = [s for s in shards if s["status"] != "done"]
    n_ok = sum(s["n_ok"] or 0 for s in shards if s["status"] == "done")
    n_done_rows = sum(s["rows"][1] - s["rows"][0] for s in shards if s["status"] == "done")
    print(f"{n_done_rows:,} of {manifest['n_rows']:,} states explained in {len(shards) - len(failed)} of "
          f"{len(shards)} shards ({n_done_rows - n_ok:,} states with an error: ok = false) -> {args.out}")
    if mcap is not None:  # the done shards, a shard at a time (failed ones are not in it: a rerun redoes them)
        print(export_dataset_folder(Path(args.out), mcap, True, control_period_of(env)), file=sys.stderr)
    if failed:
        first = failed[0]
        print(f"xaiframe: {len(failed)} shard(s) failed after {first['attempts']} attempt(s), e.g. shard "
              f"{first['index']}: {first['error']} (rerun the same command to redo them; exit code "
              f"{EXIT_PLUGIN_FAILED})", file=sys.stderr)
        return EXIT_PLUGIN_FAILED
    return EXIT_OK
