"""The live page on long runs (issue 23 item 3): what the server and the page hold is bounded, not the run.

Issue 23: the page held every item of a run and took 19 s and 220 MB to load a 10 000-step single-method
run; a day-long one (864 000 steps at 10 Hz) did not load. Asserted here is the bounded behaviour, in sizes
and counts, never a time (``benchmarks/bench_live_page.py`` measures the seconds): the server keeps an index
of the rows and builds items when they are asked for; a page's stream of a long run starts at its last
steps; the page holds a window of blocks of steps plus the run downsampled. The page's own scripts are run
in node (``tests/page_harness.js``, skipped without node) against a real server on 127.0.0.1.
"""
from __future__ import annotations

import csv
import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("starlette")

from test_server import ACTIONS, FEATURES, FakeRun, SSEClient, _get, _steps  # noqa: E402

from xaiframe.run.records import read_run  # noqa: E402
from xaiframe.server import serve_run  # noqa: E402
from xaiframe.server.feed import ITEM_CACHE, MAX_WINDOW, RunFeed  # noqa: E402
from xaiframe.server.tailer import CsvTail, parse_flags, parse_floats, parse_ints, scan_rows  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
STATIC = REPO / "xaiframe" / "server" / "static"
HARNESS = REPO / "tests" / "page_harness.js"
NODE = shutil.which("node")
BLOCK, MAX_BLOCKS = 250, 12  # store.js


def _long_run(root: Path, n: int, live: bool = False, untrusted_every: int = 37) -> FakeRun:
    """``n`` steps written with the runner's writers, in big writes (the rows are the writers' own)."""
    r = FakeRun(root, live=live)
    recs, traj = [], []
    for s in range(n):
        text, (x, a) = r.row(s, untrusted=(s % untrusted_every == 5))
        recs.append(text)
        traj.append((s, x, a))
        if len(recs) == 5000 or s == n - 1:
            r.rec.write_text("".join(recs))
            for k, x_, a_ in traj:
                r.traj.write(0, k, k * 0.05, -1.0, x_, a_)
            recs, traj = [], []
    return r


def _read_all(feed: RunFeed) -> None:
    for _ in range(1000):
        feed.poll()
        if feed.caught_up and not json.loads(feed.current()[-1])["waiting_records"]:
            return
    raise AssertionError("the feed did not read the run")


@pytest.fixture(scope="module")
def long_run(tmp_path_factory):
    return _long_run(tmp_path_factory.mktemp("long") / "run", 20_000)


# --------------------------------------------------------------------------- rows found in bulk
def test_scan_rows_finds_what_the_row_reader_finds():
    header = ["a", "b", "c"]
    lines = [b'1,"x, y",3', b'2,"say ""hi"", ok",4', b'3,"""",5', b"", b"4,5", b"5,6,7,8", b'6,"open,7',
             b"7,\xff,9", b"8,,\r", b'9,"a\r",1\r', b"10,b,c"]
    buf = b"\n".join(lines) + b"\n"
    starts, lengths, good, fields, bad = scan_rows(buf, 3, [0, 1, 2])
    # what CsvTail (csv.reader, one line at a time) keeps
    expected = []
    for raw in lines:
        try:
            text = raw.rstrip(b"\r").decode("utf-8")
        except UnicodeDecodeError:
            continue
        if text and len(row := next(csv.reader([text]))) == 3:
            expected.append(row)
    got = []
    for k in range(len(fields[0][0])):
        cells = [bytes(buf[lo[k]:hi[k]]).decode() for lo, hi in fields]
        got.append([c[1:-1].replace('""', '"') if c.startswith('"') else c for c in cells])
    assert got == [row for row in expected if row != ["6", "open,7"]]  # an unbalanced quote is not a row here
    assert bad == 4 and len(starts) == len(lines) - 1  # the empty line is skipped, not bad
    assert [bytes(buf[s:s + n]) for s, n in zip(starts[:2], lengths[:2])] == [lines[0] + b"\n", lines[1] + b"\n"]
    b = b"12,3.0,,x,7, 5\n"
    lo, hi = np.array([0, 3, 7, 8, 10, 12]), np.array([2, 6, 7, 9, 11, 14])
    assert parse_ints(b, lo, hi).tolist() == [12, 3, -1, -1, 7, 5]
    assert np.array_equal(parse_floats(b, lo, hi), [12.0, 3.0, np.nan, np.nan, 7.0, 5.0], equal_nan=True)
    assert parse_flags(b, lo, hi).tolist() == [0, 0, 0, ord("x"), ord("7"), 0]


def test_bulk_index_agrees_with_the_row_tail(long_run):
    feed = RunFeed(long_run.root)
    _read_all(feed)
    tail = CsvTail(long_run.root, long_run.root / "trajectory.csv")
    rows = []
    while True:
        got, _ = tail.poll()
        if not got:
            break
        rows += got
    assert feed.n_steps == len(rows) == 20_000
    got = [json.loads(t) for t in feed.window(12_345, 12_350)]
    steps = [it for it in got if it["type"] == "step"]
    assert [it["i"] for it in steps] == list(range(12_345, 12_350))
    col = {c: k for k, c in enumerate(tail.header)}
    for it in steps:
        row = rows[it["i"]]
        assert it["s"] == int(row[col["step"]]) and it["x"] == [float(row[col[f]]) for f in FEATURES]


