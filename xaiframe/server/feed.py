"""A run folder as an append-only log of JSON items: what the page's stream sends, in the order it sends it.

:class:`RunFeed` polls one run folder (:mod:`xaiframe.server.tailer`) and
appends an entry per thing it learns. Entries are immutable once appended, so
every client gets the same stream from any position, a client that
reconnects resumes where it stopped (``Last-Event-ID``), and a finished run,
an interrupted one and one still being written are all served by the same
code. Items (JSON objects, non-finite numbers as ``null``; built by
:mod:`xaiframe.server.items`):

``meta``
    the run: environment, agent, feature/action names, units and bounds,
    control period, ``live`` (``period_s``, ``speed``) for a live run, the
    methods (``name``, ``kind``, ``surrogate``), the operator groups, the
    fallback method, the trust threshold and the environment's static
    ``scene`` (``EnvSpec.scene``; ``null`` when it gives none: the page draws
    state bars). Sent first, and again when ``run.json`` changes its methods.
``step``
    one trajectory row: ``i`` (its position in the run, 0, 1, ...), episode
    ``e``, step ``s``, sim time ``t``, reward ``r``, state ``x``, action ``a``
    and the step's scene ``shapes`` (``EnvSpec.scene_shapes``).
``rec``
    one explanation (a records row) of method ``m`` for the step at ``i``:
    ``ok``/``err``, ``lat`` (latency), ``stale`` (live runs: state time to
    explanation end; else the latency), ``skip`` (states skipped before it,
    live), ``ready`` (the first step index at which it was available:
    ``i + floor(stale / period)``), ``trusted`` (true/false; null for methods
    that are not surrogates), ``label`` (the untrusted label views use,
    ``xaiframe.run.trust.untrusted_label``) and ``reason``; for attributions the
    raw ``attr`` (outputs x features), ``groups`` (operator shares,
    ``xaiframe.viz.data.compress_attributions``), ``features`` (each
    feature's share), ``base``, ``pred`` and, for tree surrogates, ``rules``
    (the decision path with the state's values and the leaf's functions);
    for counterfactuals ``found``, ``valid``, ``feasible``, ``cf_x``,
    ``cf_a``, the ``sentence`` (``xaiframe.viz.counterfactual``) and the
    counterfactual's scene ``overlay``. A record waits until its step's
    trajectory row is there (the offline runner writes records first).
``fallback``
    the fallback's attribution of a step its surrogate ``m`` was untrusted on.
``status``
    ``finished``, ``steps``, row counts, held-back bytes, ``indexed`` (the share
    of the files read so far), problems (files refused, rows that could not be
    read); sent when any of it changes.
``reset``
    the folder was written anew (``--overwrite``): the page starts over.
``tail``
    only at the start of a stream that begins at the last steps (``from``: the first of them); the
    records that follow it in the same message are of the steps before ``from``.

Memory in proportion to a run's length, not its items: the feed keeps an index
of the rows (offsets, a few numbers per row, found in bulk by
:class:`~xaiframe.server.tailer.CsvRows`) and one small log entry per item; an
item's JSON is built from its row when it is asked for (a bounded cache holds
the recent ones, the newest are built as they arrive). A page asks for what it
shows: the stream from the last steps on (:meth:`RunFeed.tail`), a block of
steps (:meth:`RunFeed.window`) and the whole run downsampled for its
timeline (:meth:`RunFeed.history`).
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.artifacts import ArtifactError, parse_json_text
from xaiframe.plugins import get_environment
from xaiframe.run.records import check_run_meta
from xaiframe.server.items import ItemBuilder, clean_shapes, dumps
from xaiframe.server.tailer import CsvRows, RowBatch, read_small_file

__all__ = ["CARRY", "ITEM_CACHE", "MAX_WINDOW", "RunFeed", "clean_shapes", "dumps"]

#: items (JSON text) kept built; older ones are built again from their rows when asked for
ITEM_CACHE = 20_000
#: most steps one :meth:`RunFeed.window` returns
MAX_WINDOW = 2000
#: records per method before a window's first step that come with it (the explanation shown there may be older)
CARRY = 8
#: new log entries built as they arrive (a larger backlog is built when asked for)
_PREBUILD = 512
_CTRL, _STEP, _REC, _FALLBACK = 0, 1, 2, 3
_KEY_E = 1 << 32  # a step's key: episode * 2**32 + step
_RESET = dumps({"type": "reset"})


class _Grow:
    """A 1-D numpy array that grows by appending (capacity doubles)."""

    def __init__(self, dtype: Any) -> None:
        self._a = np.empty(256, dtype=dtype)
        self.n = 0

    def extend(self, values: Any) -> None:
        v = np.asarray(values, dtype=self._a.dtype)
        need = self.n + len(v)
        if need > len(self._a):
            bigger = np.empty(max(need, 2 * len(self._a)), dtype=self._a.dtype)
            bigger[:self.n] = self._a[:self.n]
            self._a = bigger
        self._a[self.n:need] = v
        self.n = need

    @property
    def a(self) -> np.ndarray:
        return self._a[:self.n]

    @property
    def capacity_bytes(self) -> int:
        return int(self._a.nbytes)

    def __len__(self) -> int:
        return self.n


class _Rows:
    """The index of one records (or fallback) file: per row its offset, length, step index (-1 while it waits
    for its step), timeline value (staleness, else latency), ``ok`` and ``trusted`` (1, 0, -1: none)."""

    def __init__(self, tail: CsvRows) -> None:
        self.tail = tail
        self.off, self.len, self.i = _Grow(np.int64), _Grow(np.int32), _Grow(np.int64)
        self.val, self.ok, self.trusted = _Grow(np.float32), _Grow(np.bool_), _Grow(np.int8)
        self.pending = np.zeros(0, np.int64)  # row numbers waiting for their step
        self.pending_keys = np.zeros(0, np.int64)

    def add(self, batch: RowBatch) -> tuple[np.ndarray, np.ndarray]:
        """Index ``batch``; returns ``(row numbers, step keys)`` of its rows (key -1: not a step)."""
        f = batch.fields
        keys = _keys(f["episode"], f["step"])
        first = len(self.off)
        self.off.extend(batch.offsets)
        self.len.extend(batch.lengths)
        self.i.extend(np.full(len(batch), -1))
        self.ok.extend(f["ok"] == ord("1"))
        if "latency_s" in f:
            stale = f["staleness_s"]
            self.val.extend(np.where(np.isfinite(stale), stale, f["latency_s"]))
            t = f["trusted"]
            self.trusted.extend(np.where(t == ord("1"), 1, np.where(t == ord("0"), 0, -1)))
        return np.arange(first, first + len(batch), dtype=np.int64), keys


def _keys(e: np.ndarray, s: np.ndarray) -> np.ndarray:
    """A step's key, episode * 2**32 + step (-1 where either is not an integer in range)."""
    return np.where((e >= 0) & (e < 2**30) & (s >= 0) & (s < _KEY_E), e * _KEY_E + s, -1)


