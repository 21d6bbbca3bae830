"""Explain a dataset of states (logs, recorded runs) in resumable parquet shards, in this process or on Ray.

The library side is :func:`explain_dataset` (a fitted explainer, an array of
states, an output folder, a :class:`~xaiframe.run.config.RunConfig` with its
backend) and :func:`read_results` (the shards as one DataFrame); the command,
``xaiframe explain-dataset``, is :mod:`xaiframe.cli.dataset`. The folder format
is in :mod:`.core`'s docstring and the docs.

May import: :mod:`xaiframe.run` (the backend interface, the configuration),
:mod:`xaiframe.core` and the plugin host; not the other modes, not the command
line.
"""
from __future__ import annotations

from xaiframe.dataset.core import (
    DEFAULT_CHUNK,
    FORMAT,
    FORMAT_VERSION,
    DatasetFolderError,
    explain_dataset,
    read_manifest,
    read_results,
    shard_columns,
)
from xaiframe.dataset.states import StatesError, file_fingerprint, load_states

__all__ = ["DEFAULT_CHUNK", "FORMAT", "FORMAT_VERSION", "DatasetFolderError", "StatesError", "explain_dataset",
           "file_fingerprint", "load_states", "read_manifest", "read_results", "shard_columns"]
