"""ROS 1 nodes and messages for the bridge's tests: a docking episode as ROS 1 messages, a replaying publisher and
a recording listener (each run as its own process: rospy allows one node per process).

``python tests/ros_nodes.py publish EPISODE.npz --rate 10 [--repeat]``: publishes the docking log of the episode
(tests/robot_bags.py's topics, custom types included) with rospy, message classes made from the ROS 1
definitions (no message package needed), its times scaled so the states come at ``--rate`` Hz; it waits for a
subscriber on every topic (or those of ``--wait-for``) first. ``python tests/ros_nodes.py listen OUT.jsonl READY --topics ...``: records every
message of the topics (std_msgs/String: its data; Float64MultiArray: dims and data; DiagnosticArray: its
statuses) as JSON lines, and touches READY once every topic has a publisher connected.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

import robot_bags as rb


def ros1_name(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg/Name``."""
    pkg, _, name = msgtype.partition("/msg/")
    return f"{pkg}/{name}" if name else msgtype


def ros1_messages(X: np.ndarray, A: np.ndarray, period_s: float = 1.0) -> list[tuple[str, str, str, bytes, int]]:
    """The docking log of ``(X, A)`` as ROS 1 messages ``(topic, type, definition, bytes, time ns)``, one state every
    ``period_s`` from 0, each other topic at the log's own offset from its state (/clearance 60 ms and /odom 30 ms
    before it, /thrusters 20 ms after)."""
    s = rb.store(ros1=True)
    defs: dict[str, str] = {}
    out = []
    for topic, msgtype, t, values in rb.docking_messages(X, A):
        if msgtype not in defs:
            defs[msgtype] = s.generate_msgdef(msgtype, ros_version=1)[0]
        raw = bytes(s.serialize_ros1(rb.build(s, msgtype, values), msgtype))
        k = round((t - rb.T0) / rb.DOCKING_DT)
        when = int(round(k * period_s * 1e9)) + (t - rb.T0 - k * rb.DOCKING_DT)
        out.append((topic, ros1_name(msgtype), defs[msgtype], raw, when))
    return sorted(out, key=lambda m: m[4])


def _classes(messages: list[tuple[str, str, str, bytes, int]]) -> dict[str, Any]:
    import genpy.dynamic  # with rospy

    out: dict[str, Any] = {}
    for _, msgtype, definition, _, _ in messages:
        if msgtype not in out:
            out[msgtype] = genpy.dynamic.generate_dynamic(msgtype, definition)[msgtype]
    return out


def publish(args: argparse.Namespace) -> None:
    import rospy

    ep = np.load(args.episode)
    msgs = ros1_messages(ep["X"], ep["A"], 1.0 / args.rate)
    classes = _classes(msgs)
    rospy.init_node("replay", disable_signals=True)
    pubs = {}
    for topic, msgtype, _, _, _ in msgs:
        if topic not in pubs:
            pubs[topic] = rospy.Publisher(topic, classes[msgtype], queue_size=1000)
    end = time.monotonic() + args.wait
    wait_for = [pubs[t] for t in (args.wait_for or pubs)]
    while any(p.get_num_connections() == 0 for p in wait_for):
        if time.monotonic() > end:
            raise SystemExit(f"replay: no subscriber connected to every topic of {args.wait_for or list(pubs)}")
        time.sleep(0.02)
    time.sleep(0.3)  # every connection's handshake done
    objs = [(topic, classes[msgtype]().deserialize(raw), t) for topic, msgtype, _, raw, t in msgs]
    span = (msgs[-1][4] - msgs[0][4]) / 1e9 + 1.0 / args.rate
    rounds = 0
    print("replay: publishing", flush=True)
    base = time.monotonic() - msgs[0][4] / 1e9
    while True:
        start = base + rounds * span
        for topic, obj, t in objs:
            delay = start + t / 1e9 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pubs[topic].publish(obj)
        rounds += 1
        if not args.repeat:
            break
    time.sleep(args.linger)
    print("replay: done", flush=True)


def _plain(msg: Any) -> Any:
    if hasattr(msg, "layout"):
        return {"dims": [[d.label, d.size, d.stride] for d in msg.layout.dim], "data": list(msg.data)}
    if hasattr(msg, "status"):
        return {"stamp_ns": msg.header.stamp.to_nsec(),
                "status": [{"level": int(s.level), "name": s.name, "message": s.message,
                            "values": {kv.key: kv.value for kv in s.values}} for s in msg.status]}
    return msg.data


def listen(args: argparse.Namespace) -> None:
    import rospy
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray, String

    rospy.init_node("listener", disable_signals=True)
    out = open(args.out, "a", buffering=1)
    subs = []
    for topic in args.topics:
        cls = DiagnosticArray if topic == "/diagnostics" else Float64MultiArray if topic.endswith("_array") else String

        def cb(msg: Any, topic: str = topic) -> None:
            out.write(json.dumps({"topic": topic, "msg": _plain(msg)}, allow_nan=True) + "\n")

        subs.append(rospy.Subscriber(topic, cls, cb, queue_size=10_000))
    while any(s.get_num_connections() == 0 for s in subs):
        time.sleep(0.02)
    time.sleep(0.3)
    Path(args.ready).write_text("ready")
    try:
        while not rospy.is_shutdown():
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    out.close()


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("publish")
    a.add_argument("episode")
    a.add_argument("--rate", type=float, default=10.0)
    a.add_argument("--repeat", action="store_true")
    a.add_argument("--wait", type=float, default=120.0)
    a.add_argument("--linger", type=float, default=1.0)
    a.add_argument("--wait-for", nargs="*", default=None, help="start once these topics have a subscriber (all)")
    b = sub.add_parser("listen")
    b.add_argument("out")
    b.add_argument("ready")
    b.add_argument("--topics", nargs="+", required=True)
    args = p.parse_args()
    from xaiframe.ros.ros1 import import_rospy

    import_rospy()  # Debian's rospy, after the project's environment (as the bridge finds it)
    publish(args) if args.cmd == "publish" else listen(args)


if __name__ == "__main__":
    main()
