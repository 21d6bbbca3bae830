"""Save and load fitted trees as versioned JSON (no pickle).

Format ``xaiframe-lmt`` version 2, one JSON object::

    {
      "format": "xaiframe-lmt", "format_version": 2,
      "mode": "joint" | "separate",          # one multi-output tree, or one tree per output
      "feature_names": [...], "output_names": [...],
      "params": {...},                        # the builder's parameters (informative, except
                                              #   "output_bounds": [[low...], [high...]] or null,
                                              #   the range predictions are clipped to)
      "metadata": {...},                      # free-form: env, agent fingerprint, fidelity, ...
      "checksum": "sha256:<hex>",             # of the canonical JSON of the whole document
                                              #   without "checksum" (version 1: of "trees" only)
      "trees": [{                             # one entry (joint) or one per output (separate)
        "feature": [int], "threshold": [float | null], "left": [int], "right": [int],
        "parent": [int], "depth": [int], "n_samples": [int],
        "coef": [[[float]]],                  # (n_nodes, n_outputs, n_features), data units
        "intercept": [[float]]                # (n_nodes, n_outputs)
      }]
    }

Node arrays follow :class:`TreeArrays` (node 0 is the root, leaves have
``feature == left == right == -1`` and ``threshold == null``). Floats are
written with Python's shortest round-trip repr, so a loaded tree predicts
bit-for-bit like the saved one.

Version 2 (written since the hardening release) checksums the whole document,
so an edit to ``params.output_bounds``, ``mode``, the names or the metadata
(the agent fingerprint) is caught like an edit to a coefficient. Version 1
files still load; their checksum covers only ``trees``.

Files are read through :mod:`xaiframe.core.artifacts`; every problem is an
:class:`xaiframe.core.artifacts.ArtifactError` (a ``ValueError``) whose message is
``"{file}: {field}: {problem}"``, e.g. ``tree.json: trees[0].coef[3][0][1]: is
NaN, expected a finite number``. Rejected: a missing, unreadable, oversized
(256 MiB), too deeply nested (64 levels), truncated or non-strict JSON file
(NaN/Infinity); another ``format`` or a ``format_version`` that is not the
integer 1 or 2 (``1.0`` and ``true`` are rejected); a missing or wrong
``checksum`` (required); wrong types or shapes; numbers that are not finite
or have ``|v| > 1e15`` (:data:`xaiframe.core.artifacts.MAX_ABS`); node indices out
of range, negative ``n_samples``, a structure that is not a binary tree
rooted at node 0; ``params`` of the wrong type or range. :func:`save_tree`
checks the document with the same rules before writing (a NaN coefficient
names the file and ``trees[i].coef[...]``), so every saved tree loads back,
and writes atomically (temporary file + rename, removed on failure).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.artifacts import (MAX_ABS, ArtifactError, check_choice, check_dict, check_float, check_float_array,
                                check_header, check_int, check_int_array, check_str_list, checksum, field,
                                read_json_artifact, sub_field, verify_checksum, write_json_atomic)

from .structure import TreeArrays
from .tree import LinearModelTree

__all__ = ["check_tree_file", "TREE_FORMAT", "TREE_VERSION", "TREE_VERSIONS", "save_tree", "load_tree", "tree_to_dict", "tree_from_dict", "read_metadata"]

TREE_FORMAT = "xaiframe-lmt"
TREE_VERSION = 2
#: versions this reader accepts (1: the checksum covers only "trees")
TREE_VERSIONS = (1, 2)
_INT_FIELDS = ("feature", "left", "right", "parent", "depth", "n_samples")
#: most nodes per tree and most features/outputs a tree file may describe
MAX_NODES = 10_000_000
MAX_NAMES = 100_000
MAX_N_SAMPLES = 10**15


def jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, np.generic):
        return jsonable(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return repr(v)


def _tree_payload(t: TreeArrays) -> dict[str, Any]:
    d: dict[str, Any] = {k: np.asarray(getattr(t, k)).astype(np.int64).tolist() for k in _INT_FIELDS}
    d["threshold"] = [None if math.isnan(x) else float(x) for x in np.asarray(t.threshold, dtype=np.float64).tolist()]
    d["coef"] = np.asarray(t.coef, dtype=np.float64).tolist()
    d["intercept"] = np.asarray(t.intercept, dtype=np.float64).tolist()
    return d


def _tree_doc(est: LinearModelTree, metadata: dict[str, Any] | None, source: str) -> dict[str, Any]:
    est.check_fitted()
    trees = [_tree_payload(t) for t in est.trees_]
    doc: dict[str, Any] = {
        "format": TREE_FORMAT,
        "format_version": TREE_VERSION,
        "mode": "joint" if est.tree_ is not None else "separate",
        "feature_names": list(est.feature_names_),
        "output_names": list(est.output_names_),
        "params": jsonable({k: v for k, v in est.get_params().items()
                             if k not in ("feature_names", "output_names", "progress", "n_jobs")}),
        "metadata": jsonable(metadata or {}),
        "trees": trees,
    }
    doc["checksum"] = checksum(doc, path=source)
    return doc


def tree_to_dict(est: LinearModelTree, metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON document of a fitted estimator (see the module docstring).

    A tree holding a value JSON cannot store (NaN or inf in a coefficient)
    raises :class:`~xaiframe.core.artifacts.ArtifactError` naming the field.
    """
    return _tree_doc(est, metadata, "<tree>")


