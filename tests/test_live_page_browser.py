"""The live page in a real headless browser (Debian's ``chromium``, driven over the Chrome DevTools protocol).

Two runs: the replay of a short recorded pendulum run (real ``lmt`` and
``cfe``, 40 steps), and a live pendulum run written while the page is open (a
real :class:`xaiframe.live.LiveSession` at 20 Hz when ``xaiframe.live``
imports, else rows appended at 20 Hz by the runner's writers). For both: the
page loads with no console errors and no failed requests, the shown step
advances, enough updates arrive, the numbers shown for a step are the
records', an untrusted step shows its label text, and a screenshot is not
blank. The live run also measures what the docs report: updates per
second, gaps in the shown steps, the delay from a row written to the row
shown, and how busy the browser's main thread is - measured and printed
(``-s``), not asserted: they move with the machine's load. What is asserted
is behaviour (the page advances, shows every step in order, shows the
records' numbers), each awaited with a generous timeout that ends as soon as
it happens.

Chromium listens for DevTools on 127.0.0.1 only (``--remote-debugging-port=0``,
the port read from its profile's ``DevToolsActivePort``); the page's server
binds 127.0.0.1. Skipped (with the reason) when chromium or websockets is
missing.
"""
from __future__ import annotations

import asyncio
import base64
import io
import json
import math
import os
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
websockets = pytest.importorskip("websockets", reason="websockets is needed to drive chromium (pip install websockets)")
pytest.importorskip("starlette")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")

from xaiframe.server import serve_run  # noqa: E402

#: the page's frame sizes: 1280 x 800, the smallest screen it is laid out for
WIDTH, HEIGHT = 1280, 800
#: how long the page may take to show something awaited on a loaded machine (seconds; well under 1 s idle)
PATIENCE_S = 60.0
#: what the live run's measurements were (read by the report of this work, printed with -s)
MEASURED: dict[str, float] = {}


# --------------------------------------------------------------------------- a minimal DevTools client
class Browser:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.profile = tmp / "profile"
        self.profile.mkdir(parents=True, exist_ok=True)
        (self.profile / "DevToolsActivePort").unlink(missing_ok=True)  # a stale one names a dead port
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--remote-debugging-port=0",
             "--remote-debugging-address=127.0.0.1", f"--user-data-dir={self.profile}", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--disable-default-apps", "--disable-extensions", "--mute-audio", "--hide-scrollbars",
             "--disable-features=Translate,MediaRouter,OptimizationHints", "--proxy-server=direct://",
             f"--window-size={WIDTH},{HEIGHT}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + PATIENCE_S
        while not port_file.is_file() or len(port_file.read_text().splitlines()) < 2:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.proc.stderr.read().decode(errors="replace")[-2000:] if self.proc.stderr else ""
                self.close()
                pytest.fail(f"chromium did not start its DevTools endpoint: {err}")
            time.sleep(0.05)
        self.port = int(port_file.read_text().splitlines()[0])

    def page_ws(self) -> str:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=10) as r:
            targets = json.loads(r.read())
        pages = [t for t in targets if t.get("type") == "page"]
        return pages[0]["webSocketDebuggerUrl"]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


