"""A run folder as an append-only list of JSON items: what the page's stream sends, in the order it sends it.

:class:`RunFeed` polls one run folder (:mod:`xaiframe.server.tailer`) and
appends an item per thing it learns. Items are immutable once appended, so
every client gets the same stream from any position, a client that
reconnects resumes where it stopped (``Last-Event-ID``), and a finished run,
an interrupted one and one still being written are all served by the same
code. Items (JSON objects, non-finite numbers as ``null``):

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
    ``finished``, row counts, held-back bytes, problems (files refused, rows
    that could not be read); sent when any of it changes.
``reset``
    the folder was written anew (``--overwrite``): the page starts over.
"""
from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from xaiframe.core.artifacts import ArtifactError, parse_json_text
from xaiframe.core.environment import SCENE_ROLES, SCENE_SHAPE_TYPES
from xaiframe.plugins import get_environment
from xaiframe.run.records import check_run_meta
from xaiframe.run.trust import untrusted_label
from xaiframe.server.tailer import CsvTail, read_small_file
from xaiframe.viz.counterfactual import counterfactual_sentence, engineered_sentence
from xaiframe.viz.data import compress_attributions
from xaiframe.viz.tree import feature_name, leaf_function_text

__all__ = ["RunFeed", "clean_shapes", "dumps"]

_MAX_SHAPES = 2000
_MAX_POINTS = 5000
_MAX_TEXT = 200


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _cell(v: str) -> float | None:
    """A CSV cell as a number (``None`` for empty or non-finite)."""
    if v == "":
        return None
    return _num(v)


def _vec(a: Any) -> list[float | None]:
    return [_num(x) for x in np.asarray(a, dtype=np.float64).reshape(-1).tolist()]


def dumps(obj: Any) -> str:
    """Compact JSON (no NaN: the browser's ``JSON.parse`` refuses it)."""
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def _colour(v: Any) -> str | None:
    if not isinstance(v, str):
        return None
    if v == "none":
        return v
    if len(v) in (4, 7) and v[0] == "#" and all(c in "0123456789abcdefABCDEF" for c in v[1:]):
        return v
    return None


_STYLE_KEYS = ("width", "opacity")


def _clean_shape(sh: Any) -> dict[str, Any] | None:
    """A shape of the documented vocabulary with only its known keys and finite numbers; ``None`` if malformed."""
    if not isinstance(sh, dict):
        return None
    t = sh.get("type")
    if t not in SCENE_SHAPE_TYPES:
        return None
    out: dict[str, Any] = {"type": t}

    def nums(*keys: str) -> bool:
        for k in keys:
            v = _num(sh.get(k))
            if v is None:
                return False
            out[k] = round(v, 6)
        return True

    if t in ("line", "arrow"):
        if not nums("x1", "y1", "x2", "y2"):
            return None
    elif t in ("polyline", "polygon"):
        pts = sh.get("points")
        if not isinstance(pts, (list, tuple)) or not 1 <= len(pts) <= _MAX_POINTS:
            return None
        clean = []
        for p in pts:
            if not isinstance(p, (list, tuple)) or len(p) != 2:
                return None
            x, y = _num(p[0]), _num(p[1])
            if x is None or y is None:
                return None
            clean.append([round(x, 6), round(y, 6)])
        out["points"] = clean
    elif t == "circle":
        if not nums("cx", "cy", "r"):
            return None
    elif t == "text":
        if not nums("x", "y"):
            return None
        out["text"] = str(sh.get("text", ""))[:_MAX_TEXT]
        size = _num(sh.get("size"))
        if size is not None and 4 <= size <= 64:
            out["size"] = size
        if sh.get("anchor") in ("start", "middle", "end"):
            out["anchor"] = sh["anchor"]
    elif t == "trace":
        if not nums("x", "y"):
            return None
        tid = sh.get("id")
        if not isinstance(tid, str) or not tid or len(tid) > 64:
            return None
        out["id"] = tid
        mp = _num(sh.get("max_points"))
        if mp is not None and mp >= 2:
            out["max_points"] = int(mp)
    if sh.get("role") in SCENE_ROLES:
        out["role"] = sh["role"]
    for k in ("stroke", "fill"):
        c = _colour(sh.get(k))
        if c is not None:
            out[k] = c
    for k in _STYLE_KEYS:
        v = _num(sh.get(k))
        if v is not None and v >= 0:
            out[k] = min(v, 1.0) if k == "opacity" else min(v, 50.0)
    if sh.get("dash") is True:
        out["dash"] = True
    return out


