"""``xaiframe compare``: explain episodes with several explainers and compare them."""
from __future__ import annotations

import argparse
import contextlib

from xaiframe.cli.common import apply_tree, check_set_names, env_spec, explainer_class, make_explainer, parse_sets
from xaiframe.cli.runs import checked_config, finish_run, metrics_config, own_agent_extra, run_explainers, run_folder
from xaiframe.core.errors import UsageError
from xaiframe.distributed import open_backend
from xaiframe.run.runner import compare
from xaiframe.run.tables import format_table


def cmd_compare(args: argparse.Namespace) -> int:
    if args.seeds is not None and (args.seed is not None or args.episodes is not None):
        raise UsageError("--seeds replaces --seed and --episodes (one episode per seed; the first seed also seeds "
                         "the explainers): give --seeds alone, or --seed/--episodes")
    seed = args.seeds[0] if args.seeds is not None else (0 if args.seed is None else args.seed)
    # episodes as backend tasks (xaiframe.run.fanout) with --seeds or any backend option
    fan_out = args.seeds is not None or args.backend != "local" or args.address is not None or \
        args.workers is not None
    spec = env_spec(args)
    names = run_explainers(args, spec)
    fallback = getattr(args, "fallback", None)
    built = list(names)
    if fallback is not None:
        tags = explainer_class(fallback).tags
        if tags.kind != "attribution" or tags.surrogate:
            raise UsageError(f"--fallback {fallback}: the fallback must be an attribution method that explains the "
                             f"agent directly, not a {'surrogate' if tags.surrogate else tags.kind} method "
                             f"(e.g. --fallback shap_kernel)")
        if not any(explainer_class(n).tags.surrogate for n in names):
            raise UsageError(f"--fallback {fallback}: no explainer of the comparison is a surrogate (lmt, cfe), so "
                             f"no step can be untrusted; add one to --explainers")
        if fallback not in built:
            built.append(fallback)
    sets = parse_sets(args.set)
    check_set_names(sets, built)
    apply_tree(sets, args.tree, names)
    domain = spec.make_env()  # names inside parameters (OFS groups, targets) checked against it
    for n in built:  # every typed parameter checked before any work (compare() builds them again the same way)
        make_explainer(spec, n, sets.get(n, {}), seed=seed, domain=domain)
    config = checked_config(
        episodes=args.episodes, max_steps=args.steps, seed=seed, episode_seeds=args.seeds,
        fit_episodes=args.fit_episodes, trust_threshold=getattr(args, "trust_threshold", 5.0) / 100.0,
        fallback=fallback, metrics=metrics_config(getattr(args, "metrics", "fast"), getattr(args, "metrics_set", None)),
        metrics_every=getattr(args, "metrics_every", 1), overwrite=args.overwrite, progress=not args.no_progress,
        extra_meta=own_agent_extra(args))
    with contextlib.ExitStack() as stack:
        backend = None  # the in-process runner, every row streamed as it is produced
        if fan_out:  # opened before the run folder: a bad --workers/--address leaves nothing behind
            backend = stack.enter_context(open_backend(args.backend, address=args.address, workers=args.workers))
        out = run_folder(args, spec)
        try:
            summary, run_dir = compare(spec.name, names, config.replace(backend=backend), params=sets, out_dir=out)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    return finish_run(args, summary, run_dir, format_table(summary))
