"""The ``report`` and ``animate`` commands (their options are in :mod:`xaiframe.cli.parser`).

Every number is bounded (:mod:`xaiframe.core.limits`) and the output file is
checked (folder writable, name valid) before any figure is drawn.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from xaiframe.cli.common import check_not_in_package
from xaiframe.core.argtypes import writable_file
from xaiframe.core.errors import UsageError
from xaiframe.core.names import is_valid_name
from xaiframe.run.csv_io import RunFolderError
from xaiframe.viz.animate import animate_episode
from xaiframe.viz.report import write_report

__all__ = ["run_report", "run_animate", "report_run_folder"]


def _check_run_dir(path: str) -> None:
    p = Path(path)
    if not p.is_dir():
        raise UsageError(f"{path} is not a run folder (no such directory)")


def run_report(args: argparse.Namespace) -> int:
    target = Path(args.out) if args.out else Path(args.run_dir) / "report.html"
    check_not_in_package(target, getattr(args, "force", False))
    out = writable_file(args.out, (".html", ".htm"), "report file") if args.out else None
    _check_run_dir(args.run_dir)
    try:
        path = write_report(args.run_dir, out, episode=getattr(args, "episode", 0),
                            dpi=getattr(args, "dpi", 100.0), progress=not getattr(args, "no_progress", False),
                            animation=not getattr(args, "no_animation", False), step=getattr(args, "step", None))
    except (RunFolderError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(f"report written to {path}", file=sys.stderr)
    print(path)
    return 0


def run_animate(args: argparse.Namespace) -> int:

    if not is_valid_name(args.method):
        raise UsageError(f"--method {args.method!r} is not a method name")

    if args.out:
        check_not_in_package(args.out, args.force)
        writable_file(args.out, (".gif",), "animation file")
    _check_run_dir(args.run_dir)
    out = Path(args.out) if args.out else Path(args.run_dir) / f"episode-{args.method}-{args.view}.gif"
    check_not_in_package(out, args.force)
    writable_file(out, (".gif",), "animation file")
    try:
        path = animate_episode(args.run_dir, args.method, out, view=args.view, episode=args.episode,
                               every=args.every, max_frames=args.max_frames, fps=args.fps, dpi=args.dpi,
                               progress=not args.no_progress)
    except (RunFolderError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(f"animation written to {path}", file=sys.stderr)
    print(path)
    return 0


def report_run_folder(run_dir: str | Path, quiet: bool) -> int:
    """``xaiframe report RUN_DIR`` on a run just written (``compare --report``, ``live --report``)."""
    return int(run_report(argparse.Namespace(run_dir=str(run_dir), out=None, no_progress=quiet)) or 0)