# --------------------------------------------------------------------------- the server holds an index
def test_feed_holds_an_index_not_the_items(long_run):
    """Before: every item's JSON was built and kept (20 000 steps: 40 002 items, ~40 MB). Now: nothing is
    built until it is asked for, and what is kept is bounded."""
    feed = RunFeed(long_run.root)
    _read_all(feed)
    mem = feed.memory()
    assert mem["steps"] == 20_000 and mem["entries"] >= 40_000
    assert mem["items"] == 0  # a backlog is indexed, not built
    assert mem["index_bytes"] / mem["steps"] < 250  # bytes per step of the index and the log
    for i0 in range(0, 20_000, 1_000):
        feed.window(i0, i0 + 250)
    assert feed.memory()["items"] <= ITEM_CACHE
    assert len([t for t in feed.window(0, 10**9) if '"type":"step"' in t]) == MAX_WINDOW


def test_window_and_history_are_the_records(long_run):
    meta, traj, recs = read_run(long_run.root)
    lmt = recs["lmt"]
    feed = RunFeed(long_run.root)
    _read_all(feed)
    items = [json.loads(t) for t in feed.window(7_000, 7_250)]
    steps = {it["i"]: it for it in items if it["type"] == "step"}
    got = [it for it in items if it["type"] == "rec"]
    assert sorted(steps) == list(range(7_000, 7_250))
    carry = [it for it in got if it["i"] < 7_000]
    assert [it["i"] for it in carry] == list(range(6_992, 7_000))  # the records just before the window
    own = [it for it in got if it["i"] >= 7_000]
    assert [it["i"] for it in own] == list(range(7_000, 7_250))
    for it in own[:20]:
        row = lmt[lmt["step"] == it["s"]].iloc[0]
        assert it["lat"] == row["latency_s"] and it["trusted"] is bool(row["trusted"] == 1)
        assert steps[it["i"]]["a"] == [traj["action.torque"].iloc[it["i"]]]
    h = feed.history(1000)
    m = h["methods"]["lmt"]
    assert h["n"] == 20_000 and h["buckets"] == 1000 and sum(m["count"]) == 20_000
    assert sum(m["untrusted"]) == int((lmt["trusted"] == 0).sum()) > 0
    assert max(v for v in m["max"] if v is not None) == pytest.approx(lmt["latency_s"].max(), rel=1e-6)
    assert feed.history(50)["buckets"] == 50 and sum(feed.history(50)["methods"]["lmt"]["count"]) == 20_000


# --------------------------------------------------------------------------- the stream of a page
def test_stream_of_a_long_run_starts_at_its_last_steps(tmp_path):
    r = _long_run(tmp_path / "run", 3_000, live=True)
    with serve_run(r.root, poll_s=0.02) as h:
        c = SSEClient("127.0.0.1", h.port, "?tail=250&block=250")
        assert c.wait_for(lambda items: len(_steps(items)) == 250, 60)
        kinds = [it["type"] for it in c.items]
        assert kinds[:3] == ["meta", "status", "tail"] and c.items[2]["from"] == 2_750
        assert [it["i"] for it in c.items if it["type"] == "step"] == list(range(2_750, 3_000))
        carry = [it["i"] for it in c.items[3:] if it["type"] == "rec" and it["i"] < 2_750]
        assert carry == list(range(2_742, 2_750))
        for s in range(3_000, 3_010):  # the run goes on: the new steps follow
            r.step(s)
        assert c.wait_for(lambda items: _steps(items)[-1:] == [3_009], 60)
        assert len(c.items) < 700  # not the 6 000 items of the whole run
        c.close()
        only = SSEClient("127.0.0.1", h.port, "?tail=0")  # a finished run's page: the meta and status only
        r.finish()
        assert only.wait_for(lambda items: any(it["type"] == "status" and it["finished"] for it in items), 60)
        assert {it["type"] for it in only.items} <= {"meta", "status"}
        only.close()
        status, body, _ = _get(h.url + "api/window?from=100&to=90")
        assert status == 400
        status, body, _ = _get(h.url + "api/history?buckets=100")
        assert status == 200 and json.loads(body)["n"] == 3_010
        assert json.loads(_get(h.url + "api/status")[1])["finished"] is True
        for name in ("store.js", "scene.js", "timeline.js", "app.js"):
            assert _get(h.url + "static/" + name)[0] == 200


