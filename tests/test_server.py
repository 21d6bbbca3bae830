"""The live page's server (xaiframe.server): tokens, no path traversal, streams to many clients, tailing a run.

Every server here binds a loopback address (127.0.0.1, or 127.0.0.2 for the
token rule) and every client connects to it there; nothing else is reached.
Run folders are written with the real writers (xaiframe.run.records), a step at a
time, so "a run still being written" is exactly what a runner leaves on disk.
"""
from __future__ import annotations

import json
import os
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")

from xaiframe.core.explanation import AttributionExplanation  # noqa: E402
from xaiframe.run.records import RecordWriter, TrajectoryWriter, write_json  # noqa: E402
from xaiframe.run.folder import base_run_meta  # noqa: E402
from xaiframe.server import serve_run  # noqa: E402
from xaiframe.server.feed import RunFeed, clean_shapes  # noqa: E402
from xaiframe.server.tailer import CsvTail  # noqa: E402
from xaiframe.run.trust import Assessment  # noqa: E402

FEATURES, ACTIONS = ("x", "y", "theta_dot"), ("torque",)


class _Domain:
    feature_names, action_names = FEATURES, ACTIONS
    feature_units, action_units = ("m", "m", "rad/s"), ("N·m",)
    state_low, state_high = np.array([-1.0, -1.0, -8.0]), np.array([1.0, 1.0, 8.0])
    action_low, action_high = np.array([-2.0]), np.array([2.0])


class FakeRun:
    """A pendulum run folder written step by step with the runner's writers (one surrogate method, ``lmt``)."""

    def __init__(self, root: Path, live: bool = False) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        meta = base_run_meta(_Domain(), env_name="pendulum", agent_name="test agent", seed=0,
                             control_period_s=0.05, trust_threshold=0.05)
        meta["methods"] = {"lmt": {"kind": "attribution", "tags": {"kind": "attribution", "surrogate": True}}}
        if live:
            meta["live"] = {"period_s": 0.05, "speed": 1.0}
        self.meta = meta
        write_json(root / "run.json", meta)
        self.traj = TrajectoryWriter(root / "trajectory.csv", FEATURES, ACTIONS)
        self.rec = RecordWriter(root / "records" / "lmt.csv", "lmt", "attribution", FEATURES, ACTIONS, surrogate=True,
                                live=live)
        self.live = live

    def row(self, s: int, untrusted: bool = False) -> tuple[str, list]:
        th = 0.1 * s
        x = np.array([np.cos(th), np.sin(th), 0.5 - 0.01 * s])
        a = np.array([np.clip(np.sin(0.3 * s) * 2, -2, 2)])
        attr = np.array([[0.5, -0.3, 0.2]]) * (1 + 0.01 * s)
        pred = a + (0.5 if untrusted else 0.01)
        expl = AttributionExplanation("lmt", x, attr, np.array([0.0]), FEATURES, ACTIONS, prediction=pred,
                                      extras={"leaf": 3, "path": [{"node": 0, "feature": "theta_dot", "threshold": 0.1,
                                                                    "went_left": False}],
                                              "coef": [[0.1, 0.2, 0.3]], "intercept": [0.5]})
        gap = pred - a
        pct = np.abs(gap) / 4.0 * 100
        ass = Assessment(gap, pct, not untrusted, f"torque off by {pct[0]:.1f} % of range (threshold 5 %)"
                         if untrusted else "")
        live = (time.time_ns(), 0.004, 0, os.getpid()) if self.live else None
        now = time.time_ns()
        text = self.rec.format_row(0, s, s * 0.05, now, now + 1000, 1e-4, x, a, expl, assessment=ass, live=live)
        return text, [x, a]

    def step(self, s: int, untrusted: bool = False) -> None:
        text, (x, a) = self.row(s, untrusted)
        self.rec.write_text(text)
        self.traj.write(0, s, s * 0.05, -1.0, x, a)

    def finish(self) -> None:
        self.meta["finished"] = True
        write_json(self.root / "run.json", self.meta)


