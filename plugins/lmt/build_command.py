"""``xaiframe build-tree``: build (or repair) a linear model tree of an environment's agent, print its fidelity,
save it. Its options are in :mod:`xaiframe_lmt.cli`, which ``xaiframe --help`` imports; this module is
imported only when the command runs."""
from __future__ import annotations

import argparse
import contextlib
import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from xaiframe.agents.options import own_agent_requested, resolve_args
from xaiframe.cli.common import check_not_in_package
from xaiframe.core.argtypes import names as name_list
from xaiframe.core.argtypes import readable_file, writable_file
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import EnvSpec
from xaiframe.core.errors import UsageError
from xaiframe.core.explainer import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe.distributed import open_backend
from xaiframe.plugins import UnknownPluginError, environment_with_agent
from xaiframe.run.records import load_run_json

from .cli import parse_on_policy, parse_weights
from .explainer import LMTExplainer, agent_fingerprint, json_roundtrip
from .fanout import TreeJobsFailed, trees_on
from .fidelity import format_fidelity
from .repair import (
    DEFAULT_EXTRA_COPIES,
    DEFAULT_EXTRA_RADIUS,
    check_agent_matches,
    collect_runs,
    evaluate_repair,
    format_repair,
    old_tree_of_run,
    prior_extra_states,
    tree_params_of,
)
from .rules import export_text
from .serialize import load_tree, save_tree

__all__ = ["build_tree", "reproduce_command", "run"]


