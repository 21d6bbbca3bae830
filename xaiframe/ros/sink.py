"""The live session's records on ROS topics: a :class:`~xaiframe.live.sinks.LiveSink` publishing through a backend.

:class:`RosSink` makes the message set of :mod:`xaiframe.ros.messages` from each record as written to
``records/<method>.csv`` (the same JSON bytes the MCAP export and the Foxglove sink send), and
:class:`BridgeTimings` measures the bridge's own share of the way: from a state made on the time base to its
explanation published, less the explainer's own latency (the record's ``latency_s``).
"""
from __future__ import annotations

import json
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from xaiframe.core.validation import error_text
from xaiframe.export.topics import (
    step_row,
    PREFIX,
    STATE_TIME_NOTE,
    Topic,
    json_safe,
    record_topics,
    run_topic,
    trajectory_topics,
)
from xaiframe.ros.messages import (
    DIAGNOSTICS,
    DIAGNOSTICS_TOPIC,
    FLOAT64_ARRAY,
    STRING,
    StringPayload,
    array_topic,
    attribution_array,
    trust_diagnostic,
)
from xaiframe.ros.node import RosBackend, RosError
from xaiframe.run.records import RecordWriter

__all__ = ["BridgeTimings", "RosSink", "check_prefix"]


def check_prefix(prefix: Any) -> str:
    """A ROS graph name for the topics' prefix (``/xaiframe``, ``/robot1/xaiframe``), else ``ValueError``."""
    ok = isinstance(prefix, str) and prefix.startswith("/") and len(prefix) > 1 and not prefix.endswith("/") and all(
        part and (part[0].isalpha()) and all(c.isalnum() or c == "_" for c in part) for part in prefix[1:].split("/"))
    if not ok:
        raise ValueError(f"the topic prefix must be a ROS name like /xaiframe or /robot1/xaiframe (letters, digits, "
                         f"_; each part starting with a letter), got {prefix!r}")
    return prefix


class BridgeTimings:
    """State made -> explanation published, less the explainer's latency, per record (the last ``keep``)."""

    def __init__(self, keep: int = 100_000) -> None:
        self._lock = threading.Lock()
        self._made: OrderedDict[int, int] = OrderedDict()
        self._keep = keep
        self.overhead_ns: deque[int] = deque(maxlen=keep)
        self.end_to_end_ns: deque[int] = deque(maxlen=keep)

    def made(self, step: int, made_ns: int) -> None:
        """State ``step`` was made at ``made_ns`` (``time.monotonic_ns()``)."""
        with self._lock:
            self._made[step] = made_ns
            if len(self._made) > self._keep:
                self._made.popitem(last=False)

    def made_at(self, step: int) -> int | None:
        """When state ``step`` was made (``None``: not among the last ``keep``)."""
        with self._lock:
            return self._made.get(step)

    def published(self, step: int, published_ns: int, latency_s: float) -> None:
        """Its explanation was published at ``published_ns``; the explainer took ``latency_s``."""
        with self._lock:
            t0 = self._made.get(step)
            if t0 is None or not np.isfinite(latency_s):
                return
            total = published_ns - t0
            self.end_to_end_ns.append(total)
            self.overhead_ns.append(total - round(latency_s * 1e9))

    def summary(self) -> dict[str, Any]:
        """``n`` and the p50/p95/max of the overhead and of the whole way, in ms."""
        with self._lock:
            o = np.fromiter(self.overhead_ns, dtype=np.float64) / 1e6
            e = np.fromiter(self.end_to_end_ns, dtype=np.float64) / 1e6
        if not len(o):
            return {"n": 0}
        return {"n": len(o), "overhead_p50_ms": float(np.percentile(o, 50)),
                "overhead_p95_ms": float(np.percentile(o, 95)), "overhead_max_ms": float(o.max()),
                "end_to_end_p50_ms": float(np.percentile(e, 50)), "end_to_end_p95_ms": float(np.percentile(e, 95))}


