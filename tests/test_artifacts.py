"""One reader for versioned artifacts: each corruption found from outside gives one clean error naming file and field."""
from __future__ import annotations

import errno
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy

from xaiframe import Counterfactual, CounterfactualExplanation, Explainer, ExplainerTags
from xaiframe.core.artifacts import (ArtifactError, check_float_array, check_int, checksum, read_json_artifact,
                                write_json_atomic, write_text_atomic)
from xaiframe.run.records import RecordWriter, TrajectoryWriter, load_run_json, read_run
from xaiframe.run.csv_io import RunFolderError, RunFolderWarning, TruncatedRowWarning
from xaiframe.run.runner import run_explained
from xaiframe.run.summarize import summarize_run

REPO = Path(__file__).resolve().parents[1]
SHIPPED_TREE = REPO / "plugins" / "lmt" / "trees" / "pendulum.json"
AGENTS = REPO / "envs" / "agents"


# --------------------------------------------------------------------------- the error type and the reader
def test_error_message_format_and_attributes():
    e = ArtifactError("/x/tree.json", "trees[0].coef", "is NaN")
    assert isinstance(e, ValueError)
    assert (e.path, e.field, e.problem) == ("/x/tree.json", "trees[0].coef", "is NaN")
    assert str(e) == "/x/tree.json: trees[0].coef: is NaN"
    assert str(ArtifactError("/x/tree.json", None, "tree file not found")) == "/x/tree.json: tree file not found"
    assert issubclass(RunFolderError, ArtifactError)


@pytest.mark.parametrize("text, problem", [
    ("[" * 200_000, "nested 200000 levels deep"),
    ('{"a": NaN}', "NaN is not a JSON number"),
    ('{"a": 1e400}', "out of range"),
    ('{"a": [1, 2', "not valid JSON"),
    ("", "is empty"),
    ('{"format": "f", "format_version": 1.0}', "format_version: must be an integer"),
    ('{"format": "f", "format_version": true}', "format_version: must be an integer"),
    ('{"format": "f", "format_version": 2}', "format version 2 is not supported"),
    ('{"format": "g", "format_version": 1}', "format: format is 'g'"),
    ("[1]", "not a JSON object"),
])
def test_reader_rejects(tmp_path, text, problem):
    p = tmp_path / "a.json"
    p.write_text(text)
    with pytest.raises(ArtifactError, match=problem) as info:
        read_json_artifact(p, what="test file", format="f", versions={1})
    assert str(p) in str(info.value)


def test_reader_path_problems(tmp_path):
    for bad in ("x" * 10_000, "a\0b", 5, tmp_path, tmp_path / "missing.json"):
        with pytest.raises(ArtifactError):
            read_json_artifact(bad)
    (tmp_path / "b.json").write_bytes(b"\xff\xfe{}")
    with pytest.raises(ArtifactError, match="not UTF-8"):
        read_json_artifact(tmp_path / "b.json")
    (tmp_path / "c.json").write_text("[1, 2, 3]")
    with pytest.raises(ArtifactError, match="more than the limit of 4 bytes"):
        read_json_artifact(tmp_path / "c.json", max_bytes=4)
    assert read_json_artifact(tmp_path / "c.json") == [1, 2, 3]
    (tmp_path / "d.json").write_text('{"s": "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[["}')
    assert read_json_artifact(tmp_path / "d.json")["s"].startswith("[[[")  # brackets in strings do not count


def test_schema_helpers_name_the_field():
    with pytest.raises(ArtifactError, match=r"^f: a\[1\]\[0\]: \|1e\+308\| is more than the limit of 1e\+15$"):
        check_float_array([[1.0], [1e308]], "f", "a", shape=(2, 1))
    with pytest.raises(ArtifactError, match=r"a\[0\]\[1\]: must be a number, got True"):
        check_float_array([[1.0, True]], "f", "a")
    with pytest.raises(ArtifactError, match="must be an integer from 0 to 5"):
        check_int(10**30, "f", "n", 0, 5)
    with pytest.raises(ArtifactError, match="must be an integer"):
        check_int(1.0, "f", "n", 0, 5)
    assert checksum([1, 2]) == checksum([1, 2]) != checksum([2, 1])


