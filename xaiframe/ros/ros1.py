"""The ROS 1 backend of the bridge: rospy (Debian's ``python3-rospy``), subscribers, publishers, the master's health.

rospy is not a pip package: it comes with a ROS 1 install (Debian/Ubuntu: ``apt-get install ros-core python3-rospy``,
pure Python for the system's Python 3). When ``import rospy`` fails, :func:`import_rospy` appends the folders of
``XAIFRAME_ROSPY_PATH`` (``os.pathsep``-separated) and Debian's ``/usr/lib/python3/dist-packages`` to the **end**
of ``sys.path`` and tries again, so the project's own environment keeps winning for numpy and the rest, and says
what to install when it still fails.

Every mapped topic is subscribed to as ``rospy.AnyMsg``: the bytes arrive as serialized, and the connection
header carries the type's name and full definition, so the bridge reads custom message types with nothing of
them installed. Publishers are ``std_msgs`` (String, Float64MultiArray) and ``diagnostic_msgs`` (DiagnosticArray,
``python3-diagnostic-msgs``; without it the trust diagnostics are left out) with a queue, so publishing never
waits for a subscriber. :meth:`Ros1Backend.alive` asks the master for its pid (1 s timeout): a master that went
away (roscore killed) ends the bridge (:mod:`xaiframe.ros.bridge`).
"""
from __future__ import annotations

import importlib
import os
import sys
import threading
import xmlrpc.client
from typing import Any

from xaiframe.ros.messages import DIAGNOSTICS, FLOAT64_ARRAY, STRING, ArrayPayload, DiagnosticPayload, StringPayload
from xaiframe.ros.node import MessageCallback, RosError

__all__ = [
    "DEBIAN_DIST_PACKAGES",
    "DEFAULT_MASTER_URI",
    "ROSPY_PATH_ENV",
    "Ros1Backend",
    "import_rospy",
    "master_pid",
]

DEBIAN_DIST_PACKAGES = "/usr/lib/python3/dist-packages"
ROSPY_PATH_ENV = "XAIFRAME_ROSPY_PATH"
DEFAULT_MASTER_URI = "http://localhost:11311"
_INSTALL = ("the ROS 1 bridge needs rospy (not a pip package): on Debian/Ubuntu `apt-get install ros-core python3-rospy "
            "python3-std-msgs`; elsewhere a ROS 1 Noetic install, its Python folder named by XAIFRAME_ROSPY_PATH")


def import_rospy() -> Any:
    """``rospy``, from ``sys.path`` or else from the folders appended at its end (module docstring); :class:`RosError`
    naming what to install when it is nowhere."""
    try:
        import rospy  # the system's ROS 1 client library (not a dependency of the package)

        return rospy
    except ImportError:
        pass
    extra = [p for p in os.environ.get(ROSPY_PATH_ENV, "").split(os.pathsep) if p] + [DEBIAN_DIST_PACKAGES]
    for p in extra:
        if os.path.isdir(p) and p not in sys.path:
            sys.path.append(p)  # at the end: the project's environment wins for everything it has
    importlib.invalidate_caches()
    try:
        import rospy  # the system's ROS 1 client library, now from the appended folders

        return rospy
    except ImportError as exc:
        raise RosError(f"{_INSTALL} (import rospy: {exc}; looked in sys.path and {', '.join(extra)})") from None


class _TimeoutTransport(xmlrpc.client.Transport):
    def __init__(self, timeout: float) -> None:
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host: Any) -> Any:
        conn = super().make_connection(host)
        conn.timeout = self._timeout
        return conn


def master_pid(uri: str, timeout: float = 1.0, caller: str = "/xaiframe") -> int | None:
    """The ROS master's process id at ``uri``, or ``None`` when it does not answer within ``timeout`` s."""
    try:
        proxy = xmlrpc.client.ServerProxy(uri, transport=_TimeoutTransport(timeout))
        code, _, pid = proxy.getPid(caller)
    except (OSError, xmlrpc.client.Error, ValueError, TypeError):
        return None
    return int(pid) if code == 1 else None


