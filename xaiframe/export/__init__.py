"""Export: a run's explanations in other tools' formats, so they can be viewed beside the robot's own data.

Owns the MCAP export (``xaiframe export RUN --mcap OUT.mcap``). :func:`~xaiframe.export.mcap.export_run`
writes every explanation, prediction, trust flag, gap, staleness and counterfactual of a run folder as
JSON messages on one topic per method and kind (:mod:`.topics`). Every message is stamped with the
state's own time (:mod:`.timeline`), so Foxglove lines the file up with the robot's bag.
:func:`~xaiframe.export.mcap.write_mcap` is the format-independent writer underneath, for tables that
are not run folders. :class:`~xaiframe.export.foxglove.FoxgloveSink` publishes the same topics live
over the Foxglove WebSocket protocol, as a sink of a live session. The layout and the timestamp rule are
documented in docs/robots.md.

May import: :mod:`xaiframe.run` (the run folder's readers) and :mod:`xaiframe.core`. Not the other
modes (live, viz, server, dataset, distributed; the Foxglove sink is handed to a live session, never
imported by it), not the command line. ``mcap`` and ``foxglove`` are imported only when used.
"""
from __future__ import annotations

from xaiframe.export.mcap import (
    DEFAULT_CHUNK_ROWS,
    ExportError,
    OnceMessage,
    Source,
    export_run,
    run_sources,
    write_mcap,
)
from xaiframe.export.timeline import TIME_BASES, TimeRule, check_time_base, run_start_ns, time_rule
from xaiframe.export.topics import PREFIX, Field, Topic, topic_name

__all__ = ["DEFAULT_CHUNK_ROWS", "ExportError", "OnceMessage", "Source", "export_run", "run_sources", "write_mcap",
           "TIME_BASES", "TimeRule", "check_time_base", "run_start_ns", "time_rule", "PREFIX", "Field", "Topic",
           "topic_name"]
