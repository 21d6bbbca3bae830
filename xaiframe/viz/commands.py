"""The ``report`` and ``animate`` commands (wired into the CLI by :mod:`xaiframe.cli`).

Every number is bounded (:mod:`xaiframe.limits`) and the output file is
checked (folder writable, name valid) before any figure is drawn.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..cli_errors import UsageError
from ..cli_types import bounded_float, count, text, writable_file
from ..limits import MAX_DPI, MAX_EPISODES, MAX_FPS, MAX_FRAMES, MAX_STEPS
from ..records import RunFolderError

__all__ = ["configure_report", "run_report", "configure_animate", "run_animate"]


def configure_report(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=text("a run folder"), help="a run folder written by 'xaiframe compare' or 'xaiframe live'")
    parser.add_argument("--out", type=text("a path"), help="HTML file to write (default RUN_DIR/report.html)")
    parser.add_argument("--episode", type=count(0, MAX_EPISODES), default=0, help="episode shown in the episode views")
    parser.add_argument("--step", type=count(0, MAX_STEPS), default=None,
                        help="step shown in the single-step views (operator, bars, decision path, counterfactual); "
                             "a method without a record of it (a live run explains some steps only) shows its "
                             "explained step nearest it; default: the middle of the episode, and for "
                             "counterfactuals the first step with one")
    parser.add_argument("--dpi", type=bounded_float(10.0, MAX_DPI), default=100.0,
                        help=f"resolution of the embedded figures, 10 to {MAX_DPI:g}")
    parser.add_argument("--no-animation", action="store_true", help="leave out the embedded GIF of the episode")
    parser.add_argument("--force", action="store_true", help="allow --out inside the installed package")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _check_run_dir(path: str) -> None:
    p = Path(path)
    if not p.is_dir():
        raise UsageError(f"{path} is not a run folder (no such directory)")


def run_report(args: argparse.Namespace) -> int:
    from .report import write_report

    from ..cli import check_not_in_package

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


def configure_animate(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=text("a run folder"), help="a run folder written by 'xaiframe compare' or 'xaiframe live'")
    parser.add_argument("--method", type=text("a method name"),
                        required=True, help="attribution method to show (e.g. lmt)")
    parser.add_argument("--view", choices=("operator", "developer"), default="operator", help="which view to animate")
    parser.add_argument("--out", type=text("a path"), help="GIF to write (default RUN_DIR/episode-METHOD-VIEW.gif)")
    parser.add_argument("--episode", type=count(0, MAX_EPISODES), default=0, help="episode to animate")
    parser.add_argument("--every", type=count(1, MAX_STEPS), default=None,
                        help="use every n-th step (default: as many as keep at most --max-frames)")
    parser.add_argument("--max-frames", type=count(1, MAX_FRAMES), default=150,
                        help=f"most frames in the GIF, 1 to {MAX_FRAMES:,}")
    parser.add_argument("--fps", type=bounded_float(0.01, MAX_FPS), default=None,
                        help=f"frames per second, 0.01 to {MAX_FPS:g} (default: the episode in about "
                             "15 s, 5-20 fps)")
    parser.add_argument("--dpi", type=bounded_float(10.0, MAX_DPI), default=80.0,
                        help=f"resolution of the frames, 10 to {MAX_DPI:g}")
    parser.add_argument("--force", action="store_true", help="allow --out inside the installed package")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_animate(args: argparse.Namespace) -> int:
    from ..names import is_valid_name
    from .animate import animate_episode

    if not is_valid_name(args.method):
        raise UsageError(f"--method {args.method!r} is not a method name")
    from ..cli import check_not_in_package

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