def test_a_page_following_the_last_steps_gets_all_of_a_new_run(tmp_path):
    r = _long_run(tmp_path / "run", 3_000)
    with serve_run(r.root, poll_s=0.02) as h:
        c = SSEClient("127.0.0.1", h.port, "?tail=250&block=250")
        assert c.wait_for(lambda items: len(_steps(items)) == 250, 60)
        for p in (r.root / "trajectory.csv", r.root / "records" / "lmt.csv"):
            p.unlink()
        r2 = FakeRun(r.root)  # --overwrite: a new run in the same folder, from step 0
        for s in range(3):
            r2.step(s)
        assert c.wait_for(lambda items: any(it["type"] == "reset" for it in items) and
                          _steps(items[[it["type"] for it in items].index("reset"):]) == [0, 1, 2], 60)
        c.close()


# --------------------------------------------------------------------------- the page itself (in node)
needs_node = pytest.mark.skipif(NODE is None, reason="node is not installed (the page's scripts run in it)")


def _page(url: str, scenario: str, tmp_path: Path, timeout: float = 300) -> dict:
    script = tmp_path / "scenario.js"
    script.write_text(scenario)
    r = subprocess.run([NODE, "--expose-gc", str(HARNESS), url, str(STATIC), str(script)], capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


@needs_node
def test_page_holds_a_window_of_a_long_run(long_run, tmp_path):
    """Seeking across a 20 000-step run: the page shows each step's numbers and holds at most 12 blocks."""
    meta, traj, recs = read_run(long_run.root)
    targets = [0, 19_999, 10_000, 250, 249, 3_333, 15_000, 7_777, 18_001, 500, 12_345, 5, 16_666, 9_999]
    scenario = f"""
        await h.wait(() => xai.snapshot().cur >= 0 && xai.renders > 0);
        const out = {{shown: [], held: []}};
        for (const j of {targets}) {{
          xai.seek(j);
          await h.wait(() => xai.snapshot().cur === j && h.text("position").startsWith((j + 1) + " /"));
          out.shown.push(xai.snapshot());
          out.held.push(xai.held());
        }}
        await h.wait(() => xai.histories > 0);
        Object.assign(out, {{items: xai.items, windows: xai.windows, errors: xai.errors, heap: h.heap(),
                             position: h.text("position")}});
        return out;
    """
    with serve_run(long_run.root) as h:
        out = _page(h.url, scenario, tmp_path)
    assert out["errors"] == []
    for j, snap in zip(targets, out["shown"]):
        row = traj.iloc[j]
        assert snap["step"] == str(int(row["step"])), j
        assert snap["methods"]["lmt"]["explains"] == str(j)
        assert float(snap["state"][2]) == pytest.approx(row["theta_dot"], rel=1e-3, abs=1e-3)
    assert max(held["steps"] for held in out["held"]) <= MAX_BLOCKS * BLOCK
    assert max(held["blocks"] for held in out["held"]) <= MAX_BLOCKS
    # what it was sent: the blocks it asked for and the stream's last block, not the run's 40 000 items
    assert out["items"] <= (out["windows"] + 1) * (2 * BLOCK + 8) + 50
    assert out["windows"] <= 3 * len(targets)  # a step's block, and the one before or after it
    assert out["position"].endswith("/ 20000")


@needs_node
def test_page_follows_a_long_run_being_written(tmp_path):
    """A live run past the page's whole-run size: the page follows its newest steps from the tail block on."""
    r = _long_run(tmp_path / "run", 4_000, live=True)
    stop = threading.Event()

    def write() -> None:
        s = 4_000
        while not stop.is_set() and s < 4_600:
            r.step(s)
            s += 1
            time.sleep(0.005)

    scenario = """
        await h.wait(() => xai.snapshot().cur >= 0 && h.el("follow").checked);
        await h.wait(() => Number(xai.snapshot().step) >= 4300);
        const first = xai.shown[0];
        await h.wait(() => h.text("position").startsWith("4600 /") || Number(xai.snapshot().step) >= 4599, 120);
        return {first, last: xai.snapshot(), held: xai.held(), items: xai.items, errors: xai.errors,
                windows: xai.windows};
    """
    with serve_run(r.root, poll_s=0.02) as h:
        writer = threading.Thread(target=write, daemon=True)
        writer.start()
        try:
            out = _page(h.url, scenario, tmp_path)
        finally:
            stop.set()
            writer.join(30)
    assert out["errors"] == []
    assert out["first"] >= 3_750  # it started at the last block, not at step 0
    assert out["last"]["step"] == "4599" and out["last"]["methods"]["lmt"]["explains"] == "4599"
    assert out["held"]["steps"] <= MAX_BLOCKS * BLOCK
    # the last block, what followed, the blocks it asked for: not the 8 000 items before
    assert out["items"] <= (out["windows"] + 2) * (2 * BLOCK + 8) + 2 * 600 + 50 < 8_000
    assert out["windows"] <= 4


def test_small_runs_are_still_streamed_whole(tmp_path):
    """A short run (up to 1 500 steps) streams whole from step 0: every client sees every item, as before."""
    r = _long_run(tmp_path / "run", 300)
    with serve_run(r.root) as h:
        everything = json.loads(_get(h.url + "api/items")[1])
        c = SSEClient("127.0.0.1", h.port)
        assert c.wait_for(lambda items: len(items) >= len(everything), 60)
        assert c.items[:len(everything)] == everything
        c.close()
