"""The Ray backend: an embedded Ray on 127.0.0.1 with 2 CPUs, and a real two-node cluster started with 'ray start'.

explain-dataset on Ray equals the local backend (bitwise), a worker raising on one state records that row, a lost
worker fails only its shard (retried, then failed) and a rerun redoes just that shard. Every Ray process binds to
127.0.0.1. Skipped when the ray extra is not installed.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'xaiframe[ray]')")

from ray import cloudpickle  # Ray pickles with its own copy

from xaiframe.dataset import explain_dataset, read_manifest, read_results
from xaiframe.distributed import BACKENDS, TaskOutcome, open_backend

sys.path.insert(0, str(Path(__file__).parent))
import test_explain_dataset as local_tests

# Ray workers cannot import the test modules: their functions and classes travel by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])
cloudpickle.register_pickle_by_value(local_tests)

stable = local_tests.stable


@pytest.fixture(scope="module")
def backend():
    from xaiframe.distributed import reaper

    with open_backend("ray", workers=2) as b:
        yield b
    assert not ray.is_initialized()  # the embedded Ray it started is shut down
    assert not [p for p, t in reaper.tagged().items() if t.startswith(f"{os.getpid()}:")]  # every process of it


@pytest.fixture(scope="module")
def lmt():
    return local_tests.fitted("lmt")


@pytest.fixture(scope="module")
def shap():
    return local_tests.fitted("shap_kernel")


def square_or_fail(task, shared):
    if task == "raise":
        raise KeyError("no such thing")
    if task == "die":
        os._exit(3)  # the worker process is lost
    return task * task + shared["offset"], os.getpid()


class DieOnRow(local_tests.FailOnRow):
    """Kills its worker process on one state while ``marker`` exists (a lost worker)."""

    def __init__(self, inner, bad_state, marker: Path) -> None:
        super().__init__(inner, bad_state)
        self.marker = str(marker)

    def explain(self, x):
        if np.array_equal(x, self.bad) and os.path.exists(self.marker):
            os._exit(9)
        return self.inner.explain(x)


def test_backend_runs_tasks_on_two_workers_with_retries_and_lost_workers(backend):
    assert BACKENDS == ("local", "ray") and backend.name == "ray" and backend.workers == 2
    shared = backend.share({"offset": 100})
    tasks = [1, 2, "raise", 3, "die", 4, 5, 6]
    outs = {o.index: o for o in backend.run(square_or_fail, tasks, shared=shared, retries=1)}
    assert sorted(outs) == list(range(len(tasks))) and all(isinstance(o, TaskOutcome) for o in outs.values())
    for i in (0, 1, 3, 5, 6, 7):
        assert outs[i].error is None and outs[i].value[0] == tasks[i] ** 2 + 100 and outs[i].attempts == 1
    assert outs[2].error == "KeyError: 'no such thing'" and outs[2].attempts == 2 and outs[2].value is None
    assert outs[4].error.startswith("WorkerCrashedError: ") and outs[4].attempts == 2 and outs[4].worker == "lost"
    assert len({o.value[1] for o in outs.values() if o.ok}) >= 2  # two worker processes took part
    assert all("/" in o.worker for i, o in outs.items() if i != 4)
    with open_backend("local") as local:
        louts = list(local.run(square_or_fail, [1, "raise", 2], shared={"offset": 1}, retries=2))
    assert [(o.index, o.error, o.attempts, o.worker) for o in louts] == [
        (0, None, 1, "local"), (1, "KeyError: 'no such thing'", 3, "local"), (2, None, 1, "local")]


def mark_started(task, folder):
    Path(folder, f"{task}.started").touch()
    time.sleep(0.05)
    return task


def test_at_most_twice_the_workers_are_in_flight(backend, tmp_path):
    outs = backend.run(mark_started, list(range(20)), shared=str(tmp_path))
    first = next(outs)  # the driver now holds the generator: nothing more may be submitted
    deadline = time.monotonic() + 60  # what was submitted runs; however busy the machine, wait for all of it
    while len(list(tmp_path.glob("*.started"))) < 2 * backend.workers and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # and give a third submission (there must be none) the time to show
    started = len(list(tmp_path.glob("*.started")))
    assert first.error is None and started == 2 * backend.workers, started
    rest = list(outs)
    assert sorted([first.index] + [o.index for o in rest]) == list(range(20))
    assert len(list(tmp_path.glob("*.started"))) == 20


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _listening(pids: set[int]) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket the processes listen on (from /proc, no tools needed)."""
    inodes: set[str] = set()
    for pid in pids:
        try:
            for fd in (Path(f"/proc/{pid}/fd")).iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    out = []
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A = LISTEN
                addr_hex, port_hex = f[1].split(":")
                raw = bytes.fromhex(addr_hex)
                if width == 8:
                    addr = socket.inet_ntop(socket.AF_INET, raw[::-1])
                else:
                    addr = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
                out.append((addr, int(port_hex, 16)))
    return out


