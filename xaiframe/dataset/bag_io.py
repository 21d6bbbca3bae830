"""Open a robot log and stream its messages in time-ordered blocks of raw bytes (no ROS install).

Kinds: a rosbag2 folder (``metadata.yaml`` with sqlite3 or MCAP storage), a
single ``.db3`` or ``.mcap`` file, a ROS 1 ``.bag``. Type definitions come
from the log itself (rosbag2 and MCAP store them), else the standard ROS 2
Humble (ROS 1 Noetic for a ``.bag``) types of ``rosbags``, and custom ones
given beside the map; the log's own win. Messages are read in blocks:

* MCAP (plain or a rosbag2's storage, uncompressed or chunk-compressed with
  zstd or lz4): the chunk index of each file, chunks read one at a time in
  order of their first message, message records found by a loop over the
  decompressed chunk, released in time order up to the next chunk's first
  time (so overlapping chunks merge exactly); a file without a chunk index
  is read through the ``mcap`` library;
* rosbag2 sqlite3 (uncompressed): ``SELECT ... ORDER BY timestamp`` in
  batches;
* everything else (ROS 1 bags, message- or file-compressed rosbag2):
  ``rosbags.highlevel.AnyReader``.

Each :class:`RawBlock` holds one buffer and, per message, its topic (an
index into the topics asked for), record time (ns) and the byte range of its
serialized data; blocks are in time order (ties: the log's order).
"""
from __future__ import annotations

import sqlite3
import struct
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.dataset.states import StatesError, file_fingerprint

__all__ = ["BLOCK_BYTES", "BLOCK_MESSAGES", "BagError", "BagReader", "RawBlock", "TopicMeta", "copy_messages", "merge_blocks",
           "open_bag", "take"]

#: messages per block ...
BLOCK_MESSAGES = 65_536
#: ... and, reading MCAP, most bytes of decompressed chunks per block
BLOCK_BYTES = 16 << 20
_HDR = struct.Struct("<BQ").unpack_from
_MSG = struct.Struct("<HIQ").unpack_from
_INSTALL = "reading robot logs needs rosbags and mcap: pip install rosbags mcap"


class BagError(StatesError):
    """A log that cannot be read as asked: one line naming the file (and topic)."""


@dataclass(frozen=True)
class TopicMeta:
    """A topic of the log: its message type, message count and encoding (``cdr``, ``ros1`` or ``json``)."""

    topic: str
    msgtype: str
    count: int
    encoding: str


@dataclass
class RawBlock:
    """Messages in time order: ``topic`` (index into the topics asked for), ``time`` (ns), data ranges in ``buf``."""

    topic: np.ndarray
    time: np.ndarray
    buf: np.ndarray
    start: np.ndarray
    length: np.ndarray

    def __len__(self) -> int:
        return len(self.time)


def _block(tops: list[int], times: list[int], datas: list[bytes]) -> RawBlock:
    lengths = np.fromiter((len(d) for d in datas), dtype=np.int64, count=len(datas))
    starts = np.zeros(len(datas), dtype=np.int64)
    if len(datas) > 1:
        np.cumsum(lengths[:-1], out=starts[1:])
    buf = np.frombuffer(b"".join(datas), dtype=np.uint8)
    return RawBlock(np.asarray(tops, dtype=np.int32), np.asarray(times, dtype=np.int64), buf, starts, lengths)


