"""Robot logs for the tests, written with rosbags' own writers (rosbag2 sqlite3 and MCAP, ROS 1) and the mcap library.

A docking-like vessel log (``/berth`` PoseStamped: the berth in the vessel's frame; ``/odom`` Odometry; the custom
``/clearance`` harbour_msgs/Clearance with float32 fields; the custom ``/thrusters`` vessel_msgs/ThrusterCommand
in N and rad) and a pendulum log (``/tip`` PointStamped, ``/joint_states`` JointState, ``/torque`` Float64), each
made from an array of states and actions, with the maps that read them back.
"""
from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

CUSTOM = {
    "harbour_msgs/msg/Clearance": "std_msgs/Header header\nuint8 contact\nfloat32 distance\nfloat32 bearing\n",
    "vessel_msgs/msg/ThrusterCommand": "std_msgs/Header header\nstring mode\nfloat64[] force\nfloat64[2] azimuth\n",
}

DOCKING_MAP = """\
version: 1
time_base: /berth
max_skew_s: 0.2
features:
  x~: {topic: /berth, field: pose.position.x}
  y~: {topic: /berth, field: pose.position.y}
  psi~: {topic: /berth, field: pose, convert: yaw, scale: -1, wrap: true}
  u: {topic: /odom, field: twist.twist.linear.x}
  v: {topic: /odom, field: twist.twist.linear.y}
  r: {topic: /odom, field: twist.twist.angular.z}
  l: {topic: /clearance, field: contact}
  d_obs: {topic: /clearance, field: distance}
  psi~_obs: {topic: /clearance, field: bearing}
action:
  topic: /thrusters
  max_skew_s: 0.1
  outputs:
    f1: {field: 'force[0]', scale: 0.001}
    f2: {field: 'force[1]', scale: 0.001}
    f3: {field: 'force[2]', scale: 0.001}
    a1: {field: 'azimuth[0]', scale: 57.29577951308232}
    a2: {field: 'azimuth[1]', scale: 57.29577951308232}
"""

PENDULUM_MAP = """\
time_base: /joint_states
max_skew_s: 0.02
features:
  x: /tip point.x
  y: /tip point.y
  theta_dot: {topic: /joint_states, field: 'velocity[name=hinge]'}
action:
  topic: /torque
  align: next
  max_skew_s: 0.01
  outputs:
    torque: data
"""

#: the period and the topics' offsets from a state's time (ns)
DOCKING_DT, PENDULUM_DT = 1_000_000_000, 50_000_000
T0 = 1_700_000_000_000_000_000


