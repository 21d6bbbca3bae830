"""Trained amortized-SHAP explainers on disk: ``NAME.npz`` (the network) + ``NAME.json`` (everything else).

No pickle: the npz holds plain float arrays read with ``np.load(allow_pickle=False)``, the JSON is strict.

``NAME.json`` (format ``xaiframe-amortized-shap``, ``format_version`` 1)::

    {"format": "xaiframe-amortized-shap", "format_version": 1,
     "env": "docking" | null,                  # the environment it was trained for, when known
     "feature_names": [...], "output_names": [...],
     "players": [0, 1, ...],                   # features the background varies in (the game's players)
     "layers": [[9, 128], [128, 128], ...],    # [n_in, n_out] per Linear layer (ReLU between), chained;
                                               #   the first takes the d features, the last gives m * n_outputs
     "activation": "relu",
     "background": {"centres": [[...], ...],   # k x d: the k-means centres of shap_kernel's background
                    "weights": [...]},         #   k positive weights
     "expected_value": [...],                  # E[f] over the weighted centres, per output
     "background_params": {"n_background": 100, "n_background_states": 2000,
                           "use_trajectory_states": false, "random_state": 0},
     "recipe": {...},                          # the training parameters (see xaiframe_shap_amortized.train)
     "training": {"time_s": ..., "epoch_losses": [...], "n_states": ..., ...},
     "accuracy": {...} | null,                 # error against exact Kernel SHAP on held-out states
     "agent_fingerprint": {"states": [[...]], "actions": [[...]]},  # the agent's actions on probe states
     "npz_sha256": "<64 hex>",                 # of the npz file's bytes
     "checksum": "sha256:<hex>"}               # of the canonical JSON of everything above

``NAME.npz``: ``W{i}`` ``(n_in, n_out)`` and ``b{i}`` ``(n_out,)`` float32 per layer (``h @ W + b``),
``input_mean``/``input_std`` ``(d,)`` (``std > 0``) and ``output_scale`` ``(n_outputs,)`` (``> 0``) float64.

Every problem - a missing or truncated file, a flipped byte in either, an edited number, a wrong shape, a
non-finite value, another format or version - is an :class:`xaiframe.core.artifacts.ArtifactError` (a
``ValueError``) ``"{file}: {field}: {problem}"``.
"""
from __future__ import annotations

import hashlib
import io
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.artifacts import (
    ArtifactError,
    check_choice,
    check_float_array,
    check_int,
    check_str_list,
    checksum,
    field,
    read_bytes_artifact,
    read_json_artifact,
    sub_field,
    verify_checksum,
    write_bytes_atomic,
    write_json_atomic,
)

from .network import AmortizedNetwork

__all__ = ["WEIGHTS_FORMAT", "WEIGHTS_VERSION", "SavedExplainer", "load_weights", "save_weights", "weights_paths"]

WEIGHTS_FORMAT = "xaiframe-amortized-shap"
WEIGHTS_VERSION = 1
#: most layers and widest layer a weights file may describe
MAX_LAYERS = 16
MAX_WIDTH = 8192
_MAX_NPZ_BYTES = 256 * 1024 * 1024


@dataclass
class SavedExplainer:
    """What a weights file holds: the network, the game it was trained on and its metadata (the JSON)."""

    network: AmortizedNetwork
    centres: np.ndarray
    centre_weights: np.ndarray
    expected_value: np.ndarray
    players: np.ndarray
    meta: dict[str, Any]


