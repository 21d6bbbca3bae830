"""Live to Foxglove: a live session's steps and explanations on a Foxglove WebSocket server, as they come.

:class:`FoxgloveSink` is a sink of :class:`~xaiframe.live.LiveSession`
(``LiveSession(..., sinks=[FoxgloveSink(8765)])``, ``xaiframe live --foxglove``;
the sink protocol is :mod:`xaiframe.live.sinks`). It serves the
`foxglove-sdk <https://docs.foxglove.dev/docs/sdk>`_'s WebSocket server and
publishes **the channels of the MCAP export** (:mod:`.topics`: the same topic
names, schemas, channel metadata and message bytes), so a live view and an
exported file of the same run have the same layout and a layout made for one
works for the other:

- ``/xaiframe/run``: ``run.json`` as at the start (sent again to each client when it subscribes);
- ``/xaiframe/state``, ``/xaiframe/action``: every submitted step (reward included), handed over by
  the session with the next result that arrives;
- ``/xaiframe/<m>/attributions`` or ``/counterfactuals``, ``/trust`` (surrogates), ``/staleness``:
  every record of every method, made from the record's row as written to ``records/<m>.csv``;
- ``/xaiframe/scene`` (with ``scene=``, an environment's browser scene, e.g. the docking harbour):
  ``foxglove.SceneUpdate`` entities for Foxglove's 3D panel: the static scene, each step's shapes, and
  the best counterfactual of each counterfactual record as an overlay.

Every message's log time is its state's wall-clock time (``state_time_ns``), as the export's
``state`` time base stamps a live run.

Security: the SDK's server has no authentication (no token, unlike the live page), so the sink binds
to a loopback address only (:func:`check_host` refuses any other); view it from another machine
through an SSH tunnel. Anything on this machine can connect, a web page in its browser included
(that is how the Foxglove web app reaches it); the server offers no capability, so clients can
only subscribe and read.

The channels are all made before the server starts (:meth:`FoxgloveSink.start` only reserves the port):
foxglove-sdk's server (0.30) refuses a subscription sent the moment a channel is advertised to a client
already connected ("unknown channel"), which is what Foxglove does with a layout open.

``foxglove-sdk`` is imported when the sink starts (``pip install foxglove-sdk``).
"""
from __future__ import annotations

import ipaddress
import json
import math
import socket
import sys
import threading
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from xaiframe.core.validation import error_text
from xaiframe.export.timeline import run_start_ns
from xaiframe.export.topics import (
    step_row,
    STATE_TIME_NOTE,
    Topic,
    json_safe,
    record_topics,
    run_schema,
    run_topic,
    topic_name,
    trajectory_topics,
)
from xaiframe.run.records import RecordWriter

__all__ = ["FoxgloveSink", "FoxgloveError", "check_host", "DEFAULT_PORT", "DEFAULT_HOST", "SCENE_TOPIC",
           "SUBPROTOCOLS"]

#: Foxglove's usual WebSocket port
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
SCENE_TOPIC = topic_name(None, "scene")
#: the WebSocket subprotocols foxglove-sdk's server accepts (0.16 to 0.30: the sdk ones; the original
#: ``foxglove.websocket.v1`` of the ws-protocol spec is refused by the handshake, the wire format is the same)
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.sdk.v1.1")
_JSON = "json"
_SCHEMA_ENCODING = "jsonschema"
#: the live page's palette (xaiframe/server/static/scene.js): role -> (stroke, fill)
_ROLE = {"agent": ("#0072B2", "#0072B2"), "force": ("#D55E00", "#D55E00"), "overlay": ("#CC79A7", "#CC79A7"),
         "water": ("none", "#EAF3FA"), "land": ("#8C7F66", "#CFC6B4"), "berth": ("#009E73", "#009E73"),
         "path": ("#56B4E9", "none"), "guide": ("#999999", "none"), "pivot": ("#333333", "#333333"),
         "label": ("#222222", "#222222")}