class Page:
    """One DevTools session: ``call(method, **params)``, events collected into ``console``/``failed``."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.next_id = 0
        self.pending: dict[int, asyncio.Future] = {}
        self.console: list[str] = []
        self.failed: list[str] = []
        self.loaded = asyncio.Event()
        self.reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        async for raw in self.ws:
            msg = json.loads(raw)
            if "id" in msg:
                fut = self.pending.pop(msg["id"], None)
                if fut is not None and not fut.done():
                    fut.set_result(msg)
                continue
            m, p = msg.get("method"), msg.get("params", {})
            if m == "Runtime.exceptionThrown":
                self.console.append("exception: " + json.dumps(p.get("exceptionDetails", {}))[:500])
            elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert", "warning"):
                self.console.append(f"console.{p['type']}: " + json.dumps(p.get("args", []))[:500])
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") in ("error", "warning"):
                self.console.append("log: " + json.dumps(p["entry"])[:500])
            elif m == "Network.loadingFailed" and not p.get("canceled"):
                self.failed.append(json.dumps(p)[:500])
            elif m == "Network.responseReceived" and p.get("response", {}).get("status", 200) >= 400:
                self.failed.append(f"{p['response']['status']} {p['response'].get('url')}")
            elif m == "Page.loadEventFired":
                self.loaded.set()

    async def call(self, method: str, timeout: float = PATIENCE_S, **params):
        params = {k: v for k, v in params.items() if v is not None}
        self.next_id += 1
        fut = asyncio.get_running_loop().create_future()
        self.pending[self.next_id] = fut
        await self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        msg = await asyncio.wait_for(fut, timeout)
        if "error" in msg:
            raise RuntimeError(f"{method}: {msg['error']}")
        return msg.get("result", {})

    async def js(self, expr: str):
        r = await self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    async def key(self, key: str, code: str, keycode: int) -> None:
        for kind in ("keyDown", "keyUp"):
            await self.call("Input.dispatchKeyEvent", type=kind, key=key, code=code, windowsVirtualKeyCode=keycode,
                            nativeVirtualKeyCode=keycode, text=" " if key == " " and kind == "keyDown" else None)

    async def wait_js(self, expr: str, timeout: float = PATIENCE_S) -> object:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            v = await self.js(expr)
            if v:
                return v
            await asyncio.sleep(0.05)
        raise AssertionError(f"timed out waiting for {expr}: {await self.js('JSON.stringify(window.__xai && window.__xai.snapshot())')}")

    async def screenshot_std(self) -> tuple[float, int]:
        from PIL import Image

        png = base64.b64decode((await self.call("Page.captureScreenshot", format="png"))["data"])
        img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
        assert img.shape[:2] == (HEIGHT, WIDTH), img.shape
        flat = img.reshape(-1, 3)
        return float(flat.std()), len(np.unique(flat[:: max(1, len(flat) // 50000)].astype(np.uint8), axis=0))


async def _open(browser: Browser, url: str) -> tuple[Page, float]:
    ws = await websockets.connect(browser.page_ws(), max_size=None, ping_interval=None)
    page = Page(ws)
    for domain in ("Page", "Runtime", "Log", "Network", "Performance"):
        await page.call(f"{domain}.enable")
    await page.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1,
                    mobile=False)
    t0 = time.monotonic()
    await page.call("Page.navigate", url=url)
    await asyncio.wait_for(page.loaded.wait(), PATIENCE_S)
    return page, time.monotonic() - t0


def _fmt(v: float) -> str:
    """The page's number format: 4 significant digits, as JavaScript prints ``Number(v.toPrecision(4))``."""
    s = f"{float(v):.4g}"
    if "e" in s:
        m, e = s.split("e")
        return f"{m}e{'+' if int(e) >= 0 else '-'}{abs(int(e))}"
    return s


def _async(coro):
    return asyncio.run(coro)


# --------------------------------------------------------------------------- runs
@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """40 steps of the shipped pendulum agent explained by the real lmt and cfe (the shipped tree: fast)."""
    from xaiframe.plugins import get_environment, get_explainer
    from xaiframe.run.runner import run_explained

    spec = get_environment("pendulum")
    out = tmp_path_factory.mktemp("page") / "pendulum"
    explainers = {n: get_explainer(n)(**spec.explainer_defaults.get(n, {})) for n in ("lmt", "cfe")}
    run_explained(spec.make_env(), spec.load_agent(), explainers, out, max_steps=40, seed=0, fit_episodes=1,
                  env_name="pendulum", progress=False, log=lambda m: None)
    return out


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    b = Browser(tmp_path_factory.mktemp("chromium"))
    yield b
    b.close()