def clean_shapes(shapes: Any) -> tuple[list[dict[str, Any]], int]:
    """``(valid shapes, number dropped)`` of an environment's shape list."""
    if not isinstance(shapes, (list, tuple)):
        return [], 1 if shapes is not None else 0
    out, dropped = [], 0
    for sh in list(shapes)[:_MAX_SHAPES]:
        c = _clean_shape(sh)
        if c is None:
            dropped += 1
        else:
            out.append(c)
    return out, dropped + max(0, len(shapes) - _MAX_SHAPES)


def _clean_scene(scene: Any) -> tuple[dict[str, Any] | None, int]:
    if not isinstance(scene, dict):
        return None, 0
    vb = scene.get("viewBox")
    if not isinstance(vb, (list, tuple)) or len(vb) != 4:
        return None, 1
    v = [_num(x) for x in vb]
    if any(x is None for x in v) or v[2] <= 0 or v[3] <= 0:
        return None, 1
    shapes, dropped = clean_shapes(scene.get("shapes", []))
    out: dict[str, Any] = {"viewBox": v, "shapes": shapes}
    bg = scene.get("background")
    if bg in SCENE_ROLES or _colour(bg):
        out["background"] = bg
    cu = scene.get("closeup")
    if isinstance(cu, dict) and isinstance(cu.get("trace"), str) and (_num(cu.get("size")) or 0) > 0:
        out["closeup"] = {"trace": cu["trace"][:64], "size": _num(cu["size"])}
    legend = scene.get("legend")
    if isinstance(legend, (list, tuple)):
        out["legend"] = [[str(r), str(t)[:_MAX_TEXT]] for r, t in
                         (x for x in legend if isinstance(x, (list, tuple)) and len(x) == 2)
                         if r in SCENE_ROLES][:20]
    return out, dropped