_FRAME = "xaiframe"


class FoxgloveError(ValueError):
    """The Foxglove server cannot be served as asked (a non-loopback host, a port in use, no foxglove-sdk)."""


def check_host(host: Any) -> str:
    """``host`` if it is a loopback address (``localhost`` becomes ``127.0.0.1``), else :class:`FoxgloveError`."""
    if not isinstance(host, str) or not host.strip():
        raise FoxgloveError(f"host must be a loopback address such as 127.0.0.1, got {host!r}")
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return DEFAULT_HOST
    try:
        ok = ipaddress.ip_address(h).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise FoxgloveError(f"{host!r} is not a loopback address: the Foxglove WebSocket server (foxglove-sdk) has "
                            f"no authentication, so it binds to 127.0.0.1 or ::1 only; to watch from another "
                            f"machine, tunnel it: ssh -L {DEFAULT_PORT}:127.0.0.1:{DEFAULT_PORT} THIS_HOST")
    return h


def check_port(port: Any) -> int:
    """A TCP port, 0 (a free one) to 65535, else :class:`FoxgloveError`."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise FoxgloveError(f"port must be an integer from 0 (a free one) to 65535, got {port!r}")
    return port


class _Listener:
    """The server's callbacks (the SDK's threads): counts subscriptions, resends the once-messages."""

    def __init__(self, sink: "FoxgloveSink") -> None:
        self.sink = sink
        self.lock = threading.Lock()
        self.subscribed: dict[str, int] = {}

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.lock:
            self.subscribed[channel.topic] = self.subscribed.get(channel.topic, 0) + 1
        self.sink.resend(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self.lock:
            self.subscribed[channel.topic] = max(0, self.subscribed.get(channel.topic, 0) - 1)


class FoxgloveSink:
    """A live session's sink serving its channels over the Foxglove WebSocket protocol (module docstring).

    ``port`` (0: a free one; :attr:`port` says which after :meth:`start`) and ``host`` (a loopback
    address: :func:`check_host`). ``scene``/``scene_shapes``: an environment's browser scene
    (:class:`xaiframe.EnvSpec`'s ``scene(meta)`` and ``scene_shapes(state, action, overlay=False)``)
    to publish on ``/xaiframe/scene``; ``None``: no scene. ``backlog``: messages queued per client
    before the oldest is dropped (a client too slow to keep up loses messages, the session never
    waits). ``log``: where warnings go (default stderr).

    :meth:`start` reserves the port (call it early to fail before a long fit; :meth:`open` does it
    otherwise), :meth:`open` starts the server once the channels exist, :meth:`close` stops it. ``start``
    and ``close`` can be called more than once; a sink serves one session.
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, *, name: str = "xaiframe",
                 scene: Callable[[dict], dict] | None = None, scene_shapes: Callable[..., list] | None = None,
                 backlog: int = 1024, log: Callable[[str], Any] | None = None) -> None:
        self.host, self.requested_port = check_host(host), check_port(port)
        if scene is not None and not callable(scene) or scene_shapes is not None and not callable(scene_shapes):
            raise TypeError("scene and scene_shapes must be callables (an EnvSpec's scene and scene_shapes)")
        if isinstance(backlog, bool) or not isinstance(backlog, int) or not 1 <= backlog <= 1_000_000:
            raise FoxgloveError(f"backlog must be an integer from 1 to 1000000, got {backlog!r}")
        self.name, self.backlog = str(name), backlog
        self._scene_fn, self._shapes_fn = scene, scene_shapes
        self._say = log or (lambda msg: print(msg, file=sys.stderr))
        self._listener = _Listener(self)
        self._server: Any = None
        self._reserved: socket.socket | None = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}
        self._methods: dict[str, list[tuple[Topic, Any]]] = {}
        self._traj: list[tuple[Topic, Any]] = []
        self._step_cols: tuple[list[str], list[str]] = ([], [])  # trajectory.csv's state and action columns
        self._run: tuple[bytes, int] | None = None
        self._scene: Any = None
        self._closed = False

    # ------------------------------------------------------------------ the server
    def start(self) -> "FoxgloveSink":
        """Reserve the port: bind it (not listening yet: a client is refused until :meth:`open`); check that
        foxglove-sdk is there. :class:`FoxgloveError` when either fails. Does nothing the second time.

        The server itself starts in :meth:`open`, once every channel exists: foxglove-sdk's server (0.30)
        refuses a subscription sent at once to a channel it advertised after the client connected
        ("unknown channel"), so all of them are advertised together, when a client connects."""
        if self._server is not None or self._reserved is not None:
            return self
        if self._closed:
            raise FoxgloveError("this FoxgloveSink is closed")
        try:
            import foxglove  # noqa: F401 - optional (the robots extra): said now, not when the session opens
        except ImportError:
            raise FoxgloveError("publishing to Foxglove needs the foxglove-sdk package: pip install foxglove-sdk") \
                from None
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)  # no SO_REUSEADDR: nobody else binds it meanwhile
        try:
            sock.bind((self.host, self.requested_port))
        except OSError as exc:
            sock.close()
            raise FoxgloveError(f"cannot serve Foxglove on {self.host}:{self.requested_port}: "
                                f"{exc.strerror or exc}") from None
        self._reserved = sock
        return self

    def _serve(self) -> None:
        """Give the reserved port to foxglove-sdk's server (after the channels are made)."""
        import foxglove  # optional: checked by start()

        port = self.port
        if self._reserved is not None:
            self._reserved.close()
            self._reserved = None
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=port, capabilities=[],
                                                 server_listener=self._listener, context=self._context,
                                                 message_backlog_size=self.backlog)
        except (RuntimeError, OSError, ValueError) as exc:
            raise FoxgloveError(f"cannot serve Foxglove on {self.host}:{port}: {exc}") from None

    @property
    def port(self) -> int:
        """The port (after :meth:`start`: the one reserved, also when 0 was asked; the requested one before)."""
        if self._server is not None:
            return int(self._server.port)
        if self._reserved is not None:
            return int(self._reserved.getsockname()[1])
        return self.requested_port

    @property
    def serving(self) -> bool:
        """The server is up (from :meth:`open` to :meth:`close`)."""
        return self._server is not None

    @property
    def url(self) -> str:
        """``ws://host:port``: what Foxglove's *Open connection* -> *Foxglove WebSocket* takes."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def app_url(self) -> str | None:
        """A Foxglove web-app URL that opens this server (``None`` before :meth:`open` or after :meth:`close`)."""
        return None if self._server is None else self._server.app_url()

    def subscriber_count(self, topic: str | None = None) -> int:
        """Subscriptions now to ``topic`` (``None``: to all topics together)."""
        with self._listener.lock:
            subs = self._listener.subscribed
            return sum(subs.values()) if topic is None else subs.get(topic, 0)

    @property
    def topics(self) -> list[str]:
        """The topics this sink publishes (after :meth:`open`)."""
        return list(self._channels)

    def _channel(self, topic: Topic, schema: bytes, metadata: Mapping[str, str]) -> Any:
        import foxglove  # optional: checked by start()

        if topic.name in self._channels:
            raise ValueError(f"topic {topic.name} is given twice")
        ch = foxglove.Channel(topic.name, schema=foxglove.Schema(name=topic.schema_name, encoding=_SCHEMA_ENCODING,
                                                                 data=schema),
                              message_encoding=_JSON, context=self._context, metadata=dict(metadata))
        self._channels[topic.name] = ch
        return ch

    # ------------------------------------------------------------------ the sink protocol (xaiframe.live.sinks)
    def open(self, meta: Mapping[str, Any]) -> None:
        """Make the run's channels (``meta``: its run.json) and start the server on the reserved port; once."""
        import foxglove  # optional: checked by start()

        if self._run is not None:
            raise FoxgloveError("this FoxgloveSink serves one session already: give each session its own")
        self.start()
        self._context = foxglove.Context()  # this sink's own channels, apart from any other user of the SDK
        features, outputs = list(meta["feature_names"]), list(meta["action_names"])
        self._step_cols = (features, [f"action.{o}" for o in outputs])
        rt = run_topic()
        self._channel(rt, json.dumps(run_schema(meta), separators=(",", ":")).encode("utf-8"),
                      {"time": "the run's start; sent again to each client that subscribes"})
        data = json.dumps(json_safe(meta), separators=(",", ":"), allow_nan=False, ensure_ascii=False)
        self._run = (data.encode("utf-8"), run_start_ns(meta))
        self._traj = [(t, self._channel(t, t.schema_bytes(), m)) for t, m in trajectory_topics(meta, STATE_TIME_NOTE)]
        for method, info in meta.get("methods", {}).items():
            if not isinstance(info, dict) or info.get("fit_error") or info.get("kind") not in ("attribution",
                                                                                              "counterfactual"):
                continue
            tags = info.get("tags") if isinstance(info.get("tags"), dict) else {}
            columns = RecordWriter(None, method, info["kind"], features, outputs,
                                   surrogate=bool(tags.get("surrogate")), live=True).columns
            self._methods[method] = [(t, self._channel(t, t.schema_bytes(), m))
                                     for t, m in record_topics(meta, method, columns, STATE_TIME_NOTE)]
        if self._scene_fn is not None or self._shapes_fn is not None:
            try:
                self._scene = _Scene(self._scene_fn, self._shapes_fn, meta, features, outputs)
                self._scene.channel = self._scene_channel()
                self._scene.static()  # made now, sent to each client that subscribes
            except Exception as exc:  # noqa: BLE001 - an environment's scene failing leaves the data channels
                self._scene = None
                self._say(f"warning: Foxglove: the scene is left out: {error_text(exc)}")
        self._serve()  # every channel exists: a client that connects gets them all in one advertise

    def _scene_channel(self) -> Any:
        import foxglove.channels  # optional: checked by start()

        ch = foxglove.channels.SceneUpdateChannel(SCENE_TOPIC, context=self._context,
                                                  metadata={"time": STATE_TIME_NOTE, "frame": _FRAME})
        self._channels[SCENE_TOPIC] = ch
        return ch

    def resend(self, topic: str) -> None:
        """Send ``/xaiframe/run`` (or the static scene) again: a client just subscribed to it."""
        try:
            if topic == run_topic().name and self._run is not None:
                self._channels[topic].log(self._run[0], log_time=self._run[1])
            elif topic == SCENE_TOPIC and self._scene is not None:
                self._scene.log_static()
        except Exception:  # noqa: BLE001 - the SDK's thread: nothing to report to; the next client retries
            pass

    def steps(self, steps: Sequence[Any]) -> None:
        """Publish each step's state and action (and its scene)."""
        if self._closed or not self._traj:
            return
        (st, st_ch), (at, at_ch) = self._traj
        features, outputs = self._step_cols
        for s in steps:
            row = step_row(s, features, outputs)
            t = int(s.time_ns)
            if st_ch.has_sinks():  # nobody subscribed: no message made (the collector thread's time)
                st_ch.log(st.message(row), log_time=t)
            if at_ch.has_sinks():
                at_ch.log(at.message(row), log_time=t)
            if self._scene is not None:
                self._scene_call(self._scene.log_step, s)

    def write(self, result: Any, record: Mapping[str, str]) -> None:
        """Publish one record on its method's topics, stamped with its state's time."""
        topics = self._methods.get(getattr(result, "method", ""))
        if self._closed or not topics:
            return
        t = int(record["state_time_ns"])
        for topic, ch in topics:
            if ch.has_sinks():  # nobody subscribed: no message made (the collector thread's time)
                ch.log(topic.message(record), log_time=t)
        if self._scene is not None and "found" in record:
            self._scene_call(self._scene.log_counterfactual, result.method, record, t)

    def _scene_call(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - the environment's scene code: the data channels go on
            self._scene = None
            self._say(f"warning: Foxglove: the scene failed and is left out from now: {error_text(exc)}")

    def close(self) -> None:
        """Stop the server (the clients see it close), or free the reserved port."""
        self._closed = True
        server, self._server = self._server, None
        if server is not None:
            server.stop()
        if self._reserved is not None:
            self._reserved.close()
            self._reserved = None
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:  # noqa: BLE001 - closing: nothing left to report to
                pass

    def __repr__(self) -> str:
        return f"FoxgloveSink({self.url!r})"


# --------------------------------------------------------------------------- the scene (foxglove.SceneUpdate)
def _rgba(text: Any, opacity: float = 1.0) -> tuple[float, float, float, float] | None:
    """``#rgb``/``#rrggbb`` and an opacity as RGBA in 0-1; ``None`` for ``"none"`` or anything else."""
    if not isinstance(text, str) or not text.startswith("#") or len(text) not in (4, 7):
        return None
    h = text[1:]
    if len(h) == 3:
        h = "".join(c * 2 for c in h)
    try:
        r, g, b = (int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4))
    except ValueError:
        return None
    return r, g, b, max(0.0, min(1.0, float(opacity)))