def _get(url: str, headers: dict | None = None, timeout: float = 5.0) -> tuple[int, bytes, dict]:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(), dict(exc.headers)


def _raw(host: str, port: int, target: str, extra: str = "") -> tuple[int, bytes]:
    """A request with the target exactly as given (urllib would normalise ``..`` and ``%2e``)."""
    with socket.create_connection((host, port), timeout=5) as s:
        s.sendall(f"GET {target} HTTP/1.1\r\nHost: {host}:{port}\r\nConnection: close\r\n{extra}\r\n".encode())
        data = b""
        while True:
            b = s.recv(65536)
            if not b:
                break
            data += b
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


class SSEClient:
    """Reads ``/api/stream`` in a thread and keeps every item (as parsed JSON)."""

    def __init__(self, host: str, port: int, query: str = "", headers: str = "") -> None:
        self.items: list[dict] = []
        self.status = None
        self.sock = socket.create_connection((host, port), timeout=10)
        self.sock.sendall(f"GET /api/stream{query} HTTP/1.1\r\nHost: {host}:{port}\r\n{headers}\r\n".encode())
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        buf = b""
        try:
            while True:
                b = self.sock.recv(65536)
                if not b:
                    return
                buf += b
                if self.status is None and b"\r\n\r\n" in buf:
                    head, _, buf = buf.partition(b"\r\n\r\n")
                    self.status = int(head.split()[1])
                while b"\n\n" in buf:
                    ev, _, buf = buf.partition(b"\n\n")
                    for line in ev.split(b"\n"):
                        # chunked transfer: chunk-size lines interleave; only data lines matter
                        line = line.strip(b"\r")
                        if line.startswith(b"data: "):
                            self.items.extend(json.loads(line[6:]))
        except (OSError, ValueError):
            return

    def wait_for(self, pred, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred(self.items):
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()


def _steps(items: list[dict]) -> list[int]:
    return [it["s"] for it in items if it["type"] == "step"]


@pytest.fixture
def run(tmp_path):
    r = FakeRun(tmp_path / "run")
    for s in range(10):
        r.step(s, untrusted=(s == 4))
    return r


# --------------------------------------------------------------------------- security
def test_token_required_off_127_0_0_1(run):
    with serve_run(run.root, host="127.0.0.2") as h:
        assert h.token and len(h.token) >= 24 and "token=" in h.url and h.url.startswith("http://127.0.0.2:")
        base = f"http://127.0.0.2:{h.port}"
        for path in ("/", "/static/app.js", "/api/items", "/api/status"):
            status, body, _ = _get(base + path)
            assert status == 401, path
            assert b"run.json" not in body and b"pendulum" not in body
        assert _get(base + "/api/items", {"X-Xaiframe-Token": "wrong-token-123"})[0] == 401
        assert _get(base + "/?token=" + h.token[:-1] + "x")[0] == 401
        # the stream too
        c = SSEClient("127.0.0.2", h.port)
        assert c.wait_for(lambda _: c.status is not None, 5) and c.status == 401
        c.close()
        # the right token: header, bearer, query (which sets the cookie), cookie
        status, body, _ = _get(base + "/api/items", {"X-Xaiframe-Token": h.token})
        assert status == 200 and json.loads(body)[0]["type"] == "meta"
        assert _get(base + "/api/status", {"Authorization": f"Bearer {h.token}"})[0] == 200
        status, body, headers = _get(h.url)
        assert status == 200 and b"<html" in body
        cookie = headers.get("set-cookie", "")
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
        assert _get(base + "/static/app.js", {"Cookie": cookie.split(";")[0]})[0] == 200
        c = SSEClient("127.0.0.2", h.port, "?token=" + urllib.parse.quote(h.token))
        assert c.wait_for(lambda items: len(_steps(items)) == 10)
        c.close()


def test_given_token_and_no_token_on_localhost(run):
    with serve_run(run.root, host="127.0.0.2", token="my-own-token-42") as h:
        assert h.token == "my-own-token-42"
        assert _get(f"http://127.0.0.2:{h.port}/api/status", {"X-Xaiframe-Token": "my-own-token-42"})[0] == 200
    with serve_run(run.root) as h:  # 127.0.0.1: no token, but the Host header must be loopback
        assert h.token is None and h.url == f"http://127.0.0.1:{h.port}/"
        assert _get(h.url + "api/status")[0] == 200
        assert _raw("127.0.0.1", h.port, "/api/status", "")[0] == 200
        with socket.create_connection(("127.0.0.1", h.port), timeout=5) as s:  # DNS rebinding: a foreign Host
            s.sendall(b"GET /api/items HTTP/1.1\r\nHost: evil.example:80\r\nConnection: close\r\n\r\n")
            assert b" 403 " in s.recv(4096).split(b"\r\n")[0] + b" "
        status, _, _ = _get(h.url + "api/items", timeout=5)
        assert status == 200
        # only GET
        req = urllib.request.Request(h.url + "api/items", data=b"x", method="POST")
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=5)
        assert e.value.code == 405
    with pytest.raises(ValueError):
        serve_run(run.root, token="short")


