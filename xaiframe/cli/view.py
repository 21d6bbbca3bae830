"""``xaiframe view RUN_DIR``, and the live page started beside ``xaiframe live --serve``.

The options are in :mod:`xaiframe.cli.parser` (``view_options``, ``add_serve_options``); this module
runs the commands. The server itself (starlette, uvicorn) is imported when a page is served.
"""
from __future__ import annotations

import argparse
import errno
import socket
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from xaiframe import server  # its names load starlette on first use (xaiframe.server.__getattr__)

__all__ = ["run_view", "start_for_live", "serve_problem"]


def serve_problem(exc: OSError, host: str, port: int, host_flag: str = "--host", port_flag: str = "--port") -> str:
    """One line saying why the page cannot be served on ``host:port``, naming the option to change."""
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    if isinstance(exc, socket.gaierror):
        return (f"{host_flag} {host}: no such address: it does not resolve ({exc.strerror or exc}); give an address "
                f"of this machine, e.g. 127.0.0.1 (the default)")
    if exc.errno == errno.EADDRINUSE:
        return f"{port_flag} {port}: {where} is already in use; choose another port, or 0 for a free one"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"{port_flag} {port}: binding {where} is not permitted (ports below 1024 need privileges); choose " \
               f"another port, or 0 for a free one"
    if exc.errno == errno.EADDRNOTAVAIL:
        return f"{host_flag} {host}: not an address of this machine; give one of its addresses, e.g. 127.0.0.1"
    return f"cannot serve on {where}: {exc.strerror or exc}"


def _say_url(handle: Any, what: str, out: TextIO) -> None:
    print(f"{what} at {handle.url}", file=out, flush=True)
    if handle.token:
        print(f"the page needs its token (it is in the URL above): {handle.token}", file=out, flush=True)


def run_view(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """``xaiframe view``: serve ``args.run_dir`` until Ctrl-C; returns the exit code."""
    out = out or sys.stdout
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        why = "a file, not a folder" if run_dir.exists() else "no such directory"
        print(f"xaiframe view: error: {run_dir} is not a run folder ({why})", file=sys.stderr)
        return 2
    if not (run_dir / "run.json").exists():
        print(f"xaiframe view: {run_dir} has no run.json yet; the page waits for it", file=sys.stderr)
    try:
        handle = server.serve_run(run_dir, host=args.host, port=args.port, token=args.token, open_browser=args.open)
    except ValueError as exc:
        print(f"xaiframe view: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the address or port given: bad input, one line, exit 2
        print(f"xaiframe view: error: {serve_problem(exc, args.host, args.port)}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # the server did not start in time
        print(f"xaiframe view: error: {exc}", file=sys.stderr)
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


def start_for_live(run_dir: str | Path, args: argparse.Namespace, out: TextIO | None = None) -> Any:
    """Start the page's server on ``run_dir`` (which the live run may not have created yet) when ``--serve``.

    Returns the :class:`~xaiframe.server.ServerHandle` (call ``stop()`` when the run is over; the page
    keeps the finished run for replay until then) or ``None`` without ``--serve``. Raises ``ValueError``
    for a bad host/token and ``OSError`` when the port cannot be bound.
    """
    if not getattr(args, "serve", False):
        return None
    host, port = getattr(args, "serve_host", "127.0.0.1"), getattr(args, "serve_port", 0)
    try:
        handle = server.serve_run(run_dir, host=host, port=port, token=getattr(args, "serve_token", None),
                                  open_browser=getattr(args, "serve_open", False), must_exist=False)
    except OSError as exc:
        problem = OSError(serve_problem(exc, host, port, "--serve-host", "--port"))  # str(): the line alone
        problem.errno = exc.errno
        raise problem from None
    _say_url(handle, "live page", out or sys.stderr)
    return handle