class RunFeed:
    """The items of one run folder (module docstring); :meth:`poll` reads what is new and appends items.

    ``spec_lookup(env_name)`` returns the environment's :class:`xaiframe.EnvSpec` or ``None`` (default: the
    installed plugins). Thread-safe: one thread polls, any thread reads :meth:`items_from`.
    """

    def __init__(self, run_dir: str | Path, spec_lookup: Callable[[str], Any] | None = None) -> None:
        self.root = Path(run_dir).resolve()
        self._lookup = spec_lookup or _installed_spec
        self._lock = threading.Lock()
        self._items: list[str] = []
        self._listeners: list[Callable[[], None]] = []
        self._reset_state()
        self.problems: dict[str, str] = {}

    # ---------------------------------------------------------------- reading
    def __len__(self) -> int:
        return len(self._items)

    def items_from(self, pos: int, limit: int = 1000) -> list[str]:
        """Items ``pos, pos+1, ...`` (at most ``limit``) as JSON text."""
        with self._lock:
            return self._items[pos:pos + limit]

    def add_listener(self, fn: Callable[[], None]) -> None:
        """``fn()`` is called (in the polling thread) after new items were appended."""
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[], None]) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    @property
    def n_steps(self) -> int:
        return len(self._index)

    # ---------------------------------------------------------------- state
    def _reset_state(self) -> None:
        self.meta: dict[str, Any] | None = None
        self._meta_key: Any = None
        self._meta_sig: Any = None
        self._spec: Any = None
        self._traj: CsvTail | None = None
        self._recs: dict[str, CsvTail] = {}
        self._fallbacks: dict[str, CsvTail] = {}
        self._index: dict[tuple[int, int], int] = {}
        self._ep_last: dict[int, int] = {}
        self._pending: list[tuple[str, str, dict[str, str]]] = []  # (kind, method, row) waiting for their step
        self._status_sig: Any = None
        self._summary_seen = False
        self._shape_drops = 0
        self._scene_error = ""

    def _append(self, items: list[dict[str, Any]]) -> None:
        if not items:
            return
        text = [dumps(it) for it in items]
        with self._lock:
            self._items.extend(text)

    # ---------------------------------------------------------------- polling
    def poll(self) -> bool:
        """Read what is new in the folder; True when items were appended."""
        before = len(self._items)
        out: list[dict[str, Any]] = []
        self._poll_meta(out)
        if self.meta is not None:
            self._poll_rows(out)
        self._poll_status(out)
        self._append(out)
        added = len(self._items) > before
        if added:
            for fn in list(self._listeners):
                try:
                    fn()
                except Exception:  # noqa: BLE001 - a listener's failure must not stop the feed
                    pass
        return added

    def _problem(self, key: str, text: str) -> None:
        if text:
            self.problems[key] = text
        else:
            self.problems.pop(key, None)

    def _poll_meta(self, out: list[dict[str, Any]]) -> None:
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
            # another run in the same folder (overwrite): everything starts over
            self._reset_state()
            self._meta_key = key
            out.append({"type": "reset"})
        changed = sig != self._meta_sig
        self.meta, self._meta_sig = meta, sig
        if changed:
            if self._spec is None:
                self._spec = self._lookup(str(meta.get("env", "")))
            out.append(self._meta_item(meta))

    def _groups(self, meta: dict[str, Any]) -> dict[str, list[str]]:
        feats = list(meta["feature_names"])
        groups = dict(getattr(self._spec, "feature_groups", None) or {})
        if groups and all(isinstance(v, (list, tuple)) and all(f in feats for f in v) for v in groups.values()):
            return {str(k): list(v) for k, v in groups.items()}
        return {f: [f] for f in feats}

    def _meta_item(self, meta: dict[str, Any]) -> dict[str, Any]:
        scene = None
        fn = getattr(self._spec, "scene", None)
        if callable(fn) and callable(getattr(self._spec, "scene_shapes", None)):
            try:
                scene, dropped = _clean_scene(fn(dict(meta)))
                self._shape_drops += dropped
                self._scene_error = "" if scene is not None else "the environment's scene is not a valid scene"
            except Exception as exc:  # noqa: BLE001 - an outside plugin's scene must not take the page down
                self._scene_error = f"the environment's scene failed: {type(exc).__name__}: {exc}"[:300]
        live = meta.get("live") if isinstance(meta.get("live"), dict) else None
        fb = meta.get("fallback") if isinstance(meta.get("fallback"), dict) else {}
        self._groups_cache = self._groups(meta)
        return {
            "type": "meta", "env": str(meta.get("env", "")), "agent": str(meta.get("agent", "")),
            "feature_names": list(meta["feature_names"]), "feature_units": list(meta.get("feature_units") or []),
            "action_names": list(meta["action_names"]), "action_units": list(meta.get("action_units") or []),
            "state_low": _vec(meta["state_low"]), "state_high": _vec(meta["state_high"]),
            "action_low": _vec(meta["action_low"]), "action_high": _vec(meta["action_high"]),
            "control_period_s": float(meta["control_period_s"]),
            "live": None if live is None else {"period_s": _num(live.get("period_s")),
                                                "speed": _num(live.get("speed"))},
            "methods": [{"name": m, "kind": str(i.get("kind")), "surrogate": bool((i.get("tags") or {}).get(
                "surrogate", False)), "fit_error": str(i.get("fit_error") or "")}
                for m, i in meta["methods"].items()],
            "groups": [[g, fs] for g, fs in self._groups_cache.items()],
            "fallback": str(fb["method"]) if "method" in fb else None,
            "trust_threshold_pct": 100.0 * float(meta.get("trust_threshold") or 0.05),
            "scene": scene, "started_at": str(meta.get("started_at", "")),
        }

    def _poll_rows(self, out: list[dict[str, Any]]) -> None:
        meta = self.meta
        assert meta is not None
        if self._traj is None:
            self._traj = CsvTail(self.root, self.root / "trajectory.csv")
        for m in meta["methods"]:  # names are checked against NAME_PATTERN by check_run_meta: no path parts
            if m not in self._recs:
                self._recs[m] = CsvTail(self.root, self.root / "records" / f"{m}.csv")
        fb = meta.get("fallback") if isinstance(meta.get("fallback"), dict) else {}
        for s in fb.get("surrogates", []) or []:
            if s in meta["methods"] and s not in self._fallbacks:
                self._fallbacks[s] = CsvTail(self.root, self.root / "records" / f"{s}_fallback.csv")
        rows, reset = self._traj.poll()
        if reset:
            self._restart(out)
            return
        self._problem("trajectory.csv", "trajectory.csv " + self._traj.refused if self._traj.refused else "")
        if rows:
            self._steps(rows, out)
        for m, tail in self._recs.items():
            rows, reset = tail.poll()
            if reset:
                self._restart(out)
                return
            self._problem(f"records/{m}.csv", f"records/{m}.csv {tail.refused}" if tail.refused else "")
            self._pending.extend(("rec", m, dict(zip(tail.header or [], r))) for r in rows)
        for m, tail in self._fallbacks.items():
            rows, reset = tail.poll()
            if not reset:
                self._pending.extend(("fallback", m, dict(zip(tail.header or [], r))) for r in rows)
        if self._pending:
            waiting = []
            for kind, m, row in self._pending:
                key = (_int(row.get("episode")), _int(row.get("step")))
                i = self._index.get(key)
                if i is None:
                    waiting.append((kind, m, row))
                    continue
                try:
                    item = self._rec_item(m, row, i) if kind == "rec" else self._fallback_item(m, row, i)
                except Exception as exc:  # noqa: BLE001 - a damaged row is counted, not fatal
                    self._problem(f"row {m}", f"records/{m}.csv: a row could not be read: {type(exc).__name__}: "
                                              f"{exc}"[:300])
                    continue
                if item is not None:
                    out.append(item)
            self._pending = waiting

    def _restart(self, out: list[dict[str, Any]]) -> None:
        self._reset_state()
        out.append({"type": "reset"})

    def _steps(self, rows: list[list[str]], out: list[dict[str, Any]]) -> None:
        meta = self.meta
        assert meta is not None and self._traj is not None
        header = self._traj.header or []
        col = {c: k for k, c in enumerate(header)}
        feats, acts = list(meta["feature_names"]), list(meta["action_names"])
        try:
            fi = [col[f] for f in feats]
            ai = [col[f"action.{a}"] for a in acts]
            ei, si = col["episode"], col["step"]
        except KeyError as exc:
            self._problem("trajectory.csv", f"trajectory.csv lacks column {exc}")
            return
        ti, ri = col.get("sim_time_s"), col.get("reward")
        shapes_fn = getattr(self._spec, "scene_shapes", None) if callable(getattr(self._spec, "scene", None)) \
            else None
        for r in rows:
            e, s = _int(r[ei]), _int(r[si])
            if e is None or s is None or (e, s) in self._index:
                self._traj.bad_rows += 1
                continue
            x = [_cell(r[k]) for k in fi]
            a = [_cell(r[k]) for k in ai]
            i = len(self._index)
            self._index[(e, s)] = i
            self._ep_last[e] = i
            item: dict[str, Any] = {"type": "step", "i": i, "e": e, "s": s,
                                    "t": _cell(r[ti]) if ti is not None else None,
                                    "r": _cell(r[ri]) if ri is not None else None, "x": x, "a": a}
            if shapes_fn is not None and None not in x and None not in a:
                item["shapes"] = self._shapes(shapes_fn, x, a, False)
            out.append(item)

    def _shapes(self, fn: Callable[..., Any], x: list, a: list, overlay: bool) -> list[dict[str, Any]]:
        try:
            raw = fn(np.asarray(x, dtype=np.float64), np.asarray(a, dtype=np.float64), overlay=overlay)
        except Exception as exc:  # noqa: BLE001
            self._scene_error = f"the environment's scene_shapes failed: {type(exc).__name__}: {exc}"[:300]
            return []
        shapes, dropped = clean_shapes(raw)
        self._shape_drops += dropped
        return shapes

    # ---------------------------------------------------------------- records
    def _rec_item(self, method: str, row: dict[str, str], i: int) -> dict[str, Any] | None:
        meta = self.meta
        assert meta is not None
        info = meta["methods"].get(method, {})
        kind = str(info.get("kind"))
        surrogate = bool((info.get("tags") or {}).get("surrogate", False))
        feats, acts = list(meta["feature_names"]), list(meta["action_names"])
        ok = row.get("ok") == "1"
        lat = _cell(row.get("latency_s", ""))
        stale = _cell(row.get("staleness_s", "")) if "staleness_s" in row else None
        live = meta.get("live") if isinstance(meta.get("live"), dict) else None
        period = _num((live or {}).get("period_s")) or float(meta["control_period_s"])
        ready = i  # offline runs explain each step before the next one: the record belongs to its own step
        if stale is not None and period > 0:  # live: the first step at which it was finished
            ready = i + int(math.floor(max(stale, 0.0) / period))
        item: dict[str, Any] = {
            "type": "rec", "m": method, "kind": kind, "i": i, "e": _int(row.get("episode")),
            "s": _int(row.get("step")), "ok": ok, "err": row.get("error", "")[:500], "lat": lat, "stale": stale,
            "skip": _int(row.get("skipped_before")) if row.get("skipped_before") else None, "ready": ready,
        }
        trusted_cell = row.get("trusted", "")
        trusted = None if not surrogate or trusted_cell == "" else trusted_cell == "1"
        item["trusted"] = trusted
        item["reason"] = row.get("trust_reason", "")[:500]
        item["label"] = self._label(method, row, acts) if trusted is False else ""
        if not ok:
            return item
        x = np.array([_cell(row.get(f"state.{f}", "")) for f in feats], dtype=np.float64)
        a = np.array([_cell(row.get(f"action.{o}", "")) for o in acts], dtype=np.float64)
        extras = _extras(row.get("extras", ""))
        if kind == "attribution":
            attr = np.array([[_cell(row.get(f"attr.{o}.{f}", "")) for f in feats] for o in acts], dtype=np.float64)
            attr = np.where(np.isfinite(attr), attr, 0.0)
            item.update(self._shares(attr, feats))
            item["attr"] = [_vec(r) for r in attr]
            item["base"] = [_cell(row.get(f"base.{o}", "")) for o in acts]
            item["pred"] = [_cell(row.get(f"pred.{o}", "")) for o in acts]
            rules = _rules(extras, feats, list(meta.get("feature_units") or [""] * len(feats)), acts, x)
            if rules is not None:
                item["rules"] = rules
        else:
            item.update(self._counterfactual(row, extras, x, a, feats, acts, meta))
        return item

    def _shares(self, attr: np.ndarray, feats: list[str]) -> dict[str, Any]:
        groups = getattr(self, "_groups_cache", None) or {f: [f] for f in feats}
        return {"groups": _vec(compress_attributions(attr, feats, groups)),
                "features": _vec(compress_attributions(attr, feats, {f: [f] for f in feats}))}

    def _label(self, method: str, row: dict[str, str], acts: list[str]) -> str:
        pct = [_cell(row.get(f"gap_pct.{o}", "")) for o in acts]
        if any(p is not None for p in pct):
            j = max(range(len(acts)), key=lambda k: -1.0 if pct[k] is None else pct[k])
            return untrusted_label(method, acts[j], float(pct[j]))
        reason = row.get("trust_reason", "")
        return f"UNTRUSTED: {method}: {reason}" if reason else f"UNTRUSTED: {method}"

    def _counterfactual(self, row: dict[str, str], extras: dict[str, Any], x: np.ndarray, a: np.ndarray,
                        feats: list[str], acts: list[str], meta: dict[str, Any]) -> dict[str, Any]:
        found = (_cell(row.get("found", "")) or 0) > 0
        out: dict[str, Any] = {"found": found, "valid": (_cell(row.get("valid", "")) or 0) > 0,
                               "feasible": (_cell(row.get("feasible", "")) or 0) > 0}
        if not found:
            msg = extras.get("message")
            out["sentence"] = f"No counterfactual for this step: {msg}" if isinstance(msg, str) and msg \
                else "No counterfactual found for this step."
            return out
        cf_x = np.array([_cell(row.get(f"cf_state.{f}", "")) for f in feats], dtype=np.float64)
        cf_a = np.array([_cell(row.get(f"cf_action.{o}", "")) for o in acts], dtype=np.float64)
        out["cf_x"], out["cf_a"] = _vec(cf_x), _vec(cf_a)
        sspan = np.asarray(meta["state_high"], dtype=np.float64) - np.asarray(meta["state_low"], dtype=np.float64)
        aspan = np.asarray(meta["action_high"], dtype=np.float64) - np.asarray(meta["action_low"], dtype=np.float64)
        funits = list(meta.get("feature_units") or [""] * len(feats))
        aunits = list(meta.get("action_units") or [""] * len(acts))
        if np.isfinite(cf_x).all() and np.isfinite(cf_a).all() and np.isfinite(x).all() and np.isfinite(a).all():
            da = cf_a - a
            out["sentence"] = counterfactual_sentence(feats, funits, cf_x - x, sspan, acts, aunits, da, aspan)
            try:
                eng = engineered_sentence(extras, acts, aunits, da, aspan)
            except (TypeError, ValueError):
                eng = None
            if eng:
                out["engineered"] = eng
            fn = getattr(self._spec, "scene_shapes", None) if callable(getattr(self._spec, "scene", None)) \
                else None
            if fn is not None:
                out["overlay"] = self._shapes(fn, _vec(cf_x), _vec(cf_a), True)
        return out

    def _fallback_item(self, surrogate: str, row: dict[str, str], i: int) -> dict[str, Any] | None:
        meta = self.meta
        assert meta is not None
        if row.get("ok") != "1":
            return None
        feats, acts = list(meta["feature_names"]), list(meta["action_names"])
        attr = np.array([[_cell(row.get(f"attr.{o}.{f}", "")) for f in feats] for o in acts], dtype=np.float64)
        attr = np.where(np.isfinite(attr), attr, 0.0)
        item = {"type": "fallback", "m": surrogate, "fb": row.get("method", ""), "i": i,
                "e": _int(row.get("episode")), "s": _int(row.get("step")), "lat": _cell(row.get("latency_s", ""))}
        item.update(self._shares(attr, feats))
        return item

    # ---------------------------------------------------------------- status
    def _poll_status(self, out: list[dict[str, Any]]) -> None:
        finished = bool(self.meta and self.meta.get("finished"))
        if not self._summary_seen:
            try:
                self._summary_seen = (self.root / "summary.json").is_file()
            except OSError:
                pass
        tails = ([self._traj] if self._traj else []) + list(self._recs.values()) + list(self._fallbacks.values())
        bad = sum(t.bad_rows for t in tails)
        held = sum(1 for t in tails if t.pending_bytes)
        problems = dict(self.problems)
        if bad:
            problems["rows"] = f"{bad} row(s) could not be read and were skipped"
        if self._shape_drops:
            problems["shapes"] = f"{self._shape_drops} malformed scene shape(s) dropped"
        if self._scene_error:
            problems["scene"] = self._scene_error
        sig = (finished, self._summary_seen, self.meta is not None, held, tuple(sorted(problems.items())),
               len(self._pending))
        if sig == self._status_sig:
            return
        self._status_sig = sig
        out.append({"type": "status", "finished": finished or self._summary_seen, "has_meta": self.meta is not None,
                    "steps": len(self._index), "held_back": held, "waiting_records": len(self._pending),
                    "problems": [v for _, v in sorted(problems.items())], "time": time.time()})