def save_tree(path: str | Path, est: LinearModelTree, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``est`` to ``path`` as JSON (atomically: a temporary file is renamed); returns the path.

    The document is checked with the loader's rules first, so a tree that
    could not be loaded back (NaN, ``|v| > 1e15``, ...) is never written; the
    error names ``path`` and the field.
    """
    path = Path(path)
    if not isinstance(est, LinearModelTree):
        raise TypeError(f"save_tree saves a fitted LinearModelTree, got {type(est).__name__}")
    if path.is_dir():
        raise ValueError(f"tree file {path}: is a folder; give a file name such as tree.json")
    doc = _tree_doc(est, metadata, str(path))
    tree_from_dict(doc, str(path))  # the same checks as load_tree: what is saved loads back
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, doc, allow_nan=False, separators=(",", ":"))
    return path


def _arrays_from(d: Any, i: int, src: str, n_features: int, n_outputs: int) -> TreeArrays:
    where = f"trees[{i}]"
    check_dict(d, src, where)
    arr = {k: field(d, k, src, where) for k in (*_INT_FIELDS, "threshold", "coef", "intercept")}
    first = arr["feature"]
    if not isinstance(first, list) or not first:
        raise ArtifactError(src, f"{where}.feature", "must be a non-empty list (one entry per node)")
    n = len(first)
    if n > MAX_NODES:
        raise ArtifactError(src, f"{where}.feature", f"has {n:,} nodes, more than {MAX_NODES:,}")
    ranges = {"feature": (-1, n_features - 1), "left": (-1, n - 1), "right": (-1, n - 1), "parent": (-1, n - 1),
              "depth": (0, n - 1), "n_samples": (0, MAX_N_SAMPLES)}
    ints = {}
    for k, (lo, hi) in ranges.items():
        try:
            ints[k] = check_int_array(arr[k], src, f"{where}.{k}", shape=(n,), low=lo, high=hi)
        except ArtifactError as exc:
            if k in ("left", "right") and "must be an integer from" in exc.problem:
                raise ArtifactError(src, exc.field, f"child index out of range (the tree has {n} nodes, "
                                                    f"-1 marks a leaf): {exc.problem.split(', got ')[-1]}") from None
            raise
    thr = check_float_array(arr["threshold"], src, f"{where}.threshold", shape=(n,), allow_null=True)
    coef = check_float_array(arr["coef"], src, f"{where}.coef", shape=(n, n_outputs, n_features))
    inter = check_float_array(arr["intercept"], src, f"{where}.intercept", shape=(n, n_outputs))
    try:
        t = TreeArrays(threshold=thr, coef=coef, intercept=inter, **ints)
    except ValueError as exc:
        raise ArtifactError(src, where, str(exc)) from None
    _check_structure(t, src, where)
    return t


def _check_structure(t: TreeArrays, src: str, where: str) -> None:
    def fail(fld: str, problem: str) -> ArtifactError:
        return ArtifactError(src, f"{where}.{fld}" if fld else where, problem)

    n = t.n_nodes
    leaf = t.feature < 0
    if np.any(leaf != (t.left < 0)) or np.any(leaf != (t.right < 0)):
        raise fail("feature", "leaves and children disagree (feature -1 must go with left = right = -1)")
    inner = np.flatnonzero(~leaf)
    for arr, name in ((t.left, "left"), (t.right, "right")):
        c = arr[inner]
        bad = (c <= inner) | (c >= n)
        if np.any(bad):
            k = int(inner[np.argmax(bad)])
            raise fail(f"{name}[{k}]", f"child index out of range: node {k}'s child must come after it")
        if np.any(t.parent[c] != inner) or np.any(t.depth[c] != t.depth[inner] + 1):
            raise fail("parent", "parent/depth arrays do not match the children")
    children = np.concatenate([t.left[inner], t.right[inner]])
    if t.parent[0] != -1 or t.depth[0] != 0 or np.unique(children).size != n - 1 or 0 in set(children.tolist()):
        raise fail("", "not a binary tree rooted at node 0")
    if not np.all(np.isfinite(t.threshold[inner])) or not np.all(np.isnan(t.threshold[leaf])):
        raise fail("threshold", "thresholds must be numbers at splits and null at leaves")


# params read back into the estimator: name -> check of the JSON value (None = absent or null)
def _int_param(low: int, high: int):
    return lambda v, src, name: check_int(v, src, name, low, high)


def _float_param(low: float, high: float):
    return lambda v, src, name: check_float(v, src, name, low=low, high=high)


def _any_json(v: Any, src: str, name: str) -> Any:
    return v


def _random_state(v: Any, src: str, name: str) -> Any:
    return check_int(v, src, name, 0, 2**32 - 1)


def _output_weights(v: Any, src: str, name: str) -> Any:
    return check_float_array(v, src, name, ndim=1, max_abs=MAX_ABS).tolist()


def _output_bounds(v: Any, src: str, name: str) -> Any:
    # JSON has no infinity: an unbounded side was written as null
    low_high = check_float_array(v, src, name, ndim=2, allow_null=True)
    if low_high.shape[0] != 2:
        raise ArtifactError(src, name, f"must be [[low...], [high...]], has shape {low_high.shape}")
    low = np.where(np.isnan(low_high[0]), -math.inf, low_high[0])
    high = np.where(np.isnan(low_high[1]), math.inf, low_high[1])
    return (low.tolist(), high.tolist())


_PARAMS = {
    "max_leaves": _int_param(1, 10**7), "min_samples_leaf": _int_param(1, MAX_N_SAMPLES),
    "min_loss_decrease": _float_param(0.0, MAX_ABS), "n_thresholds": _int_param(1, 10**7),
    "n_thresholds_psv": _int_param(0, 10**7), "jitter": _float_param(0.0, MAX_ABS),
    "ofs": _any_json, "exclude_features": _any_json, "ridge": _float_param(0.0, MAX_ABS),
    "n_trees": _int_param(1, 10**6), "validation_fraction": _float_param(0.0, 1.0),
    "random_state": _random_state, "output_weights": _output_weights, "output_bounds": _output_bounds,
}


def tree_from_dict(doc: Any, source: str = "<dict>") -> tuple[LinearModelTree, dict[str, Any]]:
    """Rebuild a fitted estimator from a JSON document; returns ``(estimator, metadata)``.

    Every problem raises :class:`~xaiframe.core.artifacts.ArtifactError` (a
    ``ValueError``) naming ``source``, the field and the problem.
    """
    src = str(source)
    check_header(doc, src, format=TREE_FORMAT, versions=set(TREE_VERSIONS))
    mode = check_choice(field(doc, "mode", src), ("joint", "separate"), src, "mode")
    fnames = check_str_list(field(doc, "feature_names", src), src, "feature_names", unique=True, max_items=MAX_NAMES)
    onames = check_str_list(field(doc, "output_names", src), src, "output_names", unique=True, max_items=MAX_NAMES)
    trees = field(doc, "trees", src, types=list)
    expected = 1 if mode == "joint" else len(onames)
    if len(trees) != expected:
        raise ArtifactError(src, "trees", f"mode {mode!r} with {len(onames)} output(s) needs {expected} tree(s), "
                                          f"found {len(trees)}")
    stored = field(doc, "checksum", src, default=None)
    n_out = len(onames) if mode == "joint" else 1
    arrays = [_arrays_from(t, i, src, len(fnames), n_out) for i, t in enumerate(trees)]
    if doc["format_version"] == 1:
        verify_checksum(stored, trees, src, "checksum", covers="the trees")
    params = field(doc, "params", src, types=dict, default=None) or {}
    keep: dict[str, Any] = {}
    for k, check in _PARAMS.items():
        v = params.get(k)
        if v is not None:
            keep[k] = check(v, src, sub_field("params", k))
    meta = field(doc, "metadata", src, types=dict, default=None) or {}
    try:
        est = LinearModelTree.from_arrays(arrays if mode == "separate" else arrays[0], feature_names=fnames,
                                          output_names=onames, multi_output=mode, **keep)
        est.bounds()
    except (TypeError, ValueError, OverflowError) as exc:
        raise ArtifactError(src, "params", str(exc)) from None
    if doc["format_version"] >= 2:  # last: a malformed field is named as such, a well-formed edit is caught here
        verify_checksum(stored, {k: v for k, v in doc.items() if k != "checksum"}, src, "checksum",
                        covers="the document's contents")
    return est, meta


def load_tree(path: str | Path, with_metadata: bool = False) -> Any:
    """Load a tree saved by :func:`save_tree`: the estimator, or ``(estimator, metadata)``."""
    doc = read_json_artifact(path, what="tree file", format=TREE_FORMAT, versions=set(TREE_VERSIONS))
    est, meta = tree_from_dict(doc, str(path))
    return (est, meta) if with_metadata else est


def read_metadata(path: str | Path) -> dict[str, Any]:
    """Only the metadata of a tree file (validates the whole file)."""
    return load_tree(path, with_metadata=True)[1]


def check_tree_file(path: Any, name: str = "tree_path") -> None:
    """Parameter check for explainers taking a saved tree: the file loads, else ``ValueError`` naming ``name``.

    Explainers call it in ``validate_params`` so ``--tree afile.txt`` fails before any work (a tree
    loads in milliseconds), instead of as a fit failure after the agent's trajectories were collected.
    """
    if path is None:
        return
    try:
        load_tree(path)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