def test_atomic_write_names_the_non_finite_field_and_leaves_nothing(tmp_path):
    p = tmp_path / "x.json"
    with pytest.raises(ArtifactError, match=r"x\.json: a\.b\[1\]: is NaN"):
        write_json_atomic(p, {"a": {"b": [1.0, float("nan")]}})
    with pytest.raises(ArtifactError, match=r"x\.json: o: is a object"):
        write_json_atomic(p, {"o": object()})
    assert os.listdir(tmp_path) == []
    write_json_atomic(p, {"a": float("nan")}, allow_nan=True)
    assert json.loads(p.read_text())["a"] != 0


def test_atomic_write_failure_removes_the_temp_file_and_keeps_the_old_content(tmp_path, monkeypatch):
    p = tmp_path / "x.json"
    p.write_text("old")

    def disk_full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", disk_full)
    with pytest.raises(OSError, match="No space"):
        write_text_atomic(p, "new")
    assert os.listdir(tmp_path) == ["x.json"] and p.read_text() == "old"


# --------------------------------------------------------------------------- trees
@pytest.fixture(scope="module")
def small_tree(tmp_path_factory):
    from xaiframe_lmt.serialize import save_tree
    from xaiframe_lmt.tree import LinearModelTree

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (600, 2))
    est = LinearModelTree(max_leaves=4, random_state=0).fit(X, np.abs(X[:, :1]) + X[:, 1:])
    return save_tree(tmp_path_factory.mktemp("tree") / "tree.json", est), est


def _edited_tree(small_tree, tmp_path, fn, *, keep_checksum=False):
    from xaiframe.core.artifacts import checksum as cs

    doc = json.loads(small_tree[0].read_text())
    fn(doc)
    if keep_checksum and "checksum" in doc:
        doc["checksum"] = cs(doc["trees"]) if all(_finite(doc["trees"])) else doc["checksum"]
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(doc, allow_nan=True))
    return p


def _finite(v):
    if isinstance(v, float):
        yield np.isfinite(v)
    elif isinstance(v, (list, dict)):
        for x in v.values() if isinstance(v, dict) else v:
            yield from _finite(x)


def test_shipped_tree_has_a_checksum_and_loads():
    from xaiframe_lmt.serialize import load_tree

    assert json.loads(SHIPPED_TREE.read_text())["checksum"].startswith("sha256:")
    assert load_tree(SHIPPED_TREE).predict(np.zeros((1, 3))).shape == (1, 1)


def _set_coef(value):
    return lambda d: d["trees"][0]["coef"][0][0].__setitem__(0, value)


@pytest.mark.parametrize("edit, keep, message", [
    (lambda d: (d.pop("checksum"), _set_coef(123.0)(d)), False, "checksum: required key is missing"),
    (lambda d: d.update(format_version=1.0), False, "format_version: must be an integer"),
    (lambda d: d.update(format_version=True), False, "format_version: must be an integer"),
    (_set_coef(1e308), True, r"trees\[0\]\.coef\[0\]\[0\]\[0\]: \|1e\+308\| is more than"),
    (_set_coef(float("nan")), True, r"not valid JSON: NaN"),
    (lambda d: d["trees"][0]["n_samples"].__setitem__(0, -5), True, r"trees\[0\]\.n_samples\[0\]: must be an integer"),
    (lambda d: d["trees"][0]["left"].__setitem__(0, 10**30), True, r"trees\[0\]\.left\[0\]: child index out of range"),
    (lambda d: d["trees"][0]["left"].__setitem__(0, 99), True, r"trees\[0\]\.left\[0\]: child index out of range"),
    (lambda d: d["trees"][0].__setitem__("coef", "x"), True, r"trees\[0\]\.coef: must be a number"),
    (lambda d: d.update(trees=[["x"]]), True, r"trees\[0\]: must be an object"),
    (lambda d: d["params"].update(max_leaves=10**30), True, r"params\.max_leaves: must be an integer"),
    (lambda d: d["params"].update(random_state="x"), True, r"params\.random_state: must be an integer"),
    (lambda d: d.update(metadata=[1]), True, r"metadata: must be an object"),
    (lambda d: d.update(feature_names=["a", "a"]), True, r"feature_names\[1\]: 'a' appears more than once"),
])
def test_corrupt_trees_are_clean_errors(small_tree, tmp_path, edit, keep, message):
    from xaiframe_lmt.serialize import load_tree

    p = _edited_tree(small_tree, tmp_path, edit, keep_checksum=keep)
    with pytest.raises(ArtifactError, match=message) as info:
        load_tree(p)
    assert str(info.value).startswith(str(p) + ": ")


