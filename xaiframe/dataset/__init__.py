"""Explain a dataset of states (logs, recorded runs) in resumable parquet shards, in this process or on Ray.

The library side is :func:`explain_dataset` (a fitted explainer, an array of
states or a stream of them such as a robot log's :class:`~.bag.BagStates`, an
output folder, a :class:`~xaiframe.run.config.RunConfig` with its backend) and :func:`read_results` (the shards as one DataFrame); the command,
``xaiframe explain-dataset``, is :mod:`xaiframe.cli.dataset`. The folder format
is in :mod:`.core`'s docstring and the docs.

May import: :mod:`xaiframe.run` (the backend interface, the configuration),
:mod:`xaiframe.core` and the plugin host; not the other modes, not the command
line.

Robot logs (rosbag2 sqlite3/MCAP, plain MCAP, ROS 1 bags; optional
dependencies ``rosbags``, ``mcap`` and PyYAML) are :mod:`.bag`: a MAP.yaml
(:mod:`.bag_map`) says how their topics make states.
"""
from __future__ import annotations

from xaiframe.dataset.bag import (
    TIME_COLUMN,
    BagChunk,
    BagError,
    BagMap,
    BagMapError,
    BagStates,
    action_trust,
    read_bag_states,
    scaffold_map,
)
from xaiframe.dataset.core import (
    DEFAULT_CHUNK,
    FORMAT,
    FORMAT_VERSION,
    DatasetFolderError,
    explain_dataset,
    iter_results,
    read_manifest,
    read_results,
    shard_columns,
)
from xaiframe.dataset.states import StatesError, file_fingerprint, load_states
from xaiframe.dataset.stream import StateStream

__all__ = ["DEFAULT_CHUNK", "FORMAT", "FORMAT_VERSION", "TIME_COLUMN", "BagChunk", "BagError", "BagMap", "BagMapError",
           "BagStates", "DatasetFolderError", "StateStream", "StatesError", "action_trust", "explain_dataset",
           "file_fingerprint", "iter_results", "load_states", "read_bag_states", "read_manifest", "read_results",
           "scaffold_map", "shard_columns"]