# --------------------------------------------------------------------------- replay
def test_replay_of_a_recorded_run(recorded_run, browser):
    from xaiframe.run.records import read_run
    from xaiframe.viz.data import compress_attributions
    from xaiframe_envs.scenes import PENDULUM_GROUPS

    meta, traj, records = read_run(recorded_run)
    lmt = records["lmt"]
    untrusted = lmt.loc[lmt["trusted"] == 0, "step"].tolist()
    assert untrusted, "the recorded run has no untrusted lmt step to show"
    n_items = None

    async def go():
        nonlocal n_items
        with serve_run(recorded_run) as h:
            n_items = json.loads(urllib.request.urlopen(h.url + "api/status", timeout=5).read())["items"]
            page, load_s = await _open(browser, h.url)
            await page.wait_js(f"window.__xai && window.__xai.items >= {n_items}")
            MEASURED["replay_load_s"] = load_s
            MEASURED["replay_first_data_ms"] = await page.js("window.__xai.firstItemAt")
            assert await page.js("document.getElementById('mode').textContent") == "finished · replay"
            assert await page.js("window.__xai.snapshot().cur") == 0  # a finished run starts paused at step 0
            # play with the space key: the shown step advances (20 steps/s at 1x, as fast as the machine lets it)
            await page.key(" ", "Space", 32)
            await page.wait_js("window.__xai.snapshot().cur >= 1")
            await page.key(" ", "Space", 32)  # pause
            await asyncio.sleep(0.2)
            paused = await page.js("window.__xai.snapshot().cur")
            assert 1 <= paused <= 39, paused
            assert await page.js("window.__xai.updates") >= 1
            await asyncio.sleep(0.3)
            assert await page.js("window.__xai.snapshot().cur") == paused  # paused stays put
            if paused == 39:  # played to the end before the pause key: step back so the arrows can go both ways
                await page.key("ArrowLeft", "ArrowLeft", 37)
                await page.wait_js("window.__xai.snapshot().cur === 38")
                paused = 38
            # step with the arrow keys
            await page.key("ArrowRight", "ArrowRight", 39)
            await page.wait_js(f"window.__xai.snapshot().cur === {paused + 1}")
            await page.key("ArrowLeft", "ArrowLeft", 37)
            await page.wait_js(f"window.__xai.snapshot().cur === {paused}")
            # the numbers shown for an untrusted step are the records'
            s = int(untrusted[0])
            await page.js(f"window.__xai.seek({s})")
            await page.wait_js(f"window.__xai.snapshot().step === '{s}'")
            await asyncio.sleep(0.1)
            snap = await page.js("window.__xai.snapshot()")
            row = traj[traj["step"] == s].iloc[0]
            assert snap["state"] == [_fmt(row[f]) for f in meta["feature_names"]]
            assert snap["action"] == [_fmt(row["action.torque"])]
            rec = lmt[lmt["step"] == s].iloc[0]
            attr = np.array([[rec[f"attr.torque.{f}"] for f in meta["feature_names"]]])
            shares = compress_attributions(attr, meta["feature_names"], PENDULUM_GROUPS)
            m = snap["methods"]["lmt"]
            assert m["explains"] == str(s)
            assert m["bars"] == [f"{100 * v:.1f} %" for v in shares]
            pct = float(rec["gap_pct.torque"])
            assert f"UNTRUSTED: lmt off by {pct:.0f} % of range on torque" in m["trust"]
            assert m["rules"] >= 1  # the decision path is listed
            cf = records["cfe"][records["cfe"]["step"] == s].iloc[0]
            if float(cf["found"]) > 0:
                assert snap["methods"]["cfe"]["sentence"].startswith("If ")
            # the all-features switch shows one bar per feature
            await page.js("document.getElementById('allfeat').click()")
            await asyncio.sleep(0.1)
            bars = (await page.js("window.__xai.snapshot()"))["methods"]["lmt"]["bars"]
            per_feature = compress_attributions(attr, meta["feature_names"], {f: [f] for f in meta["feature_names"]})
            assert bars == [f"{100 * v:.1f} %" for v in per_feature]
            std, colours = await page.screenshot_std()
            assert std > 20 and colours > 50, (std, colours)
            assert await page.js("window.__xai.errors.length") == 0
            assert not page.console, page.console
            assert not page.failed, page.failed
            await page.ws.close()

    _async(go())


