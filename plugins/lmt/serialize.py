"""Save and load fitted trees as versioned JSON (no pickle).

Format ``xaiframe-lmt`` version 1, one JSON object::

    {
      "format": "xaiframe-lmt", "format_version": 1,
      "mode": "joint" | "separate",          # one multi-output tree, or one tree per output
      "feature_names": [...], "output_names": [...],
      "params": {...},                        # the builder's parameters (informative, except
                                              #   "output_bounds": [[low...], [high...]] or null,
                                              #   the range predictions are clipped to)
      "metadata": {...},                      # free-form: env, agent fingerprint, fidelity, ...
      "checksum": "sha256:<hex>",             # of the canonical JSON of "trees"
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
bit-for-bit like the saved one. A missing, truncated, corrupt, edited
(checksum) or wrong-version file raises ``ValueError`` naming the file and
the problem.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .structure import TreeArrays
from .tree import LinearModelTree

__all__ = ["TREE_FORMAT", "TREE_VERSION", "save_tree", "load_tree", "tree_to_dict", "tree_from_dict", "read_metadata"]

TREE_FORMAT = "xaiframe-lmt"
TREE_VERSION = 1
_INT_FIELDS = ("feature", "left", "right", "parent", "depth", "n_samples")


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return repr(v)


def _tree_payload(t: TreeArrays) -> dict[str, Any]:
    d: dict[str, Any] = {k: np.asarray(getattr(t, k)).astype(np.int64).tolist() for k in _INT_FIELDS}
    d["threshold"] = [None if not math.isfinite(x) else float(x) for x in t.threshold.tolist()]
    d["coef"] = t.coef.tolist()
    d["intercept"] = t.intercept.tolist()
    return d


def _checksum(trees: list[dict[str, Any]]) -> str:
    canon = json.dumps(trees, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return "sha256:" + hashlib.sha256(canon.encode()).hexdigest()


def tree_to_dict(est: LinearModelTree, metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON document of a fitted estimator (see the module docstring)."""
    est._check_fitted()
    trees = [_tree_payload(t) for t in est.trees_]
    return {
        "format": TREE_FORMAT,
        "format_version": TREE_VERSION,
        "mode": "joint" if est.tree_ is not None else "separate",
        "feature_names": list(est.feature_names_),
        "output_names": list(est.output_names_),
        "params": _jsonable({k: v for k, v in est.get_params().items()
                             if k not in ("feature_names", "output_names", "progress", "n_jobs")}),
        "metadata": _jsonable(metadata or {}),
        "checksum": _checksum(trees),
        "trees": trees,
    }


