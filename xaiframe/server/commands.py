"""CLI glue for the live page: ``xaiframe view RUN_DIR`` and the ``--serve`` options of ``xaiframe live``.

``xaiframe.cli`` wires these in (this module imports neither starlette nor
uvicorn until a server is started, so building the parser stays fast)::

    view = sub.add_parser("view", help="...")
    configure_view(view)                 # RUN_DIR, --host, --port, --token, --open
    ... args.func / dispatch -> run_view(args)

    add_serve_options(live_parser)       # --serve, --port, --open, --serve-host, --serve-token
    handle = start_for_live(run_dir, args)   # before the run starts; None without --serve
    try: run_live(..., out_dir=run_dir) finally: handle and handle.stop()
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, TextIO

__all__ = ["configure_view", "run_view", "add_serve_options", "start_for_live", "VIEW_HELP"]

VIEW_HELP = "serve a run folder's live page (replay, or follow a run still being written) in the browser"


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer from 0 to 65535, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be an integer from 0 to 65535, got {v}")
    return v


def configure_view(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe view``."""
    parser.add_argument("run_dir", metavar="RUN_DIR", type=Path,
                        help="the run folder (finished, interrupted, or still being written)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default: 127.0.0.1; any other address needs a token)")
    parser.add_argument("--port", type=_port, default=0, help="port, 0 = a free one (default: 0)")
    parser.add_argument("--token", default=None,
                        help="the token clients must present (default: none on 127.0.0.1, a random one elsewhere)")
    parser.add_argument("--open", action="store_true", help="open the page in the default browser")


def _say_url(handle: Any, what: str, out: TextIO) -> None:
    print(f"{what} at {handle.url}", file=out, flush=True)
    if handle.token:
        print(f"the page needs its token (it is in the URL above): {handle.token}", file=out, flush=True)


def run_view(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """``xaiframe view``: serve ``args.run_dir`` until Ctrl-C; returns the exit code."""
    from .app import serve_run

    out = out or sys.stdout
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        print(f"xaiframe view: error: {run_dir} is not a run folder (no such directory)", file=sys.stderr)
        return 2
    if not (run_dir / "run.json").exists():
        print(f"xaiframe view: {run_dir} has no run.json yet; the page waits for it", file=sys.stderr)
    try:
        handle = serve_run(run_dir, host=args.host, port=args.port, token=args.token, open_browser=args.open)
    except ValueError as exc:
        print(f"xaiframe view: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"xaiframe view: error: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    _say_url(handle, f"serving {run_dir}", out)
    print("Ctrl-C to stop", file=out, flush=True)
    try:
        while handle.running:
            time.sleep(0.25)
    except KeyboardInterrupt:
        pass
    finally:
        handle.stop()
    return 0


def add_serve_options(parser: argparse.ArgumentParser) -> None:
    """``--serve [--port P] [--open] [--serve-host H] [--serve-token T]`` for ``xaiframe live``."""
    g = parser.add_argument_group("live page")
    g.add_argument("--serve", action="store_true", help="serve the live page of the run while it goes")
    g.add_argument("--port", dest="serve_port", type=_port, default=0,
                   help="the page's port with --serve, 0 = a free one (default: 0)")
    g.add_argument("--open", dest="serve_open", action="store_true",
                   help="with --serve: open the page in the default browser")
    g.add_argument("--serve-host", dest="serve_host", default="127.0.0.1",
                   help="with --serve: address to bind (default: 127.0.0.1; any other needs a token)")
    g.add_argument("--serve-token", dest="serve_token", default=None,
                   help="with --serve: the page's token (default: none on 127.0.0.1, random elsewhere)")


def start_for_live(run_dir: str | Path, args: argparse.Namespace, out: TextIO | None = None) -> Any:
    """Start the page's server on ``run_dir`` (which the live run may not have created yet) when ``--serve``.

    Returns the :class:`~xaiframe.server.ServerHandle` (call ``stop()`` when the run is over; the page
    keeps the finished run for replay until then) or ``None`` without ``--serve``. Raises ``ValueError``
    for a bad host/token and ``OSError`` when the port cannot be bound.
    """
    if not getattr(args, "serve", False):
        return None
    from .app import serve_run

    handle = serve_run(run_dir, host=getattr(args, "serve_host", "127.0.0.1"), port=getattr(args, "serve_port", 0),
                       token=getattr(args, "serve_token", None), open_browser=getattr(args, "serve_open", False),
                       must_exist=False)
    _say_url(handle, "live page", out or sys.stderr)
    return handle