def weights_paths(path: str | Path) -> tuple[Path, Path]:
    """``(NAME.npz, NAME.json)`` for ``NAME``, ``NAME.npz`` or ``NAME.json``."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".npz", ".json") else p
    return stem.with_name(stem.name + ".npz"), stem.with_name(stem.name + ".json")


def save_weights(path: str | Path, network: AmortizedNetwork, meta: dict[str, Any]) -> Path:
    """Write ``NAME.npz`` and ``NAME.json`` (``meta``: every JSON key but the header, hash and checksum)."""
    npz, js = weights_paths(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    for i, (W, b) in enumerate(network.layers):
        arrays[f"W{i}"] = np.asarray(W, dtype=np.float32)
        arrays[f"b{i}"] = np.asarray(b, dtype=np.float32)
    arrays["input_mean"] = network.input_mean
    arrays["input_std"] = network.input_std
    arrays["output_scale"] = network.output_scale
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    doc = {"format": WEIGHTS_FORMAT, "format_version": WEIGHTS_VERSION, **meta,
           "layers": network.layer_sizes, "activation": "relu", "npz_sha256": hashlib.sha256(data).hexdigest()}
    doc.pop("checksum", None)
    doc["checksum"] = checksum(doc, path=js)
    write_bytes_atomic(npz, data)
    write_json_atomic(js, doc, indent=1, sort_keys=True)
    return js


def load_weights(path: str | Path) -> SavedExplainer:
    """Read and check both files; any problem is an ``ArtifactError`` naming the file and field."""
    npz, js = weights_paths(path)
    doc = read_json_artifact(js, what="amortized SHAP weights metadata", format=WEIGHTS_FORMAT,
                             versions={WEIGHTS_VERSION})
    verify_checksum(doc.get("checksum"), {k: v for k, v in doc.items() if k != "checksum"}, js,
                    covers="the weights metadata")
    features = check_str_list(field(doc, "feature_names", js), js, "feature_names", unique=True)
    outputs = check_str_list(field(doc, "output_names", js), js, "output_names", unique=True)
    d, o = len(features), len(outputs)
    players = np.asarray(field(doc, "players", js, types=list), dtype=object)
    players = np.array([check_int(v, js, sub_field("players", i), 0, d - 1) for i, v in enumerate(players)],
                       dtype=np.int64)
    if len(set(players.tolist())) != len(players) or np.any(np.diff(players) <= 0):
        raise ArtifactError(js, "players", "must be increasing feature indices without repeats")
    m = len(players)
    if m < 1:
        raise ArtifactError(js, "players", "must name at least one feature")
    check_choice(field(doc, "activation", js), ("relu",), js, "activation")
    sizes = _check_layers(field(doc, "layers", js, types=list), js, d, m * o)
    bg = field(doc, "background", js, types=dict)
    centres = check_float_array(field(bg, "centres", js, "background"), js, "background.centres", shape=(None, d))
    cw = check_float_array(field(bg, "weights", js, "background"), js, "background.weights",
                           shape=(len(centres),))
    if len(centres) < 1 or np.any(cw <= 0):
        raise ArtifactError(js, "background", "needs at least one centre, every weight positive")
    ev = check_float_array(field(doc, "expected_value", js), js, "expected_value", shape=(o,))
    fp = field(doc, "agent_fingerprint", js, types=dict)
    check_float_array(field(fp, "states", js, "agent_fingerprint"), js, "agent_fingerprint.states", shape=(None, d))
    check_float_array(field(fp, "actions", js, "agent_fingerprint"), js, "agent_fingerprint.actions",
                      shape=(None, o))
    sha = field(doc, "npz_sha256", js, types=str)

    data = read_bytes_artifact(npz, what="amortized SHAP weights file", max_bytes=_MAX_NPZ_BYTES)
    if hashlib.sha256(data).hexdigest() != sha:
        raise ArtifactError(npz, None, f"does not match its metadata {js.name} (npz_sha256): the file was changed "
                                       f"or damaged after saving")
    expected: dict[str, tuple[int, ...]] = {}
    for i, (n_in, n_out) in enumerate(sizes):
        expected[f"W{i}"] = (n_in, n_out)
        expected[f"b{i}"] = (n_out,)
    expected.update(input_mean=(d,), input_std=(d,), output_scale=(o,))
    arrays = _read_npz(npz, data, expected)
    if np.any(arrays["input_std"] <= 0) or np.any(arrays["output_scale"] <= 0):
        raise ArtifactError(npz, "input_std" if np.any(arrays["input_std"] <= 0) else "output_scale",
                            "must be positive")
    net = AmortizedNetwork([(arrays[f"W{i}"], arrays[f"b{i}"]) for i in range(len(sizes))], arrays["input_mean"],
                           arrays["input_std"], arrays["output_scale"], m)
    return SavedExplainer(net, centres, cw, ev, players, doc)


def _check_layers(layers: list[Any], js: Path, d: int, n_last: int) -> list[tuple[int, int]]:
    if not 1 <= len(layers) <= MAX_LAYERS:
        raise ArtifactError(js, "layers", f"must list 1 to {MAX_LAYERS} layers, lists {len(layers)}")
    sizes: list[tuple[int, int]] = []
    for i, pair in enumerate(layers):
        name = sub_field("layers", i)
        if not isinstance(pair, list) or len(pair) != 2:
            raise ArtifactError(js, name, "must be [n_in, n_out]")
        n_in, n_out = (check_int(v, js, sub_field(name, k), 1, MAX_WIDTH) for k, v in enumerate(pair))
        if n_in != (d if i == 0 else sizes[-1][1]):
            raise ArtifactError(js, name, f"takes {n_in} inputs, expected {d if i == 0 else sizes[-1][1]}")
        sizes.append((n_in, n_out))
    if sizes[-1][1] != n_last:
        raise ArtifactError(js, sub_field("layers", len(sizes) - 1),
                            f"gives {sizes[-1][1]} outputs, expected players x outputs = {n_last}")
    return sizes


def _read_npz(npz: Path, data: bytes, expected: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            names = set(z.files)
            if names != set(expected):
                extra, missing = sorted(names - set(expected)), sorted(set(expected) - names)
                raise ArtifactError(npz, None, f"arrays do not match the metadata: missing {missing}, "
                                               f"unexpected {extra}")
            for k in expected:
                arrays[k] = z[k]
    except ArtifactError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, SyntaxError) as exc:
        raise ArtifactError(npz, None, f"is not a readable .npz archive: {type(exc).__name__}: {exc}") from None
    for k, shape in expected.items():
        a = arrays[k]
        if a.dtype.kind != "f":
            raise ArtifactError(npz, k, f"must hold floats, holds {a.dtype}")
        arrays[k] = check_float_array(a, npz, k, shape=shape)
    return arrays
