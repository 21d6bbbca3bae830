"""The page's HTTP server: a starlette app on uvicorn, serving one run folder and the package's own assets.

Routes (GET/HEAD only; anything else is 405):

``/``                 the page (``static/index.html``)
``/static/<name>``    one of the package's assets, looked up by exact name in a table read at start-up
                      (no path is ever built from a request, so there is nothing to traverse)
``/favicon.ico``      the page's icon
``/api/stream``       Server-Sent Events: ``event: items``, ``data:`` a JSON array of feed items
                      (:mod:`xaiframe.server.feed`), ``id:`` the position after them; ``?from=N`` or the
                      ``Last-Event-ID`` header resumes there; ``?tail=K&block=B`` starts at the last ``K``
                      steps (the page: a long run is not sent whole), after a prelude of the current ``meta``,
                      ``status`` and the records just before. A comment line every 10 s keeps it open.
``/api/window``       the items of steps ``?from=I&to=J`` (at most 2000) as one JSON array (:meth:`RunFeed.window`)
``/api/history``      the whole run downsampled to ``?buckets=B`` spans (:meth:`RunFeed.history`), for the timeline
``/api/items``        the log's items as one JSON array (``?from=N&limit=M``, at most 20 000), for tools and tests
``/api/status``       ``{"items", "steps", "clients", "run", "finished"}``

Security. Bound to ``127.0.0.1`` (the default) no token is needed, but the
``Host`` header must name a loopback address or ``localhost`` (a web page
cannot reach the server through DNS rebinding). Bound to any other address a
token is required: random (``secrets.token_urlsafe``) unless given, printed
in the URL, and checked on every request and stream with
:func:`secrets.compare_digest`, from ``Authorization: Bearer T``,
``X-Xaiframe-Token: T``, ``?token=T`` or the cookie the page's first request
sets (``HttpOnly; SameSite=Strict``). Responses carry a strict
``Content-Security-Policy`` (scripts, styles and connections only from the
page's own origin) and ``no-store``. The feed reads only ``run.json``,
``trajectory.csv``, ``records/<method>.csv``, ``records/<method>_fallback.csv``
and ``summary.json`` of its folder, only as regular files whose real path is
inside it; nothing is unpickled.
"""
from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import mimetypes
import secrets
import socket
import threading
import time
import urllib.parse
import webbrowser
from importlib import resources
from pathlib import Path
from typing import Any

from xaiframe.server.feed import RunFeed, dumps

__all__ = ["serve_run", "ServerHandle", "build_app", "guarded_protocol", "DEFAULT_HOST", "POLL_S", "TOKEN_COOKIE",
           "HEADER_TIMEOUT_S", "MAX_CONNECTIONS"]

DEFAULT_HOST = "127.0.0.1"
#: seconds between two polls of the run folder
POLL_S = 0.025
#: name of the cookie that carries the token after the first request (the port is appended)
TOKEN_COOKIE = "xaiframe_token"
#: seconds a connection has to send a request's complete headers (from connecting, or from the end of the
#: previous response on a kept-alive connection); then it is closed (slow or half-open clients)
HEADER_TIMEOUT_S = 10.0
#: connections served at once; one more is answered ``503`` and closed (a page uses one stream and a few requests)
MAX_CONNECTIONS = 64
_HEARTBEAT_S = 10.0
#: log entries per stream message (built from the rows when not cached: small batches reach the page sooner)
_BATCH = 500
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
        "font-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_SECURITY_HEADERS = [
    (b"content-security-policy", _CSP.encode()), (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"), (b"x-frame-options", b"DENY"), (b"cache-control", b"no-store"),
    (b"cross-origin-resource-policy", b"same-origin"),
]


def _load_assets() -> dict[str, tuple[bytes, str]]:
    """``{name: (bytes, content type)}`` of every file in ``xaiframe/server/static`` (read once, at start-up)."""
    out: dict[str, tuple[bytes, str]] = {}
    root = resources.files("xaiframe.server") / "static"
    for entry in root.iterdir():
        name = entry.name
        if not entry.is_file() or name.startswith("."):
            continue
        ctype = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
                 ".html": "text/html; charset=utf-8", ".svg": "image/svg+xml"}.get(Path(name).suffix)
        out[name] = (entry.read_bytes(), ctype or mimetypes.guess_type(name)[0] or "application/octet-stream")
    return out


