"""The MCAP topics of a run: names, JSON Schemas and messages, all made from one field list per topic.

A :class:`Topic` is a name (``/xaiframe/<method>/attributions``), a schema name and a tuple of
:class:`Field`\\ s. Each field says which column(s) of a records table it comes from and what JSON it
becomes. Both the topic's JSON Schema (:meth:`Topic.schema`) and its messages (:meth:`Topic.messages`)
are made from that one list, so the two always agree.

The schemas are the subset of JSON Schema that Foxglove turns into message definitions: every property
has a single ``type`` (``number``, ``integer``, ``boolean``, ``string`` or ``object`` with
``properties``). JSON has no NaN, and Foxglove rejects a nullable type like ``["number", "null"]``, so
**a value the CSV holds as nan, inf or -inf (or an empty flag) is left out of the message**. The schema
lists the key but does not require it. Every other number is the CSV's own value: Python writes a float
with the same shortest round-trip repr in the CSV and in the JSON, so the two are equal to the last bit.

Field kinds (:data:`KINDS`):

``int``     an integer column, always present (``integer``)
``bool``    a 1/0 integer column (``ok``), always present (``boolean``)
``text``    a string column, always present (``string``; may be empty)
``number``  a float column, left out when not finite (``number``)
``count``   a float column holding a whole number or nothing, left out when empty (``integer``)
``flag``    a 1/0/empty column (``trusted``, ``found``), left out when empty (``boolean``)
``numbers`` an object ``name -> number``, one column per name; a non-finite value's key is left out
``table``   an object ``output -> {feature -> number}`` (attributions), the columns output-major
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from xaiframe.run.records import LIVE_FIELDS

__all__ = ["PREFIX", "KINDS", "Field", "Topic", "state_topic", "action_topic", "run_topic", "attribution_topic",
           "counterfactual_topic", "trust_topic", "staleness_topic", "fallback_topic", "topic_name",
           "run_schema", "RECORD_HEAD", "json_safe", "STATE_TIME_NOTE", "PUBLISH_NOTE", "units_json",
           "trajectory_topics", "record_topics", "step_row"]

#: every topic's prefix
PREFIX = "/xaiframe"
KINDS = ("int", "bool", "text", "number", "count", "flag", "numbers", "table")
_JSON_SCHEMA = "https://json-schema.org/draft/2020-12/schema"
_TYPE = {"int": "integer", "bool": "boolean", "text": "string", "number": "number", "count": "integer",
         "flag": "boolean"}
_ALWAYS = ("int", "bool", "text", "numbers", "table")  # kinds whose key is in every message


@dataclass(frozen=True)
class Field:
    """One key of a topic's messages.

    ``columns`` are the source columns (one for the scalar kinds). For ``numbers``, ``names`` are the keys
    (one per column). For ``table``, ``names`` are the outputs and ``inner`` the features, and the columns
    go output by output.
    """

    key: str
    kind: str
    columns: tuple[str, ...]
    description: str = ""
    names: tuple[str, ...] = ()
    inner: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"field {self.key!r}: kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        want = (len(self.names) * len(self.inner) if self.kind == "table" else
                len(self.names) if self.kind == "numbers" else 1)
        if len(self.columns) != want:
            raise ValueError(f"field {self.key!r}: {len(self.columns)} column(s), expected {want}")

    def schema(self) -> dict[str, Any]:
        if self.kind in _TYPE:
            out: dict[str, Any] = {"type": _TYPE[self.kind]}
        elif self.kind == "numbers":
            out = _object({n: {"type": "number"} for n in self.names}, required=())
        else:
            inner = _object({f: {"type": "number"} for f in self.inner}, required=())
            out = _object({o: dict(inner) for o in self.names}, required=self.names)
        if self.description:
            out["description"] = self.description
        return out


def _object(properties: Mapping[str, Any], required: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": dict(properties)}
    if required:
        out["required"] = list(required)
    out["additionalProperties"] = False
    return out


@dataclass(frozen=True)
class Topic:
    """A channel: its topic name, its schema's name and description, and the fields of its messages."""

    name: str
    schema_name: str
    fields: tuple[Field, ...]
    description: str = ""

    @property
    def columns(self) -> list[str]:
        """The source columns the messages are made of, in field order, each once."""
        return list(dict.fromkeys(c for f in self.fields for c in f.columns))

    def schema(self) -> dict[str, Any]:
        """The messages' JSON Schema (draft 2020-12; only what Foxglove reads, see the module docstring)."""
        props = {f.key: f.schema() for f in self.fields}
        out: dict[str, Any] = {"$schema": _JSON_SCHEMA, "title": self.schema_name}
        if self.description:
            out["description"] = self.description
        out.update(_object(props, required=[f.key for f in self.fields if f.kind in _ALWAYS]))
        return out

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema(), separators=(",", ":"), ensure_ascii=False).encode("utf-8")

    def message(self, row: Mapping[str, Any]) -> bytes:
        """The message of one row: ``row`` maps each of :attr:`columns` to its value, a number or the CSV
        field's text (``""`` is an empty field: a float column's NaN). The same bytes :meth:`messages`
        makes of that row in a table (a live view sends these; an export writes those)."""
        msg = {}
        for f in self.fields:
            v = _row_value(f, row)
            if v is not None:
                msg[f.key] = v
        return _DUMPS(msg).encode("ascii")

    def messages(self, cols: Mapping[str, np.ndarray]) -> list[bytes]:
        """One JSON message (ASCII bytes; non-ASCII names escaped) per row of ``cols`` (column -> a 1-D
        array, every array the same length)."""
        keys = [f.key for f in self.fields]
        values = [_values(f, cols) for f in self.fields]
        # no NaN (left out above), no cycles (plain trees): the C encoder's fastest settings, ASCII output
        dumps = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False).encode
        optional = any(f.kind not in _ALWAYS for f in self.fields)
        out = []
        for row in zip(*values):
            msg = {k: v for k, v in zip(keys, row) if v is not None} if optional else dict(zip(keys, row))
            out.append(dumps(msg).encode("ascii"))
        return out


