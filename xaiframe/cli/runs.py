"""The plumbing of the commands that make a run folder (``compare``, ``live``): which explainers, which folder,
which metrics, and how a finished run is reported."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

from xaiframe.cli.common import EXIT_OK, EXIT_PLUGIN_FAILED, check_not_in_package, command_function, explainer_class
from xaiframe.core.argtypes import parse_set_value, writable_dir
from xaiframe.core.errors import UsageError
from xaiframe.plugins import explainers as installed
from xaiframe.plugins import plugin_errors
from xaiframe.run.config import RunConfig
from xaiframe.run.faithfulness import FaithfulnessConfig
from xaiframe.run.folder import default_out_dir


def checked_config(**fields: Any) -> RunConfig:
    """The command's :class:`RunConfig`, made (and so checked) once, before any work; a bad value is exit 2."""
    try:
        return RunConfig(**fields)
    except (TypeError, ValueError) as exc:
        raise UsageError(str(exc)) from None


def metrics_config(level: str, items: Sequence[str] | None):
    """``--metrics`` plus ``--metrics-set P=V`` as a level name or a checked ``FaithfulnessConfig``."""
    if not items:
        return level
    if level == "none":
        raise UsageError("--metrics-set given with --metrics none: no metrics are measured")
    import dataclasses

    fields = [f.name for f in dataclasses.fields(FaithfulnessConfig) if f.name != "level"]
    params: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in fields:
            raise UsageError(f"--metrics-set expects PARAM=VALUE with PARAM one of {', '.join(fields)}, got {item!r}")
        if key in params:
            raise UsageError(f"--metrics-set gives {key} twice")
        params[key] = parse_set_value(value)
    try:
        return FaithfulnessConfig(level=level, **params)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"--metrics-set: {exc}") from None


def failed_methods(summary: dict[str, Any]) -> list[str]:
    """Methods that failed to fit, or failed on every step of a run that had steps."""
    out = []
    for name, m in summary.get("methods", {}).items():
        if m.get("fit_error") or m.get("failed") or (summary.get("steps") and m.get("n") == 0):
            out.append(name)
    return out


def _path_params(items: Sequence[str] | None) -> set[str]:
    """Methods given a saved model on the command line: ``--set NAME.<something>_path=...``."""
    out = set()
    for item in items or ():
        key = item.partition("=")[0].strip()
        method, dot, param = key.partition(".")
        if dot and param.endswith("_path"):
            out.add(method)
    return out


def run_explainers(args: argparse.Namespace, spec, saved: Sequence[str] = ()) -> list[str]:
    """``--explainers`` (default: every installed one), each a known explainer, for an environment with an agent.

    An own agent's default leaves out the methods whose fit trains a model for it (``tags.trains_model``:
    ``shap_amortized``, minutes of training before the first explanation) unless their weights are at hand:
    in ``saved`` (a run's fitted state being reused) or given with ``--set NAME.weights_path=...``. Naming
    them in ``--explainers`` always includes them. What is left out is said on stderr, with how to include it.
    """
    if spec.load_agent is None:
        raise UsageError(f"environment {spec.name!r} ships no agent to explain")
    names = args.explainers or sorted(installed())
    if not names:
        raise UsageError("no explainers installed (check XAIFRAME_PLUGINS / XAIFRAME_DISABLE_PLUGIN_AUTOLOAD)")
    for n in names:
        explainer_class(n)
    if not args.explainers and getattr(args, "own_agent_meta", None):
        have = set(saved) | _path_params(getattr(args, "set", None))
        left = [n for n in names if getattr(explainer_class(n).tags, "trains_model", False) and n not in have]
        if left:
            names = [n for n in names if n not in left]
            print(f"note: left out of your agent's default methods, since they train a model for this agent before "
                  f"their first explanation (minutes): {', '.join(left)}. Name them in --explainers to include them; "
                  f"a run that trained one keeps its weights in fitted/ (live --from-run RUN reuses them)",
                  file=sys.stderr)
    return names


def run_folder(args: argparse.Namespace, spec) -> Path:
    """The run's ``--out`` (default ``runs/ENV-TIMESTAMP``), checked writable; plugin warnings printed."""

    if args.out is not None:
        check_not_in_package(args.out, False)
    out = writable_dir(Path(args.out) if args.out else default_out_dir(spec.name), "run folder")
    for e in plugin_errors():
        print(f"warning: {e}", file=sys.stderr)
    return out


def own_agent_extra(args: argparse.Namespace) -> dict[str, Any] | None:
    """``run.json``'s ``own_agent`` for a run on ``--gym-id``/``--agent``, else ``None``."""
    return {"own_agent": args.own_agent_meta} if args.own_agent_meta else None


def finish_run(args: argparse.Namespace, summary: dict[str, Any], run_dir: Path, table: str) -> int:
    """Print the table and where the run is; exit code 3 when an explainer failed; ``--report`` if asked."""
    print(table)
    print(f"\nrecords and summary.json in {run_dir}")
    code = EXIT_OK
    lost = summary.get("failed_episodes") or []
    if lost:  # a fanned-out run's episodes that failed; the others are written
        first = lost[0]
        print(f"xaiframe: {len(lost)} episode(s) failed ({', '.join(str(e['episode']) for e in lost[:10])}"
              f"{', ...' if len(lost) > 10 else ''}); first: episode {first['episode']} (seed {first['seed']}): "
              f"{first['error']} (the other episodes are written; exit code {EXIT_PLUGIN_FAILED})", file=sys.stderr)
        code = EXIT_PLUGIN_FAILED
    failed = failed_methods(summary)
    if failed:
        print(f"xaiframe: {len(failed)} explainer(s) failed: {', '.join(failed)} (the others finished; exit code "
              f"{EXIT_PLUGIN_FAILED})", file=sys.stderr)
        code = EXIT_PLUGIN_FAILED
    if getattr(args, "report", False):
        # the report's module (matplotlib, the figures) is imported only when a report is asked for
        rc = command_function("xaiframe.cli.viz:report_run_folder")(run_dir, args.no_progress)
        code = code or rc
    return code