# --------------------------------------------------------------------------- live
class _Writer(threading.Thread):
    """Drives a live pendulum run at 20 Hz into ``out`` and records when each trajectory row was written."""

    def __init__(self, out: Path, seconds: float) -> None:
        super().__init__(daemon=True)
        self.out, self.seconds = out, seconds
        self.written: dict[int, float] = {}
        self.error: BaseException | None = None
        self.kind = ""
        self.ready = threading.Event()

    def run(self) -> None:
        try:
            try:
                from xaiframe.live import LiveSession  # noqa: F401
            except Exception:  # noqa: BLE001 - live mode not there: simulate it with the runner's writers
                self._simulated()
            else:
                self._live()
        except BaseException as exc:  # noqa: BLE001
            self.error = exc
            self.ready.set()

    def _live(self) -> None:
        from xaiframe.live import LiveSession
        from xaiframe.plugins import get_environment, get_explainer

        self.kind = "LiveSession"
        spec = get_environment("pendulum")
        env, agent = spec.make_env(), spec.load_agent()
        explainers = {n: get_explainer(n)(**spec.explainer_defaults.get(n, {})) for n in ("lmt", "cfe")}
        session = LiveSession(agent, env, explainers, self.out, env_name="pendulum", log=lambda m: None)  # 20 Hz
        try:
            obs, _ = env.reset(seed=0)
            self.ready.set()
            period = env.control_period_s
            t0 = time.monotonic()
            k, episode, step = 0, 0, 0
            while time.monotonic() - t0 < self.seconds:
                target = t0 + k * period
                time.sleep(max(0.0, target - time.monotonic()))
                a = agent(np.asarray(obs, dtype=np.float64)[None])[0]
                next_obs, reward, term, trunc, _ = env.step(env.unscale_action(a))
                session.submit(obs, action=a, reward=reward, episode=episode, step=step)
                self.written[k] = time.time() * 1000.0
                obs, step, k = next_obs, step + 1, k + 1
                if term or trunc:
                    obs, _ = env.reset(seed=episode + 1)
                    episode, step = episode + 1, 0
        finally:
            session.close(timeout=10)

    def _simulated(self) -> None:
        from test_server import FakeRun

        self.kind = "simulated"
        r = FakeRun(self.out, live=True)
        self.ready.set()
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < self.seconds:
            time.sleep(max(0.0, t0 + k * 0.05 - time.monotonic()))
            r.step(k, untrusted=(k % 25 == 7))
            self.written[k] = time.time() * 1000.0
            k += 1
        r.finish()