def _int(v: Any) -> int | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f) or f != int(f):
        return None
    return int(f)


def _extras(text: str) -> dict[str, Any]:
    if not text or not text.strip():
        return {}
    try:
        v = json.loads(text, parse_constant=lambda c: None)
    except (ValueError, RecursionError):
        return {}
    return v if isinstance(v, dict) else {}


def _rules(extras: dict[str, Any], feats: list[str], units: list[str], acts: list[str],
           state: np.ndarray) -> dict[str, Any] | None:
    """The decision path of a tree surrogate's record (as :mod:`xaiframe.viz.tree` reads it), or ``None``."""
    path = extras.get("path")
    if not isinstance(path, list) or not path:
        return None
    chains = path if isinstance(path[0], list) else [path]
    leaves = extras.get("leaf")
    leaves = leaves if isinstance(leaves, list) else [leaves] * len(chains)
    coef = np.asarray(extras.get("coef", []), dtype=np.float64) if extras.get("coef") is not None else np.zeros(0)
    icpt = np.asarray(extras.get("intercept", []), dtype=np.float64).reshape(-1) \
        if extras.get("intercept") is not None else np.zeros(0)
    has_fn = coef.shape == (len(acts), len(feats)) and icpt.shape == (len(acts),)
    out_chains = []
    for j, chain in enumerate(chains):
        steps = []
        for p in chain:
            if not isinstance(p, dict):
                return None
            f = feature_name(p, feats)
            k = feats.index(f)
            u = units[k] if k < len(units) and units[k] not in ("", "-", None) else ""
            steps.append({"f": f, "thr": _num(p.get("threshold")), "v": _num(state[k]), "left": bool(p.get("went_left")),
                          "unit": u or "", "node": _int(p.get("node"))})
        fns = []
        if has_fn:
            outs = range(len(acts)) if len(chains) == 1 else [j] if j < len(acts) else []
            fns = [leaf_function_text(acts[o], coef[o], float(icpt[o]), feats, state) for o in outs]
        out_chains.append({"output": acts[j] if len(chains) > 1 and j < len(acts) else None,
                           "leaf": leaves[j] if j < len(leaves) and isinstance(leaves[j], (int, str)) else None,
                           "path": steps, "functions": fns})
    return {"chains": out_chains}


def _installed_spec(env_name: str) -> Any:
    try:
        return get_environment(env_name)
    except Exception:  # noqa: BLE001 - an environment that is not installed has no scene: the page draws bars
        return None
