"""xaiframe: explain RL agents step by step; list plugins, evaluate and train agents, compare explainers.

Bad input (unknown names, bad numbers, unwritable folders) is reported as one
line on stderr with exit code 2, never a traceback; ``--debug`` shows it.
"""
from __future__ import annotations

import os
import sys
from typing import Sequence

from xaiframe.cli.common import EXIT_INTERNAL, EXIT_USAGE, command_function
from xaiframe.cli.parser import build_parser
from xaiframe.core.errors import UsageError
from xaiframe.core.threads import limit_threads
from xaiframe.plugins import get_plugin_manager

__all__ = ["main"]


# ------------------------------------------------------------------------- wiring


def set_threads(n: int) -> None:
    """Cap torch's and the BLAS pools' threads (see :mod:`xaiframe.core.threads`); torch is not imported for it."""
    limit_threads(n)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an interrupt so the runner closes its files the same way as on Ctrl-C."""


def _on_sigterm(signum, frame) -> None:  # pragma: no cover - exercised through subprocess tests
    raise _Terminated()


def _one_line_warnings(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}".replace("\n", " "), file=sys.stderr)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``xaiframe`` command; returns its exit code (see the epilog of ``--help``)."""
    import signal
    import threading
    import warnings

    argv = list(sys.argv[1:] if argv is None else argv)
    for stream in (sys.stdout, sys.stderr):  # an ASCII-only terminal gets '?' for 'µs'/'Δφ', not a crash
        if (getattr(stream, "encoding", "") or "").lower().replace("-", "") not in ("utf8", "utf_8"):
            try:
                stream.reconfigure(errors="replace")
            except (AttributeError, ValueError, OSError):
                pass
    debug = "--debug" in argv or bool(os.environ.get("XAIFRAME_DEBUG"))
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    old_showwarning, old_filters = warnings.showwarning, list(warnings.filters)
    if not debug:
        warnings.showwarning = _one_line_warnings
        warnings.filterwarnings("once", category=UserWarning)  # two readers of one truncated file: said once
    try:
        try:  # XAIFRAME_PLUGINS naming a plugin that is not installed: bad input, said in one line
            get_plugin_manager()
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            print("xaiframe: error: give a command (listed above)", file=sys.stderr)
            return EXIT_USAGE
        set_threads(args.threads)
        return int(command_function(args.func)(args) or 0)
    except UsageError as exc:
        if debug:
            raise
        msg = _one_line(exc)
        print(msg if msg.startswith("xaiframe") else f"xaiframe: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(f"xaiframe: {what} (everything already written is kept)", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130
    except BrokenPipeError:  # `xaiframe ... | head`: the reader left; say nothing more
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 141
    except OSError as exc:  # disk full, a folder that vanished, ...: the environment's fault, said in one line
        if debug:
            raise
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"xaiframe: error: {_one_line(exc) if not exc.strerror else exc.strerror}{where}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # noqa: BLE001 - a bug: one line and the way to the traceback
        if debug:
            raise
        print(f"xaiframe: internal error: {type(exc).__name__}: {_one_line(exc)[:300]} (a bug; rerun with --debug "
              f"for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        warnings.showwarning = old_showwarning
        warnings.filters[:] = old_filters


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