@pytest.mark.realtime
def test_live_run_while_the_page_is_open(tmp_path, browser):
    from xaiframe.run.records import read_run

    out = tmp_path / "live"
    seconds = 8.0

    async def go():
        with serve_run(out, must_exist=False) as h:
            page, load_s = await _open(browser, h.url)  # before the run folder exists: the page waits
            MEASURED["live_load_s"] = load_s
            writer = _Writer(out, seconds)
            writer.start()
            assert await asyncio.to_thread(writer.ready.wait, PATIENCE_S * 2)
            if writer.error:
                raise writer.error
            await page.wait_js("window.__xai.snapshot().cur >= 0")
            assert await page.js("document.getElementById('follow').checked") is True
            m0 = {m["name"]: m["value"] for m in (await page.call("Performance.getMetrics"))["metrics"]}
            u0, w0 = await page.js("window.__xai.updates"), time.monotonic()
            await asyncio.sleep(4.0)
            m1 = {m["name"]: m["value"] for m in (await page.call("Performance.getMetrics"))["metrics"]}
            u1, w1 = await page.js("window.__xai.updates"), time.monotonic()
            rate = (u1 - u0) / (w1 - w0)
            busy = (m1["TaskDuration"] - m0["TaskDuration"]) / (w1 - w0)
            MEASURED.update(live_updates_per_s=rate, live_main_thread_busy=busy)  # 20 Hz written; printed, not
            assert u1 > u0, (u0, u1)  # asserted: the page kept updating (the rate is the machine's load's)
            await asyncio.to_thread(writer.join, PATIENCE_S * 2)
            assert writer.error is None, writer.error
            await page.wait_js("document.getElementById('mode').textContent.includes('finished')")
            n = len(writer.written)
            await page.wait_js(f"window.__xai.snapshot().cur === {n - 1}")
            shown = await page.js("window.__xai.shown")
            received = await page.js("window.__xai.receivedAt")
            rendered = await page.js("window.__xai.renderedAt")
            # every step shown, in order, up to the last (after the first one the page saw); the one gap allowed is
            # the page's own catch-up, a jump to the newest step when it fell more than 30 steps behind (a browser
            # starved of CPU on a loaded machine)
            first = shown[0]
            jumps = [b - a for a, b in zip(shown, shown[1:]) if b - a != 1]
            assert shown[-1] == n - 1 and all(j > 30 for j in jumps), jumps[:10]
            MEASURED["live_catch_up_jumps"] = len(jumps)
            lat_rx = [received[str(k)] - writer.written[k] for k in range(first, n) if str(k) in received]
            lat_show = [rendered[str(k)] - writer.written[k] for k in range(first, n) if str(k) in rendered]
            MEASURED.update(live_steps=n, live_first_shown=first, latency_received_ms_p50=float(np.median(lat_rx)),
                            latency_received_ms_p95=float(np.percentile(lat_rx, 95)),
                            latency_shown_ms_p50=float(np.median(lat_show)),
                            latency_shown_ms_p95=float(np.percentile(lat_show, 95)))
            # the numbers shown for a step are the records'
            meta, traj, records = read_run(out)
            lmt = records["lmt"]
            s_row = lmt[lmt["ok"] == 1].iloc[len(lmt) // 2]
            i = int(np.flatnonzero((traj["episode"] == s_row["episode"]).to_numpy()
                                   & (traj["step"] == s_row["step"]).to_numpy())[0])
            await page.js(f"window.__xai.seek({i})")
            await page.wait_js(f"window.__xai.snapshot().cur === {i}")
            await asyncio.sleep(0.1)
            snap = await page.js("window.__xai.snapshot()")
            trow = traj.iloc[i]
            assert snap["state"] == [_fmt(trow[f]) for f in meta["feature_names"]]
            assert snap["methods"]["lmt"]["explains"] == str(int(s_row["step"]))
            # an untrusted step shows its label
            bad = lmt[lmt["trusted"] == 0]
            if len(bad):
                b = bad.iloc[0]
                j = int(np.flatnonzero((traj["episode"] == b["episode"]).to_numpy()
                                       & (traj["step"] == b["step"]).to_numpy())[0])
                await page.js(f"window.__xai.seek({j})")
                await page.wait_js(f"window.__xai.snapshot().cur === {j}")
                await asyncio.sleep(0.1)
                trust = (await page.js("window.__xai.snapshot()"))["methods"]["lmt"]["trust"]
                assert "UNTRUSTED: lmt off by" in trust, trust
            else:
                MEASURED["live_untrusted"] = 0
            std, colours = await page.screenshot_std()
            assert std > 20 and colours > 50, (std, colours)
            assert await page.js("window.__xai.errors.length") == 0
            assert not page.console, page.console
            assert not page.failed, page.failed
            MEASURED["live_kind"] = 1.0 if writer.kind == "LiveSession" else 0.0
            await page.ws.close()

    _async(go())
    print("\nlive page measurements:", json.dumps(MEASURED, indent=1))
