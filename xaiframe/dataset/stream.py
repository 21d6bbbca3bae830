"""States that come as a stream (a robot log) and the lazy task list that feeds them to explain-dataset's shards."""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence
from typing import Any, Protocol

import numpy as np

__all__ = ["CACHE_BYTES", "STREAM_CACHE", "StateStream", "StreamTasks", "check_states", "is_stream"]


class StateStream(Protocol):
    """States that come as a stream (a robot log): counted once, then read shard by shard.

    ``chunks(chunk, wanted)`` yields ``(shard index, states (m, n_features), {extra column: (m,) values})``
    for each shard index in ``wanted`` (all when ``None``), in increasing order, shard ``i`` holding rows
    ``[i*chunk, (i+1)*chunk)``; it may be called again (a resumed run, a retried shard).
    """

    #: the number of states (the stream's first pass)
    n_rows: int
    #: the names of the extra columns each chunk carries, in the order they go into the shards
    extra_columns: tuple[str, ...]

    def chunks(self, chunk: int, wanted: set[int] | None = None) -> Iterator[tuple[int, np.ndarray, dict[str, Any]]]:
        """The shards' states in order (see the class docstring)."""

    def fingerprint(self) -> dict[str, Any]:
        """The input identity recorded in the manifest (a rerun resumes only on an equal one)."""


def is_stream(obj: Any) -> bool:
    """Whether ``obj`` is a :class:`StateStream` (told by its ``chunks`` and ``extra_columns``, not by counting)."""
    return callable(getattr(obj, "chunks", None)) and hasattr(obj, "extra_columns") and hasattr(obj, "fingerprint")


def check_states(X: np.ndarray, n_features: int, where: str = "states") -> None:
    """``ValueError`` unless ``X`` is a non-empty finite ``(n, n_features)`` array."""
    if X.ndim != 2 or X.shape[1] != n_features or len(X) == 0:
        raise ValueError(f"{where} must be a non-empty array of shape (n, {n_features}), got {X.shape}")
    if not np.all(np.isfinite(X)):
        r = int(np.flatnonzero(~np.isfinite(X).all(axis=1))[0])
        raise ValueError(f"{where}: row {r} holds NaN or inf")


class StreamTasks(Sequence[Any]):
    """The tasks of the shards ``todo`` of a stream, read as the backend asks for them.

    The stream is read forward; the last :data:`STREAM_CACHE` tasks (at most :data:`CACHE_BYTES`) are kept (a
    backend with tasks in flight or a retry asks for a recent one again); an older one restarts the stream.
    """

    def __init__(self, stream: Any, chunk: int, todo: list[int], shards: list[dict[str, Any]], n_features: int,
                 extra: Sequence[str]) -> None:
        self._stream, self._chunk, self._todo, self._shards = stream, chunk, todo, shards
        self._n_features, self._extra = n_features, tuple(extra)
        self._position = {i: k for k, i in enumerate(todo)}
        self._cache: OrderedDict[int, tuple[Any, ...]] = OrderedDict()
        self._it: Iterator[Any] | None = None
        self._next = 0

    def __len__(self) -> int:
        return len(self._todo)

    def __getitem__(self, k: Any) -> Any:
        if not isinstance(k, int) or not 0 <= k < len(self._todo):
            raise IndexError(k)
        if k in self._cache:
            return self._cache[k]
        if self._it is None or k < self._next:
            self._it = iter(self._stream.chunks(self._chunk, set(self._todo)))
            self._next = 0
        for i, X, extra in self._it:
            if i not in self._position:
                continue
            kk = self._position[i]
            start, stop = self._shards[i]["rows"]
            X = np.ascontiguousarray(X, dtype=np.float64)
            check_states(X, self._n_features, f"states of shard {i}")
            if len(X) != stop - start or set(extra) != set(self._extra) \
                    or any(len(extra[c]) != len(X) for c in self._extra):
                raise ValueError(f"the states stream gave shard {i} {len(X)} rows (extra columns "
                                 f"{sorted(extra)}), expected rows {start} to {stop - 1} with {list(self._extra)}")
            task = (i, start, X, {c: np.asarray(extra[c]) for c in self._extra})
            self._next = kk + 1
            self._cache[kk] = task
            while len(self._cache) > 1 and (len(self._cache) > STREAM_CACHE or sum(
                    t[2].nbytes + sum(v.nbytes for v in t[3].values()) for t in self._cache.values()) > CACHE_BYTES):
                self._cache.popitem(last=False)
            if kk == k:
                return task
        raise ValueError(f"the states stream ended before shard {self._todo[k]} (it holds fewer states than it "
                         f"counted: changed while being read?)")


#: most tasks a stream keeps for a backend that asks for one again (Ray: those in flight, a retry) ...
STREAM_CACHE = 16
#: ... and most bytes of states they hold (the oldest go first; one is always kept)
CACHE_BYTES = 16 << 20
