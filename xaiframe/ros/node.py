"""The ROS bridge's logic, independent of the client library: live messages in, states out.

A backend (:mod:`xaiframe.ros.ros1` for rospy, :mod:`xaiframe.ros.ros2` for rclpy; the :class:`RosBackend`
protocol) subscribes to the topics a MAP.yaml reads and hands each message over as raw serialized bytes with
its type's name and definition. :class:`StateAssembler` makes the states from them **with the code that makes
them from a robot log** (:func:`xaiframe.dataset.bag.compile_map`, the same field paths, quaternion helpers,
scale, offset and wrap), by the map's rule, live:

- each message of the ``time_base`` topic makes one state, at the time the bridge receives it;
- any other topic gives that state its latest message received before it, at most ``max_skew_s`` old (per topic:
  the map's ``topics``); none (``no_message``, also while a topic has not been heard yet) or too old
  (``too_old``): the state is skipped and counted under that topic, as a log's states are (``unreadable``:
  a message that does not hold the field; ``skipped_not_finite``: a NaN or infinite value);
- the map's ``action`` (the logged action) is not read: it is aligned on the message *after* the state, which a
  live bridge would have to wait for (explain the recorded bag with ``explain-dataset`` for that trust line).

Message types come from the messages themselves (ROS 1's connection header carries the full definition, so
custom types need nothing installed), else the standard ROS 1 Noetic or ROS 2 Humble types of ``rosbags`` and
the map's ``types``/``msg_paths``. :class:`RosSource` is the library's door: the mapped topics of a running
robot as a stream of :class:`AssembledState`\\ s (a callback, or :meth:`RosSource.states`).
"""
from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from xaiframe.dataset.bag import BagError, BagMap, BagMapError, compile_map, compute_feature
from xaiframe.dataset.bag_fields import MessageError, TopicFields, UnsupportedLayout
from xaiframe.dataset.bag_io import RawBlock, TopicMeta

__all__ = [
    "AssembledState",
    "LiveTopics",
    "MessageCallback",
    "RosBackend",
    "RosError",
    "RosSource",
    "StateAssembler",
]


class RosError(RuntimeError):
    """The bridge cannot run as asked (no client library, no master, a map its topics do not fit): one line."""


#: ``callback(topic, msgtype, definition, data)``: one received message, its type's name and definition text
#: (``""``: unknown, the standard or the map's types are used) and its serialized bytes
MessageCallback = Callable[[str, str, str, bytes], None]


class RosBackend(Protocol):
    """What the bridge needs of a ROS client library (rospy: :class:`~xaiframe.ros.ros1.Ros1Backend`)."""

    #: the serialization of the messages handed over: ``ros1`` or ``cdr``
    encoding: str
    #: where the graph is (the master's URI), for messages
    where: str

    def subscribe(self, topic: str, callback: MessageCallback) -> None:
        """Receive every message of ``topic`` (any type) as raw bytes."""

    def advertise(self, topic: str, kind: str, latch: bool = False) -> None:
        """Offer ``topic`` with the message type of ``kind`` (:data:`xaiframe.ros.messages.KINDS`)."""

    def publish(self, topic: str, payload: Any) -> None:
        """Publish a payload (:mod:`xaiframe.ros.messages`) on an advertised topic; never blocks for long."""

    def alive(self) -> bool:
        """The ROS graph is still there (ROS 1: the master answers)."""

    def shutdown(self, reason: str) -> None:
        """Close every subscription and publisher and leave the graph."""


@dataclass(frozen=True)
class AssembledState:
    """One state made on the time base: ``index`` (the time-base message's number since the start, from 0),
    ``t_ns`` (when it was received, ``time.monotonic_ns()``), ``state`` (features in the environment's order),
    ``assembled_ns`` (``time.monotonic_ns()`` when the state was made)."""

    index: int
    t_ns: int
    state: np.ndarray
    assembled_ns: int


def _full_name(msgtype: str) -> str:
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else msgtype


