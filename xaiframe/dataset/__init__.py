"""Explain a dataset of states (logs, recorded runs) in resumable parquet shards, in this process or on Ray.

``xaiframe explain-dataset`` is :mod:`.command`; the library side is
:func:`explain_dataset` (a fitted explainer, an array of states, an output
folder, a backend) and :func:`read_results` (the shards as one DataFrame).
The folder format is in :mod:`.core`'s docstring and the README.
"""
from __future__ import annotations

from .core import (
    DEFAULT_CHUNK,
    FORMAT,
    FORMAT_VERSION,
    DatasetFolderError,
    explain_dataset,
    read_manifest,
    read_results,
    shard_columns,
)
from .states import StatesError, file_fingerprint, load_states

__all__ = ["DEFAULT_CHUNK", "FORMAT", "FORMAT_VERSION", "DatasetFolderError", "StatesError", "explain_dataset",
           "file_fingerprint", "load_states", "read_manifest", "read_results", "shard_columns"]