class RunFeed:
    """The items of one run folder (module docstring); :meth:`poll` reads what is new and appends entries.

    ``spec_lookup(env_name)`` returns the environment's :class:`xaiframe.EnvSpec` or ``None`` (default: the
    installed plugins). Thread-safe: one thread polls, any thread reads.
    """

    def __init__(self, run_dir: str | Path, spec_lookup: Callable[[str], Any] | None = None) -> None:
        self.root = Path(run_dir).resolve()
        self._lookup = spec_lookup or _installed_spec
        self._lock = threading.RLock()  # the index and the log
        self._build_lock = threading.Lock()  # building items (reads rows, runs the environment's scene code)
        self._listeners: list[Callable[[], None]] = []
        self._cache: OrderedDict[tuple[int, int, int], str] = OrderedDict()
        self._log_base = 0
        self._last_meta: str | None = None
        self._last_status: str | None = None
        self.problems: dict[str, str] = {}
        self.caught_up = False
        self._reset_state()

    # ---------------------------------------------------------------- state
    def _reset_state(self) -> None:
        with self._lock:
            self.meta: dict[str, Any] | None = None
            self._meta_key: Any = None
            self._meta_sig: Any = None
            self._spec: Any = None
            self._builder: ItemBuilder | None = None
            self._traj: CsvRows | None = None
            self._recs: dict[str, _Rows] = {}
            self._fallbacks: dict[str, _Rows] = {}
            self._t_off, self._t_len, self._t_key = _Grow(np.int64), _Grow(np.int32), _Grow(np.int64)
            self._t_log = _Grow(np.int64)  # log position of each step's entry
            self._sorted: tuple[np.ndarray, np.ndarray] | None = None  # keys sorted, and their step indices
            self._monotonic = True
            self._log_kind, self._log_a, self._log_m = _Grow(np.uint8), _Grow(np.int64), _Grow(np.int16)
            self._ctrl: dict[int, str] = {}
            self._mcodes: dict[tuple[int, str], int] = {}
            self._mnames: list[tuple[int, str]] = []
            self._status_sig: Any = None
            self._summary_seen = False
            self._history: tuple[Any, dict[str, Any]] | None = None
            self._cache.clear()

    # ---------------------------------------------------------------- reading
    def __len__(self) -> int:
        return self._log_base + len(self._log_kind)

    @property
    def n_steps(self) -> int:
        return len(self._t_off)

    @property
    def log_base(self) -> int:
        """Position of the oldest entry held: the last ``reset`` (what came before it is gone)."""
        return self._log_base

    @property
    def finished(self) -> bool:
        """The run says it finished (``run.json``), or has its ``summary.json``."""
        return bool(self.meta and self.meta.get("finished")) or self._summary_seen

    def add_listener(self, fn: Callable[[], None]) -> None:
        """``fn()`` is called (in the polling thread) after new items were appended."""
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[], None]) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    def items_from(self, pos: int, limit: int = 1000) -> list[str]:
        """Items ``pos, pos+1, ...`` (at most ``limit`` entries) as JSON text (a reset drops what came before)."""
        return self.entries_from(pos, limit)[0]

    def entries_from(self, pos: int, limit: int = 1000, min_step: int = 0) -> tuple[list[str], int]:
        """``(items, next position)`` of up to ``limit`` log entries from ``pos`` (an entry whose row can no
        longer be read gives no item, so there may be fewer items than entries). With ``min_step``, the
        steps before it and their records and fallbacks are skipped (not built)."""
        with self._lock:
            if pos < self._log_base:  # a reset since: what follows is a new run, from its first step
                pos, min_step = self._log_base, 0
            k0 = pos - self._log_base
            k1 = min(len(self._log_kind), k0 + max(0, limit))
            kinds, refs, codes = self._log_kind.a[k0:k1], self._log_a.a[k0:k1], self._log_m.a[k0:k1]
            keep = np.ones(len(kinds), dtype=bool)
            if min_step > 0:
                steps = kinds == _STEP
                keep[steps] = refs[steps] >= min_step
                for code in np.unique(codes[(kinds == _REC) | (kinds == _FALLBACK)]).tolist():
                    kind, name = self._mnames[code]
                    sel = (codes == code) & (kinds == kind)
                    rows = (self._recs if kind == _REC else self._fallbacks)[name]
                    keep[sel] = rows.i.a[refs[sel]] >= min_step
            entries = [(k0 + self._log_base + j, int(kinds[j]), int(refs[j]), int(codes[j]))
                       for j in np.flatnonzero(keep).tolist()]
            ctrl = {p: self._ctrl[p] for p, kd, _a, _m in entries if kd == _CTRL}
            nxt = k1 + self._log_base
        refs = [(kd, m, a) for _p, kd, a, m in entries if kd != _CTRL]
        built = self._build(refs)
        out = [ctrl[p] if kd == _CTRL else built.get((kd, m, a)) for p, kd, a, m in entries]
        return [t for t in out if t is not None], nxt

    def tail(self, steps: int, block: int = 1) -> tuple[int, list[str], int]:
        """Where a page that shows the last ``steps`` steps starts the stream: ``(position, prelude items, first
        step)`` (read on with ``entries_from(position, min_step=first step)``: the log there also holds older
        steps' records).

        The first step is aligned down to a multiple of ``block``. From step 0 that is the whole log (no
        prelude); later, the prelude is the current ``meta``, the last ``status``, a ``tail`` item (``from``:
        the first step) and the records of the :data:`CARRY` steps before it (what is shown at the first step
        may be an older explanation).
        """
        with self._lock:
            n = self.n_steps
            s0 = max(0, n - max(0, steps))
            s0 -= s0 % max(1, block)
            if s0 == 0:
                return self._log_base, [], 0
            pos = int(self._t_log.a[s0]) if s0 < n else len(self)
            prelude = [t for t in (self._last_meta, self._last_status) if t is not None]
            prelude.append(dumps({"type": "tail", "from": s0}))
            refs = self._carry(s0)
        built = self._build(refs)
        return pos, prelude + [t for r in refs if (t := built.get(r)) is not None], s0

    def memory(self) -> dict[str, int]:
        """What the feed holds: ``steps``, log ``entries``, ``items`` built and kept (at most :data:`ITEM_CACHE`),
        ``index_bytes`` (the row index and the log, allocated)."""
        with self._lock:
            arrays = [self._t_off, self._t_len, self._t_key, self._t_log, self._log_kind, self._log_a, self._log_m]
            for rows in [*self._recs.values(), *self._fallbacks.values()]:
                arrays += [rows.off, rows.len, rows.i, rows.val, rows.ok, rows.trusted]
            return {"steps": self.n_steps, "entries": len(self), "items": len(self._cache),
                    "index_bytes": sum(g.capacity_bytes for g in arrays)}

    def current(self) -> list[str]:
        """The newest ``meta`` and ``status`` items (what a page that skips the log needs first)."""
        with self._lock:
            return [t for t in (self._last_meta, self._last_status) if t is not None]

    def ctrl_from(self, pos: int) -> tuple[list[str], int, bool]:
        """``(items, next position, reset)``: the ``meta``/``status``/``reset`` items from ``pos`` on (the rows'
        items skipped); it stops after a ``reset`` (``reset`` True: what follows is a new run)."""
        with self._lock:
            pos = max(pos, self._log_base)
            k0 = pos - self._log_base
            kinds = self._log_kind.a[k0:]
            out = []
            for k in np.flatnonzero(kinds == _CTRL).tolist():
                text = self._ctrl[pos + k]
                out.append(text)
                if text == _RESET:
                    return out, pos + k + 1, True
            return out, pos + len(kinds), False

    def lag(self, pos: int) -> int:
        """Steps of the log after position ``pos`` (how far a stream at ``pos`` is behind the run)."""
        with self._lock:
            return self.n_steps - int(np.searchsorted(self._t_log.a, pos))

    def window(self, i0: int, i1: int) -> list[str]:
        """The ``step`` items of steps ``i0 .. i1 - 1`` (at most :data:`MAX_WINDOW`), the ``rec`` and
        ``fallback`` items of those steps, and the records of the :data:`CARRY` steps before ``i0``."""
        with self._lock:
            i0 = max(0, int(i0))
            i1 = min(self.n_steps, int(i1), i0 + MAX_WINDOW)
            refs: list[tuple[int, int, int]] = [(_STEP, 0, i) for i in range(i0, i1)]
            for kind, table in ((_REC, self._recs), (_FALLBACK, self._fallbacks)):
                for m, rows in table.items():
                    ii = rows.i.a
                    hit = np.flatnonzero((ii >= i0) & (ii < i1))
                    hit = hit[np.argsort(ii[hit], kind="stable")]
                    refs += [(kind, self._mcode(kind, m), r) for r in hit.tolist()]
            refs = self._carry(i0) + refs
        built = self._build(refs)
        return [t for r in refs if (t := built.get(r)) is not None]

    def history(self, buckets: int = 1000) -> dict[str, Any]:
        """The whole run downsampled to at most ``buckets`` spans of steps, per method: records, the largest and
        smallest staleness (latency offline), untrusted and failed records (for the page's timeline)."""
        with self._lock:
            n = self.n_steps
            b = max(1, min(int(buckets), n or 1))
            key = (n, b, tuple((m, len(r.off), len(r.pending)) for m, r in self._recs.items()))
            if self._history is not None and self._history[0] == key:
                return self._history[1]
            out: dict[str, Any] = {"n": n, "buckets": b, "methods": {}}
            for m, rows in self._recs.items():
                ii = rows.i.a
                sel = ii >= 0
                k = (ii[sel] * b // max(n, 1)).astype(np.int64)
                vals = rows.val.a[sel].astype(np.float64)
                hi, lo = np.full(b, np.nan), np.full(b, np.nan)
                fin = np.isfinite(vals)
                np.fmax.at(hi, k[fin], vals[fin])
                np.fmin.at(lo, k[fin], vals[fin])

                def nums(a: np.ndarray) -> list[float | None]:
                    return [None if not np.isfinite(v) else float(v) for v in a.tolist()]

                out["methods"][m] = {
                    "count": np.bincount(k, minlength=b).tolist(), "max": nums(hi), "min": nums(lo),
                    "untrusted": np.bincount(k, weights=rows.trusted.a[sel] == 0, minlength=b).astype(int).tolist(),
                    "errors": np.bincount(k, weights=~rows.ok.a[sel], minlength=b).astype(int).tolist()}
            self._history = (key, out)
            return out

    # ---------------------------------------------------------------- building items
    def _mcode(self, kind: int, m: str) -> int:
        code = self._mcodes.get((kind, m))
        if code is None:
            code = self._mcodes[(kind, m)] = len(self._mnames)
            self._mnames.append((kind, m))
        return code

    def _carry(self, i0: int) -> list[tuple[int, int, int]]:
        refs = []
        for m, rows in self._recs.items():
            ii = rows.i.a
            before = np.flatnonzero((ii >= 0) & (ii < i0))
            if len(before):
                last = before[np.argsort(ii[before], kind="stable")[-CARRY:]]
                refs += [(_REC, self._mcode(_REC, m), r) for r in last.tolist()]
        return refs

    def _build(self, refs: list[tuple[int, int, int]]) -> dict[tuple[int, int, int], str]:
        """JSON text of the items ``(kind, method code, step index or row number)``, from the cache or the rows."""
        out: dict[tuple[int, int, int], str] = {}
        if not refs:
            return out
        with self._build_lock:
            missing = []
            with self._lock:
                for r in refs:
                    t = self._cache.get(r)
                    if t is None:
                        missing.append(r)
                    else:
                        self._cache.move_to_end(r)
                        out[r] = t
                if not missing:
                    return out
                builder, traj = self._builder, self._traj
                jobs: dict[Any, list[tuple[tuple[int, int, int], int, int, Any]]] = {}
                for r in set(missing):
                    kind, m, a = r
                    if kind == _STEP:
                        if a < self.n_steps:
                            jobs.setdefault(("traj",), []).append((r, int(self._t_off.a[a]), int(self._t_len.a[a]),
                                                                   int(self._t_key.a[a])))
                        continue
                    km = self._mnames[m] if m < len(self._mnames) else None
                    rows = (self._recs if kind == _REC else self._fallbacks).get(km[1]) if km else None
                    if rows is not None and a < len(rows.off):
                        jobs.setdefault((kind, km[1]), []).append((r, int(rows.off.a[a]), int(rows.len.a[a]),
                                                                   int(rows.i.a[a])))
                tails = {key: (traj if key == ("traj",) else (self._recs if key[0] == _REC else
                                                              self._fallbacks)[key[1]].tail) for key in jobs}
            if builder is None:
                return out
            for key, items in jobs.items():
                items.sort(key=lambda j: j[1])
                tail = tails[key]
                parsed = tail.read([j[1] for j in items], [j[2] for j in items]) if tail is not None else []
                header = tail.header or [] if tail is not None else []
                for (r, _off, _len, extra), fields in zip(items, parsed):
                    if fields is None:
                        continue
                    row = dict(zip(header, fields))
                    try:
                        if key == ("traj",):
                            item = builder.step_item(r[2], row, extra // _KEY_E, extra % _KEY_E)
                        elif key[0] == _REC:
                            item = builder.rec_item(key[1], row, extra)
                        else:
                            item = builder.fallback_item(key[1], row, extra)
                    except Exception as exc:  # noqa: BLE001 - a damaged row is reported, not fatal
                        self.problems[f"row {key[-1]}"] = (f"{tail.path.name}: a row could not be read: "
                                                           f"{type(exc).__name__}: {exc}")[:300]
                        continue
                    if item is not None:
                        out[r] = dumps(item)
            with self._lock:
                for r in missing:
                    if r in out:
                        self._cache[r] = out[r]
                while len(self._cache) > ITEM_CACHE:
                    self._cache.popitem(last=False)
        return out

    # ---------------------------------------------------------------- polling
    def poll(self) -> bool:
        """Read what is new in the folder; True when entries were appended."""
        before = len(self)
        self._poll_meta()
        if self.meta is not None:
            self._poll_rows()
        self._poll_status()
        added = len(self) > before
        if added:
            new = len(self) - before
            if new <= _PREBUILD:  # the live edge: built now, so every stream sends text it already has
                self.entries_from(before, new)
            for fn in list(self._listeners):
                try:
                    fn()
                except Exception:  # noqa: BLE001 - a listener's failure must not stop the feed
                    pass
        return added

    def _append_ctrl(self, item: dict[str, Any]) -> None:
        text = dumps(item)
        with self._lock:
            self._ctrl[len(self)] = text
            self._log_kind.extend([_CTRL])
            self._log_a.extend([0])
            self._log_m.extend([0])
            if item["type"] == "meta":
                self._last_meta = text
            elif item["type"] == "status":
                self._last_status = text

    def _append(self, kind: int, m: int, a: np.ndarray) -> None:
        self._log_kind.extend(np.full(len(a), kind, dtype=np.uint8))
        self._log_a.extend(a)
        self._log_m.extend(np.full(len(a), m, dtype=np.int16))

    def _problem(self, key: str, text: str) -> None:
        if text:
            self.problems[key] = text
        else:
            self.problems.pop(key, None)

    def _restart(self) -> None:
        with self._lock:
            base = len(self)
            self._reset_state()
            self._log_base = base
        self._append_ctrl({"type": "reset"})

    def _poll_meta(self) -> None:
        path = self.root / "run.json"
        try:
            st = path.stat()
            key = (st.st_mtime_ns, st.st_size, st.st_ino)
        except (OSError, ValueError):
            key = None
        if key is None or key == self._meta_key:
            return
        data, why = read_small_file(self.root, path)
        self._problem("run.json", "run.json " + why if why else "")
        if data is None:
            return
        try:
            meta = parse_json_text(data.decode("utf-8"), path=path, field=None, allow_nan=True)
            meta = check_run_meta(meta, path)
        except (ArtifactError, UnicodeDecodeError, ValueError) as exc:
            self._problem("run.json", f"run.json: {exc}")
            return  # written atomically, so a bad one stays bad until rewritten; try again when it changes
        self._meta_key = key
        sig = (meta.get("env"), tuple(meta["feature_names"]), tuple(meta["action_names"]),
               tuple((m, i.get("kind")) for m, i in meta["methods"].items()),
               dumps(meta.get("fallback")) if isinstance(meta.get("fallback"), dict) else None)
        if self.meta is not None and sig[:3] != self._meta_sig[:3]:
            self._restart()  # another run in the same folder (overwrite): everything starts over
            self._meta_key = key
        changed = sig != self._meta_sig
        self.meta, self._meta_sig = meta, sig
        if changed:
            with self._build_lock:
                if self._spec is None:
                    self._spec = self._lookup(str(meta.get("env", "")))
                if self._builder is None:
                    self._builder = ItemBuilder(meta, self._spec)
                item = self._builder.meta_item(meta)
            self._append_ctrl(item)
        elif self._builder is not None:
            self._builder.meta = meta

    def _poll_rows(self) -> None:
        meta = self.meta
        assert meta is not None
        if self._traj is None:
            self._traj = CsvRows(self.root, self.root / "trajectory.csv", {"episode": "int", "step": "int"})
        want = {"episode": "int", "step": "int", "ok": "flag", "latency_s": "float", "staleness_s": "float",
                "trusted": "flag"}
        for m in meta["methods"]:  # names are checked against NAME_PATTERN by check_run_meta: no path parts
            if m not in self._recs:
                self._recs[m] = _Rows(CsvRows(self.root, self.root / "records" / f"{m}.csv", want))
        fb = meta.get("fallback") if isinstance(meta.get("fallback"), dict) else {}
        for s in fb.get("surrogates", []) or []:
            if s in meta["methods"] and s not in self._fallbacks:
                self._fallbacks[s] = _Rows(CsvRows(self.root, self.root / "records" / f"{s}_fallback.csv",
                                                   {"episode": "int", "step": "int", "ok": "flag"}))
        batch, reset = self._traj.poll()
        if reset:
            self._restart()
            return
        self._problem("trajectory.csv", "trajectory.csv " + self._traj.refused if self._traj.refused else "")
        if batch is not None and len(batch):
            self._steps(batch)
        new: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = {}
        for kind, table in ((_REC, self._recs), (_FALLBACK, self._fallbacks)):
            for m, rows in table.items():
                got, reset = rows.tail.poll()
                if reset:
                    if kind == _REC:
                        self._restart()
                        return
                    continue
                if kind == _REC:
                    self._problem(f"records/{m}.csv", f"records/{m}.csv {rows.tail.refused}"
                                  if rows.tail.refused else "")
                if got is not None and len(got):
                    if kind == _FALLBACK:  # a failed fallback explanation has no item
                        got = got.select(got.fields["ok"] == ord("1"))
                    with self._lock:
                        new[(kind, m)] = rows.add(got)
        with self._lock:
            for kind, table in ((_REC, self._recs), (_FALLBACK, self._fallbacks)):
                for m, rows in table.items():
                    got_rows, got_keys = new.get((kind, m), (np.zeros(0, np.int64), np.zeros(0, np.int64)))
                    bad = got_keys < 0
                    rows.tail.bad_rows += int(bad.sum())
                    cand = np.concatenate([rows.pending, got_rows[~bad]])
                    keys = np.concatenate([rows.pending_keys, got_keys[~bad]])
                    if not len(cand):
                        continue
                    steps = self._find(keys)
                    hit = steps >= 0
                    rows.i.a[cand[hit]] = steps[hit]
                    rows.pending, rows.pending_keys = cand[~hit], keys[~hit]
                    self._append(kind, self._mcode(kind, m), cand[hit])

    def _find(self, keys: np.ndarray) -> np.ndarray:
        """The step index of each key (-1: no such step yet)."""
        if self._monotonic:
            sk, order = self._t_key.a, None
        else:
            if self._sorted is None:
                order = np.argsort(self._t_key.a, kind="stable")
                self._sorted = (self._t_key.a[order], order)
            sk, order = self._sorted
        if not len(sk) or not len(keys):
            return np.full(len(keys), -1, dtype=np.int64)
        pos = np.minimum(np.searchsorted(sk, keys), len(sk) - 1)
        hit = sk[pos] == keys
        idx = pos if order is None else order[pos]
        return np.where(hit, idx, -1)

    def _steps(self, batch: RowBatch) -> None:
        meta = self.meta
        assert meta is not None and self._traj is not None
        header = set(self._traj.header or [])
        need = ["episode", "step", *meta["feature_names"], *(f"action.{a}" for a in meta["action_names"])]
        lacking = [c for c in need if c not in header]
        if lacking:
            self._problem("trajectory.csv", f"trajectory.csv lacks column {lacking[0]!r}")
            return
        keys = _keys(batch.fields["episode"], batch.fields["step"])
        with self._lock:
            ok = keys >= 0
            ok &= self._find(keys) < 0  # a step that is already there
            _, first = np.unique(keys, return_index=True)
            once = np.zeros(len(keys), dtype=bool)
            once[first] = True
            ok &= once  # twice in this batch
            self._traj.bad_rows += int((~ok).sum())
            k = keys[ok]
            if not len(k):
                return
            last = self._t_key.a[-1] if len(self._t_key) else -1
            if self._monotonic and not (k[0] > last and (len(k) < 2 or bool(np.all(np.diff(k) > 0)))):
                self._monotonic = False
            self._sorted = None
            n0 = self.n_steps
            self._t_off.extend(batch.offsets[ok])
            self._t_len.extend(batch.lengths[ok])
            self._t_key.extend(k)
            self._t_log.extend(len(self) + np.arange(len(k)))
            self._append(_STEP, 0, np.arange(n0, n0 + len(k)))

    # ---------------------------------------------------------------- status
    def _poll_status(self) -> None:
        finished = bool(self.meta and self.meta.get("finished"))
        if not self._summary_seen:
            try:
                self._summary_seen = (self.root / "summary.json").is_file()
            except OSError:
                pass
        tails = ([self._traj] if self._traj else []) + [r.tail for r in self._recs.values()] + \
            [r.tail for r in self._fallbacks.values()]
        bad = sum(t.bad_rows for t in tails)
        held = sum(1 for t in tails if t.pending_bytes)
        size = sum(t.size for t in tails)
        indexed = 1.0 if not size else min(1.0, sum(min(t.offset, t.size) for t in tails) / size)
        problems = dict(self.problems)
        if bad:
            problems["rows"] = f"{bad} row(s) could not be read and were skipped"
        for name, line in worker_restart_lines(self.meta):  # a live run's restarted workers, with why
            problems[f"restarts {name}"] = line
        builder = self._builder
        if builder is not None and builder.shape_drops:
            problems["shapes"] = f"{builder.shape_drops} malformed scene shape(s) dropped"
        if builder is not None and builder.scene_error:
            problems["scene"] = builder.scene_error
        waiting = sum(len(r.pending) for r in self._recs.values()) + \
            sum(len(r.pending) for r in self._fallbacks.values())
        #: every byte of the folder's files read (a stream that follows the last steps waits for it)
        self.caught_up = indexed >= 1.0
        sig = (finished, self._summary_seen, self.meta is not None, held, tuple(sorted(problems.items())),
               waiting, round(indexed, 2) if indexed < 1 else 1.0, self.n_steps if indexed < 1 else None)
        if sig == self._status_sig:
            return
        self._status_sig = sig
        self._append_ctrl({"type": "status", "finished": finished or self._summary_seen,
                           "has_meta": self.meta is not None, "steps": self.n_steps, "held_back": held,
                           "waiting_records": waiting, "indexed": round(indexed, 4),
                           "problems": [v for _, v in sorted(problems.items())], "time": time.time()})


def worker_restart_lines(meta: Any) -> list[tuple[str, str]]:
    """``(method, line)`` for each live worker ``run.json`` says was restarted or given up, e.g.
    ``"lmt: its worker was restarted 2 times (hang 1, memory 1)"``; the page shows them with the run's problems."""
    live = meta.get("live") if isinstance(meta, dict) else None
    workers = live.get("workers") if isinstance(live, dict) else None
    out = []
    for name, w in sorted(workers.items()) if isinstance(workers, dict) else ():
        if not isinstance(w, dict):
            continue
        n = w.get("restarts") if isinstance(w.get("restarts"), int) and not isinstance(w.get("restarts"), bool) else 0
        reasons = w.get("restart_reasons") if isinstance(w.get("restart_reasons"), dict) else {}
        why = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()) if isinstance(v, int) and v > 0)
        if w.get("failed"):
            out.append((str(name), f"{name}: its worker was given up after {n} restart(s) ({why or 'crash'}): "
                                   f"{str(w['failed'])[:200]}"))
        elif n > 0:
            out.append((str(name), f"{name}: its worker was restarted {n} time(s)" + (f" ({why})" if why else "")))
    return out


def _installed_spec(env_name: str) -> Any:
    try:
        return get_environment(env_name)
    except Exception:  # noqa: BLE001 - an environment that is not installed has no scene: the page draws bars
        return None