class LiveTopics:
    """The topics heard so far, shown as a log's reader shows its topics (``topics``, ``defs``, ``deserializer``),
    which is what :func:`~xaiframe.dataset.bag.compile_map` reads."""

    def __init__(self, custom: Mapping[str, str], encoding: str, where: str = "ROS") -> None:
        try:
            from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # optional (the robots extra)
        except ImportError:
            raise RosError("the ROS bridge reads messages with rosbags: pip install rosbags (xaiframe's robots "
                           "extra)") from None

        if encoding not in ("ros1", "cdr"):
            raise ValueError(f"encoding must be ros1 or cdr, got {encoding!r}")
        self.path, self.encoding = where, encoding
        self._parse = get_types_from_msg
        self._store_of = get_typestore
        self._empty = Stores.EMPTY
        base = get_typestore(Stores.ROS1_NOETIC if encoding == "ros1" else Stores.ROS2_HUMBLE)
        self.defs: dict[str, Any] = dict(base.fielddefs)
        for name, text in custom.items():
            try:
                self.defs.update(get_types_from_msg(text, name))
            except Exception as exc:  # noqa: BLE001 - rosbags' parser errors
                raise BagMapError(f"custom type {name}: cannot be parsed: {' '.join(str(exc).split())[:200]}") \
                    from None
        self.topics: dict[str, TopicMeta] = {}
        self._store: Any = None

    def learn(self, topic: str, msgtype: str, definition: str) -> bool:
        """Note a topic's type (and its definition, which wins over the standard one); True when it is new."""
        name = _full_name(msgtype)
        known = self.topics.get(topic)
        if known is not None and known.msgtype == name:
            return False
        if definition.strip():
            try:
                self.defs.update(self._parse(definition, name))
            except Exception as exc:  # noqa: BLE001 - rosbags' parser errors
                raise BagError(f"{self.path}: topic {topic}: its type {msgtype} cannot be parsed: "
                               f"{' '.join(str(exc).split())[:200]}") from None
        self.topics[topic] = TopicMeta(topic, name, 0, self.encoding)
        self._store = None
        return True

    def deserializer(self, msgtype: str) -> Callable[[bytes], Any]:
        """A full deserialisation of ``msgtype`` (the fallback of the byte reader)."""
        if self._store is None:
            self._store = self._store_of(self._empty)
            self._store.register(self.defs)
        store = self._store
        if self.encoding == "ros1":
            return lambda raw: store.deserialize_ros1(raw, msgtype)
        return lambda raw: store.deserialize_cdr(raw, msgtype)


@dataclass
class _Latest:
    """A topic's newest message, and its leaves once read (a message used by several states is read once)."""

    data: bytes
    t_ns: int
    leaves: np.ndarray | None = None
    ok: bool = True


class StateAssembler:
    """The map's rule over live messages (module docstring); thread-safe (``add`` from any callback thread).

    ``feature_names``: the environment's, in its order (the map must name exactly those). ``encoding``: the
    backend's. ``clock``: ``time.monotonic_ns`` (a message's time is when :meth:`add` takes it, under the lock,
    so the times of all topics are in one order). :attr:`stats` has the keys of a log's skip counts
    (:func:`xaiframe.dataset.bag.skip_summary` prints it).
    """

    def __init__(self, bag_map: BagMap, feature_names: Sequence[str], encoding: str = "ros1", *,
                 where: str = "ROS", clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.map = dataclasses.replace(bag_map, action=None)  # the logged action needs a later message
        self.ignored_action = bag_map.action.topic if bag_map.action is not None else None
        self.names = tuple(feature_names)
        self.map.check_names(self.names)
        self.topic_names = self.map.topics()
        self.live = LiveTopics(self.map.types, encoding, where)
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[str, _Latest] = {}
        self._compiled: tuple[list[Any], list[tuple[Any, int, list[int]]]] | None = None
        used = list(dict.fromkeys(f.topic for f in self.map.features))
        self.stats: dict[str, Any] = {
            "time_base_messages": 0, "states": 0, "skipped": 0,
            "skipped_by_topic": {t: {"no_message": 0, "too_old": 0, "unreadable": 0} for t in self.topic_names
                                 if t in used},
            "skipped_not_finite": {}, "messages": {t: 0 for t in self.topic_names}}

    @property
    def topics(self) -> list[str]:
        """The topics to subscribe to: the time base first."""
        return list(self.topic_names)

    def add(self, topic: str, msgtype: str, definition: str, data: bytes,
            t_ns: int | None = None) -> AssembledState | None:
        """Take one message (``t_ns``: its time, default now); the state it makes when it is a time-base one.

        :class:`~xaiframe.dataset.BagMapError` when the map does not fit the topic's type (a field it has not):
        the bridge cannot go on."""
        with self._lock:
            if topic not in self.stats["messages"]:
                return None
            t = self._clock() if t_ns is None else int(t_ns)
            self.stats["messages"][topic] += 1
            if self.live.learn(topic, msgtype, definition):
                self._compiled = None
                for e in self._latest.values():
                    e.leaves = None
            entry = _Latest(bytes(data), t)
            self._latest[topic] = entry
            if topic != self.map.time_base:
                return None
            index = self.stats["time_base_messages"]
            self.stats["time_base_messages"] += 1
            x = self._assemble(t)
            if x is None:
                self.stats["skipped"] += 1
                return None
            self.stats["states"] += 1
            return AssembledState(index, t, x, self._clock())

    def _compile(self) -> tuple[list[Any], list[tuple[Any, int, list[int]]]]:
        if self._compiled is None:
            try:
                topics, feats, _ = compile_map(self.live, self.map, self.names, None)
            except BagError as exc:  # a topic not heard yet cannot happen here: every one was checked
                raise BagMapError(str(exc)) from None
            self._compiled = (topics, feats)
        return self._compiled

    def _assemble(self, t: int) -> np.ndarray | None:
        counts = self.stats["skipped_by_topic"]
        failed = False
        for name in counts:
            if name == self.map.time_base:
                continue
            e = self._latest.get(name)
            if e is None:
                counts[name]["no_message"] += 1  # under every topic that fails the state, as a log's
                failed = True
            elif t - e.t_ns > self.map.skew_ns(name):
                counts[name]["too_old"] += 1
                failed = True
        if failed:
            return None
        topics, feats = self._compile()
        leaves: dict[int, np.ndarray] = {}
        for k, top in enumerate(topics):
            if not top.leaves:
                continue
            e = self._latest[top.name]
            if e.leaves is None:
                e.leaves, e.ok = self._read(top, e)
            if not e.ok:
                counts[top.name]["unreadable"] += 1
                failed = True
            leaves[k] = e.leaves
        if failed:
            return None
        x = np.empty(len(feats))
        for c, (spec, k, cols) in enumerate(feats):
            with np.errstate(all="ignore"):
                x[c] = compute_feature(spec, leaves[k][:, cols])[0]
            if not np.isfinite(x[c]):
                nf = self.stats["skipped_not_finite"]
                nf[spec.name] = nf.get(spec.name, 0) + 1
                return None
        return x

    def _read(self, top: Any, e: _Latest) -> tuple[np.ndarray, bool]:
        """One message's leaves: the byte walker on its own (a log's reader gathers many messages after one walk;
        one message is one walk, the same bytes read the same way), else the topic's own reader (its fallback to
        full deserialisation included)."""
        if isinstance(top.extractor, TopicFields):
            try:
                return np.asarray([top.extractor.walk(e.data, 0, len(e.data)).values]), True
            except UnsupportedLayout:
                pass
            except MessageError:
                return np.full((1, len(top.leaves)), np.nan), False
        one = np.zeros(1, dtype=np.int64)
        block = RawBlock(one.astype(np.int32), np.array([e.t_ns], dtype=np.int64),
                         np.frombuffer(e.data, dtype=np.uint8), one, np.array([len(e.data)], dtype=np.int64))
        vals, ok = top.extract(self.live, block, one)
        return vals, bool(ok[0])

    def report(self) -> dict[str, Any]:
        """A copy of :attr:`stats`."""
        with self._lock:
            return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.stats.items()}


