"""``xaiframe build-tree``: build an LMT for an environment's agent, print its fidelity, save it as JSON.

::

    xaiframe build-tree --env pendulum --leaves 220 --out tree.json
    xaiframe build-tree --env docking --ofs "0:x~,y~,psi~;3:d_obs,psi~_obs;6:u,v,r" --seeds 4 --jobs 2
    xaiframe build-tree --env docking --add-states runs/docking-1 --out repaired.json   # trust-driven repair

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
import contextlib
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from xaiframe.agents.own_agent import add_own_agent_options, own_agent_requested, resolve_args
from xaiframe.cli.common import check_not_in_package
from xaiframe.core.argtypes import (bounded_float, count, names as name_list, parse_float, readable_file,
                                    seed as seed_type, text, writable_file)
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import EnvSpec
from xaiframe.core.errors import UsageError
from xaiframe.core.explainer import FitData
from xaiframe.core.limits import (MAX_FIT_EPISODES, MAX_ITERATIONS, MAX_JOBS, MAX_LEAVES, MAX_SAMPLES, MAX_SEED,
                                  MAX_TREES)
from xaiframe.core.rollout import rollout_states
from xaiframe.distributed import add_backend_options, open_backend
from xaiframe.plugins import UnknownPluginError, environment_with_agent
from xaiframe.run.records import load_run_json

from .explainer import MAX_EXTRA_COPIES, LMTExplainer, agent_fingerprint, json_roundtrip
from .fanout import TreeJobsFailed, trees_on
from .fidelity import format_fidelity
from .repair import (DEFAULT_EXTRA_COPIES, DEFAULT_EXTRA_RADIUS, DEFAULT_TRUST_THRESHOLD_PCT, check_agent_matches,
                     collect_runs, evaluate_repair, format_repair, old_tree_of_run, prior_extra_states,
                     tree_params_of)
from .rules import export_text
from .serialize import load_tree, save_tree

__all__ = ["HELP", "configure", "run", "build_tree", "parse_weights"]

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
    kwargs = {**spec.explainer_defaults.get("lmt", {}), **params, "use_shipped": False, "progress": progress}
    try:
        explainer = LMTExplainer(**kwargs)
        explainer.validate_params(env)  # also the names inside --exclude/--ofs/--weights, before any work
    except (TypeError, ValueError) as exc:
        raise UsageError(f"bad LMT parameters: {exc}") from None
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
        }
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
