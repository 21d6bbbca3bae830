"""``xaiframe live``: the agent on a wall clock, explainers beside it in their own processes.

``--serve`` adds the live page; ``--foxglove [PORT]`` a Foxglove WebSocket server with the MCAP export's
channels (:class:`~xaiframe.export.foxglove.FoxgloveSink`, a sink of the live session). Both ports are
taken before the explainers are fitted, so a port in use or a refused host fails at once (the Foxglove
server itself serves from when the session starts).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from xaiframe.cli.common import EXIT_PLUGIN_FAILED, apply_tree, check_set_names, env_spec, make_explainer, parse_sets
from xaiframe.cli.explain import run_reload_params
from xaiframe.cli.parser import check_foxglove_options, check_serve_options
from xaiframe.cli.runs import checked_config, finish_run, own_agent_extra, run_explainers, run_folder
from xaiframe.cli.view import start_for_live
from xaiframe.core.environment import EnvSpec
from xaiframe.core.errors import UsageError
from xaiframe.export.foxglove import DEFAULT_HOST, FoxgloveError, FoxgloveSink
from xaiframe.live.loop import LiveFitError, run_live
from xaiframe.run.csv_io import RunFolderError
from xaiframe.run.records import load_run_json
from xaiframe.run.tables import format_live_table


def start_foxglove(args: argparse.Namespace, spec: EnvSpec) -> FoxgloveSink | None:
    """The Foxglove sink with ``--foxglove``, its port reserved and its URL printed to stderr, else ``None``; a
    refused host or a port that cannot be bound is a :class:`UsageError`."""
    if getattr(args, "foxglove", None) is None:
        return None
    try:
        sink = FoxgloveSink(args.foxglove, getattr(args, "foxglove_host", DEFAULT_HOST),
                            scene=getattr(spec, "scene", None), scene_shapes=getattr(spec, "scene_shapes", None))
        sink.start()
    except FoxgloveError as exc:
        raise UsageError(f"--foxglove: {exc}") from None
    print(f"Foxglove: {sink.url} (in Foxglove: Open connection > Foxglove WebSocket; served once the run starts)",
          file=sys.stderr)
    return sink


def fitted_in_run(run: str, spec: EnvSpec) -> dict[str, dict[str, Any]]:
    """``--from-run RUN``: the parameters that reload each method's fitted state saved in RUN (its trees,
    weights), for the same environment and agent; a run of another environment is refused."""
    run_dir = Path(run)
    try:
        meta = load_run_json(run_dir)
    except (RunFolderError, OSError) as exc:
        raise UsageError(f"--from-run {run}: {exc}") from None
    if meta.get("env") != spec.name:
        raise UsageError(f"--from-run {run} is a run of {meta.get('env')!r}, not of {spec.name!r}: its fitted "
                         f"state explains another agent")
    out = {}
    for method in meta.get("methods", {}):
        params = run_reload_params(run_dir, meta, method)
        if params:
            out[method] = params
    return out


def cmd_live(args: argparse.Namespace) -> int:
    check_serve_options(args)  # --port/--open/--serve-host/--serve-token without --serve: refused, not ignored
    check_foxglove_options(args)  # --foxglove-host without --foxglove: refused
    spec = env_spec(args)  # first: an own agent's recipe (own_agent_extra) is read here
    config = checked_config(episodes=args.episodes, seed=args.seed, fit_episodes=args.fit_episodes,
                            trust_threshold=args.trust_threshold / 100.0, overwrite=args.overwrite,
                            progress=not args.no_progress, extra_meta=own_agent_extra(args))
    reuse = fitted_in_run(args.from_run, spec) if getattr(args, "from_run", None) else {}
    names = run_explainers(args, spec, saved=list(reuse))  # --explainers itself refuses a name given twice
    sets = parse_sets(args.set)
    check_set_names(sets, names, "live run")
    apply_tree(sets, args.tree, names)
    reused = [n for n in names if n in reuse]
    for n in reused:  # under --set and --tree: what the command line says wins
        sets[n] = {**reuse[n], **sets.get(n, {})}
    if args.from_run:
        missing = [n for n in names if n not in reuse]
        print(f"reusing the fitted state {args.from_run} saved for {', '.join(reused) or 'no method'}"
              + (f"; fitting {', '.join(missing)} here" if missing else ""), file=sys.stderr)
    domain = spec.make_env()
    for n in names:  # every typed parameter checked before any work (run_live builds them again the same way)
        make_explainer(spec, n, sets.get(n, {}), seed=args.seed, domain=domain)
    sink = start_foxglove(args, spec)  # prints the URL; None without --foxglove; before the run folder exists
    try:
        return _run(args, spec, config, names, sets, sink)
    finally:
        if sink is not None:  # the session closed it already; not a run that failed before the session
            sink.close()


def _run(args: argparse.Namespace, spec: EnvSpec, config: Any, names: list[str], sets: dict[str, Any],
         sink: FoxgloveSink | None) -> int:
    out = run_folder(args, spec)
    duration = args.duration if args.episodes is None else None
    try:
        page = start_for_live(out, args)  # prints the URL; None without --serve
    except (ValueError, OSError) as exc:
        raise UsageError(f"--serve: {exc}") from None
    sinks = {"sinks": [sink]} if sink is not None else {}  # run_live(sinks=...): the session's sinks
    try:
        summary, run_dir = run_live(spec, names, config, params=sets, speed=args.speed, duration_s=duration,
                                    baseline_seconds=args.baseline_seconds, out_dir=out,
                                    threads_per_worker=args.threads_per_worker, agent_threads=args.threads,
                                    loop_cpu=args.loop_cpu, **sinks)
    except LiveFitError as exc:
        print(f"xaiframe: error: {exc}", file=sys.stderr)
        return EXIT_PLUGIN_FAILED
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    finally:
        if page is not None:
            page.stop()
    return finish_run(args, summary, run_dir, format_live_table(summary))
