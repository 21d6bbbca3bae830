"""``xaiframe ros``: explain a running ROS 1 robot live and publish the explanations on ``/xaiframe/...`` topics.

The map (``--map MAP.yaml``, as ``explain-dataset --map`` reads a log) says how the subscribed topics make the
states; the explainers run beside in their own processes (a live session), their records stream to a run
folder as ``xaiframe live`` writes it, and each is published on ROS (:mod:`xaiframe.ros`, docs/ros.md). The
bridge ends on Ctrl-C (or SIGTERM), after ``--duration``/``--max-states``, or when the ROS master stops
answering; every finished record is kept either way.
"""
from __future__ import annotations

import argparse
import sys
from typing import Any

from xaiframe.cli.common import EXIT_USAGE, apply_tree, check_set_names, env_spec, make_explainer, parse_sets
from xaiframe.cli.runs import finish_run, run_explainers, run_folder
from xaiframe.core.errors import UsageError
from xaiframe.core.rollout import rollout_states
from xaiframe.dataset.bag import BagMap, BagMapError, skip_summary
from xaiframe.ros import RosBridge, RosError
from xaiframe.ros.ros1 import Ros1Backend
from xaiframe.ros.sink import check_prefix
from xaiframe.run.tables import format_live_table

__all__ = ["cmd_ros"]


def _map(args: argparse.Namespace, features: Any) -> BagMap:
    try:
        m = BagMap.load(args.map)
        m.check_names(tuple(features))
    except BagMapError as exc:
        raise UsageError(f"--map: {exc}") from None
    return m


def _overhead_line(report: dict[str, Any]) -> str:
    o = report.get("overhead", {})
    if not o.get("n"):
        return "bridge overhead: no explanation published"
    return (f"bridge overhead (state made -> explanation published, less the explainer's latency) over {o['n']:,} "
            f"records: p50 {o['overhead_p50_ms']:.2f} ms, p95 {o['overhead_p95_ms']:.2f} ms")


def cmd_ros(args: argparse.Namespace) -> int:
    spec = env_spec(args)
    names = run_explainers(args, spec)
    sets = parse_sets(args.set)
    check_set_names(sets, names, "ROS bridge")
    apply_tree(sets, args.tree, names)
    domain = spec.make_env()
    explainers = {n: make_explainer(spec, n, sets.get(n, {}), seed=args.seed, domain=domain) for n in names}
    bag_map = _map(args, domain.feature_names)
    try:
        prefix = check_prefix(args.prefix)
    except ValueError as exc:
        raise UsageError(f"--prefix: {exc}") from None
    out = run_folder(args, spec)
    try:
        backend = Ros1Backend(args.master_uri, args.node_name, queue_size=args.queue_size)
    except RosError as exc:
        raise UsageError(str(exc)) from None
    try:
        black_box = spec.load_agent()
        n_fit = spec.fit_episodes if args.fit_episodes is None else args.fit_episodes
        traj = rollout_states(domain, black_box, n_fit, seed=args.seed + 100_000) if n_fit else None
        period = {"period_s": args.period, "control_period_s": args.period} if args.period else {}
        bridge = RosBridge(backend, bag_map, black_box, domain, explainers, out, prefix=prefix,
                           arrays=not args.no_arrays, diagnostics=not args.no_diagnostics, overwrite=args.overwrite,
                           trajectory_states=traj, seed=args.seed, env_name=spec.name,
                           agent_name=spec.agent_description or black_box.name,
                           trust_threshold=args.trust_threshold / 100.0,
                           threads_per_worker=args.threads_per_worker, **period)
    except ValueError as exc:
        backend.shutdown("xaiframe ros could not start")
        raise UsageError(str(exc)) from None
    except BaseException:
        backend.shutdown("xaiframe ros could not start")
        raise
    bridge.start()
    print(f"ros: explaining with {', '.join(bridge.session.methods)} the states of {bag_map.time_base} from "
          f"{backend.where}; subscribed to {', '.join(bridge.topics)}; publishing {prefix}/<method>/...; records in "
          f"{out} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    if bridge.source.assembler.ignored_action:
        print(f"ros: the map's action ({bridge.source.assembler.ignored_action}) is not read live (it is aligned on "
              f"the message after each state); explain the recorded log with explain-dataset for its trust line",
              file=sys.stderr)
    try:
        why = bridge.run(duration_s=args.duration, max_states=args.max_states)
    finally:
        summary = bridge.close()
    report = bridge.report()
    print(f"ros: ended ({why}); {skip_summary(report['states'])}", file=sys.stderr)
    print(f"ros: {_overhead_line(report)}", file=sys.stderr)
    if why == "master gone":
        print(f"ros: the ROS master at {backend.where} stopped answering; every finished record is kept in {out}",
              file=sys.stderr)
    code = finish_run(args, summary or {}, out, format_live_table(summary or {}))
    if why == "error":
        print(f"xaiframe: error: --map: {report.get('error', '')} (the records so far are kept in {out})",
              file=sys.stderr)
        return EXIT_USAGE
    return code
