"""The ``report`` and ``animate`` commands (wired into the CLI by :mod:`xaiframe.cli`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..cli_errors import UsageError
from ..records import RunFolderError

__all__ = ["configure_report", "run_report", "configure_animate", "run_animate"]


def configure_report(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="a run folder written by 'xaiframe compare'")
    parser.add_argument("--out", help="HTML file to write (default RUN_DIR/report.html)")
    parser.add_argument("--episode", type=int, default=0, help="episode shown in the episode views (default 0)")
    parser.add_argument("--dpi", type=float, default=100.0, help="resolution of the embedded figures (default 100)")
    parser.add_argument("--no-animation", action="store_true", help="leave out the embedded GIF of the episode")
    parser.add_argument("--no-progress", action="store_true")


def run_report(args: argparse.Namespace) -> int:
    from .report import write_report

    try:
        path = write_report(args.run_dir, getattr(args, "out", None), episode=getattr(args, "episode", 0),
                            dpi=getattr(args, "dpi", 100.0), progress=not getattr(args, "no_progress", False),
                            animation=not getattr(args, "no_animation", False))
    except (RunFolderError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(f"report written to {path}", file=sys.stderr)
    print(path)
    return 0


def configure_animate(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="a run folder written by 'xaiframe compare'")
    parser.add_argument("--method", required=True, help="attribution method to show (e.g. lmt)")
    parser.add_argument("--view", choices=("operator", "developer"), default="operator")
    parser.add_argument("--out", help="GIF to write (default RUN_DIR/episode-METHOD-VIEW.gif)")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--every", type=int, default=None, help="use every n-th step (default: at most --max-frames)")
    parser.add_argument("--max-frames", type=int, default=150)
    parser.add_argument("--fps", type=float, default=None, help="frames per second (default: the episode in about 15 s, 5-20 fps)")
    parser.add_argument("--dpi", type=float, default=80.0)
    parser.add_argument("--no-progress", action="store_true")


def run_animate(args: argparse.Namespace) -> int:
    from .animate import animate_episode

    out = Path(args.out) if args.out else Path(args.run_dir) / f"episode-{args.method}-{args.view}.gif"
    try:
        path = animate_episode(args.run_dir, args.method, out, view=args.view, episode=args.episode,
                               every=args.every, max_frames=args.max_frames, fps=args.fps, dpi=args.dpi,
                               progress=not args.no_progress)
    except (RunFolderError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(f"animation written to {path}", file=sys.stderr)
    print(path)
    return 0
