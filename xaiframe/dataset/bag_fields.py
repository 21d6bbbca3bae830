"""Numeric fields of ROS messages read from their serialized bytes (CDR or ROS 1), many messages at once.

A field path names one number of a message type: ``pose.pose.position.x``,
``position[0]`` (an element of an array or sequence), ``position[name=hinge]``
(the element at the index where the sibling string sequence ``name`` holds
``hinge``; the key field must come before the indexed one, as in
``sensor_msgs/JointState``). :class:`TopicFields` reads a topic's fields
from the raw messages: it walks one message's bytes by the type's definition
(the ``fielddefs`` of a rosbags typestore: CDR alignment and encapsulation
header for ROS 2, none for ROS 1), which gives each field's byte offset and
the length and count fields that decide those offsets, then reads every other
message whose length and count fields hold the same bytes with one NumPy
gather per field, and walks the rest one by one. The values are the bytes'
own (float64 as is, float32 and integers converted exactly to float64).
:class:`JsonFields` does the same for JSON-encoded MCAP messages (one
``json.loads`` a message), :class:`DecodedFields` through a full
deserialisation (the fallback for types the walker does not read, and the
reference the tests compare with).
"""
from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from struct import unpack_from
from typing import Any

import numpy as np

__all__ = ["NUMERIC_TYPES", "DecodedFields", "FieldError", "JsonFields", "MessageError", "Segment", "TopicFields",
           "UnsupportedLayout", "numeric_fields", "parse_path", "resolve_type"]

#: rosbags' node kinds in ``fielddefs``: a base type, a named (message) type, a fixed array, a sequence
BASE, NAME, ARRAY, SEQUENCE = 1, 2, 3, 4

#: numeric base types: their size in bytes and NumPy kind
NUMERIC_TYPES: dict[str, tuple[int, str]] = {
    "bool": (1, "u1"), "byte": (1, "u1"), "char": (1, "u1"), "octet": (1, "u1"), "int8": (1, "i1"),
    "uint8": (1, "u1"), "int16": (2, "i2"), "uint16": (2, "u2"), "int32": (4, "i4"), "uint32": (4, "u4"),
    "int64": (8, "i8"), "uint64": (8, "u8"), "float32": (4, "f4"), "float64": (8, "f8")}
_STRUCT = {"u1": "B", "i1": "b", "u2": "H", "i2": "h", "u4": "I", "i4": "i", "u8": "Q", "i8": "q", "f4": "f",
           "f8": "d"}
_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+|[A-Za-z_][A-Za-z0-9_]*=[^\]]*)\])?")


class FieldError(ValueError):
    """A field path that does not name a number of the message type (found before any message is read)."""


class MessageError(ValueError):
    """A message whose bytes do not hold the field (an index past the end, a missing key, a truncated message)."""


class UnsupportedLayout(MessageError):
    """A type the byte walker does not read (a wstring before the field, XCDR2 or parameter-list CDR)."""


@dataclass(frozen=True)
class Segment:
    """One step of a field path: a field name, with an element index or a ``key=value`` selector."""

    name: str
    index: int | None = None
    key: tuple[str, str] | None = None

    def __str__(self) -> str:
        sel = f"[{self.index}]" if self.index is not None else f"[{self.key[0]}={self.key[1]}]" if self.key else ""
        return self.name + sel


def parse_path(text: str) -> tuple[Segment, ...]:
    """``"a.b[2].c[name=x]"`` as segments; :class:`FieldError` for text that is not a field path."""
    if not isinstance(text, str) or not text.strip():
        raise FieldError(f"a field path must be a non-empty string like pose.position.x, got {text!r}")
    out, pos, text = [], 0, text.strip()
    while True:
        m = _SEGMENT.match(text, pos)
        if m is None:
            raise FieldError(f"field path {text!r}: cannot read it at {text[pos:pos + 20]!r} (expected name, "
                             f"name[3] or name[key=value] parts joined by dots)")
        sel = m.group(2)
        if sel is None:
            out.append(Segment(m.group(1)))
        elif sel.isdigit():
            out.append(Segment(m.group(1), index=int(sel)))
        else:
            k, _, v = sel.partition("=")
            out.append(Segment(m.group(1), key=(k, v)))
        pos = m.end()
        if pos == len(text):
            return tuple(out)
        if text[pos] != ".":
            raise FieldError(f"field path {text!r}: expected '.' at {text[pos:pos + 20]!r}")
        pos += 1