#: the messages' encoder: no NaN (left out), no cycles (plain trees), compact, ASCII
_DUMPS = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False).encode


def _float(v: Any) -> float:
    """A float column's value: a number, or the CSV's text (empty: NaN)."""
    if isinstance(v, str):
        return float(v) if v.strip() else math.nan
    return float(v)


def _row_value(f: Field, row: Mapping[str, Any]) -> Any:
    """The field's JSON value in one row (``None``: left out), exactly as :func:`_values` makes it in a table."""
    k = f.kind
    if k == "int":
        return int(row[f.columns[0]])
    if k == "bool":
        return int(row[f.columns[0]]) != 0
    if k == "text":
        v = row[f.columns[0]]
        return "" if v is None else str(v)
    if k == "numbers":
        vals = [_float(row[c]) for c in f.columns]
        return {n: v for n, v in zip(f.names, vals) if math.isfinite(v)}
    if k == "table":
        nf = len(f.inner)
        vals = [_float(row[c]) for c in f.columns]
        return {o: {n: v for n, v in zip(f.inner, vals[i * nf:(i + 1) * nf]) if math.isfinite(v)}
                for i, o in enumerate(f.names)}
    v = _float(row[f.columns[0]])
    if not math.isfinite(v):
        return None
    if k == "number":
        return v
    return int(v) if k == "count" else v != 0  # count, flag


def _floats(a: Any) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def _scalar_or_none(a: np.ndarray) -> list[Any]:
    """Floats as Python floats, a non-finite one as ``None`` (left out of the message)."""
    vals = a.tolist()
    fin = np.isfinite(a)
    if fin.all():
        return vals
    return [v if ok else None for v, ok in zip(vals, fin.tolist())]


def _maps(block: np.ndarray, names: Sequence[str]) -> list[dict[str, float]]:
    """Rows of ``block`` (n, len(names)) as ``{name: value}``, the non-finite values left out."""
    rows = block.tolist()
    fin = np.isfinite(block)
    if fin.all():
        return [dict(zip(names, r)) for r in rows]
    return [{k: v for k, v, ok in zip(names, r, f) if ok} for r, f in zip(rows, fin.tolist())]


