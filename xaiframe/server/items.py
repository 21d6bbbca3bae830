"""The page's JSON items built from a run folder's rows: the pieces :class:`~xaiframe.server.feed.RunFeed` serves.

:class:`ItemBuilder` turns ``run.json`` into the ``meta`` item and one
trajectory, records or fallback row (a ``{column: text}`` dict) into a
``step``, ``rec`` or ``fallback`` item (their fields: :mod:`xaiframe.server.feed`).
Scene shapes from an environment plugin are checked against the documented
vocabulary (:func:`clean_shapes`); numbers that are not finite become
``null`` (:func:`dumps` refuses NaN: the browser's ``JSON.parse`` would).
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from xaiframe.core.environment import SCENE_ROLES, SCENE_SHAPE_TYPES
from xaiframe.run.trust import untrusted_label
from xaiframe.viz.counterfactual import counterfactual_sentence, engineered_sentence
from xaiframe.viz.data import compress_attributions
from xaiframe.viz.tree import feature_name, leaf_function_text

__all__ = ["ItemBuilder", "cell", "clean_scene", "clean_shapes", "dumps", "to_int"]

_MAX_SHAPES = 2000
_MAX_POINTS = 5000
_MAX_TEXT = 200


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def cell(v: str) -> float | None:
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


def clean_scene(scene: Any) -> tuple[dict[str, Any] | None, int]:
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


class ItemBuilder:
    """Items of one run (``meta`` from ``run.json``, ``spec`` the environment's :class:`~xaiframe.EnvSpec` or
    ``None``): :meth:`meta_item`, :meth:`step_item`, :meth:`rec_item`, :meth:`fallback_item`.

    :attr:`shape_drops` and :attr:`scene_error` say what an environment's scene got wrong (for the status).
    """

    def __init__(self, meta: dict[str, Any], spec: Any) -> None:
        self.meta, self._spec = meta, spec
        self.shape_drops = 0
        self.scene_error = ""
        self._groups_cache = self._groups(meta)
        feats, acts = list(meta["feature_names"]), list(meta["action_names"])
        self._feats, self._acts = feats, acts
        self._shapes_fn = getattr(spec, "scene_shapes", None) if callable(getattr(spec, "scene", None)) else None

    def _groups(self, meta: dict[str, Any]) -> dict[str, list[str]]:
        feats = list(meta["feature_names"])
        groups = dict(getattr(self._spec, "feature_groups", None) or {})
        if groups and all(isinstance(v, (list, tuple)) and all(f in feats for f in v) for v in groups.values()):
            return {str(k): list(v) for k, v in groups.items()}
        return {f: [f] for f in feats}

    def meta_item(self, meta: dict[str, Any]) -> dict[str, Any]:
        """The ``meta`` item of ``run.json`` (``meta``, checked), which the following items are built with."""
        self.meta = meta
        scene = None
        fn = getattr(self._spec, "scene", None)
        if callable(fn) and callable(getattr(self._spec, "scene_shapes", None)):
            try:
                scene, dropped = clean_scene(fn(dict(meta)))
                self.shape_drops += dropped
                self.scene_error = "" if scene is not None else "the environment's scene is not a valid scene"
            except Exception as exc:  # noqa: BLE001 - an outside plugin's scene must not take the page down
                self.scene_error = f"the environment's scene failed: {type(exc).__name__}: {exc}"[:300]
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

    def step_item(self, i: int, row: dict[str, str], e: int, s: int) -> dict[str, Any]:
        """The ``step`` item of trajectory row ``row`` (episode ``e``, step ``s``), the run's ``i``-th step."""
        x = [cell(row.get(f, "")) for f in self._feats]
        a = [cell(row.get(f"action.{o}", "")) for o in self._acts]
        item: dict[str, Any] = {"type": "step", "i": i, "e": e, "s": s,
                                "t": cell(row["sim_time_s"]) if "sim_time_s" in row else None,
                                "r": cell(row["reward"]) if "reward" in row else None, "x": x, "a": a}
        if self._shapes_fn is not None and None not in x and None not in a:
            item["shapes"] = self._shapes(self._shapes_fn, x, a, False)
        return item

    def _shapes(self, fn: Callable[..., Any], x: list, a: list, overlay: bool) -> list[dict[str, Any]]:
        try:
            raw = fn(np.asarray(x, dtype=np.float64), np.asarray(a, dtype=np.float64), overlay=overlay)
        except Exception as exc:  # noqa: BLE001
            self.scene_error = f"the environment's scene_shapes failed: {type(exc).__name__}: {exc}"[:300]
            return []
        shapes, dropped = clean_shapes(raw)
        self.shape_drops += dropped
        return shapes

    def rec_item(self, method: str, row: dict[str, str], i: int) -> dict[str, Any] | None:
        """The ``rec`` item of records row ``row`` of ``method``, an explanation of step ``i``."""
        meta = self.meta
        assert meta is not None
        info = meta["methods"].get(method, {})
        kind = str(info.get("kind"))
        surrogate = bool((info.get("tags") or {}).get("surrogate", False))
        feats, acts = list(meta["feature_names"]), list(meta["action_names"])
        ok = row.get("ok") == "1"
        lat = cell(row.get("latency_s", ""))
        stale = cell(row.get("staleness_s", "")) if "staleness_s" in row else None
        live = meta.get("live") if isinstance(meta.get("live"), dict) else None
        period = _num((live or {}).get("period_s")) or float(meta["control_period_s"])
        ready = i  # offline runs explain each step before the next one: the record belongs to its own step
        if stale is not None and period > 0:  # live: the first step at which it was finished
            ready = i + int(math.floor(max(stale, 0.0) / period))
        item: dict[str, Any] = {
            "type": "rec", "m": method, "kind": kind, "i": i, "e": to_int(row.get("episode")),
            "s": to_int(row.get("step")), "ok": ok, "err": row.get("error", "")[:500], "lat": lat, "stale": stale,
            "skip": to_int(row.get("skipped_before")) if row.get("skipped_before") else None, "ready": ready,
        }
        trusted_cell = row.get("trusted", "")
        trusted = None if not surrogate or trusted_cell == "" else trusted_cell == "1"
        item["trusted"] = trusted
        item["reason"] = row.get("trust_reason", "")[:500]
        item["label"] = self._label(method, row, acts) if trusted is False else ""
        if not ok:
            return item
        x = np.array([cell(row.get(f"state.{f}", "")) for f in feats], dtype=np.float64)
        a = np.array([cell(row.get(f"action.{o}", "")) for o in acts], dtype=np.float64)
        extras = _extras(row.get("extras", ""))
        if kind == "attribution":
            attr = np.array([[cell(row.get(f"attr.{o}.{f}", "")) for f in feats] for o in acts], dtype=np.float64)
            attr = np.where(np.isfinite(attr), attr, 0.0)
            item.update(self._shares(attr, feats))
            item["attr"] = [_vec(r) for r in attr]
            item["base"] = [cell(row.get(f"base.{o}", "")) for o in acts]
            item["pred"] = [cell(row.get(f"pred.{o}", "")) for o in acts]
            rules = _rules(extras, feats, list(meta.get("feature_units") or [""] * len(feats)), acts, x)
            if rules is not None:
                item["rules"] = rules
        else:
            item.update(self._counterfactual(row, extras, x, a, feats, acts, meta))
        return item

    def _shares(self, attr: np.ndarray, feats: list[str]) -> dict[str, Any]:
        groups = self._groups_cache or {f: [f] for f in feats}
        return {"groups": _vec(compress_attributions(attr, feats, groups)),
                "features": _vec(compress_attributions(attr, feats, {f: [f] for f in feats}))}

    def _label(self, method: str, row: dict[str, str], acts: list[str]) -> str:
        pct = [cell(row.get(f"gap_pct.{o}", "")) for o in acts]
        if any(p is not None for p in pct):
            j = max(range(len(acts)), key=lambda k: -1.0 if pct[k] is None else pct[k])
            return untrusted_label(method, acts[j], float(pct[j]))
        reason = row.get("trust_reason", "")
        return f"UNTRUSTED: {method}: {reason}" if reason else f"UNTRUSTED: {method}"

    def _counterfactual(self, row: dict[str, str], extras: dict[str, Any], x: np.ndarray, a: np.ndarray,
                        feats: list[str], acts: list[str], meta: dict[str, Any]) -> dict[str, Any]:
        found = (cell(row.get("found", "")) or 0) > 0
        out: dict[str, Any] = {"found": found, "valid": (cell(row.get("valid", "")) or 0) > 0,
                               "feasible": (cell(row.get("feasible", "")) or 0) > 0}
        if not found:
            msg = extras.get("message")
            out["sentence"] = f"No counterfactual for this step: {msg}" if isinstance(msg, str) and msg \
                else "No counterfactual found for this step."
            return out
        cf_x = np.array([cell(row.get(f"cf_state.{f}", "")) for f in feats], dtype=np.float64)
        cf_a = np.array([cell(row.get(f"cf_action.{o}", "")) for o in acts], dtype=np.float64)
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

    def fallback_item(self, surrogate: str, row: dict[str, str], i: int) -> dict[str, Any] | None:
        """The ``fallback`` item of a fallback row for ``surrogate`` at step ``i`` (``None`` for a failed one)."""
        meta = self.meta
        assert meta is not None
        if row.get("ok") != "1":
            return None
        feats, acts = list(meta["feature_names"]), list(meta["action_names"])
        attr = np.array([[cell(row.get(f"attr.{o}.{f}", "")) for f in feats] for o in acts], dtype=np.float64)
        attr = np.where(np.isfinite(attr), attr, 0.0)
        item = {"type": "fallback", "m": surrogate, "fb": row.get("method", ""), "i": i,
                "e": to_int(row.get("episode")), "s": to_int(row.get("step")), "lat": cell(row.get("latency_s", ""))}
        item.update(self._shares(attr, feats))
        return item


def to_int(v: Any) -> int | None:
    """``v`` (a CSV cell) as an integer, ``None`` when it is not one."""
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
                          "unit": u or "", "node": to_int(p.get("node"))})
        fns = []
        if has_fn:
            outs = range(len(acts)) if len(chains) == 1 else [j] if j < len(acts) else []
            fns = [leaf_function_text(acts[o], coef[o], float(icpt[o]), feats, state) for o in outs]
        out_chains.append({"output": acts[j] if len(chains) > 1 and j < len(acts) else None,
                           "leaf": leaves[j] if j < len(leaves) and isinstance(leaves[j], (int, str)) else None,
                           "path": steps, "functions": fns})
    return {"chains": out_chains}