def save_tree(path: str | Path, est: LinearModelTree, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``est`` to ``path`` as JSON (atomically: a temporary file is renamed); returns the path."""
    path = Path(path)
    doc = tree_to_dict(est, metadata)
    text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    tmp.replace(path)
    return path


def _fail(src: str, problem: str) -> ValueError:
    return ValueError(f"tree file {src}: {problem}")


def _arrays_from(d: Any, i: int, src: str, n_features: int, n_outputs: int) -> TreeArrays:
    where = f"tree {i}"
    if not isinstance(d, dict):
        raise _fail(src, f"{where} is not an object")
    missing = [k for k in (*_INT_FIELDS, "threshold", "coef", "intercept") if k not in d]
    if missing:
        raise _fail(src, f"{where} lacks {missing}")
    try:
        ints = {k: np.asarray(d[k], dtype=np.int64) for k in _INT_FIELDS}
        thr = np.asarray([np.nan if v is None else v for v in d["threshold"]], dtype=np.float64)
        coef = np.asarray(d["coef"], dtype=np.float64)
        inter = np.asarray(d["intercept"], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _fail(src, f"{where} has malformed arrays: {exc}") from None
    n = len(ints["feature"])
    if n == 0:
        raise _fail(src, f"{where} has no nodes")
    if coef.shape != (n, n_outputs, n_features) or inter.shape != (n, n_outputs):
        raise _fail(src, f"{where}: coef/intercept shapes {coef.shape}/{inter.shape}, expected "
                         f"{(n, n_outputs, n_features)}/{(n, n_outputs)}")
    try:
        t = TreeArrays(threshold=thr, coef=coef, intercept=inter, **ints)
    except ValueError as exc:
        raise _fail(src, f"{where}: {exc}") from None
    _check_structure(t, src, where)
    return t


def _check_structure(t: TreeArrays, src: str, where: str) -> None:
    n = t.n_nodes
    leaf = t.feature < 0
    if np.any(t.feature >= t.n_features):
        raise _fail(src, f"{where}: a split feature index is out of range")
    if np.any(leaf != (t.left < 0)) or np.any(leaf != (t.right < 0)):
        raise _fail(src, f"{where}: leaves and children disagree (feature -1 must go with left = right = -1)")
    inner = np.flatnonzero(~leaf)
    for arr, name in ((t.left, "left"), (t.right, "right")):
        c = arr[inner]
        if np.any(c <= inner) or np.any(c >= n):
            raise _fail(src, f"{where}: {name} child index out of range")
        if np.any(t.parent[c] != inner) or np.any(t.depth[c] != t.depth[inner] + 1):
            raise _fail(src, f"{where}: parent/depth arrays do not match the children")
    children = np.concatenate([t.left[inner], t.right[inner]])
    if t.parent[0] != -1 or t.depth[0] != 0 or np.unique(children).size != n - 1 or 0 in set(children.tolist()):
        raise _fail(src, f"{where}: not a binary tree rooted at node 0")
    if not np.all(np.isfinite(t.threshold[inner])) or not np.all(np.isnan(t.threshold[leaf])):
        raise _fail(src, f"{where}: thresholds must be numbers at splits and null at leaves")
    if not (np.all(np.isfinite(t.coef)) and np.all(np.isfinite(t.intercept))):
        raise _fail(src, f"{where}: leaf functions contain non-finite numbers")


def tree_from_dict(doc: Any, source: str = "<dict>") -> tuple[LinearModelTree, dict[str, Any]]:
    """Rebuild a fitted estimator from a JSON document; returns ``(estimator, metadata)``."""
    if not isinstance(doc, dict):
        raise _fail(source, "top level is not a JSON object")
    if doc.get("format") != TREE_FORMAT:
        raise _fail(source, f"format is {doc.get('format')!r}, expected {TREE_FORMAT!r}")
    if doc.get("format_version") != TREE_VERSION:
        raise _fail(source, f"format version {doc.get('format_version')!r} is not supported (this xaiframe "
                            f"reads version {TREE_VERSION})")
    for k in ("mode", "feature_names", "output_names", "trees"):
        if k not in doc:
            raise _fail(source, f"missing key {k!r}")
    fnames, onames, trees, mode = doc["feature_names"], doc["output_names"], doc["trees"], doc["mode"]
    if not (isinstance(fnames, list) and all(isinstance(s, str) for s in fnames) and fnames):
        raise _fail(source, "feature_names must be a non-empty list of strings")
    if not (isinstance(onames, list) and all(isinstance(s, str) for s in onames) and onames):
        raise _fail(source, "output_names must be a non-empty list of strings")
    if mode not in ("joint", "separate"):
        raise _fail(source, f"mode must be 'joint' or 'separate', got {mode!r}")
    if not isinstance(trees, list) or not trees:
        raise _fail(source, "trees must be a non-empty list")
    expected = 1 if mode == "joint" else len(onames)
    if len(trees) != expected:
        raise _fail(source, f"mode {mode!r} with {len(onames)} outputs needs {expected} tree(s), found {len(trees)}")
    if "checksum" in doc and doc["checksum"] != _checksum(trees):
        raise _fail(source, "checksum mismatch: the trees were changed or damaged after saving")
    n_out = len(onames) if mode == "joint" else 1
    arrays = [_arrays_from(t, i, source, len(fnames), n_out) for i, t in enumerate(trees)]
    params = doc.get("params") or {}
    keep = {k: params[k] for k in ("max_leaves", "min_samples_leaf", "min_loss_decrease", "n_thresholds",
                                   "n_thresholds_psv", "jitter", "ofs", "exclude_features", "ridge", "n_trees",
                                   "validation_fraction", "random_state", "output_weights", "output_bounds")
            if k in params}
    ob = keep.get("output_bounds")
    if isinstance(ob, list) and len(ob) == 2 and all(isinstance(v, list) for v in ob):
        # JSON has no infinity: an unbounded side was written as null
        keep["output_bounds"] = ([-math.inf if v is None else v for v in ob[0]],
                                 [math.inf if v is None else v for v in ob[1]])
    if not isinstance(keep.get("random_state"), (int, type(None))):
        keep.pop("random_state")
    est = LinearModelTree.from_arrays(arrays if mode == "separate" else arrays[0], feature_names=fnames,
                                      output_names=onames, multi_output=mode, **keep)
    try:
        est.bounds()
    except ValueError as exc:
        raise _fail(source, str(exc)) from None
    meta = doc.get("metadata") or {}
    return est, meta if isinstance(meta, dict) else {}


def load_tree(path: str | Path, with_metadata: bool = False) -> Any:
    """Load a tree saved by :func:`save_tree`: the estimator, or ``(estimator, metadata)``."""
    path = Path(path)
    if not path.is_file():
        raise _fail(str(path), "not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise _fail(str(path), f"cannot be read: {exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _fail(str(path), f"is not valid JSON (truncated or corrupt?): {exc}") from None
    est, meta = tree_from_dict(doc, str(path))
    return (est, meta) if with_metadata else est


def read_metadata(path: str | Path) -> dict[str, Any]:
    """Only the metadata of a tree file (validates the whole file)."""
    return load_tree(path, with_metadata=True)[1]
