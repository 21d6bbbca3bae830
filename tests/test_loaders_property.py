"""Property tests: whatever is done to a saved artifact, loading it is a valid load or a ValueError, never another error.

Each test starts from a real artifact (a small saved tree, the shipped
pendulum agent, a run folder from the toy environment) and damages it:
random bytes, truncation at a random offset, byte flips, a JSON value
replaced by a wrong type / a huge int / a non-finite or huge float, a deleted
key, a nesting bomb inserted anywhere.
"""
from __future__ import annotations

import json
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe.core.artifacts import ArtifactError
from xaiframe.run.csv_io import RunFolderError
from xaiframe.run.records import load_run_json, read_run
from xaiframe.run.runner import run_explained
from xaiframe.run.summarize import summarize_run

REPO = Path(__file__).resolve().parents[1]
SETTINGS = dict(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])

REPLACEMENTS = [None, True, False, "x", "", 0, -1, 1.5, 10**30, -(10**30), 1e308, -1e308, float("nan"),
                float("inf"), float("-inf"), [], {}, [1, 2], {"a": 1}, [[[[]]]], "../../outside"]


# --------------------------------------------------------------------------- mutations
def _paths(v: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a value inside a JSON document (the root is ``()``)."""
    out = [prefix]
    if isinstance(v, dict):
        for k, x in v.items():
            out += _paths(x, prefix + (k,))
    elif isinstance(v, list):
        for i, x in enumerate(v[:6]):  # the first few items of long lists are enough
            out += _paths(x, prefix + (i,))
    return out


def _mutate_doc(doc: Any, path: tuple, op: str, value: Any) -> Any:
    if not path:
        return value
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if op == "delete":
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return doc


json_mutation = st.tuples(st.integers(0, 10**6), st.sampled_from(["replace", "delete"]), st.sampled_from(REPLACEMENTS))


def _apply_json_mutation(text: str, mutation) -> str:
    index, op, value = mutation
    doc = json.loads(text)
    paths = _paths(doc)
    path = paths[index % len(paths)]
    if op == "delete" and not path:
        op = "replace"
    return json.dumps(_mutate_doc(doc, path, op, value), allow_nan=True)


byte_mutation = st.one_of(
    st.tuples(st.just("random"), st.binary(max_size=300)),
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), min_size=1, max_size=8)),
    st.tuples(st.just("bomb"), st.tuples(st.floats(0, 1), st.integers(65, 100_000))),
)


def _apply_byte_mutation(data: bytes, mutation) -> bytes:
    kind, arg = mutation
    if kind == "random":
        return arg
    if kind == "truncate":
        return data[: int(arg * len(data))]
    if kind == "flip":
        b = bytearray(data)
        for where, x in arg:
            i = min(int(where * len(b)), len(b) - 1)
            b[i] ^= x
        return bytes(b)
    where, depth = arg
    i = int(where * len(data))
    return data[:i] + b"[" * depth + data[i:]


def _only_value_errors(fn, *args) -> None:
    try:
        fn(*args)
    except ValueError:
        pass


# --------------------------------------------------------------------------- trees
@pytest.fixture(scope="module")
def tree_text(tmp_path_factory) -> bytes:
    from xaiframe_lmt.serialize import save_tree
    from xaiframe_lmt.tree import LinearModelTree

    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (400, 2))
    est = LinearModelTree(max_leaves=3, random_state=0, output_bounds=([-1.0], [1.0])).fit(X, X[:, :1] * X[:, 1:])
    return save_tree(tmp_path_factory.mktemp("t") / "tree.json", est).read_bytes()


def _load_tree_bytes(data: bytes) -> None:
    from xaiframe_lmt.serialize import load_tree

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "tree.json"
        p.write_bytes(data)
        _only_value_errors(load_tree, p)


@settings(**SETTINGS)
@given(mutation=byte_mutation)
def test_tree_bytes(tree_text, mutation):
    _load_tree_bytes(_apply_byte_mutation(tree_text, mutation))


@settings(**SETTINGS)
@given(mutation=json_mutation)
def test_tree_json_values(tree_text, mutation):
    _load_tree_bytes(_apply_json_mutation(tree_text.decode(), mutation).encode())


@settings(**SETTINGS)
@given(mutation=json_mutation)
def test_tree_json_values_with_a_recomputed_checksum(tree_text, mutation):
    """Edits that keep the checksum valid must still be caught by the schema (or load validly)."""
    from xaiframe.core.artifacts import checksum

    doc = json.loads(_apply_json_mutation(tree_text.decode(), mutation))
    if isinstance(doc, dict) and "trees" in doc:
        try:
            body = {k: v for k, v in doc.items() if k != "checksum"}
            doc["checksum"] = checksum(doc["trees"] if doc.get("format_version") == 1 else body)
        except ArtifactError:
            pass
    _load_tree_bytes(json.dumps(doc, allow_nan=True).encode())


# --------------------------------------------------------------------------- agents
@pytest.fixture(scope="module")
def agent_files() -> tuple[bytes, bytes]:
    base = REPO / "envs" / "agents" / "pendulum"
    return base.with_suffix(".json").read_bytes(), base.with_suffix(".npz").read_bytes()


def _load_agent(js: bytes, npz: bytes) -> None:
    from xaiframe_envs.agent import load_policy

    with tempfile.TemporaryDirectory() as d:
        base = Path(d) / "agent"
        base.with_suffix(".json").write_bytes(js)
        base.with_suffix(".npz").write_bytes(npz)
        _only_value_errors(load_policy, base)


@settings(**SETTINGS)
@given(mutation=json_mutation)
def test_agent_json_values(agent_files, mutation):
    _load_agent(_apply_json_mutation(agent_files[0].decode(), mutation).encode(), agent_files[1])


@settings(**SETTINGS)
@given(mutation=byte_mutation, which=st.sampled_from(["json", "npz"]))
def test_agent_bytes(agent_files, mutation, which):
    js, npz = agent_files
    if which == "json":
        js = _apply_byte_mutation(js, mutation)
    else:
        npz = _apply_byte_mutation(npz, mutation)
    _load_agent(js, npz)


# --------------------------------------------------------------------------- run folders
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    run_explained(ToyCartEnv(horizon=6), toy_policy(), {"exact": ExactLinearExplainer(n_background=5)}, out,
                  episodes=1, fit_episodes=0, progress=False, log=lambda m: None)
    return out


def _read_everything(run: Path) -> None:
    from xaiframe.viz.data import load_run

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for reader in (load_run_json, read_run, summarize_run, load_run):
            try:
                reader(run)
            except ValueError:
                pass
        try:
            rv = load_run(run)
        except ValueError:
            return
        for m in rv.methods():
            for ep in rv.episodes:
                for step in rv.method_rows(m, ep)["step"].tolist()[:2]:
                    try:
                        assert isinstance(rv.extras(m, ep, step), dict)
                    except RunFolderError:
                        pass


def _damaged_copy(run_dir: Path, name: str, data: bytes, fn) -> None:
    with tempfile.TemporaryDirectory() as d:
        run = Path(shutil.copytree(run_dir, Path(d) / "run"))
        (run / name).write_bytes(data)
        fn(run)


FILES = ["run.json", "summary.json", "trajectory.csv", "records/exact.csv"]


@settings(**SETTINGS)
@given(mutation=json_mutation, name=st.sampled_from(["run.json", "summary.json"]))
def test_run_folder_json_values(run_dir, mutation, name):
    text = (run_dir / name).read_text()
    _damaged_copy(run_dir, name, _apply_json_mutation(text, mutation).encode(), _read_everything)


@settings(**SETTINGS)
@given(mutation=byte_mutation, name=st.sampled_from(FILES))
def test_run_folder_bytes(run_dir, mutation, name):
    data = (run_dir / name).read_bytes()
    _damaged_copy(run_dir, name, _apply_byte_mutation(data, mutation), _read_everything)


@settings(**SETTINGS)
@given(offset=st.integers(0, 10**6))
def test_records_truncated_anywhere_keep_every_complete_row(run_dir, offset):
    data = (run_dir / "records" / "exact.csv").read_bytes()
    cut = offset % (len(data) + 1)
    complete_rows = data[:cut].count(b"\n") - 1  # minus the header

    def check(run: Path) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                records = read_run(run)[2]
            except RunFolderError:
                assert complete_rows < 0  # only a damaged header may fail
                return
        assert len(records["exact"]) == complete_rows

    _damaged_copy(run_dir, "records/exact.csv", data[:cut], check)


CELLS = ["", "x", "1e30", "-1", "1.5", "nan", "inf", "-inf", '"', "{", "[[[[", '"just text"', "2", "0",
         "99999999999999999999999"]


@settings(**SETTINGS)
@given(name=st.sampled_from(["trajectory.csv", "records/exact.csv"]), row=st.integers(0, 10**6),
       col=st.integers(0, 10**6), value=st.sampled_from(CELLS))
def test_run_folder_csv_cells(run_dir, name, row, col, value):
    import csv
    import io

    rows = list(csv.reader(io.StringIO((run_dir / name).read_text())))
    r = row % len(rows)
    c = col % len(rows[r])
    rows[r][c] = value
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    _damaged_copy(run_dir, name, buf.getvalue().encode(), _read_everything)
