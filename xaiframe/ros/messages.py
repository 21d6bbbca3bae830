"""What the ROS bridge publishes, as plain payloads a backend turns into its client library's messages.

The message set (docs/ros.md), made from a live session's records exactly as the MCAP export makes its
messages (:mod:`xaiframe.export.topics`):

- every channel of the MCAP export (``/xaiframe/run``, ``/xaiframe/state``, ``/xaiframe/action``,
  ``/xaiframe/<method>/attributions`` or ``/counterfactuals``, ``/trust``, ``/staleness``) as
  ``std_msgs/String`` whose ``data`` is that channel's JSON message, byte for byte (``/xaiframe/run`` latched);
- ``/xaiframe/<method>/attributions_array``: the attributions as ``std_msgs/Float64MultiArray``, output-major
  (``layout.dim``: ``output`` then ``feature``; NaN where the record has none), for numeric tools (rqt_plot,
  ``rostopic echo -p``); the names are in ``/xaiframe/run``'s ``feature_names`` and ``action_names``;
- ``/diagnostics``: each trust record of a surrogate as a ``diagnostic_msgs/DiagnosticArray`` of one status named
  ``xaiframe/<method>/trust``: OK when trusted, WARN when not (the reason as its message), ERROR when the
  explanation failed; the gaps (% of each action's range) and the step as key-values.

A payload is a :class:`StringPayload`, :class:`ArrayPayload` or :class:`DiagnosticPayload`; the backend
(:mod:`xaiframe.ros.ros1`, :mod:`xaiframe.ros.ros2`) fills its message type from it.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "ARRAY_SUFFIX",
    "DIAGNOSTICS",
    "DIAGNOSTICS_TOPIC",
    "FLOAT64_ARRAY",
    "KINDS",
    "STRING",
    "ArrayPayload",
    "DiagnosticPayload",
    "DiagnosticStatus",
    "StringPayload",
    "array_topic",
    "attribution_array",
    "csv_float",
    "trust_diagnostic",
]

#: the kinds of message a backend publishes: std_msgs/String, std_msgs/Float64MultiArray, diagnostic_msgs/DiagnosticArray
STRING, FLOAT64_ARRAY, DIAGNOSTICS = "string", "float64_array", "diagnostics"
KINDS = (STRING, FLOAT64_ARRAY, DIAGNOSTICS)
#: where ROS tools (rqt_robot_monitor, the diagnostic aggregator) look for diagnostics
DIAGNOSTICS_TOPIC = "/diagnostics"
ARRAY_SUFFIX = "_array"
#: diagnostic_msgs/DiagnosticStatus levels
OK, WARN, ERROR = 0, 1, 2


@dataclass(frozen=True)
class StringPayload:
    """``std_msgs/String``: ``data`` is the JSON text of the MCAP export's message."""

    data: str


@dataclass(frozen=True)
class ArrayPayload:
    """``std_msgs/Float64MultiArray``: ``dims`` as ``(label, size, stride)``, ``data`` row-major."""

    dims: tuple[tuple[str, int, int], ...]
    data: tuple[float, ...]


@dataclass(frozen=True)
class DiagnosticStatus:
    """One ``diagnostic_msgs/DiagnosticStatus``."""

    level: int
    name: str
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class DiagnosticPayload:
    """``diagnostic_msgs/DiagnosticArray``: its statuses, stamped ``stamp_ns`` (the state's wall-clock time)."""

    stamp_ns: int
    statuses: tuple[DiagnosticStatus, ...]


def csv_float(text: Any) -> float:
    """A records CSV field as a float (empty: NaN)."""
    if isinstance(text, str):
        return float(text) if text.strip() else math.nan
    return float(text)


def array_topic(attribution_topic: str) -> str:
    """``/xaiframe/<m>/attributions`` -> ``/xaiframe/<m>/attributions_array``."""
    return attribution_topic + ARRAY_SUFFIX


def attribution_array(record: Mapping[str, str], features: Sequence[str], outputs: Sequence[str]) -> ArrayPayload:
    """The record's attributions (columns ``attr.<output>.<feature>``) as an output x feature array."""
    nf, no = len(features), len(outputs)
    data = tuple(csv_float(record.get(f"attr.{o}.{f}", "")) for o in outputs for f in features)
    return ArrayPayload((("output", no, no * nf), ("feature", nf, nf)), data)


def trust_diagnostic(method: str, record: Mapping[str, str], outputs: Sequence[str]) -> DiagnosticPayload:
    """A surrogate's trust record as one diagnostic status (module docstring)."""
    ok = record.get("ok", "1").strip() not in ("0", "")
    trusted = record.get("trusted", "").strip()
    if not ok:
        level, message = ERROR, f"the explanation failed: {record.get('error', '')}"
    elif trusted == "1":
        level, message = OK, "trusted"
    else:
        level, message = WARN, record.get("trust_reason", "") or "untrusted"
    values = [("episode", record.get("episode", "")), ("step", record.get("step", ""))]
    values += [(f"gap_pct.{o}", record.get(f"gap_pct.{o}", "")) for o in outputs]
    stamp = int(record.get("state_time_ns") or 0)
    return DiagnosticPayload(stamp, (DiagnosticStatus(level, f"xaiframe/{method}/trust", message, "xaiframe",
                                                      tuple(values)),))
