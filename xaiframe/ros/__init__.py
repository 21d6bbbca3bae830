"""The ROS bridge: a running robot's topics made into states by a MAP.yaml, explained live, published on ROS.

Owns: the client-library-independent node logic (:mod:`.node`: :class:`StateAssembler`, :class:`RosSource`),
the message set (:mod:`.messages`), the live session's ROS sink (:mod:`.sink`), the bridge
(:mod:`.bridge`: :class:`RosBridge`), and the backends: :mod:`.ros1` (rospy, tested against a real roscore)
and :mod:`.ros2` (rclpy, untested: no ROS 2 distribution installs on the test machines). Neither client
library is a dependency: each backend imports its own when it is made.

May import: :mod:`xaiframe.live`, :mod:`xaiframe.dataset`, :mod:`xaiframe.export`, :mod:`xaiframe.run`,
:mod:`xaiframe.agents` and the core; :mod:`xaiframe.cli` imports it (``xaiframe ros``). Docs: docs/ros.md.
"""
from xaiframe.ros.bridge import RosBridge
from xaiframe.ros.node import AssembledState, RosBackend, RosError, RosSource, StateAssembler
from xaiframe.ros.sink import BridgeTimings, RosSink

__all__ = [
           "AssembledState",
           "BridgeTimings",
           "RosBackend",
           "RosBridge",
           "RosError",
           "RosSink",
           "RosSource",
           "StateAssembler",
]
