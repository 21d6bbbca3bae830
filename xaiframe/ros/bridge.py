"""The bridge: a running robot's topics -> states -> a :class:`~xaiframe.live.LiveSession` -> explanations on ROS.

:class:`RosBridge` ties a :class:`~xaiframe.ros.node.RosSource` (states made on the map's time base) to a live
session whose records stream to a run folder, as ``xaiframe live`` writes it, and whose :class:`RosSink`
publishes them. Each state is submitted from the backend's receiving thread the moment it is made (stamped with
the time its time-base message arrived; its step is that message's number since the start, so a skipped state
leaves a gap in the steps). The explainers run in the session's worker processes, so a slow one never holds up
the subscribers; a busy one takes the newest state (latest wins, the skipped ones counted).

:meth:`RosBridge.run` waits until it is interrupted, ``duration_s`` or ``max_states`` is reached, the source
fails (a map that does not fit a topic's type) or the ROS master stops answering (two polls in a row);
:meth:`RosBridge.close` then stops taking states, closes the session (every finished record written, run.json
``finished``, summary.json) and leaves the graph.
"""
from __future__ import annotations

import gc
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.explainer import Explainer
from xaiframe.dataset.bag import BagMap
from xaiframe.export.topics import PREFIX
from xaiframe.live import LiveSession
from xaiframe.live.loop import SWITCH_INTERVAL_S
from xaiframe.ros.node import AssembledState, RosBackend, RosSource
from xaiframe.ros.sink import BridgeTimings, RosSink

__all__ = ["ENDED_BY", "RosBridge"]

#: why :meth:`RosBridge.run` returned
ENDED_BY = ("interrupted", "duration", "states", "master gone", "error")


class RosBridge:
    """Explain a running robot's states live and publish the explanations on ROS (module docstring).

    ``backend``: a :class:`~xaiframe.ros.node.RosBackend` (e.g. ``Ros1Backend()``); ``bag_map``: the MAP.yaml
    (its path or a :class:`~xaiframe.dataset.BagMap`) naming exactly the black box's features; ``explainers``,
    ``out_dir`` and ``session_options`` as :class:`~xaiframe.live.LiveSession`'s (``period_s``: the time base's
    period, the explanations' deadline; default the domain's control period). ``prefix``, ``arrays``,
    ``diagnostics``: the :class:`~xaiframe.ros.sink.RosSink`'s. The explainers are fitted here (unless fitted).
    """

    def __init__(self, backend: RosBackend, bag_map: BagMap | str | Path, black_box: BlackBox, domain: Any,
                 explainers: Mapping[str, Explainer], out_dir: str | Path | None = None, *, prefix: str = PREFIX,
                 arrays: bool = True, diagnostics: bool = True, log: Any = None,
                 **session_options: Any) -> None:
        self.backend = backend
        self.timings = BridgeTimings()
        self.source = RosSource(bag_map, black_box.feature_names, backend, on_state=self._submit)
        self.sink = RosSink(backend, prefix, arrays=arrays, diagnostics=diagnostics, timings=self.timings, log=log)
        self._lock = threading.Lock()
        self._taking = False
        self.submitted = 0
        self.refused: dict[str, int] = {}
        self.ended_by = ""
        self._old_switch: float | None = None
        self.session = LiveSession(black_box, domain, explainers, out_dir, sinks=[self.sink], log=log,
                                   **session_options)

    @property
    def topics(self) -> list[str]:
        """The topics subscribed to (the time base first)."""
        return self.source.assembler.topics

    def start(self) -> RosBridge:
        """Subscribe to the map's topics: states are explained from now on.

        As ``xaiframe live``'s loop, until :meth:`close`: what was built so far (the fitted explainers) is frozen
        out of the garbage collector's reach, and the thread switch interval is 0.5 ms (the session's collector
        thread, woken by a record, waits at most that for the receiving threads to let it run; at the default
        5 ms that wait was most of the bridge's overhead)."""
        if self._old_switch is None:
            gc.collect()
            gc.freeze()
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(min(self._old_switch, SWITCH_INTERVAL_S))
        self._taking = True
        self.source.start()
        return self

    def _submit(self, s: AssembledState) -> None:
        with self._lock:  # the backend may call from several receiving threads; submit is called from one at a time
            if not self._taking:
                return
            self.timings.made(s.index, s.assembled_ns)
            try:
                self.session.submit(s.state, t=s.t_ns / 1e9, step=s.index)
                self.submitted += 1
            except (TypeError, ValueError) as exc:  # not expected: the assembler makes finite states in order
                key = type(exc).__name__
                self.refused[key] = self.refused.get(key, 0) + 1

    def run(self, duration_s: float | None = None, max_states: int | None = None, poll_s: float = 0.5) -> str:
        """Wait until the bridge should end; returns why (one of :data:`ENDED_BY`). Ctrl-C: ``interrupted``."""
        start = time.monotonic()
        misses = 0
        try:
            while True:
                time.sleep(poll_s)
                if self.source.error:
                    self.ended_by = "error"
                    break
                if max_states is not None and self.submitted >= max_states:
                    self.ended_by = "states"
                    break
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    self.ended_by = "duration"
                    break
                misses = 0 if self.backend.alive() else misses + 1
                if misses >= 2:
                    self.ended_by = "master gone"
                    break
        except KeyboardInterrupt:
            self.ended_by = "interrupted"
        return self.ended_by

    def report(self) -> dict[str, Any]:
        """What run.json's ``live.ros`` says: where, the topics, states made and skipped, the bridge's overhead."""
        out: dict[str, Any] = {"where": self.backend.where, "subscribed": self.topics, "published": self.sink.topics,
                               "submitted": self.submitted, "ended_by": self.ended_by, "states": self.source.report(),
                               "overhead": self.timings.summary()}
        if self.refused:
            out["refused"] = dict(self.refused)
        if self.source.error:
            out["error"] = self.source.error
        return out

    def close(self, timeout: float = 10.0) -> dict[str, Any] | None:
        """Stop taking states, close the session (records, run.json, summary.json), leave the graph; the summary."""
        with self._lock:
            self._taking = False
        try:
            return self.session.close(timeout, live_info={"ros": self.report()})
        finally:
            self.backend.shutdown(f"xaiframe ros ended ({self.ended_by or 'closed'})")
            if self._old_switch is not None:
                sys.setswitchinterval(self._old_switch)
                gc.unfreeze()
                self._old_switch = None

    def __enter__(self) -> RosBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

