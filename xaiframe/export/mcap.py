"""A run folder as an MCAP file: every record and step a JSON message, stamped with the state's own time.

:func:`export_run` reads the run folder with the run library's readers
(:func:`~xaiframe.run.records.read_run`, :func:`~xaiframe.run.records.read_fallbacks`), which check it
and raise :class:`~xaiframe.run.csv_io.RunFolderError` when it is damaged. It stamps every row by the
rule of :mod:`.timeline` and writes the messages one by one, in log-time order, with ``mcap``'s
writer (JSON messages, ``jsonschema`` schemas, zstd chunks). The file is written beside the target
under a temporary name and renamed into place when complete, so an interrupted export leaves no half
file and an existing file is replaced only by a complete one.

Topics (:mod:`.topics`; one schema per kind):

=====================================  ==========================================================
``/xaiframe/run``                      run.json, once, at the first message's time
``/xaiframe/state``                    each step's state and reward (trajectory.csv)
``/xaiframe/action``                   each step's action (trajectory.csv)
``/xaiframe/<m>/attributions``         attribution methods: output -> feature -> value, base, prediction
``/xaiframe/<m>/counterfactuals``      counterfactual methods: found/valid/feasible, cf_state, cf_action
``/xaiframe/<m>/trust``                surrogates: trusted, reason, gap and gap_pct per output
``/xaiframe/<m>/staleness``            live runs: state time, staleness, skipped states, worker
``/xaiframe/<surrogate>/fallback``     the fallback's attribution on steps the surrogate was untrusted
=====================================  ==========================================================

Memory: the readers hold the run's tables (as the summary and the views do). The messages are made
``chunk_rows`` rows at a time per table and written as they are made, and the writer keeps only its
current 1 MiB chunk. So the export adds little beyond the tables themselves: at most +9 MiB over the
readers' own peak RSS on a 200 000-step run in ``benchmarks/bench_export_mcap.py``.
"""
from __future__ import annotations

import heapq
import itertools
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from xaiframe.export.timeline import TimeRule, run_start_ns, time_rule
from xaiframe.export.topics import (
    PUBLISH_NOTE,
    STATE_TIME_NOTE,
    Topic,
    fallback_topic,
    json_safe,
    record_topics,
    run_schema,
    run_topic,
    trajectory_topics,
    units_json,
)
from xaiframe.run.records import read_fallbacks, read_run

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["ExportError", "Source", "StreamSource", "OnceMessage", "export_run", "write_mcap", "run_sources", "DEFAULT_CHUNK_ROWS"]

#: rows turned into messages at a time, per table
DEFAULT_CHUNK_ROWS = 4096
_JSON = "json"
_SCHEMA_ENCODING = "jsonschema"


class ExportError(ValueError):
    """The export cannot be made: the output exists (and ``overwrite`` is not given), cannot be written, or
    the run's times do not fit a timeline. One line, naming the file."""


@dataclass
class Source:
    """The rows of one table and the topics made of them: every row gives one message on each topic.

    ``columns`` maps a column name to a 1-D array (a DataFrame works too). ``log_ns`` and ``publish_ns``
    are int64 ns, one per row. ``metadata`` is each topic's channel metadata (strings).
    """

    columns: Any
    log_ns: np.ndarray
    publish_ns: np.ndarray
    topics: Sequence[Topic]
    metadata: Sequence[Mapping[str, str]] = field(default_factory=list)


@dataclass
class StreamSource:
    """Rows that arrive chunk by chunk (a dataset's shards), never all in memory; the topics made of them.

    ``chunks`` yields ``(columns, log_ns, publish_ns)`` as :class:`Source` holds them; the chunks must come
    in log-time order (each chunk's first time no earlier than the previous chunk's last; within a chunk
    any order), as a robot log's states do. A chunk out of order is an :class:`ExportError`.
    """

    chunks: Iterable[tuple[Any, np.ndarray, np.ndarray]]
    topics: Sequence[Topic]
    metadata: Sequence[Mapping[str, str]] = field(default_factory=list)


@dataclass(frozen=True)
class OnceMessage:
    """A message written once (``/xaiframe/run``): its topic, schema and content."""

    topic: Topic
    schema: dict[str, Any]
    message: Any
    metadata: Mapping[str, str]


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("xaiframe")
    except Exception:  # noqa: BLE001 - not installed (a source checkout on sys.path)
        return "unknown"