class Ros1Backend:
    """The bridge's ROS 1 side (:class:`~xaiframe.ros.node.RosBackend`): one rospy node in this process.

    ``master_uri``: default ``ROS_MASTER_URI`` (else ``http://localhost:11311``); :class:`RosError` when no master
    answers there within ``timeout_s``. ``node_name``: the node's name (``anonymous``: with a unique suffix).
    ``queue_size``: messages queued per subscriber and per publisher. The node's own address comes from
    ``ROS_IP``/``ROS_HOSTNAME`` as for any ROS 1 node. rospy allows one node per process: a second backend with
    another name is refused.
    """

    encoding = "ros1"

    def __init__(self, master_uri: str | None = None, node_name: str = "xaiframe", *, anonymous: bool = False,
                 queue_size: int = 100, timeout_s: float = 3.0) -> None:
        self.uri = master_uri or os.environ.get("ROS_MASTER_URI") or DEFAULT_MASTER_URI
        if not self.uri.startswith(("http://", "https://")):
            raise RosError(f"the ROS master URI must be like http://HOST:11311, got {self.uri!r}")
        if not (isinstance(queue_size, int) and 1 <= queue_size <= 1_000_000):
            raise RosError(f"queue_size must be an integer from 1 to 1000000, got {queue_size!r}")
        self.where = self.uri
        self.queue_size = queue_size
        self._rospy = rospy = import_rospy()
        if master_pid(self.uri, timeout_s) is None:
            raise RosError(f"no ROS master answers at {self.uri} (start roscore, or give the master's URI: --master-uri "
                           f"or ROS_MASTER_URI)")
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String  # with rospy (python3-std-msgs)

        self._String, self._Array, self._Dim = String, Float64MultiArray, MultiArrayDimension
        if rospy.core.is_initialized():
            raise RosError("this process already runs a rospy node (rospy allows one per process)")
        argv = [sys.argv[0] if sys.argv else "xaiframe", f"__master:={self.uri}"]
        rospy.init_node(node_name, argv=argv, anonymous=anonymous, disable_signals=True)
        self.node_name = rospy.get_name()
        self._subs: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self.publish_errors = 0
        self._down = False

    # ------------------------------------------------------------------ the RosBackend protocol
    def subscribe(self, topic: str, callback: MessageCallback) -> None:
        """Every message of ``topic``, any type, as raw bytes with its type's name and definition."""
        rospy = self._rospy

        def on_message(msg: Any) -> None:
            header = getattr(msg, "_connection_header", None) or {}
            callback(topic, header.get("type", ""), header.get("message_definition", ""), msg._buff)

        self._subs.append(rospy.Subscriber(topic, rospy.AnyMsg, on_message, queue_size=self.queue_size,
                                           buff_size=1 << 20, tcp_nodelay=True))

    def advertise(self, topic: str, kind: str, latch: bool = False) -> None:
        """A publisher of ``kind``'s message type (:class:`RosError` for ``diagnostics`` without diagnostic_msgs)."""
        if topic in self._pubs:
            return
        if kind == STRING:
            cls = self._String
        elif kind == FLOAT64_ARRAY:
            cls = self._Array
        elif kind == DIAGNOSTICS:
            try:
                from diagnostic_msgs.msg import DiagnosticArray  # optional (python3-diagnostic-msgs)
            except ImportError:
                raise RosError("diagnostic_msgs is not installed (apt-get install python3-diagnostic-msgs)") from None
            cls = DiagnosticArray
        else:
            raise ValueError(f"unknown message kind {kind!r}")
        self._pubs[topic] = self._rospy.Publisher(topic, cls, queue_size=self.queue_size, latch=latch)

    def publish(self, topic: str, payload: Any) -> None:
        """Publish a payload (queued: returns at once); after shutdown, counted in ``publish_errors``."""
        pub = self._pubs[topic]
        try:
            pub.publish(self._message(payload))
        except self._rospy.ROSException:
            self.publish_errors += 1

    def _message(self, payload: Any) -> Any:
        if isinstance(payload, StringPayload):
            return self._String(data=payload.data)
        if isinstance(payload, ArrayPayload):
            msg = self._Array()
            msg.layout.dim = [self._Dim(label=lab, size=n, stride=s) for lab, n, s in payload.dims]
            msg.data = list(payload.data)
            return msg
        if isinstance(payload, DiagnosticPayload):
            from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # checked by advertise

            msg = DiagnosticArray()
            msg.header.stamp = self._rospy.Time(payload.stamp_ns // 1_000_000_000, payload.stamp_ns % 1_000_000_000)
            msg.status = [DiagnosticStatus(level=s.level, name=s.name, message=s.message,
                                           hardware_id=s.hardware_id,
                                           values=[KeyValue(key=k, value=v) for k, v in s.values])
                          for s in payload.statuses]
            return msg
        raise TypeError(f"not a payload of xaiframe.ros.messages: {type(payload).__name__}")

    def alive(self) -> bool:
        """The master answers (1 s timeout) and the node is not shut down."""
        return not self._down and not self._rospy.is_shutdown() and master_pid(self.uri, 1.0) is not None

    def shutdown(self, reason: str = "xaiframe ros ended", timeout: float = 5.0) -> None:
        """Unregister everything and shut the node down (at most ``timeout`` s: a master gone makes rospy wait)."""
        if self._down:
            return
        self._down = True

        def down() -> None:
            for s in self._subs:
                s.unregister()
            for p in self._pubs.values():
                p.unregister()
            self._rospy.signal_shutdown(reason)

        t = threading.Thread(target=down, name="xaiframe-ros-shutdown", daemon=True)
        t.start()
        t.join(timeout)
