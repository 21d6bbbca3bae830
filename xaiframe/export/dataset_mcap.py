"""An explain-dataset folder as an MCAP file: every state, action and explanation a JSON message.

``xaiframe explain-dataset BAG --map MAP.yaml ... --mcap OUT.mcap`` (and ``xaiframe export FOLDER --mcap``)
writes the folder's results beside the robot's bag: each message is stamped with the **state's own time**
(``state_time_ns``, the bag's record time of the state's time-base message), so opening the bag and this
file together in Foxglove lines them up. A folder of states without a time (CSV, parquet, a run folder's
states) is laid on a simulated timeline instead: ``log_time = row x control period``, said in every
channel's ``time`` metadata.

The shards are read one at a time (the caller hands them over as an iterator: this module does not read
the folder, :mod:`xaiframe.dataset` does), so the export holds one shard's rows, never the whole log.

Topics (one schema per kind; the run folder's are in :mod:`.topics`):

=====================================  ==========================================================
``/xaiframe/dataset``                  the folder's manifest (without its shard table), once
``/xaiframe/state``                    each state (``state.<feature>``)
``/xaiframe/action``                   the agent's action there (``pred.<output>``) and, from a robot
                                       log with an action topic, the action the robot logged
``/xaiframe/<m>/attributions``         attribution methods: output -> feature -> value, base
``/xaiframe/<m>/counterfactuals``      counterfactual methods: found/valid/feasible, cost, cf_state, cf_action
=====================================  ==========================================================
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from xaiframe.export.mcap import ExportError, OnceMessage, StreamSource, write_mcap
from xaiframe.export.topics import STATE_TIME_NOTE, Field, Topic, json_safe, topic_name

__all__ = ["dataset_topics", "export_dataset", "TIME_COLUMN"]

#: the column of a robot log's state time (ns), as :mod:`xaiframe.dataset.bag` writes it
TIME_COLUMN = "state_time_ns"
_JSON_SCHEMA = "https://json-schema.org/draft/2020-12/schema"


def _numbers(key: str, prefix: str, names: list[str], description: str) -> Field:
    return Field(key, "numbers", tuple(f"{prefix}.{n}" for n in names), description, names=tuple(names))


def dataset_topics(manifest: Mapping[str, Any], method: str) -> list[Topic]:
    """The topics of an explain-dataset folder (``manifest``: its manifest.json) explained with ``method``."""
    features, outputs = list(manifest["feature_names"]), list(manifest["output_names"])
    extra = list(manifest.get("extra_columns", []))
    head: tuple[Field, ...] = (Field("row", "int", ("row",), "the state's row in the dataset (0-based)"),)
    if TIME_COLUMN in extra:
        head += (Field(TIME_COLUMN, "int", (TIME_COLUMN,), "the state's recorded time (ns): its time-base "
                                                            "message's record time in the robot log"),)
    logged = [o for o in outputs if f"logged.{o}" in extra]
    action_fields = head + (_numbers("action", "pred", outputs, "the agent's action at the state (replayed)"),)
    if logged:
        action_fields += (_numbers("logged", "logged", logged, "the action the robot logged (the map's action "
                                                               "topic; left out where none was aligned)"),)
    topics = [
        Topic(topic_name(None, "state"), "xaiframe.DatasetState",
              head + (Field("state", "numbers", tuple(f"state.{f}" for f in features), "the state, feature by feature",
                            names=tuple(features)),), "one state of the dataset"),
        Topic(topic_name(None, "action"), "xaiframe.DatasetAction", action_fields,
              "the agent's action at one state of the dataset" + (" and the robot's logged action" if logged else "")),
    ]
    record_head = head + (
        Field("ok", "bool", ("ok",), "false when the explainer raised (then error says why)"),
        Field("error", "text", ("error",)),
        Field("latency_s", "number", ("latency_s",), "the explanation's own duration (s)"),
        Field("worker", "text", ("worker",), "the worker that explained the state"),
    )
    if manifest["kind"] == "attribution":
        cols = tuple(f"attr.{o}.{f}" for o in outputs for f in features)
        topics.append(Topic(topic_name(method, "attributions"), "xaiframe.DatasetAttributions", record_head + (
            Field("attributions", "table", cols, "output -> feature -> attribution", names=tuple(outputs),
                  inner=tuple(features)),
            _numbers("base", "base", outputs, "the base value per output")), f"{method}'s explanation of the state"))
    else:
        topics.append(Topic(topic_name(method, "counterfactuals"), "xaiframe.DatasetCounterfactuals", record_head + (
            Field("found", "flag", ("cf.found",), "a counterfactual was found"),
            Field("n_counterfactuals", "count", ("cf.count",)),
            Field("valid", "flag", ("cf.valid",), "the best one gives the wanted action"),
            Field("feasible", "flag", ("cf.feasible",), "the best one is inside the state domain"),
            Field("cost", "number", ("cf.cost",), "the best one's cost"),
            _numbers("cf_state", "cf.state", features, "the best counterfactual state"),
            _numbers("cf_action", "cf.action", outputs, "the black box's action at it")),
            f"{method}'s counterfactual of the state"))
    return topics


def _manifest_schema() -> dict[str, Any]:
    return {"$schema": _JSON_SCHEMA, "title": "xaiframe.Dataset",
            "description": "the explain-dataset folder's manifest.json without its shard table", "type": "object",
            "properties": {"format": {"type": "string"}, "version": {"type": "integer"},
                           "kind": {"type": "string"}, "n_rows": {"type": "integer"},
                           "feature_names": {"type": "array", "items": {"type": "string"}},
                           "output_names": {"type": "array", "items": {"type": "string"}}},
            "required": ["format", "version", "kind", "n_rows", "feature_names", "output_names"]}


def _chunks(frames: Iterable[Any], columns: list[str], timed: bool,
            period_ns: int) -> Iterator[tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]]:
    for df in frames:
        cols = {c: df[c].to_numpy() for c in columns}
        if timed:
            t = df[TIME_COLUMN].to_numpy(dtype=np.int64)
        else:
            t = df["row"].to_numpy(dtype=np.int64) * np.int64(period_ns)
        yield cols, t, t


def export_dataset(manifest: Mapping[str, Any], frames: Iterable[Any], out_path: str | Path, *,
                   control_period_s: float | None = None, overwrite: bool = False,
                   compression: str = "zstd") -> dict[str, Any]:
    """Write an explain-dataset folder's results to ``out_path`` as MCAP; returns :func:`write_mcap`'s summary.

    ``manifest`` is the folder's manifest.json (as ``xaiframe.dataset.core.read_manifest`` gives it) and
    ``frames`` its done shards in row order, one DataFrame at a time (``xaiframe.dataset.core.iter_results``).
    A folder whose states carry ``state_time_ns`` (a robot log) is stamped with it; otherwise
    ``control_period_s`` lays row ``i`` at ``i x period`` (required then: :class:`ExportError` without it).
    The summary adds ``time_base`` (``"state"`` or ``"rows"``) and ``seconds``.
    """
    t_start = time.perf_counter()
    method = str((manifest.get("parameters") or {}).get("method") or "explainer")
    timed = TIME_COLUMN in list(manifest.get("extra_columns", []))
    period_ns = 0
    if not timed:
        if control_period_s is None or not float(control_period_s) > 0:
            raise ExportError("the dataset's states carry no time (no state_time_ns column): give the control "
                              "period that lays row i at i x period")
        period_ns = int(round(float(control_period_s) * 1e9))
    note = STATE_TIME_NOTE if timed else f"log_time = row x control period ({period_ns} ns); the states carry no time"
    topics = dataset_topics(manifest, method)
    columns = list(dict.fromkeys(["row", *([TIME_COLUMN] if timed else []), *(c for t in topics for c in t.columns)]))
    meta = [{"method": method, "kind": str(manifest["kind"]), "time": note, "publish_time": "= log_time"}
            for _ in topics]
    source = StreamSource(_chunks(frames, columns, timed, period_ns), topics, meta)
    head = {k: v for k, v in manifest.items() if k not in ("shards",)}
    once = [OnceMessage(Topic(topic_name(None, "dataset"), "xaiframe.Dataset", ()), _manifest_schema(),
                        json_safe(head), {"time": "the first message's log time"})]
    info = {"method": method, "time_base": "state" if timed else "rows", "rule": note}
    summary = write_mcap(out_path, [source], once=once, overwrite=overwrite, metadata={"xaiframe.export": info},
                         compression=compression)
    summary.update(time_base="state" if timed else "rows", seconds=time.perf_counter() - t_start)
    return summary