def test_the_embedded_ray_listens_on_loopback_only(backend):
    list(backend.run(square_or_fail, [1, 2, 3, 4], shared={"offset": 0}))  # workers are up
    sockets = _listening(_descendants(os.getpid()) | {os.getpid()})
    assert len(sockets) >= 3, sockets  # the GCS, the raylet, workers
    assert all(a in ("127.0.0.1", "::ffff:127.0.0.1", "::1") for a, _ in sockets), sockets


def test_the_embedded_rays_processes_carry_its_tag_and_a_watcher_waits_next_to_it(backend):
    from xaiframe.distributed import reaper

    list(backend.run(square_or_fail, [1, 2, 3, 4], shared={"offset": 0}))  # workers are up
    assert reaper.TAG_VAR not in os.environ  # only while ray.init started the cluster: nothing else gets it
    mine = {p for p, t in reaper.tagged().items() if t.startswith(f"{os.getpid()}:")}
    tree = _descendants(os.getpid())
    assert len(mine) >= 4 and mine <= tree, (mine, tree)  # the GCS, the raylet, its agents and workers
    titled = [p for p in mine if Path(f"/proc/{p}/cmdline").read_bytes().startswith(b"ray::")]
    assert len(titled) >= 3  # ray::DashboardAgent, ray::RuntimeEnvAgent, ray::IDLE: titles did not wipe the tag
    watchers = [p for p in tree - mine if b"reaper.py" in Path(f"/proc/{p}/cmdline").read_bytes()]
    assert len(watchers) == 1 and os.getsid(watchers[0]) == watchers[0]  # its own session: a Ctrl-C misses it
    assert not set(reaper.reap_stale()) & tree  # this driver runs: its cluster is not stale
    assert mine <= _descendants(os.getpid())


def test_explain_dataset_on_ray_equals_the_local_backend_bitwise(backend, lmt, shap, tmp_path):
    for name, (explainer, X) in (("lmt", lmt), ("shap", shap)):
        local = explain_dataset(X, explainer, tmp_path / f"{name}-local", chunk=60, progress=False)
        remote = explain_dataset(X, explainer, tmp_path / f"{name}-ray", chunk=7, backend=backend, progress=False)
        assert local["runs"][-1]["backend"] == "local" and remote["runs"][-1]["backend"] == "ray"
        a, b = read_results(tmp_path / f"{name}-local"), read_results(tmp_path / f"{name}-ray")
        assert b["ok"].all() and len(b) == len(X)
        pd.testing.assert_frame_equal(stable(a), stable(b), check_exact=True)
        assert len(set(b["worker"])) >= 1 and "local" not in set(b["worker"])


def test_a_state_raising_on_a_ray_worker_is_that_rows_error(backend, lmt, tmp_path):
    explainer, X = lmt
    m = explain_dataset(X, local_tests.FailOnRow(explainer, X[33]), tmp_path / "o", chunk=10, backend=backend,
                        progress=False)
    assert all(s["status"] == "done" for s in m["shards"]) and m["shards"][3]["n_ok"] == 9
    df = read_results(tmp_path / "o")
    assert list(df.loc[~df["ok"], "row"]) == [33]
    assert df.loc[33, "error"] == "RuntimeError: boom on this state" and df["ok"].sum() == 59


def test_a_lost_worker_fails_only_its_shard_and_a_rerun_redoes_only_that(backend, lmt, tmp_path):
    explainer, X = lmt
    marker = tmp_path / "kill-while-here"
    marker.touch()
    flaky = DieOnRow(explainer, X[25], marker)
    out = tmp_path / "o"
    m = explain_dataset(X, flaky, out, chunk=10, backend=backend, retries=1, parameters={"m": "lmt"},
                        progress=False)
    s2 = m["shards"][2]
    assert s2["status"] == "failed" and s2["attempts"] == 2 and s2["error"].startswith("WorkerCrashedError")
    assert [s["status"] for s in m["shards"]].count("done") == 5
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()}
    marker.unlink()  # the worker no longer dies
    m2 = explain_dataset(X, flaky, out, chunk=10, backend=backend, parameters={"m": "lmt"}, progress=False)
    assert m2["runs"][-1]["shards_run"] == [2] and all(s["status"] == "done" for s in m2["shards"])
    assert {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir() if p.name in mtimes} == mtimes
    whole = tmp_path / "whole"
    explain_dataset(X, explainer, whole, chunk=60, progress=False)
    pd.testing.assert_frame_equal(stable(read_results(out)), stable(read_results(whole)), check_exact=True)


def test_an_explainer_that_cannot_be_pickled_is_one_clear_error(backend, lmt, tmp_path):
    import threading

    explainer = local_tests.FailOnRow(lmt[0], lmt[1][0])
    explainer.lock = threading.Lock()
    with pytest.raises(ValueError, match=r"the fitted lmt cannot be shipped to the ray workers \(pickled\): "
                                         r"\w+Error: .*lock"):
        explain_dataset(lmt[1], explainer, tmp_path / "o", backend=backend, progress=False)
    assert all(s["status"] == "pending" for s in read_manifest(tmp_path / "o")["shards"])


