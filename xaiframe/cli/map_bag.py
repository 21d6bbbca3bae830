"""``xaiframe map-bag BAG``: a log's topics, types and numeric fields, and a starting MAP.yaml; and what
``explain-dataset BAG --map MAP.yaml`` needs of a log (:func:`bag_states`, :func:`bag_summary_lines`).

The options are in :mod:`xaiframe.cli.parser` (``map_bag_options``: ``BAG``, ``--out``, ``--env``,
``--msg-path``, ``--max-fields``, ``--force``); the library side is
:mod:`xaiframe.dataset.bag`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from xaiframe.cli.common import EXIT_OK, check_not_in_package, get_env
from xaiframe.core.errors import UsageError
from xaiframe.dataset.bag import (
    TIME_COLUMN,
    BagMap,
    BagStates,
    action_trust,
    describe_bag,
    logged_column,
    scaffold_map,
    skip_summary,
)
from xaiframe.dataset.bag_map import custom_types
from xaiframe.dataset.core import iter_results
from xaiframe.dataset.states import StatesError

__all__ = ["bag_states", "bag_summary_lines", "cmd_map_bag", "default_map_path"]


def default_map_path(bag: str | Path) -> Path:
    """``<name of the log>.map.yaml`` in the current folder."""
    p = Path(bag)
    return Path(f"{(p.stem if p.is_file() else p.name) or 'bag'}.map.yaml")


def cmd_map_bag(args: argparse.Namespace) -> int:
    """Print the log's topics, types and numeric fields; write the starting map (``--out -``: print it)."""
    try:
        custom = custom_types(None, args.msg_path, "--msg-path", Path.cwd()) if args.msg_path else {}
        topics = describe_bag(args.bag, custom)
        names = outputs = None
        if args.env is not None:
            env = get_env(args.env).make_env()
            names, outputs = list(env.feature_names), list(env.action_names)
        text = scaffold_map(args.bag, custom, names, outputs, max_fields=max(1, int(args.max_fields)))
    except StatesError as exc:  # BagError, BagMapError
        raise UsageError(str(exc)) from None
    if args.out == "-":
        sys.stdout.write(text)
        return EXIT_OK
    for t in topics:
        print(f"{t['topic']}  {t['type']}  {t['count']:,} messages ({t['encoding']})"
              + (f"  [{t['note']}]" if t["note"] else ""))
        for path, kind in t["fields"][:args.max_fields]:
            print(f"    {path}  {kind}")
        if len(t["fields"]) > args.max_fields:
            print(f"    ... {len(t['fields']) - args.max_fields} more")
        for q in t["quaternions"]:
            print(f"    {q}  quaternion (convert: yaw, roll or pitch)")
    out = Path(args.out) if args.out is not None else default_map_path(args.bag)
    check_not_in_package(out, args.force)
    if out.exists() and not args.force:
        raise UsageError(f"{out} exists; give another --out, or --force to write over it")
    out.write_text(text, encoding="utf-8")
    print(f"wrote {out}: edit it (one feature per feature of the environment), then run "
          f"xaiframe explain-dataset {args.bag} --map {out} ...", file=sys.stderr)
    return EXIT_OK


def bag_states(bag: str | Path, map_path: str | Path, env: Any) -> BagStates:
    """The log's states for ``explain-dataset BAG --map MAP.yaml`` (:class:`UsageError` when they cannot be made).

    Counts them (the first pass) so that a log giving none is refused here, with the reasons.
    """
    try:
        source = BagStates(bag, BagMap.load(map_path), tuple(env.feature_names), tuple(env.action_names))
        n = source.n_rows
    except StatesError as exc:
        raise UsageError(str(exc)) from None
    if n == 0:
        raise UsageError(f"{bag}: the map makes no state: {skip_summary(source.report())}")
    return source


def bag_summary_lines(source: BagStates, out_dir: str | Path, env: Any) -> list[str]:
    """After the run: the states made and skipped, and the action trust line when the map logs an action."""
    lines = [f"{source.path}: {skip_summary(source.report())}"]
    outs = list(source.output_names)
    if outs and source.map.action is not None:
        names = list(env.action_names)
        low = [float(env.action_low[names.index(o)]) for o in outs]
        high = [float(env.action_high[names.index(o)]) for o in outs]
        cols = ["ok", TIME_COLUMN, *(f"pred.{o}" for o in outs), *(logged_column(o) for o in outs)]
        trust = action_trust(iter_results(out_dir, cols), outs, low, high, source.map.action.tolerance)
        lines.append(trust["line"])
    return lines
