"""Held-out states of a loaded tree that are really held out (issue 25, item 0).

A saved tree is rebuilt from nothing but its file, so the states it was trained on are gone; the explainer
that loads it still reports a held-out fidelity. Two things keep that measurement off the training rows:

* the random held-out states come from their own stream, ``default_rng([seed, HELD_OUT_STREAM])``, never
  from ``default_rng(seed)``, the stream a build draws its random training states from first;
* the agent-trajectory rows a build trained on (the only other rows a caller can hand in again: an agent's
  rollouts are deterministic per seed) travel with the tree as 32-bit row hashes (``training_rows``
  metadata); a held-out candidate whose hash is among them is dropped. A false match (odds ``n / 2**32``
  per row) only drops a fresh row, it never keeps a training one. On-policy rows
  (:mod:`xaiframe_lmt.on_policy`) need no hashes: their episode seeds (from ``10**10`` on) lie above
  every run, fit and held-out seed (``MAX_SEED`` + 100 000 + ``MAX_FIT_EPISODES`` at most), and their
  perturbed rows are not any episode's.
"""
from __future__ import annotations

import base64
import zlib
from typing import Any, Mapping

import numpy as np

__all__ = ["HELD_OUT_STREAM", "HASH_KIND", "held_out_rng", "row_hashes", "encode_row_hashes", "decode_row_hashes",
           "drop_training_rows"]

#: second word of the held-out stream's seed: any fixed value other streams of this plugin do not use
HELD_OUT_STREAM = 0x4E1D_0C7
#: the hash recorded next to the hashes, so a reader can tell which function made them
HASH_KIND = "splitmix64-rows-u32"
_M1, _M2, _GOLD = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB), np.uint64(0x9E3779B97F4A7C15)


def held_out_rng(random_state: int | None) -> np.random.Generator:
    """The held-out states' own random stream for ``random_state`` (independent of ``default_rng(random_state)``)."""
    return np.random.default_rng(None if random_state is None else [int(random_state), HELD_OUT_STREAM])


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def row_hashes(X: Any) -> np.ndarray:
    """One 32-bit hash per row of ``X`` from the rows' float64 bit patterns (-0.0 counts as 0.0)."""
    arr = np.ascontiguousarray(np.atleast_2d(np.asarray(X, dtype=np.float64)) + 0.0)  # + 0.0: -0.0 -> 0.0
    with np.errstate(over="ignore"):
        h = np.full(len(arr), np.uint64(len(arr[0]) if len(arr) else 0), dtype=np.uint64)
        for col in arr.view(np.uint64).T:
            h = _mix(h * _GOLD + col)
    return (h >> np.uint64(32)).astype(np.uint32)


def encode_row_hashes(X: Any) -> dict[str, Any]:
    """The training rows' identity for a tree's metadata: sorted unique hashes, delta-coded, zlib, base64."""
    h = np.unique(row_hashes(X)) if len(np.atleast_2d(X)) else np.zeros(0, np.uint32)
    deltas = np.diff(h, prepend=np.uint32(0)).astype("<u4")
    return {"kind": HASH_KIND, "n_rows": int(len(np.atleast_2d(X))), "n_hashes": int(len(h)),
            "data": base64.b64encode(zlib.compress(deltas.tobytes(), 9)).decode("ascii")}


def decode_row_hashes(doc: Mapping[str, Any]) -> np.ndarray:
    """The sorted hashes of ``encode_row_hashes``; ``ValueError`` naming the problem for anything else."""
    if not isinstance(doc, Mapping) or doc.get("kind") != HASH_KIND or not isinstance(doc.get("data"), str):
        raise ValueError(f"training_rows: expected {{'kind': {HASH_KIND!r}, 'data': base64, ...}}")
    try:
        raw = zlib.decompress(base64.b64decode(doc["data"], validate=True))
    except (ValueError, zlib.error) as exc:
        raise ValueError(f"training_rows: cannot decode the row hashes ({exc})") from None
    if len(raw) % 4:
        raise ValueError("training_rows: the row hashes are not whole 32-bit words")
    return np.cumsum(np.frombuffer(raw, dtype="<u4"), dtype=np.uint64).astype(np.uint32)


def drop_training_rows(X: np.ndarray, hashes: np.ndarray | None) -> tuple[np.ndarray, int]:
    """``X`` without the rows whose hash is in ``hashes`` (sorted); the kept rows and how many were dropped."""
    if hashes is None or len(hashes) == 0 or len(X) == 0:
        return X, 0
    hit = np.isin(row_hashes(X), hashes, assume_unique=False)
    return X[~hit], int(hit.sum())
