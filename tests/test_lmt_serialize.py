"""Versioned JSON trees: identical predictions after a round trip; corrupt files fail clearly."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from xaiframe_lmt.serialize import TREE_VERSION, load_tree, save_tree, tree_from_dict
from xaiframe_lmt.tree import LinearModelTree


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 3))
    Y = np.stack([np.abs(X[:, 0]) + X[:, 1] ** 2, np.sin(2 * X[:, 2])], axis=1)
    return X, Y


@pytest.mark.parametrize("mode", ["joint", "separate"])
def test_round_trip_gives_identical_predictions(tmp_path, data, mode):
    X, Y = data
    est = LinearModelTree(max_leaves=12, multi_output=mode, feature_names=["a", "b", "c"], output_names=["u", "v"],
                          ofs={0: ["a", "b"], 2: ["c", "a"]}, random_state=0).fit(X, Y)
    path = save_tree(tmp_path / "t.json", est, metadata={"env": "test", "value": np.float64(1.5)})
    back, meta = load_tree(path, with_metadata=True)
    np.testing.assert_array_equal(back.predict(X), est.predict(X))
    np.testing.assert_array_equal(back.apply(X), est.apply(X))
    assert back.feature_names_ == ("a", "b", "c") and back.output_names_ == ("u", "v")
    assert (back.tree_ is None) == (mode == "separate")
    assert meta == {"env": "test", "value": 1.5}
    assert back.structure() == est.structure()
    doc = json.loads(path.read_text())
    assert doc["format"] == "xaiframe-lmt" and doc["format_version"] == TREE_VERSION


@pytest.fixture()
def saved(tmp_path, data):
    X, Y = data
    est = LinearModelTree(max_leaves=6, random_state=0).fit(X, Y)
    return save_tree(tmp_path / "tree.json", est)


def _edit(path, fn):
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def test_truncated_file_fails_naming_file(saved):
    saved.write_text(saved.read_text()[: len(saved.read_text()) // 2])
    with pytest.raises(ValueError, match=r"tree\.json.*not valid JSON"):
        load_tree(saved)


def test_missing_file_and_wrong_format(tmp_path, saved):
    with pytest.raises(ValueError, match="not found"):
        load_tree(tmp_path / "nope.json")
    _edit(saved, lambda d: d.update(format="something-else"))
    with pytest.raises(ValueError, match="format is 'something-else'"):
        load_tree(saved)


def test_wrong_version_fails(saved):
    _edit(saved, lambda d: d.update(format_version=99))
    with pytest.raises(ValueError, match="version 99 is not supported"):
        load_tree(saved)


def test_edited_numbers_fail_the_checksum(saved):
    _edit(saved, lambda d: d["trees"][0]["coef"][0][0].__setitem__(0, 123.0))
    with pytest.raises(ValueError, match="checksum mismatch"):
        load_tree(saved)


def test_structural_corruption_fails_even_without_checksum(saved):
    def break_children(d):
        d.pop("checksum")
        d["trees"][0]["left"][0] = 99

    _edit(saved, break_children)
    with pytest.raises(ValueError, match="child index out of range"):
        load_tree(saved)


def test_wrong_shapes_and_missing_keys_fail(saved):
    def drop(d):
        d.pop("checksum")
        d["trees"][0]["intercept"] = d["trees"][0]["intercept"][:-1]

    _edit(saved, drop)
    with pytest.raises(ValueError, match=r"trees\[0\]\.intercept: has shape"):
        load_tree(saved)
    _edit(saved, lambda d: d.pop("trees"))
    with pytest.raises(ValueError, match="trees: required key is missing"):
        load_tree(saved)


def test_not_an_object(saved):
    saved.write_text("[1, 2, 3]")
    with pytest.raises(ValueError, match="not a JSON object"):
        load_tree(saved)


def test_output_bounds_survive_a_round_trip_and_are_checked(tmp_path, data):
    X, Y = data
    est = LinearModelTree(max_leaves=6, random_state=0, output_bounds=([-0.5, -np.inf], [0.5, 0.2])).fit(X, Y)
    p = save_tree(tmp_path / "b.json", est)
    back = load_tree(p)
    np.testing.assert_array_equal(back.predict(X), est.predict(X))
    assert back.predict(X)[:, 0].max() <= 0.5 and back.predict(X)[:, 1].max() <= 0.2
    assert back.bounds()[0][1] == -np.inf

    def invert(d):
        d["params"]["output_bounds"] = [[1.0, 1.0], [0.0, 0.0]]

    _edit(p, invert)
    with pytest.raises(ValueError, match=r"b\.json: params.*output_bounds"):
        load_tree(p)


def test_the_checksum_covers_the_whole_document(saved, tmp_path):
    """An edit outside the trees (the clip range, the mode, the names, the agent fingerprint) is caught too."""
    import json

    doc = json.loads(Path(saved).read_text())
    assert doc["format_version"] == 2
    edits = [lambda d: d["params"].__setitem__("output_bounds", [[-50.0] * len(d["output_names"]),
                                                                 [50.0] * len(d["output_names"])]),
             lambda d: d["metadata"].__setitem__("agent_fingerprint", [0.0]),
             lambda d: d.__setitem__("feature_names", list(reversed(d["feature_names"]))),
             lambda d: d["params"].__setitem__("max_leaves", 7)]
    for i, edit in enumerate(edits):
        d = json.loads(json.dumps(doc))
        edit(d)
        p = tmp_path / f"edit{i}.json"
        p.write_text(json.dumps(d))
        with pytest.raises(ValueError, match="checksum mismatch"):
            load_tree(p)


def test_version_1_files_still_load():
    """The checksum of a version 1 file covers only its trees (files written before version 2)."""
    import json

    from xaiframe.core.artifacts import checksum

    doc = json.loads((Path(__file__).resolve().parents[1] / "plugins/lmt/trees/pendulum.json").read_text())
    doc["format_version"] = 1
    doc["checksum"] = checksum(doc["trees"])
    est, _ = tree_from_dict(doc, "v1.json")
    assert est.n_leaves_ > 1
