"""Robot logs as states: rosbag2 (sqlite3, MCAP), plain MCAP and ROS 1 bags, made into states by a MAP.yaml.

``read_bag_states(bag, map)`` streams ``(times_ns, states, actions)`` chunks;
:class:`BagStates` is the same stream as a source of
:func:`xaiframe.dataset.explain_dataset` (counted in a first pass, read
again for the shards: nothing is held but a block of messages and a chunk of
states); :func:`scaffold_map` writes a starting map; :func:`action_trust`
compares the agent's replayed actions with the logged ones.

The alignment rule (the map's ``max_skew_s``): each message of the time-base
topic makes one state at its record time ``t`` (``state_time_ns``). A feature
of another topic takes that topic's latest message recorded at or before
``t``; when there is none, or it is older than ``t - max_skew_s``, the state
is skipped and counted under the topic (``no_message``, ``too_old``). A
feature of the time-base topic reads the state's own message. A state whose
message does not hold a field (an index past the end, a truncated message:
``unreadable``) or whose value is NaN or infinite (``not_finite``, by
feature) is skipped too. The logged action (``align: next``) is the action
topic's first message at or after ``t`` within the action's ``max_skew_s``
(``align: latest``: as a feature); a state without one keeps NaN there and is
counted (``action.missing``), never skipped.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from xaiframe.dataset.bag_fields import (
    NAME,
    DecodedFields,
    FieldError,
    JsonFields,
    Segment,
    TopicFields,
    UnsupportedLayout,
    resolve_type,
)
from xaiframe.dataset.bag_io import BagError, BagReader, RawBlock, TopicMeta, copy_messages, merge_blocks, open_bag
from xaiframe.dataset.bag_map import ActionSpec, BagMap, BagMapError, FeatureSpec
from xaiframe.dataset.bag_scaffold import describe_bag, scaffold_map

__all__ = ["TIME_COLUMN", "BagChunk", "BagError", "BagMap", "BagMapError", "BagStates", "action_trust",
           "compile_map", "compute_feature", "describe_bag", "logged_column", "open_bag", "read_bag_states",
           "scaffold_map", "skip_summary"]

#: the results column of each state's time (the time-base message's record time, ns)
TIME_COLUMN = "state_time_ns"


def logged_column(output: str) -> str:
    """The results column of a logged action output."""
    return f"logged.{output}"


class BagChunk(NamedTuple):
    """Consecutive states: ``times_ns`` (n,) int64, ``states`` (n, features), ``actions`` (n, outputs) or None."""

    times_ns: np.ndarray
    states: np.ndarray
    actions: np.ndarray | None


# ---------------------------------------------------------------------------------------- compiling the map
def _quaternion(defs: Mapping[str, Any], msgtype: str, path: tuple[Segment, ...], where: str) -> tuple[Segment, ...]:
    """The path of the quaternion at or under ``path`` (a pose, transform or odometry holds one)."""
    for _ in range(5):
        node = resolve_type(defs, msgtype, path)
        if int(node[0]) != NAME:
            break
        names = [n for n, _ in defs[node[1]][1]]
        if all(c in names for c in "xyzw"):
            return path
        nxt = next((n for n in ("orientation", "rotation", "pose", "transform") if n in names), None)
        if nxt is None:
            break
        path = (*path, Segment(nxt))
    raise BagMapError(f"{where}: {'.'.join(map(str, path)) or msgtype} holds no quaternion (x, y, z, w)")


def _leaves(spec: FeatureSpec, meta: TopicMeta, defs: Mapping[str, Any], where: str) -> list[tuple[Segment, ...]]:
    """The numbers a feature is computed from (four for a quaternion, up to three for a norm)."""
    path = spec.path
    typed = meta.encoding != "json"
    if spec.convert in ("yaw", "roll", "pitch"):
        if typed:
            path = _quaternion(defs, meta.msgtype, path, where)
        return [(*path, Segment(c)) for c in "xyzw"]
    if spec.convert == "norm":
        comps = "xyz"
        if typed:
            node = resolve_type(defs, meta.msgtype, path)
            if int(node[0]) != NAME:
                raise BagMapError(f"{where}: norm needs a vector (x, y, z), {spec.field} is a number")
            names = [n for n, _ in defs[node[1]][1]]
            comps = "".join(c for c in "xyz" if c in names)
            if len(comps) < 2:
                raise BagMapError(f"{where}: norm needs a vector (x, y, z), {meta.msgtype}.{spec.field} is not one")
        return [(*path, Segment(c)) for c in comps]
    return [path]


def compute_feature(spec: FeatureSpec, v: np.ndarray) -> np.ndarray:
    """A feature's values from its leaves ``v`` (n, k): convert, scale, offset, wrap (a log's and the ROS bridge's)."""
    c = spec.convert
    if c is None:
        out = v[:, 0].copy()
    elif c in ("cos", "sin"):
        out = np.cos(v[:, 0]) if c == "cos" else np.sin(v[:, 0])
    elif c == "norm":
        out = np.sqrt(np.sum(v * v, axis=1))
    else:
        x, y, z, w = v[:, 0], v[:, 1], v[:, 2], v[:, 3]
        if c == "yaw":
            out = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        elif c == "roll":
            out = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        else:
            out = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    if spec.scale != 1.0:
        out = out * spec.scale
    if spec.offset != 0.0:
        out = out + spec.offset
    if spec.wrap:
        bad = (out < -math.pi) | (out >= math.pi)
        if bad.any():
            out[bad] = np.mod(out[bad] + math.pi, 2.0 * math.pi) - math.pi
    return out