def _is_loopback_host(host: str) -> bool:
    h = host.strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


class _Guard:
    """ASGI middleware: methods, the Host rule, the token, security headers on every response."""

    def __init__(self, app: Any, token: str | None, cookie: str, check_host: bool) -> None:
        self.app, self.token, self.cookie, self.check_host = app, token, cookie, check_host

    def _given_tokens(self, scope: dict[str, Any]) -> tuple[list[str], bool]:
        found: list[str] = []
        from_query = False
        for k, v in scope.get("headers", []):
            if k == b"authorization":
                text = v.decode("latin-1")
                if text[:7].lower() == "bearer ":
                    found.append(text[7:].strip())
            elif k == b"x-xaiframe-token":
                found.append(v.decode("latin-1").strip())
            elif k == b"cookie":
                for part in v.decode("latin-1").split(";"):
                    name, _, value = part.strip().partition("=")
                    if name == self.cookie:
                        found.append(value)
        q = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
        for t in q.get("token", []):
            found.append(t)
            from_query = True
        return found, from_query

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            await self.app(scope, receive, send)
            return
        if scope["type"] != "http":
            return  # no websockets here: close without accepting
        set_cookie = False
        if scope["method"] not in ("GET", "HEAD"):
            await _plain(send, 405, "method not allowed")
            return
        if self.check_host:
            host = ""
            for k, v in scope.get("headers", []):
                if k == b"host":
                    host = v.decode("latin-1")
            name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
            if not _is_loopback_host(name):
                await _plain(send, 403, "forbidden host")
                return
        if self.token is not None:
            given, from_query = self._given_tokens(scope)
            want = self.token.encode()
            ok = False
            for g in given:  # every candidate compared in constant time
                ok |= secrets.compare_digest(g.encode("utf-8", "replace"), want)
            if not ok:
                await _plain(send, 401, "a valid token is needed: open the URL the server printed")
                return
            set_cookie = from_query

        async def send_wrapped(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                headers = [h for h in message.get("headers", []) if h[0].lower() not in dict(_SECURITY_HEADERS)]
                headers += _SECURITY_HEADERS
                if set_cookie and self.token is not None:
                    headers.append((b"set-cookie", f"{self.cookie}={self.token}; HttpOnly; SameSite=Strict; "
                                                   f"Path=/".encode()))
                message = dict(message, headers=headers)
            await send(message)

        await self.app(scope, receive, send_wrapped)


async def _plain(send: Any, status: int, text: str) -> None:
    body = text.encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                            (b"content-length", str(len(body)).encode())] + _SECURITY_HEADERS})
    await send({"type": "http.response.body", "body": body})


class _Notifier:
    """Wakes the streams (in the event loop) when the feed appended items (in the polling thread)."""

    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self.event: asyncio.Event | None = None
        self.stopping: asyncio.Event | None = None
        self.clients = 0

    def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        self.event = asyncio.Event()
        self.stopping = asyncio.Event()

    def _wake(self) -> None:
        ev, self.event = self.event, asyncio.Event()
        if ev is not None:
            ev.set()

    def notify(self) -> None:  # any thread
        loop = self.loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._wake)

    def stop(self) -> None:  # any thread
        loop = self.loop
        if loop is not None and not loop.is_closed() and self.stopping is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.stopping.set)
                loop.call_soon_threadsafe(self._wake)


def _int_param(value: str | None, default: int, low: int, high: int) -> int | None:
    if value is None or value == "":
        return default
    try:
        v = int(value)
    except ValueError:
        return None
    return v if low <= v <= high else None