def test_tree_nesting_bomb_and_long_path(small_tree, tmp_path):
    from xaiframe_lmt.serialize import load_tree

    p = tmp_path / "bomb.json"
    p.write_text("[" * 200_000)
    with pytest.raises(ArtifactError, match="nested"):
        load_tree(p)
    with pytest.raises(ArtifactError, match="too long"):
        load_tree("t" * 10_000 + ".json")


def test_saving_a_nan_coefficient_names_file_and_field(small_tree, tmp_path):
    import copy

    from xaiframe_lmt.serialize import save_tree

    est = copy.deepcopy(small_tree[1])
    est.trees_[0].coef[1, 0, 1] = np.nan
    with pytest.raises(ArtifactError, match=r"bad\.json: trees\[0\]\.coef\[1\]\[0\]\[1\]: is NaN"):
        save_tree(tmp_path / "bad.json", est)
    assert os.listdir(tmp_path) == []
    est.trees_[0].coef[1, 0, 1] = 1e300
    with pytest.raises(ArtifactError, match=r"trees\[0\]\.coef\[1\]\[0\]\[1\]: .* more than the limit"):
        save_tree(tmp_path / "bad.json", est)
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- agents
@pytest.fixture()
def agent_copy(tmp_path):
    for ext in (".json", ".npz"):
        shutil.copy(AGENTS / f"pendulum{ext}", tmp_path / f"a{ext}")
    return tmp_path / "a"


def _edit_agent_json(base, fn):
    doc = json.loads(base.with_suffix(".json").read_text())
    fn(doc)
    base.with_suffix(".json").write_text(json.dumps(doc, allow_nan=True))


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("layers"), "layers: required key is missing"),
    (lambda d: d.update(layers=5), "layers: must be a list"),
    (lambda d: d.update(layers=[[3, 64], [64, 64], [64, 2]]), r"W2: has shape \(1, 64\), the metadata's layers say \(2, 64\)"),
    (lambda d: d.update(layers=[[3, 64], [63, 64], [64, 1]]), r"layers\[1\]: takes 63 inputs"),
    (lambda d: d.update(layers=[[3, 10**30]]), r"layers\[0\]\[1\]: must be an integer"),
    (lambda d: d.update(activation="gelu"), "activation: must be one of"),
    (lambda d: d.update(squash="yes"), "squash: must be a boolean"),
    (lambda d: d.update(clip_obs=float("nan")), "not valid JSON: NaN"),
    (lambda d: d.update(format_version=1.0), "format_version: must be an integer"),
])
def test_corrupt_agent_metadata(agent_copy, edit, message):
    from xaiframe_envs.agent import load_policy

    _edit_agent_json(agent_copy, edit)
    with pytest.raises(ArtifactError, match=message):
        load_policy(agent_copy)


def test_agent_nan_weights_and_corrupt_npz(agent_copy):
    from xaiframe_envs.agent import load_policy

    npz = agent_copy.with_suffix(".npz")
    with np.load(npz) as data:
        arrays = {k: data[k].copy() for k in data.files}
    arrays["W1"][3, 4] = np.nan
    np.savez(npz, **arrays)
    with pytest.raises(ArtifactError, match=r"a\.npz: W1\[3, 4\]: is nan"):
        load_policy(agent_copy)
    arrays["W1"][3, 4] = 0.0
    arrays["extra"] = np.zeros(2)
    np.savez(npz, **arrays)
    with pytest.raises(ArtifactError, match="does not describe"):
        load_policy(agent_copy)
    npz.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ArtifactError, match="not a readable .npz"):
        load_policy(agent_copy)
    npz.unlink()
    with pytest.raises(ArtifactError, match="not found"):
        load_policy(agent_copy)


