"""The ``export`` command: a run folder's explanations as an MCAP file, for Foxglove beside the robot's bag.

Its options are in :mod:`xaiframe.cli.parser`; the library is :func:`xaiframe.export.mcap.export_run`
and the layout is in docs/robots.md.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from xaiframe.cli.common import EXIT_OK, check_not_in_package
from xaiframe.core.argtypes import writable_file
from xaiframe.core.errors import UsageError
from xaiframe.export.mcap import export_run
from xaiframe.export.timeline import TIME_BASES, check_time_base

__all__ = ["cmd_export", "parse_time_base"]


def parse_time_base(text: str | None) -> str | int:
    """``--time-base``: one of :data:`~xaiframe.export.timeline.TIME_BASES`, or an integer t0 in ns."""
    if text is None:
        return "auto"
    t = str(text).strip()
    try:
        return check_time_base(int(t) if t.isascii() and t.isdigit() else t)
    except ValueError:
        raise UsageError(f"--time-base must be one of {', '.join(TIME_BASES)} or an integer t0 in ns since the "
                         f"epoch (e.g. the bag's start), got {text!r}") from None


def cmd_export(args: argparse.Namespace) -> int:
    """``xaiframe export RUN_DIR --mcap OUT.mcap [--overwrite] [--time-base B]``; one summary line on stdout."""
    if not getattr(args, "mcap", None):
        raise UsageError("export: give --mcap OUT.mcap (the file to write)")
    time_base = parse_time_base(getattr(args, "time_base", None))
    out = Path(args.mcap)
    check_not_in_package(out, getattr(args, "force", False), "--mcap")
    writable_file(out, (".mcap",), "MCAP file")
    if out.exists() and not args.overwrite:
        raise UsageError(f"--mcap {out} exists; choose another file, or replace it with --overwrite")
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UsageError(f"{args.run_dir} is not a run folder (no such directory)")
    try:
        summary = export_run(run_dir, out, time_base=time_base, overwrite=bool(args.overwrite))
    except ValueError as exc:  # RunFolderError, ExportError: one line, naming the file
        raise UsageError(str(exc)) from None
    topics = ", ".join(f"{name} {n}" for name, n in summary["topics"].items())
    t0 = f", t0 {summary['t0_ns']} ns" if summary["t0_ns"] is not None else ""
    print(f"wrote {summary['path']}: {summary['messages']} messages on {len(summary['topics'])} topics ({topics}); "
          f"time base {summary['time_base']}{t0}; {summary['bytes'] / 1e6:.2f} MB in {summary['seconds']:.1f} s")
    return EXIT_OK
