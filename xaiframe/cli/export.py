"""The ``export`` command: a run folder's (or an explain-dataset folder's) explanations as an MCAP file,
for Foxglove beside the robot's bag.

Its options are in :mod:`xaiframe.cli.parser`; the library is :func:`xaiframe.export.mcap.export_run`
(a run folder) and :func:`xaiframe.export.dataset_mcap.export_dataset` (an explain-dataset folder, also
written by ``explain-dataset ... --mcap``), and the layout is in docs/robots.md.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from xaiframe.cli.common import EXIT_OK, check_not_in_package
from xaiframe.core.argtypes import writable_file
from xaiframe.core.budget import control_period_of
from xaiframe.core.errors import UsageError
from xaiframe.dataset.core import MANIFEST, DatasetFolderError, iter_results, read_manifest
from xaiframe.export.dataset_mcap import TIME_COLUMN, export_dataset
from xaiframe.export.mcap import export_run
from xaiframe.export.timeline import TIME_BASES, check_time_base
from xaiframe.plugins import get_environment

__all__ = ["cmd_export", "parse_time_base", "check_mcap_out", "export_dataset_folder"]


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


def check_mcap_out(path: str, overwrite: bool, force: bool = False) -> Path:
    """``--mcap OUT.mcap`` checked before any work: a writable ``.mcap`` file, not there yet unless ``overwrite``."""
    out = Path(path)
    check_not_in_package(out, force, "--mcap")
    writable_file(out, (".mcap",), "MCAP file")
    if out.exists() and not overwrite:
        raise UsageError(f"--mcap {out} exists; choose another file, or replace it with --overwrite")
    return out


def export_dataset_folder(folder: Path, out: Path, overwrite: bool, control_period_s: float | None = None) -> str:
    """An explain-dataset folder's done shards to ``out``, a shard at a time; the summary line.

    States without a time (not a robot log) are laid at ``row x control period``: ``control_period_s``, or the
    period of the environment the manifest names.
    """
    try:
        manifest = read_manifest(folder)
        if control_period_s is None and TIME_COLUMN not in manifest.get("extra_columns", []):
            env_name = (manifest.get("parameters") or {}).get("env")
            try:
                control_period_s = control_period_of(get_environment(str(env_name)).make_env())
            except Exception as exc:  # noqa: BLE001 - any failure to rebuild it: say what is missing
                raise UsageError(f"{folder}: its states carry no time and its environment {env_name!r} cannot be "
                                 f"made here to find the control period ({exc})") from None
        summary = export_dataset(manifest, iter_results(folder), out, control_period_s=control_period_s,
                                 overwrite=overwrite)
    except (DatasetFolderError, ValueError) as exc:  # ExportError too: one line, naming the file
        raise UsageError(str(exc)) from None
    topics = ", ".join(f"{name} {n}" for name, n in summary["topics"].items())
    return (f"wrote {summary['path']}: {summary['messages']} messages on {len(summary['topics'])} topics ({topics}); "
            f"time base {summary['time_base']}; {summary['bytes'] / 1e6:.2f} MB in {summary['seconds']:.1f} s")


def cmd_export(args: argparse.Namespace) -> int:
    """``xaiframe export RUN_DIR --mcap OUT.mcap [--overwrite] [--time-base B]``; one summary line on stdout.

    ``RUN_DIR`` may also be an explain-dataset folder (its ``manifest.json``): its states, actions and
    explanations, stamped with the states' own times.
    """
    if not getattr(args, "mcap", None):
        raise UsageError("export: give --mcap OUT.mcap (the file to write)")
    time_base = parse_time_base(getattr(args, "time_base", None))
    out = check_mcap_out(args.mcap, bool(args.overwrite), getattr(args, "force", False))
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UsageError(f"{args.run_dir} is not a run folder (no such directory)")
    if (run_dir / MANIFEST).is_file() and not (run_dir / "run.json").exists():
        if time_base != "auto":
            raise UsageError("--time-base is for run folders; an explain-dataset folder is stamped with its states' "
                             "own times (or row x control period when they have none)")
        print(export_dataset_folder(run_dir, out, bool(args.overwrite)))
        return EXIT_OK
    try:
        summary = export_run(run_dir, out, time_base=time_base, overwrite=bool(args.overwrite))
    except ValueError as exc:  # RunFolderError, ExportError: one line, naming the file
        raise UsageError(str(exc)) from None
    topics = ", ".join(f"{name} {n}" for name, n in summary["topics"].items())
    t0 = f", t0 {summary['t0_ns']} ns" if summary["t0_ns"] is not None else ""
    print(f"wrote {summary['path']}: {summary['messages']} messages on {len(summary['topics'])} topics ({topics}); "
          f"time base {summary['time_base']}{t0}; {summary['bytes'] / 1e6:.2f} MB in {summary['seconds']:.1f} s")
    return EXIT_OK
