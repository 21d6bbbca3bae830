"""An embedded Ray does not outlive its driver (issue 23, item 6): SIGKILL of an ``explain-dataset --backend ray``
driver mid-run leaves no process of its cluster, and a cluster whose watcher was killed as well is reaped at the
next start, while a running driver's cluster is left alone.

Each test starts its driver in a session of its own and, whatever happens, kills what it started (by pid, checked
by start time) before it ends. Linux only (``/proc``); skipped without the ray extra.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'xaiframe[ray]')")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")]


def _procs() -> dict[int, tuple[int, str, str]]:
    """``{pid: (parent pid, start time, state)}`` of every process."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            out[int(d.name)] = (int(f[1]), f[19], f[0])
    return out


def _tree(pid: int) -> dict[int, str]:
    """``{pid: start time}`` of the running descendants of ``pid``."""
    procs = _procs()
    children: dict[int, list[int]] = {}
    for p, (ppid, _, _) in procs.items():
        children.setdefault(ppid, []).append(p)
    out, todo = {}, [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out and procs[c][2] not in "ZX":
                out[c] = procs[c][1]
                todo.append(c)
    return out


def _alive(snapshot: dict[int, str]) -> dict[int, str]:
    """Those of ``snapshot`` still running (same pid, same start time, not a zombie), with their command lines."""
    procs = _procs()
    out = {}
    for pid, start in snapshot.items():
        if pid in procs and procs[pid][1] == start and procs[pid][2] not in "ZX":
            try:
                out[pid] = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:80]
            except OSError:
                continue
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _kill_all(snapshot: dict[int, str]) -> None:
    for pid in _alive(snapshot):
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass


def _wait_gone(snapshot: dict[int, str], timeout: float) -> dict[int, str]:
    """Poll until none of ``snapshot`` runs or ``timeout`` s passed; what still runs."""
    deadline = time.monotonic() + timeout
    while (left := _alive(snapshot)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


@pytest.fixture
def states(tmp_path) -> Path:
    theta = np.random.default_rng(0).uniform(-np.pi, np.pi, 400)
    df = pd.DataFrame({"x": np.cos(theta), "y": np.sin(theta), "theta_dot": np.linspace(-8, 8, 400)})
    path = tmp_path / "states.csv"
    df.to_csv(path, index=False)
    return path


def _start_driver(states: Path, out: Path, log: Path) -> subprocess.Popen:
    """``explain-dataset --backend ray --workers 1`` (LIME, shards of 5: many seconds of work), in its own session."""
    cmd = [sys.executable, "-m", "xaiframe", "explain-dataset", str(states), "--method", "lime", "--out", str(out),
           "--chunk", "5", "--backend", "ray", "--workers", "1", "--no-progress"]
    with open(log, "wb") as fh:
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=fh, start_new_session=True,
                                env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})


def _mid_run(driver: subprocess.Popen, out: Path, log: Path, timeout: float = 240) -> dict[int, str]:
    """Once a shard is done (the cluster is up and working): the driver's descendants, ``{pid: start time}``."""
    import json

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert driver.poll() is None, log.read_text(errors="replace")[-2000:]
        try:
            shards = json.loads((out / "manifest.json").read_text())["shards"]
        except (OSError, ValueError, KeyError):
            shards = []
        if any(s.get("status") == "done" for s in shards):
            tree = _tree(driver.pid)
            assert any(_cmdline(p).startswith("ray::") for p in tree), {p: _cmdline(p)[:60] for p in tree}
            return tree
        time.sleep(0.2)
    pytest.fail(f"no shard done in {timeout:g} s: {log.read_text(errors='replace')[-2000:]}")


def _cleanup(driver: subprocess.Popen, *snapshots: dict[int, str]) -> None:
    """Leave nothing behind, whatever the test found: the driver's session, then every process it had."""
    if driver.poll() is None:
        try:
            os.killpg(driver.pid, signal.SIGKILL)
        except OSError:
            pass
        driver.wait(timeout=30)
    for snap in snapshots:
        _kill_all(snap)


def test_a_sigkilled_driver_leaves_no_process_of_its_embedded_ray(states, tmp_path):
    driver = _start_driver(states, tmp_path / "out", tmp_path / "driver.log")
    tree: dict[int, str] = {}
    try:
        tree = _mid_run(driver, tmp_path / "out", tmp_path / "driver.log")
        assert len(tree) >= 4, tree  # GCS, raylet, agents, a worker (and the watcher)
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
        left = _wait_gone(tree, timeout=60)  # generous: it takes a few seconds
        assert not left, f"still running 60 s after the driver's SIGKILL: {left}"
    finally:
        _cleanup(driver, tree)


def test_a_cluster_whose_watcher_died_too_is_reaped_at_the_next_start_and_a_running_one_is_not(states, tmp_path):
    from xaiframe.distributed import reaper

    driver = _start_driver(states, tmp_path / "out", tmp_path / "driver.log")
    other = None
    tree: dict[int, str] = {}
    other_tree: dict[int, str] = {}
    try:
        tree = _mid_run(driver, tmp_path / "out", tmp_path / "driver.log")
        tags = {t for p, t in reaper.tagged().items() if p in tree}
        assert len(tags) == 1 and tags.pop().startswith(f"{driver.pid}:")  # its processes carry its tag
        # a running driver's cluster is left alone by a sweep (another command starting meanwhile)
        assert not set(reaper.reap_stale()) & set(tree) and not set(tree) - set(_alive(tree))
        watchers = [p for p in tree if "reaper.py" in _cmdline(p)]
        assert len(watchers) == 1, {p: _cmdline(p)[:60] for p in tree}
        os.kill(watchers[0], signal.SIGKILL)  # the watcher goes first: nothing cleans up now
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
        time.sleep(5)
        stale = _alive(tree)
        if not stale:
            pytest.skip("Ray's processes all ended by themselves: nothing stale to reap")
        assert all(p != watchers[0] for p in stale)
        # the next embedded start reaps them before it starts its own cluster
        code = ("import os\nfrom xaiframe.distributed import open_backend\nfrom xaiframe.distributed import reaper\n"
                "with open_backend('ray', workers=1) as b:\n"
                "    print(len([t for t in reaper.tagged().values() if t.startswith(f'{os.getpid()}:')]))\n")
        other = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 start_new_session=True, text=True)
        deadline = time.monotonic() + 120
        while other.poll() is None and time.monotonic() < deadline:
            other_tree.update(_tree(other.pid))
            time.sleep(0.2)
        stdout, stderr = other.communicate(timeout=60)
        assert other.returncode == 0, stderr[-2000:]
        assert int(stdout.strip()) >= 3  # its own cluster was up (and tagged) meanwhile
        left = _wait_gone(tree, timeout=30)
        assert not left, f"the next start left the stale cluster running: {left}"
        # and that second driver, closed normally, left nothing either (its watcher included)
        assert not _wait_gone(other_tree, timeout=30)
        assert not [p for p, t in reaper.tagged().items() if t.startswith(f"{other.pid}:")]
    finally:
        _cleanup(driver, tree)
        if other is not None:
            _cleanup(other, other_tree)