def _values(f: Field, cols: Mapping[str, np.ndarray]) -> list[Any]:
    """The field's JSON value for every row (``None``: left out of that row's message)."""
    k = f.kind
    if k in ("numbers", "table"):
        block = np.column_stack([_floats(cols[c]) for c in f.columns]) if f.columns else np.empty((0, 0))
        if k == "numbers":
            return _maps(block, f.names)
        nf = len(f.inner)
        per_output = [_maps(block[:, i * nf:(i + 1) * nf], f.inner) for i in range(len(f.names))]
        return [dict(zip(f.names, maps)) for maps in zip(*per_output)]
    a = cols[f.columns[0]]
    if k == "int":
        return np.asarray(a, dtype=np.int64).tolist()
    if k == "bool":
        return (np.asarray(a) != 0).tolist()
    if k == "text":
        return ["" if v is None else str(v) for v in np.asarray(a, dtype=object).tolist()]
    a = _floats(a)
    if k == "number":
        return _scalar_or_none(a)
    fin = np.isfinite(a)
    if k == "count":
        return [int(v) if ok else None for v, ok in zip(a.tolist(), fin.tolist())]
    return [(v != 0) if ok else None for v, ok in zip(a.tolist(), fin.tolist())]  # flag


def json_safe(obj: Any) -> Any:
    """``obj`` (run.json's content) as plain JSON: tuples as lists, numpy scalars as numbers, NaN/inf as null."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


# --------------------------------------------------------------------------- the topics of a run
def topic_name(method: str | None, what: str) -> str:
    """``/xaiframe/<what>`` or ``/xaiframe/<method>/<what>``."""
    return f"{PREFIX}/{what}" if method is None else f"{PREFIX}/{method}/{what}"


def _head() -> tuple[Field, ...]:
    return (Field("episode", "int", ("episode",)), Field("step", "int", ("step",)),
            Field("sim_time_s", "number", ("sim_time_s",), "the step's simulated time in its episode (s)"))


#: the fields every record message starts with (episode, step, sim_time_s, ok, error, timings)
RECORD_HEAD = _head() + (
    Field("ok", "bool", ("ok",), "false when the explainer raised (then error says why)"),
    Field("error", "text", ("error",)),
    Field("latency_s", "number", ("latency_s",), "the explanation's own duration (s)"),
    Field("wall_start_ns", "int", ("wall_start_ns",), "wall clock when the explanation started (ns)"),
    Field("wall_end_ns", "int", ("wall_end_ns",), "wall clock when it ended (ns; the message's publish time)"),
)


def _numbers(key: str, prefix: str, names: Sequence[str], description: str = "") -> Field:
    return Field(key, "numbers", tuple(f"{prefix}.{n}" for n in names), description, names=tuple(names))


def state_topic(features: Sequence[str]) -> Topic:
    """``/xaiframe/state``: the agent's state at each step (trajectory.csv) and the step's reward."""
    return Topic(topic_name(None, "state"), "xaiframe.State",
                 _head() + (Field("reward", "number", ("reward",)),
                            Field("state", "numbers", tuple(features), "the state, feature by feature",
                                  names=tuple(features))),
                 "the agent's state at one step (trajectory.csv)")


def action_topic(outputs: Sequence[str]) -> Topic:
    """``/xaiframe/action``: the agent's action at each step (trajectory.csv)."""
    return Topic(topic_name(None, "action"), "xaiframe.Action",
                 _head() + (_numbers("action", "action", outputs, "the agent's action, output by output"),),
                 "the agent's action at one step (trajectory.csv)")


def run_topic() -> Topic:
    """``/xaiframe/run``: run.json, once (its one message and schema are made by :func:`run_schema`, not by
    :meth:`Topic.messages`: run.json is free-form)."""
    return Topic(topic_name(None, "run"), "xaiframe.Run", (), "the run's run.json (NaN as null), once")


