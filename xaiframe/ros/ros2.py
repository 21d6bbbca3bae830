"""The ROS 2 backend of the bridge (rclpy): a thin second class over the same node logic. UNTESTED.

No ROS 2 distribution installs on the machines this project is built and tested on, so this class has never
run; it is kept to the rclpy calls the bridge needs (raw subscriptions, std_msgs/diagnostic_msgs publishers,
one executor thread) so that trying it is cheap. Importing this module works without rclpy; making a
:class:`Ros2Backend` without it raises :class:`~xaiframe.ros.node.RosError` saying so.

Messages arrive as CDR bytes (``raw=True``); their types come from the graph (a topic is subscribed to once it
is advertised), their definitions from ``rosbags``' ROS 2 Humble types and the map's ``types``/``msg_paths``.
"""
from __future__ import annotations

import threading
import time
from typing import Any

from xaiframe.ros.messages import DIAGNOSTICS, FLOAT64_ARRAY, STRING, ArrayPayload, DiagnosticPayload, StringPayload
from xaiframe.ros.node import MessageCallback, RosError

__all__ = ["Ros2Backend"]

_INSTALL = ("the ROS 2 backend needs rclpy (a sourced ROS 2 install, e.g. `source /opt/ros/humble/setup.bash`); "
            "it is untested (no ROS 2 distribution installs on xaiframe's test machines): the ROS 1 backend is the "
            "tested one")


class Ros2Backend:
    """The bridge's ROS 2 side (:class:`~xaiframe.ros.node.RosBackend`), untested (module docstring)."""

    encoding = "cdr"

    def __init__(self, node_name: str = "xaiframe", *, queue_size: int = 100, discovery_s: float = 0.5) -> None:
        try:
            import rclpy  # a ROS 2 install's client library (not a dependency of the package)
            from rclpy.executors import MultiThreadedExecutor  # with rclpy
            from rosidl_runtime_py.utilities import get_message  # with rclpy
        except ImportError as exc:
            raise RosError(f"{_INSTALL} (import: {exc})") from None
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String  # with rclpy

        self._rclpy, self._get_message = rclpy, get_message
        self._String, self._Array, self._Dim = String, Float64MultiArray, MultiArrayDimension
        self.queue_size, self._discovery_s = queue_size, discovery_s
        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self._node = rclpy.create_node(node_name, context=self._context)
        self.where = f"ROS 2 (ROS_DOMAIN_ID {self._context.get_domain_id()})"
        self._executor = MultiThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._pending: dict[str, MessageCallback] = {}
        self._subs: dict[str, Any] = {}
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._down = False
        self._spin = threading.Thread(target=self._executor.spin, name="xaiframe-ros2-spin", daemon=True)
        self._spin.start()
        self._finder = threading.Thread(target=self._discover, name="xaiframe-ros2-discovery", daemon=True)
        self._finder.start()

    def _discover(self) -> None:
        """Subscribe to each wanted topic once the graph says its type."""
        while not self._down:
            with self._lock:
                wanted = dict(self._pending)
            if wanted:
                types = dict(self._node.get_topic_names_and_types())
                for topic, cb in wanted.items():
                    if types.get(topic):
                        self._subscribe_now(topic, types[topic][0], cb)
            time.sleep(self._discovery_s)

    def _subscribe_now(self, topic: str, msgtype: str, callback: MessageCallback) -> None:
        cls = self._get_message(msgtype)

        def on_message(data: bytes) -> None:
            callback(topic, msgtype, "", data)

        with self._lock:
            self._pending.pop(topic, None)
            self._subs[topic] = self._node.create_subscription(cls, topic, on_message, self.queue_size, raw=True)

    # ------------------------------------------------------------------ the RosBackend protocol
    def subscribe(self, topic: str, callback: MessageCallback) -> None:
        with self._lock:
            self._pending[topic] = callback

    def advertise(self, topic: str, kind: str, latch: bool = False) -> None:
        from rclpy.qos import DurabilityPolicy, QoSProfile  # with rclpy

        if topic in self._pubs:
            return
        if kind == STRING:
            cls = self._String
        elif kind == FLOAT64_ARRAY:
            cls = self._Array
        elif kind == DIAGNOSTICS:
            try:
                from diagnostic_msgs.msg import DiagnosticArray  # optional
            except ImportError:
                raise RosError("diagnostic_msgs is not installed") from None
            cls = DiagnosticArray
        else:
            raise ValueError(f"unknown message kind {kind!r}")
        qos = QoSProfile(depth=self.queue_size)
        if latch:
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
        self._pubs[topic] = self._node.create_publisher(cls, topic, qos)

    def publish(self, topic: str, payload: Any) -> None:
        self._pubs[topic].publish(self._message(payload))

    def _message(self, payload: Any) -> Any:
        if isinstance(payload, StringPayload):
            return self._String(data=payload.data)
        if isinstance(payload, ArrayPayload):
            msg = self._Array()
            msg.layout.dim = [self._Dim(label=lab, size=n, stride=s) for lab, n, s in payload.dims]
            msg.data = [float(v) for v in payload.data]
            return msg
        if isinstance(payload, DiagnosticPayload):
            from builtin_interfaces.msg import Time  # with rclpy
            from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # checked by advertise

            msg = DiagnosticArray()
            msg.header.stamp = Time(sec=payload.stamp_ns // 1_000_000_000, nanosec=payload.stamp_ns % 1_000_000_000)
            msg.status = [DiagnosticStatus(level=bytes([s.level]), name=s.name, message=s.message,
                                           hardware_id=s.hardware_id,
                                           values=[KeyValue(key=k, value=v) for k, v in s.values])
                          for s in payload.statuses]
            return msg
        raise TypeError(f"not a payload of xaiframe.ros.messages: {type(payload).__name__}")

    def alive(self) -> bool:
        return not self._down and self._rclpy.ok(context=self._context)

    def shutdown(self, reason: str = "xaiframe ros ended") -> None:
        if self._down:
            return
        self._down = True
        self._executor.shutdown()
        self._node.destroy_node()
        self._rclpy.shutdown(context=self._context)