def _fields(defs: Mapping[str, Any], typename: str) -> list[tuple[str, Any]]:
    try:
        return list(defs[typename][1])
    except KeyError:
        raise FieldError(f"message type {typename!r} has no definition (give its .msg file beside the map, or "
                         f"the bag's own definitions are missing it)") from None


def resolve_type(defs: Mapping[str, Any], msgtype: str, path: Sequence[Segment]) -> Any:
    """The node (rosbags' ``(kind, detail)``) the path ends at; :class:`FieldError` if a step does not exist."""
    node: Any = (NAME, msgtype)
    where = msgtype
    for seg in path:
        if int(node[0]) != NAME:
            raise FieldError(f"{where} is not a message, it has no field {seg.name!r}")
        fields = dict(_fields(defs, node[1]))
        if seg.name not in fields:
            raise FieldError(f"{node[1]} has no field {seg.name!r} (it has: {', '.join(fields)})")
        node, where = fields[seg.name], f"{where}.{seg.name}"
        if seg.index is not None or seg.key is not None:
            if int(node[0]) not in (ARRAY, SEQUENCE):
                raise FieldError(f"{where} is not an array, it takes no [{seg.index if seg.key is None else '='}]")
            if seg.index is not None and int(node[0]) == ARRAY and seg.index >= node[1][1]:
                raise FieldError(f"{where} holds {node[1][1]} elements, index {seg.index} is past its end")
            if seg.key is not None:
                names = [n for n, _ in fields.items()]
                key = fields.get(seg.key[0])
                if key is None or int(key[0]) not in (ARRAY, SEQUENCE) or int(key[1][0][0]) != BASE \
                        or key[1][0][1][0] != "string":
                    raise FieldError(f"{where}[{seg.key[0]}=...]: {seg.key[0]!r} is not a list of strings beside "
                                     f"{seg.name!r}")
                if names.index(seg.key[0]) > names.index(seg.name):
                    raise FieldError(f"{where}[{seg.key[0]}=...]: the key field must come before {seg.name!r}")
            node = node[1][0]
            where += f"[{seg.index if seg.key is None else f'{seg.key[0]}={seg.key[1]}'}]"
        elif int(node[0]) in (ARRAY, SEQUENCE):
            if seg is not path[-1]:
                raise FieldError(f"{where} is an array: pick an element, e.g. {seg.name}[0]")
    return node


def numeric_fields(defs: Mapping[str, Any], msgtype: str, lengths: Callable[[str], int | None] = lambda p: None,
                   max_elements: int = 9) -> list[tuple[str, str]]:
    """``[(path, base type)]`` of every number in a message type (sequences: the first ``max_elements``; longer
    fixed arrays, such as covariances, left out).

    ``lengths(path)`` gives a sequence's length in a sample message (``None``: unknown, one element shown).
    """
    out: list[tuple[str, str]] = []

    def visit(typename: str, prefix: str, depth: int) -> None:
        for name, node in _fields(defs, typename):
            path = f"{prefix}{name}"
            kind = int(node[0])
            if kind == BASE:
                if node[1][0] in NUMERIC_TYPES and name != "structure_needs_at_least_one_member":
                    out.append((path, node[1][0]))
            elif kind == NAME and depth < 8:
                visit(node[1], path + ".", depth + 1)
            elif kind in (ARRAY, SEQUENCE):
                inner = node[1][0]
                n = node[1][1] if kind == ARRAY else lengths(path)
                n = 1 if n is None else n
                if kind == ARRAY and n > max_elements:
                    continue  # a covariance or image: no state feature
                for i in range(min(n, max_elements)):
                    if int(inner[0]) == BASE and inner[1][0] in NUMERIC_TYPES:
                        out.append((f"{path}[{i}]", inner[1][0]))
                    elif int(inner[0]) == NAME and depth < 8:
                        visit(inner[1], f"{path}[{i}].", depth + 1)

    visit(msgtype, "", 0)
    return out


@dataclass
class _Want:
    """What is read inside one field: a leaf number (its position in the topic's leaves) or a sub-tree."""

    leaf: int | None = None
    sub: dict[str, _Want] | None = None
    items: list[tuple[Segment, _Want]] | None = None