def run_schema(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The schema of ``/xaiframe/run``: run.json's main keys (Foxglove needs one type per key; the rest of
    run.json is in the message too, not described)."""
    props: dict[str, Any] = {
        "format": {"type": "string"}, "format_version": {"type": "integer"}, "env": {"type": "string"},
        "agent": {"type": "string"}, "control_period_s": {"type": "number"},
        "feature_names": {"type": "array", "items": {"type": "string"}},
        "action_names": {"type": "array", "items": {"type": "string"}},
        "methods": {"type": "object", "properties": {m: {"type": "object", "properties": {"kind": {"type": "string"}}}
                                                      for m in meta.get("methods", {})}},
    }
    for key, typ in (("seed", "integer"), ("started_at", "string"), ("finished_at", "string"),
                     ("finished", "boolean"), ("trust_threshold", "number")):
        if key in meta:
            props[key] = {"type": typ}
    return {"$schema": _JSON_SCHEMA, "title": "xaiframe.Run", "description": "the run's run.json (NaN as null)",
            "type": "object", "properties": props,
            "required": ["format", "format_version", "env", "agent", "feature_names", "action_names", "methods"]}


def attribution_topic(method: str, features: Sequence[str], outputs: Sequence[str]) -> Topic:
    """``/xaiframe/<method>/attributions``: per output, feature -> attribution; the base value and prediction."""
    cols = tuple(f"attr.{o}.{f}" for o in outputs for f in features)
    return Topic(topic_name(method, "attributions"), "xaiframe.Attributions",
                 RECORD_HEAD + (
                     Field("attributions", "table", cols, "output -> feature -> attribution",
                           names=tuple(outputs), inner=tuple(features)),
                     _numbers("base", "base", outputs, "the base value per output (left out when not recorded)"),
                     _numbers("prediction", "pred", outputs,
                              "the explainer's prediction per output (left out when it gave none)")),
                 "an attribution method's explanation of the step's state")


def counterfactual_topic(method: str, features: Sequence[str], outputs: Sequence[str]) -> Topic:
    """``/xaiframe/<method>/counterfactuals``: found/valid/feasible and the best counterfactual and its action."""
    return Topic(topic_name(method, "counterfactuals"), "xaiframe.Counterfactuals",
                 RECORD_HEAD + (
                     Field("found", "flag", ("found",), "a counterfactual was found"),
                     Field("valid", "flag", ("valid",), "the best one gives the wanted action"),
                     Field("feasible", "flag", ("feasible",), "the best one is inside the state domain"),
                     Field("leaves_searched", "number", ("leaves_searched",)),
                     Field("n_counterfactuals", "count", ("n_counterfactuals",)),
                     _numbers("cf_state", "cf_state", features, "the best counterfactual state"),
                     _numbers("cf_action", "cf_action", outputs, "the black box's action at it")),
                 "a counterfactual method's explanation of the step's state")


def trust_topic(method: str, outputs: Sequence[str], counterfactual: bool = False) -> Topic:
    """``/xaiframe/<method>/trust`` (surrogates): trusted, the reason, the gap to the agent per output."""
    fields = _head() + (
        Field("trusted", "flag", ("trusted",), "the surrogate was within the threshold on every output "
                                               "(left out on error rows)"),
        Field("reason", "text", ("trust_reason",), "why not (empty when trusted)"),
        _numbers("gap", "gap", outputs, "surrogate prediction - agent action (physical units)"),
        _numbers("gap_pct", "gap_pct", outputs, "|gap| in % of the action's range"))
    if counterfactual:
        fields += (_numbers("cf_gap", "cf_gap", outputs, "the tree's prediction at the counterfactual - the black "
                                                         "box's action there"),
                   _numbers("cf_gap_pct", "cf_gap_pct", outputs, "|cf_gap| in % of the action's range"))
    return Topic(topic_name(method, "trust"), "xaiframe.CounterfactualTrust" if counterfactual else "xaiframe.Trust",
                 fields, "trust in a surrogate's explanation of the step")


def staleness_topic(method: str) -> Topic:
    """``/xaiframe/<method>/staleness`` (live runs): the state's time, its age when explained, skipped states."""
    return Topic(topic_name(method, "staleness"), "xaiframe.Staleness",
                 _head()[:2] + (
                     Field("state_time_ns", "int", ("state_time_ns",), "wall clock when the state was produced (ns)"),
                     Field("staleness_s", "number", ("staleness_s",), "explanation end - state time (s)"),
                     Field("latency_s", "number", ("latency_s",)),
                     Field("skipped_before", "int", ("skipped_before",), "newer states skipped since the previous "
                                                                         "explanation (latest wins)"),
                     Field("worker", "int", ("worker",), "the worker's process id"),
                     Field("ok", "bool", ("ok",))),
                 "how fresh a live explanation was")


