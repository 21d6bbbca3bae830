"""``xaiframe explain-dataset``: its options and the command (``xaiframe.cli`` wires them in).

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

__all__ = ["HELP", "configure", "run"]

HELP = ("explain every state of a CSV/parquet file or a run folder with one method, in resumable parquet shards, "
        "in this process or on Ray")


def configure(p: argparse.ArgumentParser) -> None:
    """The command's options."""
    from ..cli_types import count, seed, text
    from ..distributed import add_backend_options
    from ..limits import MAX_FIT_EPISODES, MAX_SEED
    from ..own_agent import add_own_agent_options
    from .core import DEFAULT_CHUNK, MAX_CHUNK

    p.add_argument("states", metavar="STATES", type=text("a states file or run folder"),
                   help="a CSV or parquet file with one column per feature (extra columns ignored), or a run folder "
                        "(its trajectory.csv)")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="environment name or gymnasium id of an installed environment (default: the run's with a "
                        "run folder, else pendulum, unless --gym-id/--agent give your own)")
    add_own_agent_options(p)
    p.add_argument("--method", type=text("a method name"), required=True,
                   help="explainer name (see 'xaiframe plugins'; no default)")
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE",
                   help="explainer constructor parameter, value as JSON or 'none' (repeatable; default: none)")
    p.add_argument("--tree", type=text("a tree file"), help="saved tree for lmt or cfe (default: fit one)")
    p.add_argument("--fit-episodes", type=count(0, MAX_FIT_EPISODES), default=None,
                   help=f"agent episodes mixed into the explainer's fitting data, 0 to {MAX_FIT_EPISODES:,} "
                        "(default: the environment's)")
    p.add_argument("--seed", type=seed(), default=0,
                   help=f"seed of the explainer and of its fit episodes, 0 to {MAX_SEED:,} (default 0)")
    p.add_argument("--out", type=text("a path"), required=True, metavar="DIR",
                   help="results folder (manifest.json + shards/); a rerun into it resumes (no default)")
    p.add_argument("--overwrite", action="store_true",
                   help="start again when --out holds a run with other arguments or input (default: refuse)")
    p.add_argument("--chunk", type=count(1, MAX_CHUNK), default=DEFAULT_CHUNK, metavar="N",
                   help=f"states per shard (one task, one parquet file), 1 to {MAX_CHUNK:,} (default {DEFAULT_CHUNK})")
    p.add_argument("--retries", type=count(0, 100), default=1, metavar="N",
                   help="times a failed shard (e.g. a lost worker) is retried before it is recorded as failed, "
                        "0 to 100 (default 1)")
    add_backend_options(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _spec_and_states(args: argparse.Namespace) -> tuple[Any, Any, Any, Path]:
    """The environment (from the options, or the run folder's) and the checked states with their file."""
    from ..cli import _env_spec, _get_env, _spec_of_run
    from ..cli_errors import UsageError
    from ..own_agent import own_agent_requested
    from ..records import RunFolderError, load_run_json
    from .states import StatesError, load_states

    path = Path(args.states)
    if path.is_dir() and args.env is None and not own_agent_requested(args):
        try:
            meta = load_run_json(path)
        except (RunFolderError, OSError) as exc:
            raise UsageError(f"{path} is a folder but not a run folder: {exc}") from None
        args.own_agent_meta = meta.get("own_agent") if isinstance(meta.get("own_agent"), dict) else None
        spec = _spec_of_run(meta)
    else:
        spec = _env_spec(args)
        meta = _run_meta(path) if path.is_dir() else None
        if meta is not None and args.env is not None and _get_env(args.env).name != meta.get("env"):
            raise UsageError(f"--env {args.env} but {path} is a run of {meta.get('env')!r}; leave --env out")
    env = spec.make_env()
    try:
        X, source = load_states(path, tuple(env.feature_names))
    except StatesError as exc:
        raise UsageError(str(exc)) from None
    return spec, env, X, source


def _run_meta(path: Path) -> dict[str, Any] | None:
    from ..records import RunFolderError, load_run_json

    try:
        return load_run_json(path)
    except (RunFolderError, OSError):
        return None  # load_states says what is wrong with the folder


def run(args: argparse.Namespace) -> int:
    """Fit the explainer once, explain every state on the backend, exit 3 when a shard failed."""
    from ..cli import (
        EXIT_OK,
        EXIT_PLUGIN_FAILED,
        _apply_tree,
        _check_set_names,
        _explainer_class,
        _load_agent,
        _make_explainer,
        _parse_sets,
        check_not_in_package,
    )
    from ..cli_errors import UsageError
    from ..distributed import open_backend
    from ..explainer import FitData
    from ..rollout import rollout_states
    from ..runner import params_json
    from .core import DatasetFolderError, check_out_dir, explain_dataset
    from .states import file_fingerprint

    check_not_in_package(args.out, False)
    spec, env, X, source = _spec_and_states(args)
    _explainer_class(args.method)
    sets = _parse_sets(args.set)
    _check_set_names(sets, [args.method], "command")
    _apply_tree(sets, args.tree, [args.method])
    params = sets.get(args.method, {})
    explainer = _make_explainer(spec, args.method, params, seed=args.seed, domain=env)
    fit_episodes = spec.fit_episodes if args.fit_episodes is None else args.fit_episodes
    agent = _load_agent(spec)
    parameters = {"env": spec.name, "own_agent": getattr(args, "own_agent_meta", None),
                  "agent": getattr(agent, "name", None), "method": args.method,
                  "params": params_json(explainer), "seed": int(args.seed), "fit_episodes": int(fit_episodes)}
    fingerprint = file_fingerprint(source)
    try:  # a rerun that would be refused is refused before the fit
        check_out_dir(args.out, {"parameters": parameters, "input": fingerprint, "chunk": args.chunk,
                                 "n_rows": len(X)}, args.overwrite)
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
            manifest = explain_dataset(X, explainer, args.out, backend=backend, chunk=args.chunk,
                                       retries=args.retries, parameters=parameters, input_fingerprint=fingerprint,
                                       overwrite=args.overwrite, input_path=str(source.resolve()),
                                       progress=not args.no_progress)
        except ValueError as exc:  # the folder, or an explainer that cannot be shipped
            raise UsageError(str(exc)) from None
    shards = manifest["shards"]
    failed = [s for s in shards if s["status"] != "done"]
    n_ok = sum(s["n_ok"] or 0 for s in shards if s["status"] == "done")
    n_done_rows = sum(s["rows"][1] - s["rows"][0] for s in shards if s["status"] == "done")
    print(f"{n_done_rows:,} of {manifest['n_rows']:,} states explained in {len(shards) - len(failed)} of "
          f"{len(shards)} shards ({n_done_rows - n_ok:,} states with an error: ok = false) -> {args.out}")
    if failed:
        first = failed[0]
        print(f"xaiframe: {len(failed)} shard(s) failed after {first['attempts']} attempt(s), e.g. shard "
              f"{first['index']}: {first['error']} (rerun the same command to redo them; exit code "
              f"{EXIT_PLUGIN_FAILED})", file=sys.stderr)
        return EXIT_PLUGIN_FAILED
    return EXIT_OK