def store(ros1: bool = False, custom: bool = True) -> Any:
    """A rosbags typestore with the standard types (ROS 2 Humble or ROS 1 Noetic) and the custom ones."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    s = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if custom:
        types: dict[str, Any] = {}
        for name, text in CUSTOM.items():
            types.update(get_types_from_msg(text, name))
        s.register(types)
    return s


def build(s: Any, msgtype: str, values: dict[str, Any] | None = None) -> Any:
    """A message of ``msgtype``: the fields in ``values`` (nested dicts), every other one zero or empty."""
    values = values or {}
    kwargs = {}
    for name, node in s.fielddefs[msgtype][1]:
        kind, detail = int(node[0]), node[1]
        v = values.get(name)
        if kind == 1:
            kwargs[name] = v if v is not None else ("" if detail[0] == "string" else 0)
        elif kind == 2:
            kwargs[name] = build(s, detail, v)
        else:
            inner = detail[0]
            n = detail[1] if kind == 3 else 0
            if int(inner[0]) == 1 and inner[1][0] != "string":
                dt = {"float64": np.float64, "float32": np.float32, "uint8": np.uint8}.get(inner[1][0], np.float64)
                kwargs[name] = np.asarray(v if v is not None else np.zeros(n), dtype=dt)
            else:
                kwargs[name] = list(v) if v is not None else []
    return s.types[msgtype](**kwargs)


def _header(t: int, frame: str = "map") -> dict[str, Any]:
    return {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}, "frame_id": frame}


def _quat(yaw: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def docking_messages(X: np.ndarray, A: np.ndarray, t0: int = T0) -> list[tuple[str, str, int, dict[str, Any]]]:
    """``(topic, type, time, values)`` of a docking log: one state per second, the other topics offset."""
    out = []
    for k, (x, a) in enumerate(zip(X, A)):
        t = t0 + k * DOCKING_DT
        out.append(("/odom", "nav_msgs/msg/Odometry", t - 30_000_000, {
            "header": _header(t), "child_frame_id": "vessel" if k % 5 else "vessel_aft",
            "twist": {"twist": {"linear": {"x": x[3], "y": x[4]}, "angular": {"z": x[5]}}}}))
        out.append(("/clearance", "harbour_msgs/msg/Clearance", t - 60_000_000, {
            "header": _header(t), "contact": int(x[6]), "distance": np.float32(x[7]), "bearing": np.float32(x[8])}))
        out.append(("/berth", "geometry_msgs/msg/PoseStamped", t, {
            "header": _header(t, "vessel"), "pose": {"position": {"x": x[0], "y": x[1]}, "orientation": _quat(-x[2])}}))
        out.append(("/thrusters", "vessel_msgs/msg/ThrusterCommand", t + 20_000_000, {
            "header": _header(t), "mode": "auto",
            "force": [a[0] * 1000.0, a[1] * 1000.0, a[2] * 1000.0],
            "azimuth": [math.radians(a[3]), math.radians(a[4])]}))
    return sorted(out, key=lambda m: m[2])


def pendulum_messages(X: np.ndarray, A: np.ndarray, t0: int = T0) -> list[tuple[str, str, int, dict[str, Any]]]:
    """A pendulum log: the joint state every 50 ms, the tip 5 ms before it, the torque 2 ms after."""
    out = []
    for k, (x, a) in enumerate(zip(X, A)):
        t = t0 + k * PENDULUM_DT
        out.append(("/tip", "geometry_msgs/msg/PointStamped", t - 5_000_000,
                    {"header": _header(t), "point": {"x": x[0], "y": x[1]}}))
        out.append(("/joint_states", "sensor_msgs/msg/JointState", t, {
            "header": _header(t), "name": ["base", "hinge"], "position": [0.0, math.atan2(x[1], x[0])],
            "velocity": [0.0, x[2]], "effort": []}))
        out.append(("/torque", "std_msgs/msg/Float64", t + 2_000_000, {"data": a[0]}))
    return sorted(out, key=lambda m: m[2])


def write_bag(path: Path, kind: str, messages: Sequence[tuple[str, str, int, dict[str, Any]]],
              chunk_size: int = 1 << 20, compression: str | None = None) -> Path:
    """Write ``messages`` as ``kind``: ``sqlite3``, ``mcap`` (rosbag2 folders; ``compression`` ``message`` or
    ``file``: zstd), ``ros1`` (``.bag``), ``plain-mcap`` (CDR, ros2msg schemas) or ``json-mcap`` (a plain MCAP
    of JSON messages). Returns the log's path."""
    topics: dict[str, str] = {}
    for topic, msgtype, _, _ in messages:
        topics.setdefault(topic, msgtype)
    if kind in ("sqlite3", "mcap"):
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        s = store()
        w = Writer(path, version=9, storage_plugin=getattr(StoragePlugin, kind.upper()))
        if compression:
            w.set_compression(getattr(CompressionMode, compression.upper()), CompressionFormat.ZSTD)
        with w:
            conns = {t: w.add_connection(t, m, typestore=s) for t, m in topics.items()}
            for topic, msgtype, t, values in messages:
                w.write(conns[topic], t, s.serialize_cdr(build(s, msgtype, values), msgtype))
        return path
    if kind == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        s = store(ros1=True)
        path = path.with_suffix(".bag")
        with Writer1(path) as w:
            conns = {t: w.add_connection(t, m, typestore=s) for t, m in topics.items()}
            for topic, msgtype, t, values in messages:
                w.write(conns[topic], t, s.serialize_ros1(build(s, msgtype, values), msgtype))
        return path
    from mcap.writer import Writer as McapWriter

    path = path.with_suffix(".mcap")
    s = store()
    with open(path, "wb") as fh:
        w = McapWriter(fh, chunk_size=chunk_size)
        w.start()
        chans = {}
        for topic, msgtype in topics.items():
            if kind == "json-mcap":
                sid = w.register_schema(msgtype, "jsonschema", b'{"type": "object"}')
                chans[topic] = w.register_channel(topic, "json", sid)
            else:
                sid = w.register_schema(msgtype, "ros2msg", s.generate_msgdef(msgtype, ros_version=2)[0].encode())
                chans[topic] = w.register_channel(topic, "cdr", sid)
        for topic, msgtype, t, values in messages:
            if kind == "json-mcap":
                data = json.dumps(_plain(values)).encode()
            else:
                data = bytes(s.serialize_cdr(build(s, msgtype, values), msgtype))
            w.add_message(chans[topic], log_time=t, data=data, publish_time=t)
        w.finish()
    return path


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    return v.item() if isinstance(v, np.generic) else v


def strip_definitions(bag: Path) -> None:
    """Make a rosbag2 sqlite3 log like one recorded before ROS 2 Iron: no message definitions stored."""
    for db in bag.glob("*.db3"):
        con = sqlite3.connect(db)
        with con:
            con.execute("DELETE FROM message_definitions")
            con.execute("UPDATE topics SET type_description_hash = ''")
        con.close()


def yaw_of(q: np.ndarray) -> np.ndarray:
    """The yaw of quaternions ``(n, 4)`` (x, y, z, w), as the map's ``convert: yaw`` computes it."""
    x, y, z, w = q.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def docking_expected(X: np.ndarray) -> np.ndarray:
    """The states a docking log of ``X`` gives back: psi~ through its quaternion, the float32 fields rounded."""
    E = np.array(X, dtype=np.float64)
    q = np.array([[0.0, 0.0, math.sin(-p / 2), math.cos(-p / 2)] for p in X[:, 2]])
    psi = -yaw_of(q)
    bad = (psi < -math.pi) | (psi >= math.pi)
    psi[bad] = np.mod(psi[bad] + math.pi, 2 * math.pi) - math.pi
    E[:, 2] = psi
    E[:, 7] = X[:, 7].astype(np.float32)
    E[:, 8] = X[:, 8].astype(np.float32)
    return E