def _check_out(out: Path, overwrite: bool) -> None:
    if str(out) == "" or out.name in ("", ".", ".."):
        raise ExportError(f"give an output file name, got {str(out)!r}")
    try:
        if out.is_dir():
            raise ExportError(f"cannot write {out}: it is a folder; give a file name")
        if out.exists() and not overwrite:
            raise ExportError(f"{out} exists; choose another file, or replace it (--overwrite; overwrite=True in "
                              f"the library)")
        if not out.parent.is_dir():
            raise ExportError(f"cannot write {out}: its folder {out.parent} does not exist")
    except OSError as exc:
        raise ExportError(f"cannot write {out}: {exc.strerror or exc}") from None


def _column(table: Any, name: str, n: int) -> np.ndarray:
    a = table[name]
    a = a.to_numpy() if hasattr(a, "to_numpy") else np.asarray(a)
    if a.shape != (n,):
        raise ValueError(f"column {name!r} has shape {a.shape}, expected ({n},)")
    return a


def _rows(i: int, src: Source, channels: Sequence[int], chunk_rows: int, seq: int = 0) -> Iterator[tuple]:
    """``(log_ns, source, seq, channel, publish_ns, payload)`` for every row and topic, in log-time order."""
    n = len(src.log_ns)
    order = np.argsort(src.log_ns, kind="stable")
    names = list(dict.fromkeys(c for t in src.topics for c in t.columns))
    cols = {c: _column(src.columns, c, n) for c in names}
    for start in range(0, n, chunk_rows):
        idx = order[start:start + chunk_rows]
        chunk = {c: a[idx] for c, a in cols.items()}
        payloads = [t.messages(chunk) for t in src.topics]
        logs, pubs = src.log_ns[idx].tolist(), src.publish_ns[idx].tolist()
        for j in range(len(idx)):
            for k, ch in enumerate(channels):
                yield logs[j], i, seq, ch, pubs[j], payloads[k][j]
                seq += 1


def _check_times(log_ns: np.ndarray, out: Path) -> None:
    if len(log_ns) and (int(log_ns.min()) < 0 or int(log_ns.max()) > 2**63 - 1):
        raise ExportError(f"cannot write {out}: log times must be 0 to 2^63-1 ns, got {int(log_ns.min())} .. "
                          f"{int(log_ns.max())}")


def _stream_rows(i: int, chunks: Iterator[tuple[Any, np.ndarray, np.ndarray]], topics: Sequence[Topic],
                 channels: Sequence[int], chunk_rows: int, out: Path) -> Iterator[tuple]:
    """:func:`_rows` over a :class:`StreamSource`'s chunks, one chunk in memory at a time."""
    seq, last = 0, None
    for k, (columns, log_ns, publish_ns) in enumerate(chunks):
        log_ns, publish_ns = np.asarray(log_ns, dtype=np.int64), np.asarray(publish_ns, dtype=np.int64)
        if len(log_ns) != len(publish_ns):
            raise ValueError(f"chunk {k} has {len(log_ns)} log times and {len(publish_ns)} publish times")
        if not len(log_ns):
            continue
        _check_times(log_ns, out)
        if last is not None and int(log_ns.min()) < last:
            raise ExportError(f"cannot write {out}: chunk {k} starts at {int(log_ns.min())} ns, before the previous "
                              f"chunk's last time {last} ns (the rows must come in time order)")
        last = int(log_ns.max())
        src = Source(columns, log_ns, publish_ns, topics)
        for row in _rows(i, src, channels, chunk_rows, seq):
            yield row
        seq += len(log_ns) * len(channels)