def _num(v: Any) -> float:
    f = float(v)
    if not math.isfinite(f):
        raise ValueError("not finite")
    return f


def _convex(pts: list[tuple[float, float]]) -> bool:
    sign = 0.0
    n = len(pts)
    for i in range(n):
        (ax, ay), (bx, by), (cx, cy) = pts[i], pts[(i + 1) % n], pts[(i + 2) % n]
        cross = (bx - ax) * (cy - by) - (by - ay) * (cx - bx)
        if cross:
            if sign and (cross > 0) != (sign > 0):
                return False
            sign = cross
    return True


class _Scene:
    """An environment's browser scene (:class:`xaiframe.EnvSpec`) as foxglove SceneUpdates on one channel.

    World ``x`` right, ``y`` up becomes the frame ``xaiframe``'s ``x``, ``y`` (``z`` up), with the origin
    moved to the middle of the scene's ``viewBox`` so Foxglove's 3D panel opens on it. Entities:
    ``static`` (the static scene, on the water), ``step`` (each step's shapes, traces joined over the
    episode) and ``<method>/counterfactual`` (the best counterfactual of the method's newest record).
    """

    def __init__(self, scene: Callable[[dict], dict] | None, shapes: Callable[..., list] | None,
                 meta: Mapping[str, Any], features: list[str], outputs: list[str]) -> None:
        import foxglove.messages as fm  # optional: checked by FoxgloveSink.start()

        self.fm = fm
        self.shapes_fn, self.features, self.outputs = shapes, features, outputs
        self.channel: Any = None
        self._colors: dict[tuple[Any, float], Any] = {}
        static = scene(dict(meta)) if scene is not None else {}
        box = static.get("viewBox") if isinstance(static, dict) else None
        x, y, w, h = ([_num(v) for v in box] if isinstance(box, list) and len(box) == 4 else [-1.0, -1.0, 2.0, 2.0])
        self.origin = (x + w / 2, y + h / 2)
        self.dz = 1e-3 * max(abs(w), abs(h), 1e-9)
        self.static_shapes = list(static.get("shapes", [])) if isinstance(static, dict) else []
        self.water = isinstance(static, dict) and static.get("background") == "water"
        self.box = (x, y, w, h)
        self.start_ns = run_start_ns(meta)
        self.traces: dict[str, list[tuple[float, float]]] = {}
        self.episode: int | None = None
        self.static_msg: Any = None

    def _color(self, text: Any, opacity: float) -> Any:
        key = (text, opacity)
        if key not in self._colors:
            rgba = _rgba(text, opacity)
            self._colors[key] = None if rgba is None else self.fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
        return self._colors[key]

    def _stamp(self, t_ns: int) -> Any:
        return self.fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)

    def _p(self, x: Any, y: Any, layer: float) -> Any:
        return self.fm.Point3(x=_num(x) - self.origin[0], y=_num(y) - self.origin[1], z=layer * self.dz)

    def _pose(self, x: float, y: float, layer: float, yaw: float = 0.0) -> Any:
        fm = self.fm
        return fm.Pose(position=fm.Vector3(x=x - self.origin[0], y=y - self.origin[1], z=layer * self.dz),
                       orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))

    def _line(self, pts: Sequence[tuple[float, float]], layer: float, width: float, color: Any,
              loop: bool = False) -> Any:
        fm = self.fm
        kind = fm.LinePrimitiveLineType.LineLoop if loop else fm.LinePrimitiveLineType.LineStrip
        return fm.LinePrimitive(type=kind, thickness=width, scale_invariant=True,
                                points=[self._p(x, y, layer) for x, y in pts], color=color)

    def _shape(self, sh: dict, layer: float, overlay: bool, out: dict[str, list]) -> None:
        """Add one shape of the page's vocabulary (:class:`xaiframe.EnvSpec`) to ``out``'s primitives."""
        fm = self.fm
        stroke_t, fill_t = _ROLE.get("overlay" if overlay else sh.get("role", "path"), _ROLE["label"])
        op = float(sh.get("opacity", 1.0))
        stroke, fill = self._color(sh.get("stroke", stroke_t), op), self._color(sh.get("fill", fill_t), op)
        width = float(sh.get("width", 1.5))
        kind = sh.get("type")
        if kind in ("line", "arrow"):
            (ax, ay), (bx, by) = (_num(sh["x1"]), _num(sh["y1"])), (_num(sh["x2"]), _num(sh["y2"]))
            if kind == "line":
                if stroke is not None:
                    out["lines"].append(self._line([(ax, ay), (bx, by)], layer, width, stroke))
                return
            n = math.hypot(bx - ax, by - ay)
            out["arrows"].append(fm.ArrowPrimitive(pose=self._pose(ax, ay, layer, math.atan2(by - ay, bx - ax)),
                                                shaft_length=0.75 * n, shaft_diameter=0.06 * n, head_length=0.25 * n,
                                                head_diameter=0.18 * n, color=stroke or fill))
        elif kind in ("polyline", "polygon"):
            pts = [(_num(px), _num(py)) for px, py in sh["points"]]
            closed = kind == "polygon"
            if closed and fill is not None and len(pts) >= 3 and _convex(pts):  # a fan fills a convex polygon
                tri = [self._p(*pts[k], layer - 0.5) for i in range(1, len(pts) - 1) for k in (0, i, i + 1)]
                out["triangles"].append(fm.TriangleListPrimitive(points=tri, color=fill))
            if stroke is not None and len(pts) >= 2:
                out["lines"].append(self._line(pts, layer, width, stroke, loop=closed))
        elif kind == "circle":
            cx, cy, r = _num(sh["cx"]), _num(sh["cy"]), abs(_num(sh["r"]))
            if fill is not None and not sh.get("dash"):
                out["cylinders"].append(fm.CylinderPrimitive(pose=self._pose(cx, cy, layer),
                                                          size=fm.Vector3(x=2 * r, y=2 * r, z=self.dz),
                                                          bottom_scale=1.0, top_scale=1.0, color=fill))
            elif stroke is not None:
                ring = [(cx + r * math.cos(k * math.pi / 24), cy + r * math.sin(k * math.pi / 24)) for k in range(48)]
                out["lines"].append(self._line(ring, layer, width, stroke, loop=True))
        elif kind == "text":
            out["texts"].append(fm.TextPrimitive(pose=self._pose(_num(sh["x"]), _num(sh["y"]), layer), billboard=True,
                                              font_size=float(sh.get("size", 12)), scale_invariant=True,
                                              color=fill or stroke, text=str(sh["text"])))
        elif kind == "trace" and not overlay:  # joined over the episode, as the page does
            pts = self.traces.setdefault(str(sh["id"]), [])
            pts.append((_num(sh["x"]), _num(sh["y"])))
            cap = sh.get("max_points")
            if isinstance(cap, int) and cap > 0:
                del pts[:-cap]
            if len(pts) >= 2 and stroke is not None:
                out["lines"].append(self._line(pts, layer, width, stroke))

    def _entity(self, ident: str, shapes: Sequence[Any], layer: float, t_ns: int, overlay: bool = False) -> Any:
        out: dict[str, list] = {"lines": [], "triangles": [], "arrows": [], "cylinders": [], "texts": []}
        for sh in shapes:
            if isinstance(sh, dict):
                try:
                    self._shape(sh, layer, overlay, out)
                except (KeyError, TypeError, ValueError):  # a malformed shape is dropped, as the live page does
                    continue
        return self.fm.SceneEntity(timestamp=self._stamp(t_ns), frame_id=_FRAME, id=ident, **out)

    def static(self) -> Any:
        """The static scene (and the water under it) as one SceneUpdate, made once."""
        if self.static_msg is None:
            x, y, w, h = self.box
            shapes = ([{"type": "polygon", "points": [[x, y], [x + w, y], [x + w, y + h], [x, y + h]],
                        "role": "water"}] if self.water else []) + self.static_shapes
            self.static_msg = self.fm.SceneUpdate(entities=[self._entity("static", shapes, -2.0, 0)])
        return self.static_msg

    def log_static(self) -> None:
        """Send the static scene (a client subscribed)."""
        self.channel.log(self.static(), log_time=self.start_ns)

    def log_step(self, step: Any) -> None:
        """One step's shapes at its state's time (traces restart with each episode)."""
        if self.shapes_fn is None:
            return
        if step.episode != self.episode:
            self.traces.clear()
            self.episode = step.episode
        shapes = self.shapes_fn(step.state, step.action)
        t = int(step.time_ns)
        if not self.channel.has_sinks():  # nobody watching: only the traces go on (the path so far)
            for sh in shapes or []:
                if isinstance(sh, dict) and sh.get("type") == "trace":
                    try:
                        self._shape(sh, 2.0, False, {"lines": []})
                    except (KeyError, TypeError, ValueError):
                        continue
            return
        self.channel.log(self.fm.SceneUpdate(entities=[self._entity("step", shapes or [], 2.0, t)]), log_time=t)

    def log_counterfactual(self, method: str, record: Mapping[str, str], t_ns: int) -> None:
        """The best counterfactual of a record as the overlay entity ``<method>/counterfactual`` (removed when
        the record has none)."""
        fm = self.fm
        if self.shapes_fn is None:
            return
        ident = f"{method}/counterfactual"
        if not self.channel.has_sinks():
            return
        try:
            x = [float(record[f"cf_state.{f}"]) for f in self.features]
            a = [float(record[f"cf_action.{o}"]) for o in self.outputs]
        except (KeyError, ValueError):
            x, a = [], []
        if record.get("found") != "1" or not x or not all(map(math.isfinite, x + a)):
            gone = fm.SceneEntityDeletion(timestamp=self._stamp(t_ns), type=fm.SceneEntityDeletionType.MatchingId,
                                          id=ident)
            self.channel.log(fm.SceneUpdate(deletions=[gone]), log_time=t_ns)
            return
        shapes = self.shapes_fn(np.asarray(x), np.asarray(a), overlay=True)
        self.channel.log(fm.SceneUpdate(entities=[self._entity(ident, shapes or [], 4.0, t_ns, overlay=True)]),
                         log_time=t_ns)