class RosSource:
    """The mapped topics of a running robot as states: subscribe, assemble on the time base, hand each on.

    ``backend``: a :class:`RosBackend` (e.g. ``Ros1Backend()``). Each state goes to ``on_state`` (called in the
    backend's receiving thread: keep it quick) or, without one, to a queue read by :meth:`states` (at most
    ``max_queued`` waiting; more drop the oldest, counted in ``dropped``). A map that does not fit a topic's
    type ends the source: :attr:`error` says why (and :meth:`states` raises it as :class:`RosError`).
    """

    def __init__(self, bag_map: BagMap | str, feature_names: Sequence[str], backend: RosBackend, *,
                 on_state: Callable[[AssembledState], Any] | None = None, max_queued: int = 1024) -> None:
        m = bag_map if isinstance(bag_map, BagMap) else BagMap.load(bag_map)
        self.backend = backend
        self.assembler = StateAssembler(m, feature_names, backend.encoding, where=backend.where)
        self._on_state = on_state
        self._queue: queue.Queue[AssembledState] = queue.Queue(max_queued)
        self.dropped = 0
        self.error = ""
        self._started = False

    def start(self) -> RosSource:
        """Subscribe to every topic of the map (once)."""
        if not self._started:
            self._started = True
            for topic in self.assembler.topics:
                self.backend.subscribe(topic, self._receive)
        return self

    def _receive(self, topic: str, msgtype: str, definition: str, data: bytes) -> None:
        if self.error:
            return
        try:
            s = self.assembler.add(topic, msgtype, definition, data)
        except (BagMapError, BagError) as exc:
            self.error = str(exc)
            return
        if s is None:
            return
        if self._on_state is not None:
            try:
                self._on_state(s)
            except Exception as exc:  # noqa: BLE001 - the receiving thread has nobody to tell: kept, then said
                self.error = f"handling state {s.index} failed: {type(exc).__name__}: {exc}"
            return
        while True:
            try:
                self._queue.put_nowait(s)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def states(self, timeout: float | None = None) -> Iterator[AssembledState]:
        """The states as they come (without ``on_state``); ends after ``timeout`` s without one or when the
        backend is gone."""
        if self._on_state is not None:
            raise RosError("this RosSource hands its states to on_state; states() reads them without one")
        last = time.monotonic()
        while True:
            if self.error:
                raise RosError(self.error)
            try:
                s = self._queue.get(timeout=0.25)
            except queue.Empty:
                if not self.backend.alive() or (timeout is not None and time.monotonic() - last >= timeout):
                    return
                continue
            last = time.monotonic()
            yield s

    def report(self) -> dict[str, Any]:
        """States made and skipped, by topic and reason, and the messages received per topic."""
        out = self.assembler.report()
        out["dropped_from_queue"] = self.dropped
        if self.assembler.ignored_action:
            out["ignored_action_topic"] = self.assembler.ignored_action
        return out