@pytest.mark.parametrize("name", ["pendulum", "docking"])
def test_shipped_agents_load(name):
    from xaiframe_envs.agent import load_policy

    net, meta = load_policy(AGENTS / name)
    assert net.n_inputs == meta["layers"][0][0]


# --------------------------------------------------------------------------- run folders
class ToyCounterfactual(Explainer):
    """A counterfactual explainer for tests: the state with p negated, when that changes the force."""

    name = "toy_cf"
    tags = ExplainerTags(kind="counterfactual", deterministic=True)

    def _fit(self, black_box, data):
        pass

    def _explain(self, x):
        cf = x.copy()
        cf[0] = -cf[0]
        a, b = self.black_box_(np.stack([x, cf]))
        c = Counterfactual(cf, b, cf - x, b - a, valid=bool(abs(b - a)[0] > 0.01))
        return CounterfactualExplanation(self.name, x, a, [c], self.feature_names_, self.output_names_, found=True,
                                         message="flip p", extras={"leaves_searched": 1})


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    run_explained(ToyCartEnv(horizon=8), toy_policy(), {"exact": ExactLinearExplainer(n_background=5),
                                                        "cfe": ToyCounterfactual()},
                  out, episodes=1, fit_episodes=0, progress=False, log=lambda m: None)
    return out


@pytest.fixture()
def run_copy(run_dir, tmp_path):
    return Path(shutil.copytree(run_dir, tmp_path / "run"))


def _edit_run_json(run, fn):
    meta = json.loads((run / "run.json").read_text())
    meta = fn(meta) or meta
    (run / "run.json").write_text(json.dumps(meta, allow_nan=True))


@pytest.mark.parametrize("edit, message", [
    (lambda m: [m], r"run\.json: top level is a list, not a JSON object"),
    (lambda m: m.pop("feature_names") and None, r"run\.json: feature_names: required key is missing"),
    (lambda m: m.update(methods={"../../outside": {"kind": "attribution"}}),
     r"run\.json: methods\.\.\./\.\./outside: '\.\./\.\./outside' is not a valid method name"),
    (lambda m: m.update(control_period_s=-1), "control_period_s: must be positive"),
    (lambda m: m.update(action_names=[]), "action_names: must not be empty"),
    (lambda m: m.update(state_low=[0.0]), "state_low: has 1 value"),
    (lambda m: m["methods"]["cfe"].update(kind="other"), r"methods\.cfe\.kind: must be one of"),
    (lambda m: m["methods"]["cfe"].update(extras="x"), r"methods\.cfe\.extras: must be an object"),
    (lambda m: m.update(feature_names=["p", "p"]), r"feature_names\[1\]: 'p' appears more than once"),
])
def test_damaged_run_json(run_copy, edit, message):
    from xaiframe.viz.data import load_run

    _edit_run_json(run_copy, edit)
    for reader in (load_run_json, read_run, summarize_run, load_run):
        with pytest.raises(RunFolderError, match=message):
            reader(run_copy)


def test_method_name_cannot_reach_outside(run_copy, tmp_path):
    (tmp_path / "outside.csv").write_text("method\n")
    _edit_run_json(run_copy, lambda m: m.update(methods={"../../outside": {"kind": "attribution"}}))
    with pytest.raises(RunFolderError):
        read_run(run_copy)


def test_summary_json_list_is_recomputed_with_a_warning(run_copy):
    from xaiframe.viz.data import load_run

    (run_copy / "summary.json").write_text("[]")
    with pytest.warns(RunFolderWarning, match=r"summary\.json: is a JSON list"):
        rv = load_run(run_copy)
    assert rv.summary["methods"]["exact"]["n"] == 8


