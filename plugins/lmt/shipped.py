"""Which saved tree stands for which agent and parameters: the parameter comparison behind the shipped trees
(``trees/<env>.json``) of :class:`~xaiframe_lmt.explainer.LMTExplainer`, and the agent fingerprint
(:mod:`xaiframe.core.fingerprint`, re-exported here)."""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.fingerprint import agent_fingerprint, fingerprint_matches, fingerprint_mismatch
from xaiframe.plugins import get_environment

from .serialize import load_tree

__all__ = ["agent_fingerprint", "env_lmt_defaults", "find_shipped_tree", "fingerprint_matches", "fingerprint_mismatch",
           "json_roundtrip", "same_value"]


def json_roundtrip(v: Any) -> Any:
    """``v`` as it reads back from JSON (tuples become lists, ...); ``repr(v)`` when JSON cannot hold it."""
    try:
        return json.loads(json.dumps(v))
    except (TypeError, ValueError):
        return repr(v)


def env_lmt_defaults(env_name: str | None, explainer_cls: Any) -> dict[str, Any]:
    """The environment's own parameters for ``explainer_cls`` (an LMT explainer or a subclass), as ``compare
    --env`` passes them (:meth:`EnvSpec.defaults_for`); none for an unknown environment."""
    if not env_name:
        return {}
    try:
        spec = get_environment(env_name)
    except Exception:  # noqa: BLE001 - an unregistered name (e.g. a test's) has no defaults
        return {}
    return spec.defaults_for(explainer_cls.name, explainer_cls)


def same_value(a: Any, b: Any) -> bool:
    try:
        return bool(a is b or a == b)
    except Exception:  # noqa: BLE001
        return False


def find_shipped_tree(directory: Path, env_name: str | None, params: Mapping[str, Any], match_keys: Sequence[str],
                      black_box: BlackBox, name: str = "lmt") -> tuple[Any, dict[str, Any], Path, str | None]:
    """``(tree, metadata, path, None)`` for the first of ``directory/<env>.<name>.json`` (a tree shipped for the
    explainer ``name``) and ``directory/<env>.json`` (the environment's) that was built with ``params`` (the
    ``match_keys`` among them) for this black box (its fingerprint, its feature and output names);
    ``(None, {}, path, why)`` when there are trees but none fits (``why`` names each one's problem);
    ``(None, {}, path, None)`` when there is none."""
    base = Path(directory) / f"{env_name}.json"
    if not env_name:
        return None, {}, base, None
    found = [p for p in (Path(directory) / f"{env_name}.{name}.json", base) if p.is_file()]
    reasons = []
    for path in found:
        tree, meta = load_tree(path, with_metadata=True)
        why = _mismatch(tree, meta, params, match_keys, black_box)
        if why is None:
            return tree, meta, path, None
        reasons.append(why if len(found) == 1 else f"{path.name}: {why}")
    return None, {}, (found[0] if found else base), ("; ".join(reasons) if reasons else None)


def _mismatch(tree: Any, meta: Mapping[str, Any], params: Mapping[str, Any], match_keys: Sequence[str],
              black_box: BlackBox) -> str | None:
    """Why a saved tree is not the one ``params`` would build for this black box, or ``None``."""
    built = meta.get("explainer_params", {})
    differ = [k for k in match_keys if not same_value(built.get(k), json_roundtrip(params[k]))]
    if differ:
        return f"it was built with other parameters ({', '.join(differ)})"
    why = fingerprint_mismatch(meta.get("agent_fingerprint"), black_box)
    if why is None and (tuple(tree.feature_names_) != black_box.feature_names
                        or tuple(tree.output_names_) != black_box.output_names):
        why = (f"it maps {list(tree.feature_names_)} -> {list(tree.output_names_)}, the agent "
               f"{list(black_box.feature_names)} -> {list(black_box.output_names)}")
    return why