class RosSink:
    """A live session's sink publishing its channels on ROS topics through ``backend`` (a :class:`RosBackend`).

    ``prefix`` replaces ``/xaiframe`` in every topic name; ``arrays`` adds
    ``<prefix>/<method>/attributions_array``; ``diagnostics`` publishes surrogates' trust on ``/diagnostics``
    (left out with a warning when the backend lacks ``diagnostic_msgs``). ``timings``: a :class:`BridgeTimings`
    told when each record is published. ``log``: where warnings go (default stderr).
    """

    def __init__(self, backend: RosBackend, prefix: str = PREFIX, *, arrays: bool = True, diagnostics: bool = True,
                 timings: BridgeTimings | None = None, log: Callable[[str], Any] | None = None) -> None:
        self.backend, self.prefix = backend, check_prefix(prefix)
        self.arrays, self.diagnostics = bool(arrays), bool(diagnostics)
        self.timings = timings
        self._say = log or (lambda msg: print(msg, file=sys.stderr))
        self._methods: dict[str, list[tuple[Topic, str]]] = {}
        self._array: dict[str, str] = {}
        self._trust: set[str] = set()
        self._traj: list[tuple[Topic, str]] = []
        self._step_cols: tuple[list[str], list[str]] = ([], [])
        self._names: tuple[list[str], list[str]] = ([], [])
        self.published: dict[str, int] = {}
        self._opened = self._closed = False

    def name(self, topic: str) -> str:
        """The ROS topic of an MCAP channel (``/xaiframe/...`` with the prefix)."""
        return self.prefix + topic[len(PREFIX):] if topic.startswith(PREFIX) else topic

    @property
    def topics(self) -> list[str]:
        """The topics this sink publishes (after :meth:`open`)."""
        out = [self.name(run_topic().name)] + [n for _, n in self._traj]
        for method, topics in self._methods.items():
            out += [n for _, n in topics]
            if method in self._array:
                out.append(self._array[method])
        if self._trust:
            out.append(DIAGNOSTICS_TOPIC)
        return out

    def _advertise(self, name: str, kind: str, latch: bool = False) -> str:
        self.backend.advertise(name, kind, latch)
        self.published.setdefault(name, 0)
        return name

    def _publish(self, name: str, payload: Any) -> None:
        self.backend.publish(name, payload)
        self.published[name] += 1

    # ------------------------------------------------------------------ the sink protocol (xaiframe.live.sinks)
    def open(self, meta: Mapping[str, Any]) -> None:
        """Advertise the run's topics (``meta``: its run.json) and publish ``/xaiframe/run`` (latched); once."""
        if self._opened:
            raise RosError("this RosSink serves one session already: give each session its own")
        self._opened = True
        features, outputs = list(meta["feature_names"]), list(meta["action_names"])
        self._names = (features, outputs)
        self._step_cols = (features, [f"action.{o}" for o in outputs])
        run = self._advertise(self.name(run_topic().name), STRING, latch=True)
        self._traj = [(t, self._advertise(self.name(t.name), STRING)) for t, _ in trajectory_topics(meta, STATE_TIME_NOTE)]
        want_diag = False
        for method, info in meta.get("methods", {}).items():
            if not isinstance(info, dict) or info.get("fit_error") or info.get("kind") not in ("attribution",
                                                                                              "counterfactual"):
                continue
            tags = info.get("tags") if isinstance(info.get("tags"), dict) else {}
            columns = RecordWriter(None, method, info["kind"], features, outputs,
                                   surrogate=bool(tags.get("surrogate")), live=True).columns
            topics = record_topics(meta, method, columns, STATE_TIME_NOTE)
            self._methods[method] = [(t, self._advertise(self.name(t.name), STRING)) for t, _ in topics]
            if self.arrays and info["kind"] == "attribution":
                self._array[method] = self._advertise(array_topic(self.name(topics[0][0].name)), FLOAT64_ARRAY)
            if self.diagnostics and any(t.name.endswith("/trust") for t, _ in topics):
                self._trust.add(method)
                want_diag = True
        if want_diag:
            try:
                self._advertise(DIAGNOSTICS_TOPIC, DIAGNOSTICS)
            except RosError as exc:
                self._say(f"warning: ROS: trust is not published on {DIAGNOSTICS_TOPIC}: {exc}")
                self._trust.clear()
        data = json.dumps(json_safe(dict(meta)), separators=(",", ":"), allow_nan=False, ensure_ascii=False)
        self._publish(run, StringPayload(data))

    def steps(self, steps: Sequence[Any]) -> None:
        """Publish each step's state and action (``/xaiframe/state``, ``/xaiframe/action``)."""
        if self._closed or not self._traj:
            return
        (st, st_name), (at, at_name) = self._traj
        features, outputs = self._step_cols
        for s in steps:
            row = step_row(s, features, outputs)
            self._publish(st_name, StringPayload(st.message(row).decode("ascii")))
            self._publish(at_name, StringPayload(at.message(row).decode("ascii")))

    def write(self, result: Any, record: Mapping[str, str]) -> None:
        """Publish one record on its method's topics (the explanation first, then its array, trust, staleness)."""
        method = getattr(result, "method", "")
        topics = self._methods.get(method)
        if self._closed or not topics:
            return
        (first, first_name), rest = topics[0], topics[1:]
        self._publish(first_name, StringPayload(first.message(record).decode("ascii")))
        if method in self._array:
            features, outputs = self._names
            self._publish(self._array[method], attribution_array(record, features, outputs))
        if self.timings is not None:
            self.timings.published(int(record["step"]), time.monotonic_ns(), _latency(record))
        for topic, name in rest:
            self._publish(name, StringPayload(topic.message(record).decode("ascii")))
        if method in self._trust:
            try:
                self._publish(DIAGNOSTICS_TOPIC, trust_diagnostic(method, record, self._names[1]))
            except (TypeError, ValueError) as exc:  # a record without the trust columns: said once
                self._trust.discard(method)
                self._say(f"warning: ROS: {method}'s trust is left out of {DIAGNOSTICS_TOPIC}: {error_text(exc)}")

    def close(self) -> None:
        """Nothing more is published (the backend's shutdown closes the publishers)."""
        self._closed = True


def _latency(record: Mapping[str, str]) -> float:
    try:
        return float(record.get("latency_s") or "nan")
    except ValueError:
        return float("nan")