def build_app(feed: RunFeed, token: str | None = None, *, cookie: str = TOKEN_COOKIE, check_host: bool = True,
              notifier: _Notifier | None = None) -> Any:
    """The ASGI app serving ``feed`` (wrapped in the security middleware)."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse
    from starlette.routing import Route

    assets = _load_assets()
    notifier = notifier or _Notifier()

    def asset(name: str) -> Response:
        hit = assets.get(name)
        if hit is None:
            return PlainTextResponse("not found", status_code=404)
        return Response(hit[0], media_type=hit[1])

    async def index(request: Request) -> Response:
        return asset("index.html")

    async def static(request: Request) -> Response:
        return asset(str(request.path_params.get("name", "")))

    async def favicon(request: Request) -> Response:
        return asset("icon.svg")

    def items(request: Request) -> Response:  # sync: starlette runs it in a thread (items are built from rows)
        start = _int_param(request.query_params.get("from"), 0, 0, 10**12)
        limit = _int_param(request.query_params.get("limit"), 10_000, 1, 20_000)  # built from rows: bounded
        if start is None or limit is None:
            return PlainTextResponse("from/limit must be non-negative integers", status_code=400)
        body = "[" + ",".join(feed.items_from(start, limit)) + "]"
        return Response(body, media_type="application/json")

    def window(request: Request) -> Response:
        i0 = _int_param(request.query_params.get("from"), 0, 0, 10**12)
        i1 = _int_param(request.query_params.get("to"), (i0 or 0) + 250, 0, 10**12)
        if i0 is None or i1 is None or i1 < i0:
            return PlainTextResponse("from/to must be non-negative integers, from <= to", status_code=400)
        return Response("[" + ",".join(feed.window(i0, i1)) + "]", media_type="application/json")

    def history(request: Request) -> Response:
        buckets = _int_param(request.query_params.get("buckets"), 1000, 1, 10_000)
        if buckets is None:
            return PlainTextResponse("buckets must be an integer from 1 to 10000", status_code=400)
        return Response(dumps(feed.history(buckets)), media_type="application/json")

    async def status(request: Request) -> Response:
        return JSONResponse({"items": len(feed), "steps": feed.n_steps, "clients": notifier.clients,
                             "run": feed.root.name, "finished": feed.finished})

    async def stream(request: Request) -> Response:
        resume = request.query_params.get("from") or request.headers.get("last-event-id")
        start = _int_param(resume, 0, 0, 10**12)
        tail = _int_param(request.query_params.get("tail"), -1, 0, 10**12)
        block = _int_param(request.query_params.get("block"), 1, 1, 10**6)
        if start is None or tail is None or block is None:
            return PlainTextResponse("from, tail and block must be non-negative integers", status_code=400)

        # all: every item from `start`; a page's first connection (tail=K) follows the last K steps of a run
        # once it is read (before that, and with tail=0, the meta/status items only): a long run is not sent
        # whole, a page that falls behind jumps to the last steps again, and after a reset it gets all of the
        # new run
        mode = "all" if resume or tail < 0 else "ctrl" if tail == 0 else "wait"
        lag_max = 2 * max(tail, block)

        async def events():
            nonlocal mode
            pos, prelude, first, base = start, [], 0, feed.log_base
            if mode == "wait" and feed.caught_up:
                mode = "tail"
                pos, prelude, first = await asyncio.to_thread(feed.tail, tail, block)
            elif mode != "all":
                pos, prelude = len(feed), feed.current()
            notifier.clients += 1
            try:
                yield "retry: 1000\n\n"
                if prelude:
                    yield f"event: items\ndata: [{','.join(prelude)}]\n\n"
                while notifier.stopping is None or not notifier.stopping.is_set():
                    if (mode == "wait" and feed.caught_up) or (mode == "tail" and feed.lag(pos) > lag_max):
                        mode, base = "tail", feed.log_base
                        pos, prelude, first = await asyncio.to_thread(feed.tail, tail, block)
                        if prelude:
                            yield f"event: items\ndata: [{','.join(prelude)}]\n\n"
                    if mode == "tail" and feed.log_base != base:  # the folder was written anew: all of the new run
                        mode, first = "all", 0
                    if mode in ("ctrl", "wait"):
                        batch, nxt, reset = feed.ctrl_from(pos)
                        if reset:
                            mode, first = "all", 0
                    else:
                        batch, nxt = await asyncio.to_thread(feed.entries_from, pos, _BATCH, first)
                    if nxt > pos:
                        pos = nxt
                        if batch:
                            yield f"id: {pos}\nevent: items\ndata: [{','.join(batch)}]\n\n"
                        continue
                    ev = notifier.event
                    if ev is None:
                        await asyncio.sleep(0.05)
                        continue
                    if len(feed) > pos:  # appended between the read and now
                        continue
                    try:
                        await asyncio.wait_for(ev.wait(), timeout=_HEARTBEAT_S)
                    except asyncio.TimeoutError:
                        yield ": keep-alive\n\n"
            finally:
                notifier.clients -= 1

        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"x-accel-buffering": "no"})

    @contextlib.asynccontextmanager
    async def lifespan(app: Any):
        notifier.start()
        feed.add_listener(notifier.notify)
        try:
            yield
        finally:
            feed.remove_listener(notifier.notify)
            if notifier.stopping is not None:
                notifier.stopping.set()

    routes = [Route("/", index), Route("/static/{name}", static), Route("/favicon.ico", favicon),
              Route("/api/stream", stream), Route("/api/items", items), Route("/api/status", status),
              Route("/api/window", window), Route("/api/history", history)]
    app = Starlette(routes=routes, lifespan=lifespan)
    app.state.notifier = notifier
    return _Guard(app, token, cookie, check_host)


class ServerHandle:
    """A running server (:func:`serve_run`): ``url`` (with the token when one is needed), ``stop()``."""

    def __init__(self, url: str, host: str, port: int, token: str | None, feed: RunFeed, server: Any,
                 thread: threading.Thread, poller: threading.Thread, stop_event: threading.Event,
                 notifier: _Notifier) -> None:
        self.url, self.host, self.port, self.token, self.feed = url, host, port, token, feed
        self._server, self._thread, self._poller, self._stop = server, thread, poller, stop_event
        self._notifier = notifier

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving (open streams are ended) and the folder's polling; returns when both have stopped."""
        self._stop.set()
        self._notifier.stop()
        self._server.should_exit = True
        self._thread.join(timeout)
        self._poller.join(timeout)

    def __enter__(self) -> "ServerHandle":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"ServerHandle({self.url!r}, running={self.running})"


