"""Reading a run folder needs memory in proportion to its files, not to the largest file it would accept.

Issue 23: every CSV read reserved ``MAX_CSV_BYTES + 1`` (4 GiB) up front, so under ``ulimit -v`` a normal
run ended in ``MemoryError`` with no ``summary.json``. Measured here with :mod:`tracemalloc` (what Python
allocates, independent of machine speed) and, end to end, in a child process under an address-space limit.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.core.artifacts import ArtifactError, read_bytes_artifact
from xaiframe.run.csv_io import MAX_CSV_BYTES, read_csv_table
from xaiframe.run.records import TrajectoryWriter, read_run
from xaiframe.run.runner import run_explained

REPO = Path(__file__).resolve().parents[1]


def _peak(fn):
    tracemalloc.start()
    try:
        out = fn()
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("mem") / "run"
    run_explained(ToyCartEnv(horizon=20), toy_policy(), {"exact": ExactLinearExplainer(n_background=5)},
                  out, episodes=1, fit_episodes=0, progress=False, log=lambda m: None)
    return out


def test_bytes_reader_reserves_the_file_size_not_the_limit(tmp_path):
    p = tmp_path / "small.bin"
    p.write_bytes(b"x" * 1000)
    data, peak = _peak(lambda: read_bytes_artifact(p, max_bytes=2 * 1024**3))
    assert data == b"x" * 1000
    assert peak < 100_000, f"{peak:,} bytes allocated to read 1,000"
    # the limit still holds, for the size on disk and for a file that grows while it is read
    with pytest.raises(ArtifactError, match="more than the limit of 999 bytes"):
        read_bytes_artifact(p, max_bytes=999)
    assert read_bytes_artifact(p, max_bytes=1000) == data


def test_bytes_reader_follows_a_file_that_grows_and_one_that_reports_no_size(tmp_path, monkeypatch):
    p = tmp_path / "grows.bin"
    p.write_bytes(b"a" * 10)
    real_fstat = os.fstat

    class Shrunk:  # fstat says 3 bytes (the file grew after it was looked at): everything is still read
        def __init__(self, st):
            self.st = st

        def __getattr__(self, k):
            return 3 if k == "st_size" else getattr(self.st, k)

    monkeypatch.setattr(os, "fstat", lambda fd: Shrunk(real_fstat(fd)))
    assert read_bytes_artifact(p, max_bytes=100) == b"a" * 10
    with pytest.raises(ArtifactError, match="more than the limit of 5 bytes"):
        read_bytes_artifact(p, max_bytes=5)


def test_csv_table_needs_memory_in_proportion_to_the_file(tmp_path):
    import pandas as pd  # noqa: F401 - imported before measuring

    w = TrajectoryWriter(tmp_path / "trajectory.csv", ["p", "v"], ["force"])
    rng = np.random.default_rng(0)
    for s in range(5000):
        w.write(0, s, 0.02 * s, float(rng.normal()), rng.normal(size=2), rng.normal(size=1))
    w.close()
    size = (tmp_path / "trajectory.csv").stat().st_size
    read = lambda: read_csv_table(tmp_path / "trajectory.csv", required=["episode", "step"],  # noqa: E731
                                  ints={"episode": (0, 10**9), "step": (0, 10**9)},
                                  floats=["sim_time_s", "reward", "p", "v", "action.force"])
    read()  # pandas' first-use allocations are not the file's
    df, peak = _peak(read)
    assert len(df) == 5000
    assert peak < 12 * size + 2_000_000, f"{peak:,} bytes allocated to read a {size:,}-byte CSV"
    assert peak < MAX_CSV_BYTES // 100


def test_summarize_run_under_an_address_space_limit(run_dir, tmp_path):
    """``ulimit -v``: the limit is set to what the child already maps plus 1.5 GiB (far below 4 GiB)."""
    code = textwrap.dedent(f"""
        import resource, sys
        sys.path.insert(0, {str(REPO / "tests")!r})
        from xaiframe.run.summarize import summarize_run
        from xaiframe.run.records import read_run, read_metrics
        import pandas
        vm = [int(l.split()[1]) * 1024 for l in open("/proc/self/status") if l.startswith("VmSize:")][0]
        limit = vm + 1536 * 1024**2
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        meta, traj, recs = read_run({str(run_dir)!r})
        s = summarize_run({str(run_dir)!r})
        print("ok", len(traj), s["methods"]["exact"]["n"])
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["ok", "20", "20"]


def test_read_run_results_are_unchanged(run_dir):
    """The streamed reader gives what pandas gives for the same file (strings as written, numbers exact)."""
    import pandas as pd

    meta, traj, recs = read_run(run_dir)
    raw = pd.read_csv(run_dir / "trajectory.csv", dtype=str, keep_default_na=False)
    assert list(traj.columns) == list(raw.columns)
    assert traj["step"].tolist() == [int(v) for v in raw["step"]]
    assert traj["p"].tolist() == [float(v) for v in raw["p"]]
    rec = pd.read_csv(run_dir / "records" / "exact.csv", dtype=str, keep_default_na=False)
    assert recs["exact"]["extras"].tolist() == rec["extras"].tolist()