def test_counterfactual_extras_must_be_an_object(run_copy):
    import pandas as pd

    from xaiframe.viz.data import load_run

    p = run_copy / "records" / "cfe.csv"
    assert load_run(run_copy).extras("cfe", 0, 2)["message"] == "flip p"
    df = pd.read_csv(p, dtype=str, keep_default_na=False)
    df.loc[2, "extras"] = '"just a string"'
    df.loc[3, "extras"] = "{not json"
    df.to_csv(p, index=False)
    rv = load_run(run_copy)
    with pytest.raises(RunFolderError, match=r"cfe\.csv: extras \(method cfe, episode 0, step 2\): is a JSON str"):
        rv.extras("cfe", 0, 2)
    with pytest.raises(RunFolderError, match=r"step 3\): not valid JSON"):
        rv.extras("cfe", 0, 3)


@pytest.mark.parametrize("name", ["records/exact.csv", "records/cfe.csv", "trajectory.csv"])
def test_truncated_last_row_is_dropped_with_a_warning(run_copy, name):
    p = run_copy / name
    text = p.read_text()
    p.write_text(text[: len(text) - 7])  # the last row loses its end
    with pytest.warns(TruncatedRowWarning, match=rf"{name.split('/')[-1]}: line 9: dropped an incomplete last row"):
        meta, traj, records = read_run(run_copy)
    table = traj if name == "trajectory.csv" else records[Path(name).stem]
    assert list(table["step"]) == list(range(7))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedRowWarning)
        assert summarize_run(run_copy)["methods"]["exact"]["n"] == (8 if name == "records/cfe.csv" else 7)  # the summary counts steps in the trajectory


@pytest.mark.parametrize("content, message", [
    ("", "is empty"),
    ("episode,step\n", "lacks columns"),
    ("episode,step,sim_time_s,reward,p,v,action.force\n0,0,0.0,1.0,x,0.0,1.0\n", r"p: row 1: 'x' is not a number"),
    ("episode,step,sim_time_s,reward,p,v,action.force\n0,1e30,0.0,1.0,0,0.0,1.0\n", "step: row 1"),
    ("episode,episode,sim_time_s,reward,p,v,action.force\n", "duplicate columns"),
])
def test_damaged_trajectory(run_copy, content, message):
    (run_copy / "trajectory.csv").write_text(content)
    with pytest.raises(RunFolderError, match=message):
        read_run(run_copy)


def test_writers_never_write_a_partial_row(tmp_path):
    from toy import ExactLinearExplainer as E

    w = RecordWriter(tmp_path / "r.csv", "exact", "attribution", ["p", "v"], ["force"])
    t = TrajectoryWriter(tmp_path / "t.csv", ["p", "v"], ["force"])
    before_r, before_t = (tmp_path / "r.csv").read_bytes(), (tmp_path / "t.csv").read_bytes()
    with pytest.raises(ValueError, match=r"state has shape \(3,\), expected \(2,\)"):
        w.write(0, 0, 0.0, 1, 2, 0.1, np.zeros(3), np.zeros(1))
    with pytest.raises(ValueError, match="state has shape"):
        t.write(0, 0, 0.0, 0.0, np.zeros(1), np.zeros(1))
    e = E().fit(toy_policy(), __import__("xaiframe").FitData(domain=ToyCartEnv()))
    expl = e.explain(np.zeros(2))
    expl.extras["bad"] = object()
    with pytest.raises(ValueError, match="extras cannot be written as JSON"):
        w.write(0, 0, 0.0, 1, 2, 0.1, np.zeros(2), np.zeros(1), expl)
    assert (tmp_path / "r.csv").read_bytes() == before_r and (tmp_path / "t.csv").read_bytes() == before_t
    with pytest.raises(ValueError, match="not a valid name"):
        RecordWriter(tmp_path / "x.csv", "../x", "attribution", ["p"], ["f"])
    expl.extras.pop("bad")
    w.write(0, 0, 0.0, 1, 2, 0.1, np.zeros(2), np.zeros(1), expl, error="line\nbreak")
    w.close()
    t.close()
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert len(lines) == 2 and "line break" in lines[1]