def write_mcap(out_path: str | Path, sources: Sequence[Source | StreamSource], *, once: Sequence[OnceMessage] = (),
               overwrite: bool = False, metadata: Mapping[str, Mapping[str, str]] | None = None,
               chunk_rows: int = DEFAULT_CHUNK_ROWS, compression: str = "zstd",
               once_ns: int | None = None) -> dict[str, Any]:
    """Write ``sources`` (and the ``once`` messages, at the first message's time) to ``out_path`` as MCAP.

    Messages go in log-time order (ties: in source order, then row order), each topic's messages with a
    running ``sequence``. The ``once`` messages are stamped ``once_ns`` (default: the first message's
    time). ``compression`` of the chunks: ``"zstd"`` (default; the smallest file), ``"lz4"`` (about 1.5x
    the size, no faster to write in ``benchmarks/bench_export_mcap.py``) or ``"none"``. The file is
    complete or absent: it is written under a temporary name, renamed at the end, and removed on any
    failure. Returns ``{"path", "messages", "topics":
    {topic: count}, "start_ns", "end_ns", "bytes"}``.
    """
    try:
        from mcap.writer import CompressionType, Writer
    except ImportError:  # pragma: no cover - a dependency; this says which
        raise ExportError("writing MCAP needs the mcap package: pip install mcap") from None
    codecs = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if compression not in codecs:
        raise ValueError(f"compression must be one of {', '.join(codecs)}, got {compression!r}")
    if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, int) or chunk_rows < 1:
        raise ValueError(f"chunk_rows must be a positive integer, got {chunk_rows!r}")
    out = Path(out_path)
    _check_out(out, overwrite)
    lows: list[int] = []
    streams_in: dict[int, Iterator[tuple[Any, np.ndarray, np.ndarray]]] = {}
    for k, s in enumerate(sources):
        if isinstance(s, StreamSource):  # its first chunk read now: the once messages go at the first time
            it = iter(s.chunks)
            head = []
            for chunk in it:
                head.append(chunk)
                if len(chunk[1]):
                    lows.append(int(np.min(chunk[1])))
                    break
            streams_in[k] = itertools.chain(head, it)
            continue
        if len(s.log_ns) != len(s.publish_ns):
            raise ValueError(f"a source has {len(s.log_ns)} log times and {len(s.publish_ns)} publish times")
        _check_times(s.log_ns, out)
        if len(s.log_ns):
            lows.append(int(s.log_ns.min()))
    first = min(lows) if lows else (0 if once_ns is None else int(once_ns))
    once_at = first if once_ns is None else int(once_ns)
    if min(first, once_at) < 0 or once_at > 2**63 - 1:
        raise ExportError(f"cannot write {out}: log times must be 0 to 2^63-1 ns, got {min(first, once_at)}")
    top = once_at if once else None
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    counts: dict[str, int] = {}
    try:
        fh = open(tmp, "wb")
    except OSError as exc:
        raise ExportError(f"cannot write {out}: {exc.strerror or exc}") from None
    written = 0
    try:
        with fh:
            writer = Writer(fh, compression=codecs[compression])
            writer.start(profile="", library=f"xaiframe {_version()} (mcap writer)")
            schema_ids: dict[tuple[str, bytes], int] = {}

            def channel(topic: Topic, schema: bytes, meta: Mapping[str, str]) -> int:
                key = (topic.schema_name, schema)
                if key not in schema_ids:
                    schema_ids[key] = writer.register_schema(topic.schema_name, _SCHEMA_ENCODING, schema)
                if topic.name in counts:
                    raise ValueError(f"topic {topic.name} is given twice")
                counts[topic.name] = 0
                return writer.register_channel(topic.name, _JSON, schema_ids[key], dict(meta))

            names: dict[int, str] = {}
            for o in once:
                ch = channel(o.topic, json.dumps(o.schema, separators=(",", ":")).encode("utf-8"), o.metadata)
                data = json.dumps(o.message, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
                writer.add_message(ch, log_time=once_at, data=data.encode("utf-8"), publish_time=once_at, sequence=0)
                counts[o.topic.name] = 1
                written += 1
            streams = []
            for i, s in enumerate(sources):
                meta = list(s.metadata) + [{}] * (len(s.topics) - len(s.metadata))
                chans = [channel(t, t.schema_bytes(), m) for t, m in zip(s.topics, meta)]
                names.update({c: t.name for c, t in zip(chans, s.topics)})
                streams.append(_stream_rows(i, streams_in[i], s.topics, chans, chunk_rows, out) if i in streams_in
                               else _rows(i, s, chans, chunk_rows))
            seqs = dict.fromkeys(names, 0)
            last = None
            for log, _, _, ch, pub, payload in heapq.merge(*streams):
                writer.add_message(ch, log_time=log, data=payload, publish_time=pub, sequence=seqs[ch])
                seqs[ch] = (seqs[ch] + 1) & 0xFFFFFFFF
                counts[names[ch]] += 1
                written += 1
                last = log
            if last is not None:
                top = last if top is None else max(top, last)
            for name, data in (metadata or {}).items():
                writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            writer.finish()
        os.replace(tmp, out)
    except OSError as exc:
        _remove(tmp)
        raise ExportError(f"cannot write {out}: {exc.strerror or exc} ({written} messages were written before; "
                          f"the partial file was removed)") from None
    except BaseException:
        _remove(tmp)
        raise
    return {"path": str(out), "messages": written, "topics": counts, "start_ns": min(first, once_at) if once else first,
            "end_ns": first if top is None else top, "bytes": out.stat().st_size}


def _remove(p: Path) -> None:
    try:
        p.unlink()
    except OSError:
        pass


# --------------------------------------------------------------------------- a run folder
def run_sources(meta: Mapping[str, Any], trajectory: pd.DataFrame, records: Mapping[str, pd.DataFrame],
                fallbacks: Mapping[str, pd.DataFrame], rule: TimeRule) -> list[Source]:
    """The sources of a run (run.json, its tables as :func:`read_run` and :func:`read_fallbacks` give them)."""
    features, outputs = list(meta["feature_names"]), list(meta["action_names"])
    time_note = STATE_TIME_NOTE if rule.base == "state" else f"log_time = {rule.t0_ns} ns + episode offset + sim_time_s"
    a_units = units_json(outputs, meta.get("action_units"))
    t_traj = rule.times(trajectory, "trajectory.csv")
    traj_note = time_note if rule.base == "sim" else (
        "log_time = the step's records' state_time_ns; interpolated by step between explained steps")
    traj = trajectory_topics(meta, traj_note)
    sources = [Source(trajectory, t_traj, t_traj, [t for t, _ in traj], [m for _, m in traj])]
    for method, df in records.items():
        pairs = record_topics(meta, method, list(df.columns), time_note)
        sources.append(Source(df, rule.times(df, f"records/{method}.csv"), df["wall_end_ns"].to_numpy(dtype=np.int64),
                              [t for t, _ in pairs], [m for _, m in pairs]))
    fb_method = (meta.get("fallback") or {}).get("method", "")
    for surrogate, df in fallbacks.items():
        t = fallback_topic(surrogate, features, outputs)
        m = {"method": str(fb_method), "surrogate": surrogate, "kind": "attribution", "time": time_note,
             "publish_time": PUBLISH_NOTE, "units": a_units}
        sources.append(Source(df, rule.times(df, f"records/{surrogate}_fallback.csv"),
                              df["wall_end_ns"].to_numpy(dtype=np.int64), [t], [m]))
    return sources


def export_run(run_dir: str | Path, out_path: str | Path, *, time_base: str | int = "auto", overwrite: bool = False,
               chunk_rows: int = DEFAULT_CHUNK_ROWS, compression: str = "zstd") -> dict[str, Any]:
    """Write run folder ``run_dir`` to ``out_path`` as MCAP; returns a summary.

    ``time_base``: ``"auto"`` (default: ``"state"`` for a live run, ``"run"`` otherwise), ``"state"``,
    ``"run"``, ``"sim"`` or an integer t0 in ns (see :mod:`xaiframe.export.timeline`). ``overwrite``
    replaces an existing file (with a complete one only); ``compression`` and ``chunk_rows`` are
    :func:`write_mcap`'s. A damaged run folder raises
    :class:`~xaiframe.run.csv_io.RunFolderError`; an output that exists or cannot be written, or times
    that fit no timeline, raise :class:`ExportError`. Both are ``ValueError``\\ s.

    The summary: ``path``, ``run_dir``, ``messages`` (total), ``topics`` (``{topic: messages}``),
    ``start_ns``/``end_ns`` (first and last log time), ``time_base`` (the base used: ``"state"``,
    ``"run"``, ``"sim"`` or ``"t0"``), ``requested`` (what was asked), ``t0_ns`` (the simulated
    timeline's origin; ``None`` for ``"state"``),
    ``interpolated_steps`` (steps of a live run whose time was interpolated), ``bytes`` and ``seconds``.
    """
    t_start = time.perf_counter()
    out = Path(out_path)
    _check_out(out, overwrite)  # before reading: a refused output costs nothing
    meta, trajectory, records = read_run(run_dir)
    fallbacks = read_fallbacks(run_dir, meta)
    try:
        rule = time_rule(time_base, meta, trajectory, [*records.values(), *fallbacks.values()])
    except ValueError as exc:
        raise ExportError(f"{run_dir}: {exc}") from None
    try:
        sources = run_sources(meta, trajectory, records, fallbacks, rule)
    except ValueError as exc:
        raise ExportError(f"{run_dir}: {exc}") from None
    base = "state" if rule.base == "state" else ("run" if rule.requested in ("auto", "run") else
                                                 "sim" if rule.requested == "sim" else "t0")
    once = [OnceMessage(run_topic(), run_schema(meta), json_safe(meta), {"time": "the first message's log time"})]
    info = {"run_dir": str(Path(run_dir).resolve()), "time_base": base, "requested": str(rule.requested),
            "t0_ns": "" if rule.t0_ns is None else str(rule.t0_ns), "xaiframe": _version(),
            "rule": "log_time = the state's own time; publish_time = when the explanation ended (wall_end_ns)"}
    empty = not any(len(s.log_ns) for s in sources)  # a run stopped before its first step: run.json at its start
    summary = write_mcap(out, sources, once=once, overwrite=overwrite, metadata={"xaiframe.export": info},
                         chunk_rows=chunk_rows, compression=compression,
                         once_ns=run_start_ns(meta) if empty else None)
    summary.update(run_dir=str(run_dir), time_base=base, requested=rule.requested, t0_ns=rule.t0_ns,
                   interpolated_steps=rule.interpolated, seconds=time.perf_counter() - t_start)
    return summary