def _add(tree: dict[str, _Want], path: Sequence[Segment], leaf: int) -> None:
    seg, rest = path[0], path[1:]
    w = tree.setdefault(seg.name, _Want())
    if seg.index is not None or seg.key is not None:
        w.items = w.items or []
        item = next((x for s, x in w.items if s == seg), None)
        if item is None:
            item = _Want()
            w.items.append((seg, item))
        w = item
    if rest:
        w.sub = w.sub if w.sub is not None else {}
        _add(w.sub, rest, leaf)
    else:
        w.leaf = leaf


class _Walk:
    """One message's walk: its leaves' values and offsets, and the regions (offset, size) that fix the layout."""

    def __init__(self, owner: TopicFields, buf: Any, base: int, end: int) -> None:
        self.o, self.buf, self.base, self.end = owner, buf, base, end
        self.values: list[float] = [float("nan")] * owner.n_leaves
        self.leaf_at: list[tuple[int, str]] = [(0, "")] * owner.n_leaves
        self.regions: list[tuple[int, int]] = []
        self.pos = base
        if owner.cdr:
            self.need(4)
            kind = buf[base + 1]
            if buf[base] != 0 or kind not in (0, 1):
                raise UnsupportedLayout(f"not plain CDR (encapsulation {bytes(buf[base:base + 2]).hex()})")
            self.e = "<" if kind == 1 else ">"
            self.regions.append((0, 4))
            self.origin = self.pos = base + 4
        else:
            self.e, self.origin, self.pos = "<", base, base

    def need(self, n: int) -> None:
        if self.pos + n > self.end:
            raise MessageError("the message is shorter than its type says (truncated or another type)")

    def align(self, n: int) -> None:
        if self.o.cdr:
            self.pos += -(self.pos - self.origin) % n

    def u32(self) -> int:
        self.align(4)
        self.need(4)
        self.regions.append((self.pos - self.base, 4))
        (v,) = unpack_from(self.e + "I", self.buf, self.pos)
        self.pos += 4
        return int(v)

    def skip(self, node: Any) -> None:
        kind, detail = int(node[0]), node[1]
        if kind == BASE:
            name = detail[0]
            if name in NUMERIC_TYPES:
                size = NUMERIC_TYPES[name][0]
                self.align(size)
                self.pos += size
            elif name == "string":
                n = self.u32()  # before the +=, which would read pos first
                self.pos += n
            else:
                raise UnsupportedLayout(f"base type {name!r} is not read by the byte walker")
        elif kind == NAME:
            self.struct(detail, None, True)
        else:
            count = detail[1] if kind == ARRAY else self.u32()
            inner = detail[0]
            if int(inner[0]) == BASE and inner[1][0] in NUMERIC_TYPES:
                size = NUMERIC_TYPES[inner[1][0]][0]
                if count:
                    self.align(size)
                self.pos += count * size
            else:
                for _ in range(count):
                    self.skip(inner)
        self.need(0)

    def strings(self, node: Any) -> list[str]:
        kind, detail = int(node[0]), node[1]
        start = self.pos
        count = detail[1] if kind == ARRAY else self.u32()
        out = []
        for _ in range(count):
            n = self.u32()
            self.need(n)
            out.append(bytes(self.buf[self.pos:self.pos + n]).rstrip(b"\0").decode("utf-8", "replace"))
            self.pos += n
        self.regions.append((start - self.base, self.pos - start))
        return out

    def leaf(self, name: str, w: _Want) -> None:
        size, kind = NUMERIC_TYPES[name]
        self.align(size)
        self.need(size)
        assert w.leaf is not None
        (v,) = unpack_from(self.e + _STRUCT[kind], self.buf, self.pos)
        self.values[w.leaf] = float(v)
        self.leaf_at[w.leaf] = (self.pos - self.base, self.e + kind)
        self.pos += size

    def struct(self, typename: str, want: dict[str, _Want] | None, need_end: bool) -> None:
        fields = self.o.fields(typename)
        keys = self.o.keys(typename, want)
        last = max((i for i, (n, _) in enumerate(fields) if want and (n in want or n in keys)), default=-1)
        keyvals: dict[str, list[str]] = {}
        for i, (name, node) in enumerate(fields):
            if i > last and not need_end:
                return
            w = want.get(name) if want else None
            if name in keys:
                keyvals[name] = self.strings(node)
            elif w is None:
                self.skip(node)
            else:
                self.field(node, w, need_end or i < last, keyvals)

    def field(self, node: Any, w: _Want, need_after: bool, keyvals: Mapping[str, list[str]]) -> None:
        kind, detail = int(node[0]), node[1]
        if kind == BASE:
            self.leaf(detail[0], w)
        elif kind == NAME:
            self.struct(detail, w.sub, need_after)
        else:
            count = detail[1] if kind == ARRAY else self.u32()
            picks = []
            for seg, item in w.items or []:
                if seg.key is not None:
                    names = keyvals.get(seg.key[0], [])
                    if seg.key[1] not in names:
                        raise MessageError(f"{seg}: {seg.key[0]} holds no {seg.key[1]!r}")
                    idx = names.index(seg.key[1])
                else:
                    idx = seg.index
                if idx >= count:
                    raise MessageError(f"{seg}: the message holds {count} elements")
                picks.append((idx, item))
            picks.sort(key=lambda p: p[0])
            inner = detail[0]
            if int(inner[0]) == BASE and inner[1][0] in NUMERIC_TYPES:
                size = NUMERIC_TYPES[inner[1][0]][0]
                if count:
                    self.align(size)
                start = self.pos
                for idx, item in picks:
                    self.pos = start + idx * size
                    self.leaf(inner[1][0], item)
                self.pos = start + count * size
                self.need(0)
                return
            chosen = dict(picks)
            top = max(chosen) if chosen else -1
            for k in range(count):
                if k > top and not need_after:
                    return
                item = chosen.get(k)
                if item is None:
                    self.skip(inner)
                elif int(inner[0]) == NAME:
                    self.struct(inner[1], item.sub, need_after or k < top)
                else:
                    self.leaf(inner[1][0], item)


