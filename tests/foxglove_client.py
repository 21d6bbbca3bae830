"""A minimal client of the Foxglove WebSocket protocol, written from its spec (foxglove/ws-protocol, docs/spec.md),
for tests/test_foxglove_sink.py and benchmarks/bench_foxglove.py.

The protocol: the client opens a WebSocket with a Foxglove subprotocol; the server sends JSON text messages
(``serverInfo`` first, then ``advertise`` with its channels: ``id``, ``topic``, ``encoding``, ``schemaName``,
``schema``, ``schemaEncoding``, ``metadata``; later ``unadvertise``, ``status``...); the client sends
``{"op": "subscribe", "subscriptions": [{"id": SUB, "channelId": CH}]}``; the server then sends each message
of a subscribed channel as a binary frame: opcode ``0x01``, the subscription id (uint32, little-endian), the
log time (uint64 ns, little-endian), the payload. The spec's subprotocol is ``foxglove.websocket.v1``;
foxglove-sdk's server (0.16 to 0.30 at least) accepts only its own ``foxglove.sdk.v1`` (same frames), so
both are offered and the server picks.
"""
from __future__ import annotations

import json
import struct
import threading
import time
from typing import Any, Callable

from websockets.sync.client import connect

#: what the client offers, the spec's own first
SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
MESSAGE_DATA = 0x01
TIME = 0x02
_HEAD = struct.Struct("<BIQ")  # opcode, subscription id, log time


class FoxgloveClient:
    """Connects, collects the server's channels, subscribes, and records every message it receives.

    ``received[topic]`` is a list of ``(log_time_ns, payload, received_wall_ns)`` in arrival order.
    """

    def __init__(self, url: str, timeout: float = 30.0, eager: bool = False) -> None:
        """``eager``: subscribe to each channel the moment it is advertised (as Foxglove does with a layout)."""
        # entered as a context manager (websockets 17 warns otherwise; older ones return the connection itself)
        self._connecting = connect(url, subprotocols=list(SUBPROTOCOLS), compression=None, max_size=None,
                                   open_timeout=timeout, user_agent_header=None)
        self.ws = self._connecting.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.eager = eager
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[int, dict[str, Any]] = {}
        self.statuses: list[dict[str, Any]] = []
        self.other_ops: list[str] = []
        self._subs: dict[int, int] = {}  # subscription id -> channel id
        self._next_sub = 1
        self.received: dict[str, list[tuple[int, bytes, int]]] = {}
        self.closed = False
        self.error: BaseException | None = None
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="foxglove-test-client", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ receiving
    def _run(self) -> None:
        try:
            for frame in self.ws:
                if isinstance(frame, str):
                    self._text(json.loads(frame))
                else:
                    self._binary(bytes(frame))
        except Exception as exc:  # noqa: BLE001 - kept for the test to see
            if not self.closed:
                self.error = exc
        finally:
            with self._cond:
                self.closed = True
                self._cond.notify_all()

    def _text(self, msg: dict[str, Any]) -> None:
        op = msg.get("op")
        with self._cond:
            if op == "serverInfo":
                self.server_info = msg
            elif op == "advertise":
                for ch in msg["channels"]:
                    self.channels[int(ch["id"])] = ch
                if self.eager:  # from this (the receiving) thread, before anything else is read
                    self._send_subscribe(msg["channels"])
            elif op == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(int(cid), None)
            elif op == "status":
                self.statuses.append(msg)
            else:
                self.other_ops.append(str(op))
            self._cond.notify_all()

    def _binary(self, data: bytes) -> None:
        now = time.time_ns()
        if data[0] != MESSAGE_DATA:
            return  # TIME and the service/asset responses: not used here
        _, sub, log_time = _HEAD.unpack_from(data)
        with self._cond:
            cid = self._subs.get(sub)
            ch = self.channels.get(cid) if cid is not None else None
            topic = ch["topic"] if ch is not None else f"?{sub}"
            self.received.setdefault(topic, []).append((log_time, data[_HEAD.size:], now))
            self._cond.notify_all()

    # ------------------------------------------------------------------ asking
    def wait_for(self, predicate: Callable[["FoxgloveClient"], bool], timeout: float) -> bool:
        """Wait until ``predicate(self)`` holds (checked under the lock, on every frame) or ``timeout`` s."""
        end = time.monotonic() + timeout
        with self._cond:
            while not predicate(self):
                left = end - time.monotonic()
                if left <= 0 or (self.closed and not predicate(self)):
                    return predicate(self)
                self._cond.wait(min(left, 0.25))
            return True

    def topics(self) -> dict[str, dict[str, Any]]:
        """The advertised channels by topic."""
        with self._cond:
            return {ch["topic"]: ch for ch in self.channels.values()}

    def subscribe(self, topics: list[str] | None = None) -> None:
        """Subscribe to ``topics`` (default: every advertised channel)."""
        with self._cond:
            chans = [c for c in self.channels.values() if topics is None or c["topic"] in topics]
            self._send_subscribe(chans)

    def _send_subscribe(self, chans: list[dict[str, Any]]) -> None:
        with self._cond:
            subs = []
            for ch in chans:
                sid, self._next_sub = self._next_sub, self._next_sub + 1
                self._subs[sid] = int(ch["id"])
                subs.append({"id": sid, "channelId": int(ch["id"])})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, topic: str) -> list[tuple[int, bytes, int]]:
        with self._cond:
            return list(self.received.get(topic, []))

    def count(self, topic: str) -> int:
        return len(self.received.get(topic, []))

    def close(self) -> None:
        self.closed = True
        try:
            self._connecting.__exit__(None, None, None)
        except Exception:  # noqa: BLE001 - closing a connection the server may have closed already
            pass
        self._thread.join(5.0)
