"""``xaiframe plugins``, ``xaiframe envs`` and ``xaiframe new-plugin``: what is installed, and a new plugin to start from."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from xaiframe.cli.common import EXIT_OK, EXIT_PLUGIN_FAILED
from xaiframe.cli.scaffold import check_plugin_name, scaffold_plugin
from xaiframe.core.argtypes import writable_dir
from xaiframe.core.errors import UsageError
from xaiframe.plugins import ENTRY_POINT_GROUP, environments, explainers, plugin_errors, plugin_failures
from xaiframe.run.tables import table_lines


# ------------------------------------------------------------------------ commands
def plugin_load_warnings(args: argparse.Namespace) -> int:
    """Print every plugin problem as a warning on stderr; with ``--strict`` any of them is exit 3."""
    errors = plugin_errors()
    for e in errors:
        print(f"warning: {e}", file=sys.stderr)
    if errors and getattr(args, "strict", False):
        print(f"xaiframe: error: {len(errors)} plugin problem(s) above (--strict; exit {EXIT_PLUGIN_FAILED})",
              file=sys.stderr)
        return EXIT_PLUGIN_FAILED
    return EXIT_OK


def cmd_plugins(args: argparse.Namespace) -> int:
    infos = sorted(explainers().values(), key=lambda i: i.name) + sorted(environments().values(), key=lambda i: i.name)
    rows = [
        {"name": i.name, "type": i.type, "kind": i.kind, "plugin": i.plugin, "distribution": i.distribution,
         "version": i.version, "class": f"{i.obj.__module__}.{i.obj.__qualname__}" if i.type == "explainer" else None}
        for i in infos
    ]
    if args.json:  # entry points that failed to load are rows too, after the loaded ones: {"type": "failed", ...}
        failed = [{"name": f["name"], "type": "failed", "module": f["module"], "distribution": f["distribution"] or None,
                   "error": f["error"]} for f in plugin_failures()]
        print(json.dumps(rows + failed, indent=2))
    else:
        cells = [[r["name"], r["type"], r["kind"], f"{r['distribution'] or '?'} ({r['plugin']})"] for r in rows]
        print("\n".join(table_lines(["name", "type", "kind", "provided by"], cells)))
    return plugin_load_warnings(args)


def cmd_envs(args: argparse.Namespace) -> int:
    envs = sorted(environments().items())
    if args.json:
        print(json.dumps([{"name": n, "gym_id": i.obj.gym_id, "description": i.obj.description,
                           "agent": i.obj.agent_description, "plugin": i.plugin} for n, i in envs], indent=2))
    else:
        print("\n".join(table_lines(["name", "gymnasium id", "description"],
                                     [[n, i.obj.gym_id or "", i.obj.description] for n, i in envs])))
    return plugin_load_warnings(args)


def cmd_new_plugin(args: argparse.Namespace) -> int:
    import importlib.metadata as md

    name = args.name
    try:
        check_plugin_name(name)
    except ValueError as exc:
        raise UsageError(f"new-plugin: {exc}") from None
    both = not (args.explainer or args.environment)
    explainer, environment = args.explainer or both, args.environment or both
    taken = [what for what, names, on in (
        ("an installed entry point", {ep.name for ep in md.entry_points(group=ENTRY_POINT_GROUP)}, True),
        ("an installed explainer", set(explainers()), explainer),
        ("an installed environment", set(environments()), environment)) if on and name in names]
    if taken:  # the new plugin's entry point or names would be skipped as duplicates
        raise UsageError(f"new-plugin: {name!r} is already the name of {' and '.join(taken)} (see 'xaiframe "
                         f"plugins'); pick another NAME")
    target = Path(args.out) / name
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise UsageError(f"new-plugin: {target} already exists and is not empty; nothing written (give another "
                         f"--out or NAME)")
    writable_dir(args.out, "--out folder")
    try:
        folder = scaffold_plugin(name, args.out, explainer=explainer, environment=environment)
    except ValueError as exc:
        raise UsageError(f"new-plugin: {exc}") from None
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    print(f"wrote {len(files)} files to {folder}:")
    for f in files:
        print(f"  {f}")
    what = " and ".join(w for w, on in ((f"explainer {name!r}", explainer), (f"environment {name!r}", environment))
                        if on)
    print(f"next: pip install -e {folder} && python -m pytest {folder}  (then 'xaiframe plugins' lists {what})")
    return EXIT_OK