def test_no_path_traversal(run, tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET-CONTENT")
    # a records file that is a symlink out of the folder is never read
    os.symlink(secret, run.root / "records" / "evil.csv")
    with serve_run(run.root) as h:
        for target in ("/../run.json", "/static/../run.json", "/static/..%2frun.json", "/static/%2e%2e/run.json",
                       "/static/%2e%2e%2f%2e%2e%2fsecret.txt", "/%2e%2e/%2e%2e/secret.txt", "/run.json",
                       "/trajectory.csv", "/records/lmt.csv", "/static/" + str(secret), "//" + str(secret),
                       "/static//etc/passwd", "/static/%2Fetc%2Fpasswd", "/static/..\\..\\run.json",
                       "/static/app.js/../../run.json", "/api/items/../../run.json", "/records/evil.csv",
                       "/static/evil.csv", "/static/%00app.js", "/" + str(secret)):
            status, body = _raw("127.0.0.1", h.port, target)
            assert status in (400, 404), (target, status)
            assert b"TOP-SECRET" not in body and b"xaiframe-run" not in body and b"episode,step" not in body, target
        assert _raw("127.0.0.1", h.port, "/static/app.js")[0] == 200


def test_symlinked_files_out_of_the_folder_are_refused(tmp_path):
    r = FakeRun(tmp_path / "run")
    for s in range(3):
        r.step(s)
    outside = FakeRun(tmp_path / "other")
    for s in range(5):
        outside.step(s)
    (r.root / "trajectory.csv").unlink()
    os.symlink(outside.root / "trajectory.csv", r.root / "trajectory.csv")
    feed = RunFeed(r.root)
    feed.poll()
    items = [json.loads(t) for t in feed.items_from(0, 1000)]
    assert not _steps(items)
    status = [it for it in items if it["type"] == "status"][-1]
    assert any("outside the run folder" in p for p in status["problems"])
    # a FIFO is not read (it would block)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    rows, _ = CsvTail(tmp_path, fifo).poll()
    assert rows == []


# --------------------------------------------------------------------------- tailing
def test_partial_last_row_is_held_back(tmp_path):
    r = FakeRun(tmp_path / "run")
    for s in range(3):
        r.step(s)
    text, (x, a) = r.row(3, untrusted=True)
    cut = len(text) // 2
    r.rec.write_text(text[:cut])  # an explanation half written
    r.traj.write(0, 3, 0.15, -1.0, x, a)
    feed = RunFeed(r.root)
    feed.poll()
    items = [json.loads(t) for t in feed.items_from(0, 1000)]
    recs = [it for it in items if it["type"] == "rec"]
    assert [it["s"] for it in recs] == [0, 1, 2] and _steps(items) == [0, 1, 2, 3]
    assert [it for it in items if it["type"] == "status"][-1]["held_back"] == 1
    r.rec.write_text(text[cut:-1])  # all but the line end
    feed.poll()
    assert [json.loads(t)["s"] for t in feed.items_from(0, 1000) if '"type":"rec"' in t] == [0, 1, 2]
    r.rec.write_text(text[-1:])
    feed.poll()
    recs = [json.loads(t) for t in feed.items_from(0, 1000) if '"type":"rec"' in t]
    assert [it["s"] for it in recs] == [0, 1, 2, 3]
    assert recs[-1]["trusted"] is False and recs[-1]["label"] == "UNTRUSTED: lmt off by 12 % of range on torque"
    assert recs[-1]["groups"] == pytest.approx([0.8, 0.2])  # pendulum groups: Angle (x, y), Angular velocity


def test_records_wait_for_their_trajectory_row(tmp_path):
    r = FakeRun(tmp_path / "run")
    text, (x, a) = r.row(0)
    r.rec.write_text(text)  # the offline runner writes a step's records first
    feed = RunFeed(r.root)
    feed.poll()
    assert not [t for t in feed.items_from(0, 100) if '"type":"rec"' in t]
    r.traj.write(0, 0, 0.0, -1.0, x, a)
    feed.poll()
    rec = [json.loads(t) for t in feed.items_from(0, 100) if '"type":"rec"' in t]
    assert len(rec) == 1 and rec[0]["i"] == 0 and rec[0]["rules"]["chains"][0]["path"][0]["f"] == "theta_dot"


def test_scene_shapes_are_checked():
    shapes, dropped = clean_shapes([
        {"type": "line", "x1": 0, "y1": 0, "x2": 1, "y2": float("nan")},          # non-finite: dropped
        {"type": "script", "x": 0},                                                 # unknown type: dropped
        {"type": "text", "x": 0, "y": 0, "text": "<img src=x onerror=alert(1)>", "fill": "red;x:url(evil)"},
        {"type": "circle", "cx": 0, "cy": 0, "r": 1, "role": "agent", "onclick": "x", "stroke": "#123456"},
    ])
    assert dropped == 2 and len(shapes) == 2
    assert shapes[0]["text"] == "<img src=x onerror=alert(1)>" and "fill" not in shapes[0]  # text stays text
    assert shapes[1] == {"type": "circle", "cx": 0.0, "cy": 0.0, "r": 1.0, "role": "agent", "stroke": "#123456"}


def test_environment_without_scene_gets_none(run):
    class Spec:  # an outside plugin's environment: groups, no scene
        feature_groups = {}
        scene = None
        scene_shapes = None

    feed = RunFeed(run.root, spec_lookup=lambda name: Spec())
    feed.poll()
    items = [json.loads(t) for t in feed.items_from(0, 1000)]
    assert items[0]["type"] == "meta" and items[0]["scene"] is None
    assert items[0]["groups"] == [["x", ["x"]], ["y", ["y"]], ["theta_dot", ["theta_dot"]]]
    assert all("shapes" not in it for it in items if it["type"] == "step")


# --------------------------------------------------------------------------- streams
def test_run_being_written_streams_new_rows_to_five_clients(tmp_path):
    r = FakeRun(tmp_path / "run", live=True)
    r.step(0)
    with serve_run(r.root, poll_s=0.02) as h:
        clients = [SSEClient("127.0.0.1", h.port) for _ in range(5)]
        assert all(c.wait_for(lambda items: _steps(items) == [0]) for c in clients)
        t_written = {}
        for s in range(1, 40):
            r.step(s, untrusted=(s == 20))
            t_written[s] = time.monotonic()
            time.sleep(0.01)
        r.finish()
        for c in clients:
            assert c.wait_for(lambda items: _steps(items) == list(range(40))
                              and sum(it["type"] == "rec" for it in items) == 40
                              and any(it["type"] == "status" and it["finished"] for it in items)), \
                (_steps(c.items)[-3:], len(c.items))
        first = clients[0].items
        for c in clients[1:]:
            assert c.items == first  # the same stream, item for item
        rec20 = [it for it in first if it["type"] == "rec" and it["s"] == 20][0]
        assert rec20["trusted"] is False and rec20["stale"] == 0.004 and rec20["ready"] == 20
        for c in clients:
            c.close()


def test_client_that_disconnects_does_not_stop_server_or_run(tmp_path):
    r = FakeRun(tmp_path / "run", live=True)
    r.step(0)
    with serve_run(r.root, poll_s=0.02) as h:
        quitter = SSEClient("127.0.0.1", h.port)
        stayer = SSEClient("127.0.0.1", h.port)
        assert quitter.wait_for(lambda items: _steps(items) == [0])
        quitter.close()  # gone mid-stream
        # and one that connects and vanishes without reading anything
        s = socket.create_connection(("127.0.0.1", h.port))
        s.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{h.port}\r\n\r\n".encode())
        s.close()
        for k in range(1, 20):
            r.step(k)  # the run goes on
            time.sleep(0.01)
        assert stayer.wait_for(lambda items: _steps(items) == list(range(20)))
        assert h.running
        late = SSEClient("127.0.0.1", h.port)
        assert late.wait_for(lambda items: _steps(items) == list(range(20)))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:  # the server noticed the two that left
            if json.loads(_get(h.url + "api/status")[1])["clients"] == 2:
                break
            time.sleep(0.05)
        assert json.loads(_get(h.url + "api/status")[1])["clients"] == 2
        stayer.close()
        late.close()


def test_resume_from_last_event_id_and_reset(tmp_path):
    r = FakeRun(tmp_path / "run")
    for s in range(5):
        r.step(s)
    with serve_run(r.root, poll_s=0.02) as h:
        everything = json.loads(_get(h.url + "api/items")[1])
        c = SSEClient("127.0.0.1", h.port, headers="Last-Event-ID: 3\r\n")
        assert c.wait_for(lambda items: len(items) == len(everything) - 3)
        assert c.items == everything[3:]
        c.close()
        # the folder written anew (overwrite): a reset item, then the new run
        for p in (r.root / "trajectory.csv", r.root / "records" / "lmt.csv"):
            p.unlink()
        r2 = FakeRun(r.root)
        r2.step(0)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            items = json.loads(_get(h.url + "api/items")[1])
            if any(it["type"] == "reset" for it in items) and _steps(items)[-1:] == [0] and \
                    items[-1]["type"] in ("rec", "status", "step"):
                break
            time.sleep(0.05)
        kinds = [it["type"] for it in items]
        assert "reset" in kinds
        after = items[kinds.index("reset"):]
        assert _steps(after) == [0]


def test_view_command_prints_the_url(run, capsys):
    import argparse

    from xaiframe.cli import view as commands
    from xaiframe.cli.parser import add_serve_options, view_options

    p = argparse.ArgumentParser()
    view_options(p)
    args = p.parse_args([str(run.root), "--host", "127.0.0.2"])
    assert commands.run_view(argparse.Namespace(**{**vars(args), "run_dir": run.root / "nope"})) == 2
    live = argparse.ArgumentParser()
    add_serve_options(live)
    assert commands.start_for_live(run.root, live.parse_args([])) is None
    h = commands.start_for_live(run.root / "not-yet", live.parse_args(["--serve", "--port", "0"]))
    try:
        assert h.url.startswith("http://127.0.0.1:") and "live page at" in capsys.readouterr().err
    finally:
        h.stop()


# --------------------------------------------------------------------------- slow and half-open clients
def _closed_by_server(s: socket.socket, timeout: float) -> bytes | None:
    """What the server sent before closing ``s`` (``None``: still open after ``timeout`` seconds)."""
    s.settimeout(timeout)
    got = b""
    try:
        while True:
            b = s.recv(4096)
            if not b:
                return got
            got += b
    except socket.timeout:
        return None
    except ConnectionResetError:
        return got


def test_half_open_connections_are_capped_and_timed_out(run):
    """Issue 23: 100 half-open connections were held forever. Now: at most max_connections at once (the rest
    get 503 and are closed), and each must complete its headers within header_timeout seconds."""
    with serve_run(run.root, header_timeout=5.0, max_connections=8) as h:  # 5 s: all 20 arrive before any times out
        socks = []
        for k in range(20):
            s = socket.create_connection(("127.0.0.1", h.port), timeout=5)
            if k % 2:
                s.sendall(b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # headers never finished
            socks.append(s)
            time.sleep(0.02)  # accepted one by one (the count is the server's, in its own thread)
        outcomes = [_closed_by_server(s, 60) for s in socks]
        assert all(o is not None for o in outcomes), "a connection was held open"
        busy = [o for o in outcomes if o.startswith(b"HTTP/1.1 503")]
        assert len(busy) == 12 and all(b"too many connections" in o for o in busy)
        assert [o for o in outcomes if not o.startswith(b"HTTP/1.1 503")] == [b""] * 8  # timed out: closed
        for s in socks:
            s.close()
        assert _get(h.url + "api/status")[0] == 200  # the server serves on


def test_kept_alive_connection_gets_the_header_timeout_again(run):
    with serve_run(run.root, header_timeout=2.0) as h:
        # a stream outlives the header timeout (it is a response, not a wait for headers)
        c = SSEClient("127.0.0.1", h.port)
        assert c.wait_for(lambda items: len(_steps(items)) == 10, 60)
        time.sleep(4.5)
        run.step(10)
        assert c.wait_for(lambda items: len(_steps(items)) == 11, 60)
        c.close()
        s = socket.create_connection(("127.0.0.1", h.port), timeout=5)
        s.sendall(f"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1:{h.port}\r\n\r\n".encode())
        first = b""
        while b'"run"' not in first:
            first += s.recv(4096)
        assert first.startswith(b"HTTP/1.1 200")
        s.sendall(b"GET /api/status HTTP/1.1\r\n")  # the next request, trickled and never finished
        assert _closed_by_server(s, 60) == b""
        s.close()
    with pytest.raises(ValueError, match="max_connections"):
        serve_run(run.root, max_connections=0)
    with pytest.raises(ValueError, match="header_timeout"):
        serve_run(run.root, header_timeout=0)


def test_defaults_of_the_guards():
    from xaiframe.server import app

    assert (app.HEADER_TIMEOUT_S, app.MAX_CONNECTIONS) == (10.0, 64)


@pytest.mark.parametrize("how", ["unresolvable host", "port in use"])
def test_view_exits_2_with_one_line_for_a_bad_address(run, how):
    """Issue 23 item 4: these were exit 1 (and the live --serve form said "[Errno 98]")."""
    import subprocess
    import sys

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        args = ["--host", "nosuch.invalid"] if how == "unresolvable host" else ["--port", str(busy.getsockname()[1])]
        r = subprocess.run([sys.executable, "-c", "import sys; from xaiframe.cli import main; sys.exit(main())",
                            "view", str(run.root), *args],
                           capture_output=True, text=True, timeout=120)
    finally:
        busy.close()
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("xaiframe view: error: "), r.stderr
    if how == "unresolvable host":
        assert "--host nosuch.invalid: no such address" in lines[0]
    else:
        assert f"--port {args[1]}: 127.0.0.1:{args[1]} is already in use; choose another port, or 0" in lines[0]
    assert "internal error" not in r.stderr and "Errno" not in r.stderr


def test_live_serve_says_the_same_line(run):
    import argparse

    from xaiframe.cli import view as commands
    from xaiframe.cli.parser import add_serve_options

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    p = argparse.ArgumentParser()
    add_serve_options(p)
    try:
        with pytest.raises(OSError) as info:
            commands.start_for_live(run.root, p.parse_args(["--serve", "--port", str(busy.getsockname()[1])]))
    finally:
        busy.close()
    assert str(info.value).startswith("--port ") and "already in use" in str(info.value)