def build_tree(env_name: str, params: dict[str, Any], episodes: int | None, seed: int, progress: bool,
               before_fit: Callable[[BlackBox, Any], None] | None = None
               ) -> tuple[LMTExplainer, Any, EnvSpec, BlackBox]:
    """Fit an ``LMTExplainer`` (never from the shipped tree) on the environment's agent.

    Returns ``(explainer, env, spec, agent)``. ``before_fit(agent, env)``, when given, runs after the agent is
    loaded and before any rollout (a check that raises ``ValueError`` becomes a ``UsageError``).
    """
    try:
        spec = environment_with_agent(env_name)
    except (UnknownPluginError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    env = spec.make_env()
    defaults = spec.explainer_defaults.get("lmt", {})
    kwargs = {**defaults, **params, "use_shipped": False, "progress": progress}
    if isinstance(defaults.get("on_policy"), dict) and (params.get("on_policy") is True
                                                          or isinstance(params.get("on_policy"), dict)):
        # --on-policy [K=V,...] over the environment's own settings
        kwargs["on_policy"] = {**defaults["on_policy"], **(params["on_policy"] if params["on_policy"] is not True
                                                           else {})}
    try:
        explainer = LMTExplainer(**kwargs)
        explainer.validate_params(env)  # also the names inside --exclude/--ofs/--weights, before any work
    except (TypeError, ValueError) as exc:
        hint = ""
        if "on_policy" in str(exc) and "on_policy" not in params and defaults.get("on_policy"):
            hint = f" ({env_name} builds on-policy by default; --no-on-policy builds from sampled states)"
        raise UsageError(f"bad LMT parameters: {exc}{hint}") from None
    try:
        agent = spec.load_agent()
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot load the {spec.name} agent: {exc}") from None
    if before_fit is not None:
        try:
            before_fit(agent, env)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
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
    """``xaiframe build-tree``: build (or, with ``--add-states``, repair) a tree, print it, save it."""
    if not args.add_states:
        for flag in ("tree", "trust_threshold", "extra_copies", "extra_radius"):
            if getattr(args, flag) is not None:
                raise UsageError(f"--{flag.replace('_', '-')} only applies to a repair: give --add-states RUN_DIR")
    repair = _prepare_repair(args) if args.add_states else None
    env_name = args.env or (repair["runs"][0].env if repair else "pendulum")
    if own_agent_requested(args):  # your own agent: its environment is registered for this process
        if args.env is not None:
            raise UsageError("give --env or --gym-id with --agent, not both")
        env_name = resolve_args(args)[2].name
    params: dict[str, Any] = {**(repair["params"] if repair else {}), "n_jobs": args.jobs}
    if args.seed is not None or repair is None:
        params["random_state"] = 0 if args.seed is None else args.seed
    traj_seed = args.seed if args.seed is not None else (repair["seed"] if repair else 0)
    episodes = args.episodes if args.episodes is not None or repair is None else repair["fit_episodes"]
    for flag, key in (("leaves", "max_leaves"), ("min_samples", "min_samples_leaf"), ("samples", "n_samples"),
                      ("ofs", "ofs"), ("iterations", "iterations"), ("seeds", "n_trees")):
        v = getattr(args, flag)
        if v is not None:
            params[key] = v
    if args.exclude:
        try:
            params["exclude_features"] = name_list(args.exclude)
        except argparse.ArgumentTypeError as exc:
            raise UsageError(f"--exclude: {exc}") from None
    if args.separate:
        params["multi_output"] = "separate"
    if args.weights:
        params["output_weights"] = parse_weights(args.weights)
    if args.traj_share is not None:
        if not 0.0 <= args.traj_share < 1.0:  # the type checked [0, 1]; 1 would leave no random states
            raise UsageError(f"--traj-share must be in [0, 1), got {args.traj_share}")
        params["trajectory_fraction"] = args.traj_share
    if args.no_clip:
        params["clip_to_action_range"] = False
    if args.on_policy is not None:
        if repair is not None:
            raise UsageError("--on-policy builds a new training set; a repair (--add-states) rebuilds the old one")
        params["on_policy"] = parse_on_policy(args.on_policy) or True
    elif args.no_on_policy:
        params["on_policy"] = None
    out = None
    if args.out is not None:
        out = writable_file(args.out, (".json",), "--out tree file")
        check_not_in_package(out, args.force)
    before_fit = None
    if repair is not None:
        params.update(extra_states=repair["extra_states"], extra_copies=repair["extra_copies"],
                      extra_radius=repair["extra_radius"])

        def before_fit(agent: Any, env: Any) -> None:
            for r in repair["runs"]:
                check_agent_matches(agent, r)
    with contextlib.ExitStack() as stack:
        if args.backend != "local" or args.address is not None or args.workers is not None:
            if args.jobs != 1:
                raise UsageError("--jobs sizes a build on this machine; with --backend ray the Ray workers build "
                                 "the trees")
            backend = stack.enter_context(open_backend(args.backend, address=args.address, workers=args.workers))
            stack.enter_context(trees_on(backend, progress=not args.no_progress))
        t0 = time.perf_counter()
        try:
            explainer, env, spec, agent = build_tree(env_name, params, episodes, traj_seed, not args.no_progress,
                                                     before_fit=before_fit)
        except TreeJobsFailed as exc:  # a lost worker, not bad input: exit 3 like a failed explainer
            print(f"xaiframe: error: build-tree: {exc}", file=sys.stderr)
            return 3
        elapsed = time.perf_counter() - t0
    tree = explainer.tree_model_
    print(f"LMT for {spec.name} ({agent.name}): built in {elapsed:.2f} s "
          f"(tree {getattr(tree, 'fit_time_s_', float('nan')):.2f} s) on {explainer.n_train_} states")
    print(format_fidelity(explainer.fidelity_, getattr(env, "action_units", None)))
    repair_info = None
    if repair is not None:
        res = evaluate_repair(repair["old_tree"], explainer, repair["runs"], repair["threshold"], elapsed)
        print(f"old tree {repair['old_path']} -> new tree:")
        print(format_repair(res, getattr(env, "action_units", None)))
        repair_info = {**res.as_dict(), "old_tree": str(repair["old_path"])}
    if args.rules:
        print(export_text(tree))
    if out is not None:
        meta = {
            "env": spec.name,
            "agent": agent.name,
            "agent_fingerprint": agent_fingerprint(agent, env),
            "explainer_params": {k: json_roundtrip(v) for k, v in explainer.get_params().items()
                                 if k != "extra_states"},
            "fidelity": explainer.fidelity_,
            "history": explainer.history_,
            "n_train": explainer.n_train_,
            "trajectory_episodes": episodes,
            "build_seconds": elapsed,
            "created": datetime.now(timezone.utc).isoformat(),
            "command": reproduce_command(args, spec.name),
        }
        if explainer.training_rows_ is not None:
            meta["training_rows"] = explainer.training_rows_  # keeps a reload's held-out states off them
        if explainer.on_policy_ is not None:
            meta["on_policy"] = explainer.on_policy_
        if repair_info is not None:
            # the states the tree was repaired with travel with it: a later repair round adds to them (Algorithm 2)
            meta["repair"] = repair_info
            meta["extra_states"] = repair["extra_states"].tolist()
        try:
            save_tree(out, tree, metadata=meta)
        except OSError as exc:
            raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None
        except ValueError as exc:  # e.g. a non-finite leaf coefficient: named by the serialiser
            raise UsageError(str(exc)) from None
        print(f"saved {out}")
    return 0


def _prepare_repair(args: argparse.Namespace) -> dict[str, Any]:
    """``--add-states`` checked before any work: the run folders, their untrusted states, the old tree."""
    dirs = [Path(d) for d in args.add_states]
    try:
        runs = collect_runs(dirs, threshold_pct=args.trust_threshold, env=args.env)
        old_path = readable_file(args.tree, "--tree") if args.tree else old_tree_of_run(dirs[0])
        old_tree, meta = load_tree(old_path, with_metadata=True)
        prior = prior_extra_states(meta, runs[0].feature_names)
        first = load_run_json(dirs[0])
    except ValueError as exc:
        raise UsageError(f"--add-states: {exc}") from None
    r0 = runs[0]
    if tuple(old_tree.feature_names_) != r0.feature_names or tuple(old_tree.output_names_) != r0.output_names:
        raise UsageError(f"--tree {old_path}: has features {list(old_tree.feature_names_)} -> "
                         f"{list(old_tree.output_names_)}, the run {list(r0.feature_names)} -> {list(r0.output_names)}")
    new = np.concatenate([r.untrusted_states for r in runs])
    if len(new) == 0:
        thr = r0.threshold_pct
        raise UsageError(f"--add-states: no untrusted step in {', '.join(map(str, dirs))} at {thr:g} % of the action "
                         f"range: nothing to repair (a lower --trust-threshold finds more)")
    extra = np.concatenate([prior, new]) if len(prior) else new
    return {"runs": runs, "old_tree": old_tree, "old_path": old_path, "params": tree_params_of(meta),
            "threshold": r0.threshold_pct if args.trust_threshold is None else args.trust_threshold,
            "extra_states": extra, "n_prior": len(prior),
            "extra_copies": args.extra_copies if args.extra_copies is not None else DEFAULT_EXTRA_COPIES,
            "extra_radius": args.extra_radius if args.extra_radius is not None else DEFAULT_EXTRA_RADIUS,
            "seed": int(first.get("seed") or 0), "fit_episodes": first.get("fit_episodes")}


#: build-tree options that change the tree, in the order a reproducing command lists them
_TREE_FLAGS = ("leaves", "min_samples", "samples", "ofs", "exclude", "iterations", "seeds", "seed", "episodes",
               "traj_share", "weights")


def reproduce_command(args: argparse.Namespace, env_name: str) -> str:
    """The ``xaiframe build-tree`` command line that builds this tree again (recorded in its metadata)."""
    parts = ["xaiframe", "build-tree", "--env", env_name]
    for flag in _TREE_FLAGS:
        v = getattr(args, flag, None)
        if v is not None:
            parts += [f"--{flag.replace('_', '-')}", str(v)]
    for flag in ("separate", "no_clip", "no_on_policy"):
        if getattr(args, flag, False):
            parts.append(f"--{flag.replace('_', '-')}")
    if getattr(args, "on_policy", None) is not None:
        parts += ["--on-policy", args.on_policy] if args.on_policy else ["--on-policy"]
    if getattr(args, "out", None) is not None:
        parts += ["--out", str(args.out)] + (["--force"] if getattr(args, "force", False) else [])
    return shlex.join(parts)