class TopicFields:
    """Reads the numbers at ``paths`` from a topic's raw messages (``ros1``: ROS 1 serialization, else CDR).

    :class:`FieldError` at construction for a path that is not a number of ``msgtype`` in ``defs``.
    """

    def __init__(self, defs: Mapping[str, Any], msgtype: str, paths: Sequence[Sequence[Segment]],
                 ros1: bool = False) -> None:
        self.defs, self.msgtype, self.cdr = defs, msgtype, not ros1
        self.n_leaves = len(paths)
        self.tree: dict[str, _Want] = {}
        self._fields: dict[str, list[tuple[str, Any]]] = {}
        self._keys: dict[tuple[str, int], set[str]] = {}
        for i, path in enumerate(paths):
            node = resolve_type(defs, msgtype, path)
            if int(node[0]) != BASE or node[1][0] not in NUMERIC_TYPES:
                raise FieldError(f"{msgtype}.{'.'.join(map(str, path))} is not a number "
                                 f"({node[1] if int(node[0]) == NAME else node[1][0] if int(node[0]) == BASE else 'an array'})")
            _add(self.tree, list(path), i)

    def fields(self, typename: str) -> list[tuple[str, Any]]:
        f = self._fields.get(typename)
        if f is None:
            f = self._fields[typename] = _fields(self.defs, typename)
        return f

    def keys(self, typename: str, want: dict[str, _Want] | None) -> set[str]:
        """The fields of this struct that are keys of a selector on one of its wanted fields."""
        if not want:
            return set()
        k = (typename, id(want))
        got = self._keys.get(k)
        if got is None:
            got = {seg.key[0] for w in want.values() for seg, _ in (w.items or []) if seg.key is not None}
            self._keys[k] = got
        return got

    def walk(self, buf: Any, start: int, length: int) -> _Walk:
        """One message's walk (:class:`MessageError` if its bytes do not hold the fields)."""
        w = _Walk(self, buf, start, start + length)
        w.struct(self.msgtype, self.tree, False)
        return w

    def extract(self, buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(values (n, n_leaves) float64, ok (n,) bool)`` of the messages ``buf[starts[i]:starts[i]+lengths[i]]``."""
        n = len(starts)
        values = np.full((n, self.n_leaves), np.nan)
        ok = np.zeros(n, dtype=bool)
        remaining = np.arange(n)
        templates = 0
        while remaining.size and templates < 4:
            i0 = int(remaining[0])
            try:
                w = self.walk(buf, int(starts[i0]), int(lengths[i0]))
            except UnsupportedLayout:
                raise
            except MessageError:
                remaining = remaining[1:]
                continue
            templates += 1
            idx = np.concatenate([off + np.arange(nb) for off, nb in w.regions]) if w.regions else np.zeros(0, int)
            sizes = [np.dtype(dt).itemsize for _, dt in w.leaf_at]
            leaf_idx = np.concatenate([off + np.arange(s) for (off, _), s in zip(w.leaf_at, sizes)])
            reach = int(max(idx.max(initial=0) + 1, leaf_idx.max(initial=0) + 1))
            cand = remaining
            fits = lengths[cand] >= reach
            s0 = int(starts[i0])
            if idx.size:
                ref = buf[s0 + idx]
                rows = np.flatnonzero(fits)
                got = buf[starts[cand[rows], None] + idx[None, :]]
                fits[rows] = (got == ref[None, :]).all(axis=1)
            sel = cand[fits]
            raw = np.ascontiguousarray(buf[starts[sel, None] + leaf_idx[None, :]])
            col = 0
            for j, ((_, dt), s) in enumerate(zip(w.leaf_at, sizes)):
                values[sel, j] = np.ascontiguousarray(raw[:, col:col + s]).view(np.dtype(dt))[:, 0]
                col += s
            ok[sel] = True
            remaining = cand[~fits]
        for i in remaining.tolist():
            try:
                values[i] = self.walk(buf, int(starts[i]), int(lengths[i])).values
                ok[i] = True
            except MessageError:
                pass
        return values, ok


def _pick(value: Any, seg: Segment, parent: Any, get: Callable[[Any, str], Any]) -> Any:
    """``value[index]`` or the element at the key's index; :class:`MessageError` when there is none."""
    try:
        if seg.key is not None:
            names = [str(s) for s in get(parent, seg.key[0])]
            if seg.key[1] not in names:
                raise MessageError(f"{seg}: {seg.key[0]} holds no {seg.key[1]!r}")
            return value[names.index(seg.key[1])]
        return value[seg.index]
    except (IndexError, KeyError, TypeError):
        raise MessageError(f"{seg}: no such element in the message") from None


def _number(v: Any, where: str) -> float:
    if isinstance(v, (bool, int, float, np.number, np.bool_)):
        return float(v)
    raise MessageError(f"{where} is {type(v).__name__}, not a number")


class _ObjectFields:
    """Field paths read from decoded messages (objects or dicts) one message at a time."""

    def __init__(self, paths: Sequence[Sequence[Segment]]) -> None:
        self.paths = [list(p) for p in paths]
        self.n_leaves = len(self.paths)

    def get(self, obj: Any, name: str) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def decode(self, raw: bytes) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def one(self, raw: bytes) -> list[float]:
        msg = self.decode(raw)
        out = []
        for path in self.paths:
            v = msg
            for seg in path:
                parent = v
                try:
                    v = self.get(v, seg.name)
                except (AttributeError, KeyError, TypeError):
                    raise MessageError(f"the message has no field {seg.name!r}") from None
                if seg.index is not None or seg.key is not None:
                    v = _pick(v, seg, parent, self.get)
            out.append(_number(v, ".".join(map(str, path))))
        return out

    def extract(self, buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`TopicFields.extract`, one message at a time."""
        n = len(starts)
        values, ok = np.full((n, self.n_leaves), np.nan), np.zeros(n, dtype=bool)
        for i in range(n):
            try:
                values[i] = self.one(bytes(buf[starts[i]:starts[i] + lengths[i]]))
                ok[i] = True
            except (MessageError, ValueError):
                pass
        return values, ok


class JsonFields(_ObjectFields):
    """Field paths of JSON-encoded messages (MCAP ``json`` channels)."""

    def decode(self, raw: bytes) -> Any:
        try:
            return json.loads(raw)
        except (ValueError, UnicodeDecodeError) as exc:
            raise MessageError(f"not JSON: {exc}") from None

    def get(self, obj: Any, name: str) -> Any:
        return obj[name]


class DecodedFields(_ObjectFields):
    """Field paths of messages deserialised by ``deserialize(raw)`` (e.g. a rosbags typestore's)."""

    def __init__(self, paths: Sequence[Sequence[Segment]], deserialize: Callable[[bytes], Any]) -> None:
        super().__init__(paths)
        self._deserialize = deserialize

    def decode(self, raw: bytes) -> Any:
        try:
            return self._deserialize(raw)
        except Exception as exc:  # noqa: BLE001 - the deserialiser's own error types
            raise MessageError(f"cannot be deserialised: {exc}") from None

    def get(self, obj: Any, name: str) -> Any:
        return getattr(obj, name)