def fallback_topic(surrogate: str, features: Sequence[str], outputs: Sequence[str]) -> Topic:
    """``/xaiframe/<surrogate>/fallback``: the fallback's attribution on each step the surrogate was untrusted."""
    a = attribution_topic(surrogate, features, outputs)
    return Topic(topic_name(surrogate, "fallback"), "xaiframe.Fallback",
                 a.fields[:1] + (Field("method", "text", ("method",), "the fallback method"),) + a.fields[1:]
                 + (Field("trust_reason", "text", ("trust_reason",), "why the surrogate was untrusted"),),
                 "the fallback's attribution on a step where the surrogate was untrusted")


# --------------------------------------------------------------------------- the channels of a run, shared
#: the timestamp rule of a message stamped with its state's recorded time (a live run, or ``time_base="state"``)
STATE_TIME_NOTE = "log_time = the state's recorded time (state_time_ns)"
#: what an explanation's publish time is
PUBLISH_NOTE = "wall_end_ns (when the explanation ended)"


def step_row(step: Any, features: Sequence[str], outputs: Sequence[str]) -> dict[str, Any]:
    """A live step (:class:`xaiframe.live.sinks.LiveStep`) as the row :func:`state_topic` and
    :func:`action_topic` make their messages of (``features``/``outputs``: those topics' columns)."""
    row: dict[str, Any] = {"episode": step.episode, "step": step.step, "sim_time_s": step.sim_time_s,
                           "reward": step.reward}
    row.update(zip(features, step.state.tolist()))
    row.update(zip(outputs, step.action.tolist()))
    return row


def units_json(names: Sequence[str], units: Any) -> str:
    """``{"name": "unit"}`` as JSON (a channel's ``units`` metadata); units missing or of another length: ``""``."""
    units = units if isinstance(units, list) and len(units) == len(names) else [None] * len(names)
    return json.dumps({n: (u or "") for n, u in zip(names, units)}, ensure_ascii=False)


def trajectory_topics(meta: Mapping[str, Any], time_note: str) -> list[tuple[Topic, dict[str, str]]]:
    """``/xaiframe/state`` and ``/xaiframe/action`` of a run (``meta``: its run.json) with their channel metadata."""
    features, outputs = list(meta["feature_names"]), list(meta["action_names"])
    return [(state_topic(features), {"time": time_note, "units": units_json(features, meta.get("feature_units"))}),
            (action_topic(outputs), {"time": time_note, "units": units_json(outputs, meta.get("action_units"))})]


def record_topics(meta: Mapping[str, Any], method: str, columns: Sequence[str],
                  time_note: str) -> list[tuple[Topic, dict[str, str]]]:
    """The topics of one method's records (``columns``: its records table's columns) with their channel
    metadata: its attributions or counterfactuals; its trust when it is a surrogate (or has gap columns) and
    has the trust columns; its staleness when the records are live ones."""
    features, outputs = list(meta["feature_names"]), list(meta["action_names"])
    have = set(columns)
    info = meta["methods"][method]
    kind = info["kind"]
    tags = info.get("tags") if isinstance(info.get("tags"), dict) else {}
    base = {"method": method, "kind": kind, "time": time_note, "publish_time": PUBLISH_NOTE}
    f_units = units_json(features, meta.get("feature_units"))
    a_units = units_json(outputs, meta.get("action_units"))
    if kind == "attribution":
        out = [(attribution_topic(method, features, outputs), {**base, "units": a_units})]
    else:
        units = json.dumps({"cf_state": json.loads(f_units), "cf_action": json.loads(a_units)}, ensure_ascii=False)
        out = [(counterfactual_topic(method, features, outputs), {**base, "units": units})]
    cf_trust = kind == "counterfactual" and have.issuperset(f"cf_gap.{o}" for o in outputs)
    trust = trust_topic(method, outputs, counterfactual=cf_trust)
    if (tags.get("surrogate") or have.issuperset(f"gap.{o}" for o in outputs)) and have.issuperset(trust.columns):
        out.append((trust, {**base, "threshold": str(meta.get("trust_threshold", ""))}))
    if have.issuperset(LIVE_FIELDS):
        out.append((staleness_topic(method), base))
    return out