_BUSY = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\ncontent-length: 21\r\n"
         b"connection: close\r\n\r\ntoo many connections\n")


def guarded_protocol(header_timeout: float = HEADER_TIMEOUT_S, max_connections: int = MAX_CONNECTIONS) -> type:
    """uvicorn's HTTP/1.1 protocol (h11) with a header timeout and a connection cap, for ``Config(http=...)``.

    uvicorn has neither: a connection that sends nothing, or its headers a byte at a time, is held forever
    (its keep-alive timeout starts only after a response). Here every connection must complete a request's
    headers within ``header_timeout`` seconds of connecting, and again of the end of each response it is
    kept alive for; a connection in the middle of a request or a response (a stream) is never cut. A
    connection beyond ``max_connections`` open at once is answered ``503`` and closed at once.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class GuardedH11Protocol(H11Protocol):
        refused = False
        header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: Any) -> None:  # type: ignore[override]
            if len(self.connections) >= max_connections:
                self.refused = True
                transport.write(_BUSY)
                transport.close()
                return
            super().connection_made(transport)
            self._arm()

        def _arm(self) -> None:
            self._disarm()
            self.header_timer = self.loop.call_later(header_timeout, self._header_timeout)

        def _disarm(self) -> None:
            if self.header_timer is not None:
                self.header_timer.cancel()
                self.header_timer = None

        def _header_timeout(self) -> None:
            self.header_timer = None
            # their IDLE: no request's headers since the connection opened or the last response ended; our
            # DONE: the response is over and the client still sends (a slow body). A response being sent
            # (a stream) or a request being answered is left alone.
            waiting = self.conn.their_state is h11.IDLE or self.conn.our_state is h11.DONE
            if waiting and not self.transport.is_closing():
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            if not self.refused:
                super().data_received(data)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # kept alive: the next request's headers have the same time

        def eof_received(self) -> None:
            if not self.refused:
                super().eof_received()

        def connection_lost(self, exc: Exception | None) -> None:
            if self.refused:
                return
            self._disarm()
            super().connection_lost(exc)

    return GuardedH11Protocol


def _bind(host: str, port: int) -> socket.socket:
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, proto=socket.IPPROTO_TCP)
    if not infos:
        raise OSError(f"cannot resolve {host!r}")
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(128)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock


def _poll_loop(feed: RunFeed, stop: threading.Event, poll_s: float) -> None:
    while not stop.is_set():
        t0 = time.monotonic()
        try:
            feed.poll()
        except Exception as exc:  # noqa: BLE001 - keep serving what is there; say what went wrong
            feed.problems["feed"] = f"reading the run folder failed: {type(exc).__name__}: {exc}"[:300]
        stop.wait(max(0.0, poll_s - (time.monotonic() - t0)))


def serve_run(run_dir: str | Path, host: str = DEFAULT_HOST, port: int = 0, token: str | None = None,
              open_browser: bool = False, *, poll_s: float = POLL_S, must_exist: bool = True,
              spec_lookup: Any = None, start_timeout: float = 15.0, header_timeout: float = HEADER_TIMEOUT_S,
              max_connections: int = MAX_CONNECTIONS) -> ServerHandle:
    """Serve the page for ``run_dir`` in background threads; returns a :class:`ServerHandle`.

    ``port`` 0 picks a free port. ``host`` other than ``127.0.0.1`` needs a token: ``token`` or, when
    ``None``, a random one (in ``handle.url`` and ``handle.token``). A token given with ``127.0.0.1`` is
    checked too. ``must_exist=False`` serves a folder that a live run has not created yet (the page waits
    for its ``run.json``). ``open_browser`` opens the URL in the default browser. ``header_timeout`` and
    ``max_connections``: see :func:`guarded_protocol`. Binding errors are ``OSError`` (``socket.gaierror``
    for a host that does not resolve).
    """
    run_dir = Path(run_dir)
    if must_exist and not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a run folder (no such directory)")
    if not isinstance(host, str) or not host:
        raise ValueError(f"host must be an address, got {host!r}")
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port must be an integer from 0 to 65535, got {port!r}")
    if token is not None and (not isinstance(token, str) or len(token) < 8 or not token.isprintable()
                              or any(c in token for c in " ;,&=#%")):
        raise ValueError("token must be at least 8 printable characters without spaces or ; , & = # %")
    if not (isinstance(header_timeout, (int, float)) and 0 < header_timeout <= 3600):
        raise ValueError(f"header_timeout must be a number of seconds from 0 to 3600, got {header_timeout!r}")
    if isinstance(max_connections, bool) or not isinstance(max_connections, int) or max_connections < 1:
        raise ValueError(f"max_connections must be a positive integer, got {max_connections!r}")
    if host != DEFAULT_HOST and token is None:
        token = secrets.token_urlsafe(24)
    import uvicorn

    feed = RunFeed(run_dir, spec_lookup)
    sock = _bind(host, port)
    actual_port = sock.getsockname()[1]
    notifier = _Notifier()
    app = build_app(feed, token, cookie=f"{TOKEN_COOKIE}_{actual_port}", check_host=token is None,
                    notifier=notifier)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on", ws="none",
                            http=guarded_protocol(header_timeout, max_connections), timeout_graceful_shutdown=1,
                            timeout_keep_alive=5)
    server = uvicorn.Server(config)
    stop = threading.Event()
    _warm_up()
    feed.poll()  # the first items are there before the first client
    poller = threading.Thread(target=_poll_loop, args=(feed, stop, poll_s), name="xaiframe-view-poll", daemon=True)

    def run() -> None:
        try:
            server.run(sockets=[sock])
        finally:
            stop.set()
            sock.close()

    thread = threading.Thread(target=run, name="xaiframe-view-server", daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    if not server.started:
        stop.set()
        server.should_exit = True
        thread.join(2)
        raise RuntimeError(f"the server did not start on {host}:{actual_port}")
    poller.start()
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{actual_port}/" + (f"?token={urllib.parse.quote(token)}" if token else "")
    handle = ServerHandle(url, host, actual_port, token, feed, server, thread, poller, stop, notifier)
    if open_browser:
        threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()
    return handle


def _warm_up() -> None:
    """Import what the feed needs once, before serving (so the first poll of a live run is not 2 s late)."""
    with contextlib.suppress(Exception):  # lazy on purpose: this function exists to pay these imports early
        import xaiframe.viz.counterfactual  # noqa: F401
        import xaiframe.viz.data  # noqa: F401
        import xaiframe.viz.tree  # noqa: F401