@dataclass
class _Topic:
    """One topic the map reads: its extractor and which leaf columns each feature takes."""

    name: str
    meta: TopicMeta
    leaves: list[tuple[Segment, ...]] = field(default_factory=list)
    extractor: Any = None

    def leaf_columns(self, paths: list[tuple[Segment, ...]]) -> list[int]:
        cols = []
        for p in paths:
            if p not in self.leaves:
                self.leaves.append(p)
            cols.append(self.leaves.index(p))
        return cols

    def extract(self, reader: BagReader, b: RawBlock, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Leaf values ``(len(idx), n_leaves)`` and readability of the block's messages ``idx``."""
        try:
            return self.extractor.extract(b.buf, b.start[idx], b.length[idx])
        except UnsupportedLayout:  # e.g. a wstring before the field: the full deserialiser from now on
            self.extractor = DecodedFields(self.leaves, reader.deserializer(self.meta.msgtype))
            return self.extractor.extract(b.buf, b.start[idx], b.length[idx])


def compile_map(reader: BagReader, bag_map: BagMap, feature_names: Sequence[str],
                output_names: Sequence[str] | None) -> tuple[list[_Topic], list[tuple[FeatureSpec, int, list[int]]],
                                                            list[tuple[FeatureSpec, int, list[int]]]]:
    """The topics (time base first, then features', then the action's) and each feature's and output's leaves.

    Also the ROS bridge's (:mod:`xaiframe.ros`): it makes states from live messages with the same code."""
    where = bag_map.where
    names = bag_map.topics()
    for t in names:
        if t not in reader.topics:
            raise BagError(f"{reader.path}: no topic {t} (the map's {'time_base' if t == bag_map.time_base else 'topic'}"
                           f"; the log has: {', '.join(reader.topics) or 'none'})")
    topics = [_Topic(t, reader.topics[t]) for t in names]
    by_name = {t.name: i for i, t in enumerate(topics)}

    def bind(spec: FeatureSpec, what: str) -> tuple[FeatureSpec, int, list[int]]:
        k = by_name[spec.topic]
        at = f"{where}: {what} {spec.name!r} ({spec.topic} {spec.field})"
        try:
            paths = _leaves(spec, topics[k].meta, reader.defs, at)
        except FieldError as exc:
            raise BagMapError(f"{at}: {exc}") from None
        return spec, k, topics[k].leaf_columns(paths)

    order = {f.name: f for f in bag_map.features}
    feats = [bind(order[n], "feature") for n in feature_names]
    outs: list[tuple[FeatureSpec, int, list[int]]] = []
    if bag_map.action is not None:
        specs = {o.name: o for o in bag_map.action.outputs}
        for n in (output_names if output_names is not None else list(specs)):
            if n in specs:
                s = specs[n]
                outs.append(bind(FeatureSpec(s.name, bag_map.action.topic, s.field, s.path, s.convert, s.scale,
                                             s.offset, s.wrap), "action output"))
    for t in topics:
        if not t.leaves:
            continue
        enc = t.meta.encoding
        try:
            if enc == "json":
                t.extractor = JsonFields(t.leaves)
            else:
                t.extractor = TopicFields(reader.defs, t.meta.msgtype, t.leaves, ros1=enc == "ros1")
        except FieldError as exc:
            raise BagMapError(f"{where}: topic {t.name} ({t.meta.msgtype}): {exc}") from None
    return topics, feats, outs


# ---------------------------------------------------------------------------------------- aligning
class _Aligner:
    """The skew rule over time-ordered blocks; counts what it skips (``stats``)."""

    def __init__(self, reader: BagReader, bag_map: BagMap, feature_names: Sequence[str],
                 output_names: Sequence[str] | None) -> None:
        self.reader, self.map = reader, bag_map
        self.topics, self.feats, self.outs = compile_map(reader, bag_map, feature_names, output_names)
        self.action: ActionSpec | None = bag_map.action if self.outs else None
        self.action_k = self.topics.index(next(t for t in self.topics if t.name == self.action.topic)) \
            if self.action is not None else -1
        self.feature_topics = sorted({k for _, k, _ in self.feats})
        self.skew = [bag_map.skew_ns(t.name) for t in self.topics]
        self.action_skew = int(round(self.action.max_skew_s * 1e9)) if self.action is not None else 0
        self.next_rule = self.action is not None and self.action.align == "next"
        self.stats: dict[str, Any] = {
            "time_base_messages": 0, "states": 0, "skipped": 0,
            "skipped_by_topic": {t.name: {"no_message": 0, "too_old": 0, "unreadable": 0}
                                 for k, t in enumerate(self.topics) if k in self.feature_topics},
            "skipped_not_finite": {}}
        if self.action is not None:
            self.stats["action"] = {"topic": self.action.topic, "logged": 0, "missing": 0, "unreadable": 0}

    def run(self) -> Iterator[BagChunk]:
        """Aligned states block by block (a block's states, possibly none)."""
        carry: RawBlock | None = None
        last = None
        for b in self.reader.blocks([t.name for t in self.topics]):
            if len(b) == 0:
                continue
            if last is not None and b.time[0] < last:
                raise BagError(f"{self.reader.path}: messages out of time order (a record at {int(b.time[0])} ns "
                               f"after one at {int(last)} ns); this reader needs them in order")
            last = int(b.time[-1])
            if carry is not None and len(carry):
                b = merge_blocks([carry, b])
            cut = last - (self.action_skew if self.next_rule else 0)
            out, carry = self._resolve(b, cut)
            if out is not None:
                yield out
        if carry is not None and len(carry):
            out, _ = self._resolve(carry, None)
            if out is not None:
                yield out

    def _resolve(self, b: RawBlock, cut: int | None) -> tuple[BagChunk | None, RawBlock | None]:
        """The states of the block's time-base messages before ``cut`` (None: all), and what to carry on."""
        topic, time = b.topic, b.time
        is_tb = topic == 0
        if cut is not None:
            is_tb &= time < cut
        spos = np.flatnonzero(is_tb)
        carry = self._carry(b, cut) if cut is not None else None
        if spos.size == 0:
            return None, carry
        t = time[spos]
        n = len(spos)
        self.stats["time_base_messages"] += n
        valid = np.ones(n, dtype=bool)
        msg: dict[int, np.ndarray] = {0: spos}
        for k in self.feature_topics:
            if k == 0:
                continue
            pos = np.flatnonzero(topic == k)
            tk = time[pos]
            j = np.searchsorted(tk, t, side="right") - 1
            none = j < 0
            old = ~none & ((t - tk[np.maximum(j, 0)]) > self.skew[k]) if pos.size else np.zeros(n, dtype=bool)
            counts = self.stats["skipped_by_topic"][self.topics[k].name]
            counts["no_message"] += int(np.count_nonzero(none))  # under every topic that fails the state
            counts["too_old"] += int(np.count_nonzero(old))
            valid &= ~(none | old)
            msg[k] = pos[np.maximum(j, 0)] if pos.size else np.zeros(n, dtype=np.int64)
        leaf: dict[int, np.ndarray] = {}
        for k in self.feature_topics:
            sel = np.flatnonzero(valid)
            uniq, inv = np.unique(msg[k][sel], return_inverse=True)
            vals, ok = self.topics[k].extract(self.reader, b, uniq)
            full = np.full((n, vals.shape[1]), np.nan)
            full[sel] = vals[inv]
            bad = np.zeros(n, dtype=bool)
            bad[sel] = ~ok[inv]
            self.stats["skipped_by_topic"][self.topics[k].name]["unreadable"] += int(np.count_nonzero(bad))
            valid &= ~bad
            leaf[k] = full
        X = np.empty((n, len(self.feats)))
        for c, (spec, k, cols) in enumerate(self.feats):
            with np.errstate(all="ignore"):
                X[:, c] = compute_feature(spec, leaf[k][:, cols])
            bad = valid & ~np.isfinite(X[:, c])
            if bad.any():
                nf = self.stats["skipped_not_finite"]
                nf[spec.name] = nf.get(spec.name, 0) + int(np.count_nonzero(bad))
                valid &= ~bad
        self.stats["skipped"] += int(n - np.count_nonzero(valid))
        keep = np.flatnonzero(valid)
        self.stats["states"] += len(keep)
        actions = self._actions(b, t[keep]) if self.action is not None else None
        return BagChunk(t[keep].copy(), np.ascontiguousarray(X[keep]), actions), carry

    def _actions(self, b: RawBlock, t: np.ndarray) -> np.ndarray:
        k = self.action_k
        pos = np.flatnonzero(b.topic == k)
        tk = b.time[pos]
        n = len(t)
        A = np.full((n, len(self.outs)), np.nan)
        if self.next_rule:
            j = np.searchsorted(tk, t, side="left")
            have = j < len(tk)
            have[have] &= (tk[j[have]] - t[have]) <= self.action_skew
        else:
            j = np.searchsorted(tk, t, side="right") - 1
            have = j >= 0
            have[have] &= (t[have] - tk[j[have]]) <= self.action_skew
        st = self.stats["action"]
        st["missing"] += int(n - np.count_nonzero(have))
        sel = np.flatnonzero(have)
        if sel.size:
            uniq, inv = np.unique(pos[j[sel]], return_inverse=True)
            vals, ok = self.topics[k].extract(self.reader, b, uniq)
            okr = ok[inv]
            st["unreadable"] += int(np.count_nonzero(~okr))
            rows = sel[okr]
            v = vals[inv[okr]]
            with np.errstate(all="ignore"):
                for c, (spec, _, cols) in enumerate(self.outs):
                    A[rows, c] = compute_feature(spec, v[:, cols])
            st["logged"] += int(np.count_nonzero(np.isfinite(A[rows]).all(axis=1)))
        return A

    def _carry(self, b: RawBlock, cut: int) -> RawBlock:
        """The messages a later state may still use: those at or after ``cut``, and each topic's latest before it."""
        later = b.time >= cut
        keep = later.copy()
        before = np.flatnonzero(~later)
        if before.size:
            tops = b.topic[before]
            for k in range(1, len(self.topics)):
                hit = before[tops == k]
                if hit.size:
                    keep[hit[-1]] = True
        return copy_messages(b, np.flatnonzero(keep))  # its own bytes: the block's buffer is let go


# ---------------------------------------------------------------------------------------- the stream
def _rechunk(parts: Iterator[BagChunk], chunk: int) -> Iterator[BagChunk]:
    """The same states in chunks of exactly ``chunk`` rows (the last one shorter)."""
    buf: list[BagChunk] = []
    have = 0
    for p in parts:
        if not len(p.times_ns):
            continue
        buf.append(p)
        have += len(p.times_ns)
        while have >= chunk:
            t = np.concatenate([b.times_ns for b in buf])
            X = np.concatenate([b.states for b in buf])
            A = np.concatenate([b.actions for b in buf]) if buf[0].actions is not None else None
            yield BagChunk(t[:chunk], X[:chunk], A[:chunk] if A is not None else None)
            rest = BagChunk(t[chunk:], X[chunk:], A[chunk:] if A is not None else None)
            buf, have = ([rest] if len(rest.times_ns) else []), len(rest.times_ns)
    if have:
        yield BagChunk(np.concatenate([b.times_ns for b in buf]), np.concatenate([b.states for b in buf]),
                       np.concatenate([b.actions for b in buf]) if buf[0].actions is not None else None)


def read_bag_states(bag: str | Path, bag_map: BagMap | str | Path, feature_names: Sequence[str] | None = None,
                    output_names: Sequence[str] | None = None, chunk: int = 10_000,
                    stats: dict[str, Any] | None = None) -> Iterator[BagChunk]:
    """Stream a log's states as :class:`BagChunk` s of ``chunk`` rows (features in ``feature_names`` order).

    ``bag_map``: a :class:`BagMap` or the path of its YAML; ``feature_names``
    default to the map's order, ``output_names`` (the logged action's
    columns) to the map's action outputs. ``stats``, when given, is filled
    with the counts of states made and skipped (see the module docstring).
    """
    m = bag_map if isinstance(bag_map, BagMap) else BagMap.load(bag_map)
    names = tuple(feature_names) if feature_names is not None else m.feature_names
    m.check_names(names, output_names)
    with open_bag(bag, m.types) as reader:
        aligner = _Aligner(reader, m, names, output_names)
        yield from _rechunk(aligner.run(), chunk)
        if stats is not None:
            stats.update(aligner.stats)


class BagStates:
    """A log's states as an :func:`~xaiframe.dataset.explain_dataset` source (a stream, read twice).

    Checks the map against the log and the environment's names at once
    (:class:`BagError`, :class:`BagMapError`). :attr:`n_rows` counts the
    states in a first pass (cached); :meth:`chunks` streams them for the
    shards, with the extra columns ``state_time_ns`` and ``logged.<output>``.
    """

    def __init__(self, bag: str | Path, bag_map: BagMap | str | Path, feature_names: Sequence[str],
                 output_names: Sequence[str] | None = None) -> None:
        self.path = Path(bag)
        self.map = bag_map if isinstance(bag_map, BagMap) else BagMap.load(bag_map)
        self.feature_names = tuple(feature_names)
        self.map.check_names(self.feature_names, output_names)
        with open_bag(self.path, self.map.types) as reader:
            aligner = _Aligner(reader, self.map, self.feature_names, output_names)
            self.kind = reader.kind
        self.output_names = tuple(spec.name for spec, _, _ in aligner.outs)
        self.extra_columns = (TIME_COLUMN, *(logged_column(o) for o in self.output_names))
        self._n: int | None = None
        self.stats: dict[str, Any] = {}

    def _stream(self, chunk: int) -> Iterator[BagChunk]:
        stats: dict[str, Any] = {}
        yield from read_bag_states(self.path, self.map, self.feature_names, self.output_names or None, chunk, stats)
        self.stats = stats

    @property
    def n_rows(self) -> int:
        """The number of states (the first pass, once)."""
        if self._n is None:
            n = 0
            for c in self._stream(65_536):
                n += len(c.times_ns)
            self._n = n
        return self._n

    def chunks(self, chunk: int, wanted: set[int] | None = None) -> Iterator[tuple[int, np.ndarray, dict[str, Any]]]:
        """``(shard index, states, extra columns)`` of each shard in ``wanted`` (None: all), in order."""
        for i, c in enumerate(self._stream(chunk)):
            if wanted is not None and i not in wanted:
                continue
            extra: dict[str, Any] = {TIME_COLUMN: c.times_ns}
            for j, o in enumerate(self.output_names):
                extra[logged_column(o)] = c.actions[:, j] if c.actions is not None else np.full(len(c.times_ns),
                                                                                                 np.nan)
            yield i, c.states, extra

    def fingerprint(self) -> dict[str, Any]:
        """The run's input identity: the log's files (size, SHA-256) and everything of the map."""
        with open_bag(self.path, self.map.types) as reader:
            files = reader.fingerprint()
        return {"bag": {"kind": self.kind, "files": files}, "map": self.map.as_json()}

    def report(self) -> dict[str, Any]:
        """The counts of the last complete pass (states made, skipped by topic and reason, logged actions)."""
        return dict(self.stats)


def skip_summary(stats: Mapping[str, Any]) -> str:
    """One line: states made, skipped and why (from a pass's ``stats``)."""
    parts = []
    for topic, c in stats.get("skipped_by_topic", {}).items():
        why = [f"{n:,} {k.replace('_', ' ')}" for k, n in c.items() if n]
        if why:
            parts.append(f"{topic}: {', '.join(why)}")
    for name, n in stats.get("skipped_not_finite", {}).items():
        parts.append(f"{name}: {n:,} not finite")
    line = (f"{stats.get('states', 0):,} states from {stats.get('time_base_messages', 0):,} time-base messages, "
            f"{stats.get('skipped', 0):,} skipped" + (f" ({'; '.join(parts)})" if parts else ""))
    a = stats.get("action")
    if a:
        line += f"; logged action ({a['topic']}) for {a['logged']:,}, missing for {a['missing']:,}"
        if a["unreadable"]:
            line += f", unreadable for {a['unreadable']:,}"
    return line


# ---------------------------------------------------------------------------------------- the action trust line
def action_trust(frames: Any, output_names: Sequence[str], low: Sequence[float], high: Sequence[float],
                 tolerance: float = 0.05) -> dict[str, Any]:
    """How often the agent's replayed action (``pred.<o>``) is within ``tolerance`` of each output's range of the log's.

    ``frames``: a results DataFrame or an iterable of them (e.g. one per
    shard); only rows that are ok and have every logged output count. A state
    *reproduces* the logged action when ``|pred - logged| <= tolerance *
    (high - low)`` for every output. Returns the counts, the fraction, the
    per-output fractions and median errors (in % of range), and ``line``.
    """
    import pandas as pd  # as read_results: pandas only where results are read

    if isinstance(frames, pd.DataFrame):
        frames = [frames]
    span = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    n_states = n_logged = n_within = 0
    per = np.zeros(len(output_names), dtype=np.int64)
    errs: list[np.ndarray] = []
    for df in frames:
        n_states += len(df)
        pred = df[[f"pred.{o}" for o in output_names]].to_numpy(dtype=np.float64)
        logged = df[[logged_column(o) for o in output_names]].to_numpy(dtype=np.float64)
        use = df["ok"].to_numpy(dtype=bool) & np.isfinite(logged).all(axis=1) & np.isfinite(pred).all(axis=1)
        err = np.abs(pred[use] - logged[use]) / span
        n_logged += int(use.sum())
        within = err <= tolerance
        n_within += int(within.all(axis=1).sum())
        per += within.sum(axis=0)
        errs.append(err)
    e = np.concatenate(errs) if errs else np.zeros((0, len(output_names)))
    frac = n_within / n_logged if n_logged else float("nan")
    out = {"tolerance": float(tolerance), "states": n_states, "with_logged_action": n_logged,
           "reproduced": n_within, "fraction": frac,
           "per_output": {o: {"fraction": float(per[j] / n_logged) if n_logged else float("nan"),
                              "median_error_pct": float(np.median(e[:, j]) * 100) if len(e) else float("nan")}
                          for j, o in enumerate(output_names)}}
    out["line"] = (f"the agent reproduces the logged action within {tolerance * 100:g} % (of each output's range) on "
                   f"{frac * 100:.1f} % of states ({n_within:,} of {n_logged:,} with a logged action)"
                   if n_logged else "no state has a logged action to compare with")
    return out