def _full_name(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _merged(base: Mapping[str, Any], own: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated with the log's ``own`` definitions, but for an empty one (a log that stored no text)."""
    out = dict(base)
    for name, d in own.items():
        if d[1] or name not in out:
            out[name] = d
    return out


def _types_from_text(text: str, name: str, encoding: str) -> dict[str, Any]:
    """Type definitions (rosbags' Typesdict) of a schema or .msg text."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg  # optional dependency

    if encoding == "ros2idl":
        sep = "=" * 80 + "\n"
        out: dict[str, Any] = {}
        parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
        for part in parts:
            out.update(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
        return out
    return dict(get_types_from_msg(text, _full_name(name)))


class BagReader:
    """An open log (:func:`open_bag`): ``topics``, type definitions ``defs``, :meth:`blocks`; close it after use."""

    def __init__(self, path: Path, custom: Mapping[str, str]) -> None:
        try:
            import rosbags  # noqa: F401 - optional dependency, checked here for one clear message
        except ImportError:
            raise BagError(f"{path}: {_INSTALL}") from None
        self.path = path
        self.kind = ""
        self.files: list[Path] = []
        self.topics: dict[str, TopicMeta] = {}
        self.defs: dict[str, Any] = {}
        self._any: Any = None
        self._mcap: list[tuple[Any, Any]] = []  # (file handle, summary or None) per MCAP file
        self._store: Any = None
        self._storage = ""
        self._compressed = False
        try:
            self._open(custom)
        except BagError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - the readers' own error types, for a damaged or foreign file
            self.close()
            raise BagError(f"{path}: cannot be read as a robot log: {type(exc).__name__}: "
                           f"{' '.join(str(exc).split())[:300]}") from None

    # ------------------------------------------------------------------ opening
    def _base_types(self, ros1: bool, custom: Mapping[str, str]) -> dict[str, Any]:
        from rosbags.typesys import Stores, get_typestore  # optional dependency

        defs = dict(get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE).fielddefs)
        for name, text in custom.items():
            try:
                defs.update(_types_from_text(text, name, "ros2msg"))
            except Exception as exc:  # noqa: BLE001 - rosbags' TypesysError and parser errors
                raise BagError(f"custom type {name}: cannot be parsed: {' '.join(str(exc).split())[:200]}") from None
        return defs

    def _open(self, custom: Mapping[str, str]) -> None:
        p = self.path
        if not p.exists():
            raise BagError(f"{p}: no such file or folder")
        if p.is_file() and p.suffix.lower() == ".mcap":
            self.kind = "mcap"
            self.files = [p]
            self._open_mcap(custom)
            return
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            raise BagError(f"{p}: a folder without metadata.yaml is not a rosbag2 bag")
        if p.is_file() and p.suffix.lower() not in (".bag", ".db3"):
            raise BagError(f"{p}: expected a rosbag2 folder, a .mcap, .db3 or ROS 1 .bag file")
        from rosbags.highlevel import AnyReader  # optional dependency
        from rosbags.typesys import Stores, get_typestore  # optional dependency

        ros1 = p.is_file() and p.suffix.lower() == ".bag"
        base = self._base_types(ros1, custom)
        store = get_typestore(Stores.EMPTY)
        store.register(base)
        self._any = AnyReader([p], default_typestore=store)
        self._any.open()
        self.defs = _merged(base, self._any.typestore.fielddefs)
        enc = "ros1" if ros1 else "cdr"
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for c in self._any.connections:
            counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
            types.setdefault(c.topic, c.msgtype)
        self.topics = {t: TopicMeta(t, types[t], counts[t], enc) for t in sorted(types)}
        if ros1:
            self.kind, self.files = "rosbag1", [p]
            return
        reader = self._any.readers[0]
        self._compressed = bool(reader.compression_mode)
        if p.is_dir():
            import yaml  # PyYAML (optional dependency of the bag reader)

            meta = yaml.safe_load((p / "metadata.yaml").read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
            self._storage = str(meta.get("storage_identifier", ""))
            self.files = [p / "metadata.yaml"] + [p / Path(f).name for f in meta.get("relative_file_paths", [])]
        else:
            self._storage, self.files = "sqlite3", [p]
        self.kind = f"rosbag2-{self._storage}"
        if self._storage == "mcap" and not self._compressed:
            for f in self.files[1:]:
                self._mcap.append(self._mcap_file(f))

    def _mcap_file(self, f: Path) -> tuple[Any, Any]:
        from mcap.reader import make_reader  # optional dependency

        fh = open(f, "rb")  # noqa: SIM115 - closed by close()
        try:
            summary = make_reader(fh).get_summary()
        except Exception:
            fh.close()
            raise
        return fh, summary

    def _open_mcap(self, custom: Mapping[str, str]) -> None:
        fh, summary = self._mcap_file(self.path)
        self._mcap.append((fh, summary))
        if summary is None:  # no summary section: the records, read once through
            from mcap.stream_reader import StreamReader  # optional dependency

            schemas, channels, counts = {}, {}, {}
            fh.seek(0)
            for rec in StreamReader(fh, skip_magic=False).records:
                kind = type(rec).__name__
                if kind == "Schema":
                    schemas[rec.id] = rec
                elif kind == "Channel":
                    channels[rec.id] = rec
                elif kind == "Message":
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
        else:
            schemas, channels = summary.schemas, summary.channels
            stats = summary.statistics
            counts = dict(stats.channel_message_counts) if stats is not None else {}
        encodings = {"cdr": "cdr", "ros1": "ros1", "json": "json"}
        ros1 = any(c.message_encoding == "ros1" for c in channels.values())
        self.defs = self._base_types(ros1, custom)
        own: dict[str, Any] = {}
        for c in channels.values():
            enc = encodings.get(c.message_encoding)
            schema = schemas.get(c.schema_id)
            name = _full_name(schema.name) if schema is not None and schema.name else "(no schema)"
            if enc is None:
                continue  # protobuf, flatbuffer, ...: listed nowhere, read never
            if enc in ("cdr", "ros1") and schema is not None and schema.data:
                try:
                    own.update(_types_from_text(schema.data.decode("utf-8"), schema.name,
                                                "ros2idl" if schema.encoding == "ros2idl" else "ros2msg"))
                except Exception as exc:  # noqa: BLE001 - rosbags' parser errors
                    raise BagError(f"{self.path}: topic {c.topic}: its schema {schema.name} cannot be parsed: "
                                   f"{' '.join(str(exc).split())[:200]}") from None
            prev = self.topics.get(c.topic)
            self.topics[c.topic] = TopicMeta(c.topic, name, counts.get(c.id, 0) + (prev.count if prev else 0), enc)
        self.defs = _merged(self.defs, own)

    # ------------------------------------------------------------------ reading
    def deserializer(self, msgtype: str) -> Callable[[bytes], Any]:
        """A full deserialisation of ``msgtype`` (rosbags) for this log's encoding."""
        if self._store is None:
            from rosbags.typesys import Stores, get_typestore  # optional dependency

            self._store = get_typestore(Stores.EMPTY)
            self._store.register(self.defs)
        store = self._store
        if self.kind == "rosbag1" or any(m.encoding == "ros1" for m in self.topics.values()):
            return lambda raw: store.deserialize_ros1(raw, msgtype)
        return lambda raw: store.deserialize_cdr(raw, msgtype)

    def blocks(self, topics: Sequence[str], block: int | None = None) -> Iterator[RawBlock]:
        """The messages of ``topics`` (their index in it as ``RawBlock.topic``) in time-ordered blocks.

        ``block``: messages per block (default :data:`BLOCK_MESSAGES`; an MCAP block holds whole chunks).
        """
        block = block or BLOCK_MESSAGES
        missing = [t for t in topics if t not in self.topics]
        if missing:
            raise BagError(f"{self.path}: no topic {missing[0]} (topics: {', '.join(self.topics) or 'none'})")
        if self._mcap and all(s is not None and s.chunk_indexes for _, s in self._mcap):
            yield from self._mcap_blocks(topics, block)
        elif self.kind == "mcap":
            yield from self._mcap_stream_blocks(topics, block)
        elif self.kind == "rosbag2-sqlite3" and not self._compressed:
            yield from self._sqlite_blocks(topics, block)
        else:
            yield from self._any_blocks(topics, block)

    def _any_blocks(self, topics: Sequence[str], block: int) -> Iterator[RawBlock]:
        index = {t: i for i, t in enumerate(topics)}
        conns = [c for c in self._any.connections if c.topic in index]
        tops: list[int] = []
        times: list[int] = []
        datas: list[bytes] = []
        for conn, t, raw in self._any.messages(connections=conns):
            tops.append(index[conn.topic])
            times.append(t)
            datas.append(raw)
            if len(datas) >= block:
                yield _block(tops, times, datas)
                tops, times, datas = [], [], []
        if datas:
            yield _block(tops, times, datas)

    def _sqlite_blocks(self, topics: Sequence[str], block: int) -> Iterator[RawBlock]:
        index = {t: i for i, t in enumerate(topics)}
        for f in (self.files[1:] if self.path.is_dir() else self.files):
            con = sqlite3.connect(f"file:{f}?mode=ro", uri=True)
            try:
                ids = {int(i): index[n] for i, n in con.execute("SELECT id, name FROM topics") if n in index}
                if not ids:
                    continue
                cur = con.execute(f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN "
                                  f"({','.join('?' * len(ids))}) ORDER BY timestamp, id", list(ids))
                while rows := cur.fetchmany(block):
                    tid, times, datas = zip(*rows)
                    yield _block([ids[i] for i in tid], list(times), list(datas))
            finally:
                con.close()

    def _mcap_stream_blocks(self, topics: Sequence[str], block: int) -> Iterator[RawBlock]:
        from mcap.reader import make_reader  # optional dependency

        index = {t: i for i, t in enumerate(topics)}
        fh = self._mcap[0][0]
        fh.seek(0)
        tops: list[int] = []
        times: list[int] = []
        datas: list[bytes] = []
        for _, channel, msg in make_reader(fh).iter_messages(topics=list(topics), log_time_order=True):
            tops.append(index[channel.topic])
            times.append(msg.log_time)
            datas.append(msg.data)
            if len(datas) >= block:
                yield _block(tops, times, datas)
                tops, times, datas = [], [], []
        if datas:
            yield _block(tops, times, datas)

    def _mcap_blocks(self, topics: Sequence[str], block: int) -> Iterator[RawBlock]:
        index = {t: i for i, t in enumerate(topics)}
        chunks = []
        for k, (_, summary) in enumerate(self._mcap):
            want = {cid: index[c.topic] for cid, c in summary.channels.items() if c.topic in index}
            for ci in summary.chunk_indexes:
                if not ci.message_index_offsets or any(cid in want for cid in ci.message_index_offsets):
                    chunks.append((ci.message_start_time, k, ci.chunk_start_offset, ci, want))
        chunks.sort(key=lambda c: c[:3])
        pending: list[RawBlock] = []
        out: list[RawBlock] = []
        n_out = 0
        for j, (_, k, _, ci, want) in enumerate(chunks):
            pending.append(self._chunk(k, ci, want))
            watermark = chunks[j + 1][0] if j + 1 < len(chunks) else None
            keep: list[RawBlock] = []
            for part in pending:
                if watermark is None:
                    out.append(part)
                    n_out += len(part)
                    continue
                ready = part.time < watermark
                if ready.all():
                    out.append(part)
                    n_out += len(part)
                elif ready.any():
                    out.append(take(part, ready))
                    n_out += int(ready.sum())
                    keep.append(take(part, ~ready))
                else:
                    keep.append(part)
            pending = keep
            if n_out >= block or watermark is None or sum(len(p.buf) for p in out) >= BLOCK_BYTES:
                if n_out:
                    yield merge_blocks(out)
                out, n_out = [], 0

    def _chunk(self, k: int, ci: Any, want: Mapping[int, int]) -> RawBlock:
        """The wanted messages of one MCAP chunk record, sorted by time (stable)."""
        fh = self._mcap[k][0]
        offset, length = ci.chunk_start_offset, ci.chunk_length
        fh.seek(offset)
        index_length = int(ci.message_index_length or 0)
        rec = fh.read(length + index_length)  # the chunk and, right after it, its message index records
        if len(rec) < 9 or rec[0] != 0x06:
            raise BagError(f"{self.files[min(k + (1 if self.kind != 'mcap' else 0), len(self.files) - 1)]}: "
                           f"no chunk record at byte {offset} (damaged file?)")
        pos = 9 + 24
        size = struct.unpack_from("<Q", rec, 9 + 16)[0]
        (clen,) = struct.unpack_from("<I", rec, pos + 4)
        compression = rec[pos + 8:pos + 8 + clen].decode()
        pos += 8 + clen
        (dlen,) = struct.unpack_from("<Q", rec, pos)
        data = rec[pos + 8:pos + 8 + dlen]
        if compression == "zstd":
            import zstandard  # dependency of mcap

            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        elif compression == "lz4":
            import lz4.frame  # dependency of mcap's lz4 support

            data = lz4.frame.decompress(data)
        elif compression:
            raise BagError(f"{self.path}: chunk compression {compression!r} is not supported (zstd, lz4, none)")
        indexed = _indexed(data, rec, offset, length, ci.message_index_offsets, want) if index_length else None
        if indexed is not None:
            return indexed
        tops: list[int] = []
        times: list[int] = []
        starts: list[int] = []
        lens: list[int] = []
        pos, end = 0, len(data)
        get = want.get
        while pos + 9 <= end:
            op, ln = _HDR(data, pos)
            if op == 5:
                ch, _, lt = _MSG(data, pos + 9)
                t = get(ch)
                if t is not None:
                    tops.append(t)
                    times.append(lt)
                    starts.append(pos + 31)
                    lens.append(ln - 22)
            pos += 9 + ln
        b = RawBlock(np.asarray(tops, dtype=np.int32), np.asarray(times, dtype=np.int64),
                     np.frombuffer(data, dtype=np.uint8), np.asarray(starts, dtype=np.int64),
                     np.asarray(lens, dtype=np.int64))
        if len(b.time) > 1 and np.any(b.time[1:] < b.time[:-1]):
            b = take(b, np.argsort(b.time, kind="stable"))
        return b

    def fingerprint(self) -> list[dict[str, Any]]:
        """``[{file, size, sha256}]`` of the log's files (a rosbag2's metadata.yaml and storage files)."""
        return [{"file": f.name, **file_fingerprint(f)} for f in self.files]

    def close(self) -> None:
        """Close the files and readers (twice is fine)."""
        for fh, _ in self._mcap:
            fh.close()
        self._mcap = []
        if self._any is not None:
            try:
                self._any.close()
            except Exception:  # noqa: BLE001,S110 - already closed
                pass
            self._any = None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _indexed(data: bytes, rec: bytes, offset: int, length: int, index: Mapping[int, int],
             want: Mapping[int, int]) -> RawBlock | None:
    """A chunk's wanted messages found through its message index records (no loop over the records), in time
    order (ties: the chunk's order); ``None`` when an index does not check out (the loop reads the chunk then)."""
    buf = np.frombuffer(data, dtype=np.uint8)
    parts = []
    for cid, t in want.items():
        at = index.get(cid)
        if at is None:
            continue
        pos = at - offset
        if not length <= pos <= len(rec) - 15 or rec[pos] != 0x07:  # a Message Index record
            return None
        (ch,) = struct.unpack_from("<H", rec, pos + 9)
        (size,) = struct.unpack_from("<I", rec, pos + 11)
        if ch != cid or size % 16 or pos + 15 + size > len(rec):
            return None
        e = np.frombuffer(rec, dtype="<u8", count=size // 8, offset=pos + 15).reshape(-1, 2)
        parts.append((np.full(len(e), t, dtype=np.int32), e[:, 0].astype(np.int64), e[:, 1].astype(np.int64)))
    if not parts:
        return RawBlock(np.zeros(0, np.int32), np.zeros(0, np.int64), buf, np.zeros(0, np.int64), np.zeros(0, np.int64))
    topic = np.concatenate([p[0] for p in parts])
    time = np.concatenate([p[1] for p in parts])
    where = np.concatenate([p[2] for p in parts])
    if where.size and (where.max() + 31 > len(buf) or (buf[where] != 0x05).any()):
        return None
    lens = buf[where[:, None] + np.arange(1, 9)].copy().view("<u8")[:, 0].astype(np.int64) - 22
    if (lens < 0).any() or (where + 31 + lens > len(buf)).any():
        return None
    order = np.lexsort((where, time))
    return RawBlock(topic[order], time[order], buf, (where + 31)[order], lens[order])


def take(b: RawBlock, sel: np.ndarray) -> RawBlock:
    """The messages ``sel`` (a mask or indices) of a block, on the same buffer."""
    return RawBlock(b.topic[sel], b.time[sel], b.buf, b.start[sel], b.length[sel])


def copy_messages(b: RawBlock, sel: np.ndarray) -> RawBlock:
    """The messages ``sel`` of a block with their bytes copied into a buffer of their own."""
    lengths = b.length[sel]
    starts = np.zeros(len(lengths), dtype=np.int64)
    if len(lengths) > 1:
        np.cumsum(lengths[:-1], out=starts[1:])
    idx = np.repeat(b.start[sel] - starts, lengths) + np.arange(int(lengths.sum()))
    return RawBlock(b.topic[sel].copy(), b.time[sel].copy(), b.buf[idx], starts, lengths.copy())


def merge_blocks(parts: list[RawBlock]) -> RawBlock:
    """One block of several (their buffers joined), in time order, ties in the parts' order."""
    if len(parts) == 1:
        b = parts[0]
    else:  # a chunk mostly of other topics: only its messages' bytes are copied
        parts = [copy_messages(p, np.arange(len(p))) if 2 * p.length.sum() < len(p.buf) else p for p in parts]
        shift = np.cumsum([0] + [len(p.buf) for p in parts[:-1]])
        b = RawBlock(np.concatenate([p.topic for p in parts]), np.concatenate([p.time for p in parts]),
                     np.concatenate([p.buf for p in parts]),
                     np.concatenate([p.start + s for p, s in zip(parts, shift)]),
                     np.concatenate([p.length for p in parts]))
    if len(b.time) > 1 and np.any(b.time[1:] < b.time[:-1]):
        b = take(b, np.argsort(b.time, kind="stable"))
    return b


def open_bag(path: str | Path, custom_types: Mapping[str, str] | None = None) -> BagReader:
    """Open a robot log (:class:`BagError` when it cannot be read); custom types as ``{pkg/msg/Name: .msg text}``."""
    return BagReader(Path(path), dict(custom_types or {}))
