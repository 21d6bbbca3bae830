"""Ordered feature splitting (Paper C §3.2, Paper D §2.3): which features a split may use at each depth.

An OFS specification maps a depth to the features allowed in splits of nodes
at that depth. Accepted forms (features by name or by column index):

* a dict ``{first_depth: [features]}``: the group applies from
  ``first_depth`` until the next listed depth, the last group to all deeper
  depths; keys may be ints or digit strings (so it survives JSON);
  e.g. ``{0: ["x", "y"], 2: ["theta_dot"]}``;
* a list of groups ``[[...], [...], ...]``: group ``i`` at depth ``i``, the
  last group for all deeper depths;
* a string ``"0:x,y;2:theta_dot"`` (the CLI's ``--ofs``).

Depths before the first listed depth allow no split. Excluded features
(``exclude_features``) are removed from every group.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["OFSSpec", "parse_ofs", "resolve_features", "check_ofs_spec", "check_feature_items", "MAX_OFS_DEPTH"]

#: deepest depth an OFS spec may name (a tree of ``MAX_LEAVES`` leaves is never deeper)
MAX_OFS_DEPTH = 100_000

OFSSpec = Mapping[Any, Sequence[Any]] | Sequence[Sequence[Any]] | str


def resolve_features(items: Sequence[Any], feature_names: Sequence[str], what: str) -> list[int]:
    """Feature names or indices -> column indices; unknown ones raise ``ValueError`` naming them."""
    out = []
    names = list(feature_names)
    for it in items:
        if isinstance(it, (int, np.integer)) and not isinstance(it, bool):
            if not 0 <= int(it) < len(names):
                raise ValueError(f"{what}: feature index {it} is out of range for {len(names)} features")
            out.append(int(it))
        elif isinstance(it, str):
            if it not in names:
                raise ValueError(f"{what}: unknown feature {it!r}; features are {names}")
            out.append(names.index(it))
        else:
            raise ValueError(f"{what}: features must be names or indices, got {it!r}")
    return out


def check_feature_items(items: Any, what: str, allow_empty: bool = True) -> None:
    """``items`` is a list/tuple of feature names (non-empty str) or indices (int >= 0), without the feature names.

    Whether the names exist needs the black box and is checked when fitting.
    """
    if isinstance(items, (str, bytes)) or not isinstance(items, (list, tuple)):
        raise ValueError(f"{what} must be a list of feature names or indices, got {_short(items)}")
    if not items and not allow_empty:
        raise ValueError(f"{what} must list at least one feature")
    for it in items:
        if isinstance(it, (int, np.integer)) and not isinstance(it, (bool, np.bool_)):
            if not 0 <= it <= MAX_OFS_DEPTH:
                raise ValueError(f"{what}: feature index {_short(it)} is not a column index")
        elif not (isinstance(it, str) and it.strip()):
            raise ValueError(f"{what}: features must be names or indices, got {_short(it)}")


def _depth_key(k: Any) -> int | None:
    if isinstance(k, (int, np.integer)) and not isinstance(k, (bool, np.bool_)):
        d = int(k)
    elif isinstance(k, str) and k.strip().isascii() and k.strip().isdigit() and len(k.strip()) <= 12:
        d = int(k.strip())
    else:
        return None
    return d if 0 <= d <= MAX_OFS_DEPTH else None


def check_ofs_spec(spec: Any, what: str = "ofs") -> None:
    """Raise ``ValueError`` unless ``spec`` is ``None`` or a well-formed OFS spec (names are checked at fit)."""
    if spec is None:
        return
    if isinstance(spec, str):
        groups: dict[Any, Any] = _parse_string(spec)
    elif isinstance(spec, Mapping):
        groups = dict(spec)
    elif isinstance(spec, (list, tuple)):
        groups = dict(enumerate(spec))
    else:
        raise ValueError(f"{what} must be None, a dict depth -> features, a list of feature groups or a string "
                         f"'0:a,b;2:c', got {_short(spec)}")
    if not groups:
        raise ValueError(f"{what} is empty")
    for k, g in groups.items():
        if _depth_key(k) is None:
            raise ValueError(f"{what}: depth {_short(k)} is not an integer from 0 to {MAX_OFS_DEPTH:,}")
        check_feature_items(g, f"{what} group at depth {k}")


def _short(v: Any, limit: int = 60) -> str:
    text = repr(v)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _parse_string(text: str) -> dict[int, list[str]]:
    groups: dict[int, list[str]] = {}
    for part in text.split(";"):
        part = part.strip()
        if not part:
            continue
        depth, sep, feats = part.partition(":")
        if not sep:
            raise ValueError(f"ofs: expected DEPTH:feature,feature;... got {part!r}")
        d = _depth_key(depth.strip())
        if d is None:
            raise ValueError(f"ofs: depth {depth.strip()!r} is not an integer from 0 to {MAX_OFS_DEPTH:,} "
                             f"(in {_short(part)})")
        names = [f.strip() for f in feats.split(",") if f.strip()]
        if not names:
            raise ValueError(f"ofs: the group at depth {d} lists no features")
        if len(set(names)) != len(names):
            raise ValueError(f"ofs: the group at depth {d} names a feature twice ({', '.join(names)})")
        if d in groups:  # '0:x;0:y' would silently keep only the last group
            raise ValueError(f"ofs: depth {d} is given twice in {_short(text)}; give each depth one group "
                             "(e.g. '0:x,y;2:theta_dot')")
        groups[d] = names
    if not groups:
        raise ValueError(f"ofs: no groups in {text!r}")
    return groups


def parse_ofs(spec: OFSSpec | None, feature_names: Sequence[str],
              excluded: Sequence[int] = ()) -> list[tuple[int, np.ndarray]] | None:
    """Normalise an OFS spec to ``[(first_depth, feature indices), ...]`` sorted by depth (None: no OFS)."""
    if spec is None:
        return None
    if isinstance(spec, str):
        groups: dict[int, Sequence[Any]] = _parse_string(spec)
    elif isinstance(spec, Mapping):
        groups = {}
        for k, v in spec.items():
            try:
                d = int(k)
            except (TypeError, ValueError):
                raise ValueError(f"ofs: depth key {k!r} is not an integer") from None
            groups[d] = v
    elif isinstance(spec, Sequence):
        groups = {i: g for i, g in enumerate(spec)}
    else:
        raise ValueError(f"ofs must be a dict, a list of feature groups or a string, got {type(spec).__name__}")
    if not groups:
        raise ValueError("ofs is empty")
    out = []
    drop = set(int(e) for e in excluded)
    for d in sorted(groups):
        if d < 0:
            raise ValueError(f"ofs: depth {d} is negative")
        g = groups[d]
        if isinstance(g, str) or not isinstance(g, Sequence):
            raise ValueError(f"ofs: the group at depth {d} must be a list of features, got {g!r}")
        idx = [i for i in resolve_features(g, feature_names, f"ofs depth {d}") if i not in drop]
        out.append((d, np.array(sorted(set(idx)), dtype=np.int64)))
    return out


def features_at(ofs: list[tuple[int, np.ndarray]] | None, depth: int, default: np.ndarray) -> np.ndarray:
    """The features a split at ``depth`` may use."""
    if ofs is None:
        return default
    allowed = np.zeros(0, dtype=np.int64)
    for d, feats in ofs:
        if d <= depth:
            allowed = feats
        else:
            break
    return allowed