def test_cli_ray_missing_and_address_without_ray_are_one_line_errors(lmt, tmp_path, capsys, monkeypatch):
    from xaiframe.cli.main import main

    # ray is installed here: a missing one is simulated by hiding the module
    monkeypatch.setitem(sys.modules, "xaiframe.distributed.ray_backend", None)
    path = local_tests._write_states(tmp_path, lmt[1])
    rc = main(["explain-dataset", str(path), "--method", "lmt", "--out", str(tmp_path / "o"), "--backend", "ray",
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.strip() == "xaiframe: error: --backend ray needs the ray extra: pip install 'xaiframe[ray]'"
    assert main(["explain-dataset", str(path), "--method", "lmt", "--out", str(tmp_path / "o"),
                 "--address", "127.0.0.1:1", "--no-progress"]) == 2
    assert "--address goes with --backend ray" in capsys.readouterr().err


# --------------------------------------------------------------------------------------- a real two-node cluster
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# 'ray start' with --node-ip-address 127.0.0.1 kept as given: Ray >= 2.5x otherwise swaps a loopback address for
# this machine's routable one (and serves on it). A real cluster's nodes have real addresses and need none of this.
_RAY_START = ("import sys; import ray._private.services as s; s.resolve_ip_for_localhost = lambda host: host; "
              "from ray.scripts.scripts import main; sys.argv = ['ray', *sys.argv[1:]]; main()")


def _ray_start(args: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen:
    """``ray start ... --block`` in its own process group, so exactly its processes can be stopped."""
    with open(log, "ab") as fh:
        return subprocess.Popen([sys.executable, "-c", _RAY_START, "start", "--block", *args], stdout=fh,
                                stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _wait_started(proc: subprocess.Popen, log: Path, timeout: float = 120) -> None:
    """Until 'ray start' says its node runs (the head: GCS and raylet; a worker node: joined the head)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if "Ray runtime started" in log.read_text(errors="replace"):
            return
        assert proc.poll() is None, log.read_text(errors="replace")[-2000:]
        time.sleep(0.2)
    pytest.fail(f"ray start did not come up in {timeout:g} s: {log.read_text(errors='replace')[-2000:]}")


def _group_members(pgid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _stop(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 15
    while _group_members(proc.pid) and time.monotonic() < deadline:  # its raylet, GCS and workers follow
        time.sleep(0.2)
    if _group_members(proc.pid):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        time.sleep(0.5)


@pytest.mark.slow
def test_a_two_node_cluster_started_with_ray_start_gives_the_local_results(lmt, tmp_path):
    port = _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)  # the embedded Ray of the module's fixture set it here
    tmp_ray = Path("/tmp") / f"xf-ray-{os.getpid()}-{port}"  # short: Ray's socket paths have a length limit
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--temp-dir", str(tmp_ray)]
    path = local_tests._write_states(tmp_path, np.tile(lmt[1], (2, 1)))
    head = _ray_start(["--head", "--port", str(port), "--include-dashboard=false", *common], tmp_path / "head.log",
                      env)
    worker = None
    try:
        _wait_started(head, tmp_path / "head.log")
        worker = _ray_start(["--address", f"127.0.0.1:{port}", *common], tmp_path / "worker.log", env)
        _wait_started(worker, tmp_path / "worker.log")
        # LIME with 10000 samples: ~30 ms a state, so shards keep a node's one CPU busy for seconds and the others
        # go to the other node (whose worker first has to import xaiframe)
        lime = ["--method", "lime", "--set", "lime.num_samples=10000"]
        cmd = [sys.executable, "-m", "xaiframe", "explain-dataset", str(path), *lime, "--chunk", "4",
               "--backend", "ray", "--address", f"127.0.0.1:{port}", "--out", str(tmp_path / "cluster"),
               "--no-progress"]
        rc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
        assert rc.returncode == 0, rc.stderr[-2000:]
        assert "120 of 120 states explained in 30 of 30 shards" in rc.stdout
        sockets = _listening(_descendants(head.pid) | _descendants(worker.pid) | {head.pid, worker.pid})
        assert len(sockets) >= 4, sockets  # two raylets, the GCS, ...
        assert all(a in ("127.0.0.1", "::ffff:127.0.0.1", "::1") for a, _ in sockets), sockets
    finally:
        for p in (worker, head):
            if p is not None:
                _stop(p)
        shutil.rmtree(tmp_ray, ignore_errors=True)
    assert not _group_members(head.pid) and not _group_members(worker.pid)  # exactly those processes are gone
    man = read_manifest(tmp_path / "cluster")
    assert man["runs"][-1]["backend"] == "ray" and man["runs"][-1]["workers"] == 2
    remote = read_results(tmp_path / "cluster")
    from xaiframe.cli.main import main

    assert main(["explain-dataset", str(path), *lime, "--out", str(tmp_path / "local"), "--no-progress"]) == 0
    pd.testing.assert_frame_equal(stable(read_results(tmp_path / "local")), stable(remote), check_exact=True)
    nodes = {w.split("/")[0] for w in remote["worker"]}
    assert len(nodes) == 2, nodes  # both nodes explained shards
    assert head.poll() is not None and worker.poll() is not None
