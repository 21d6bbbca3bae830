"""Which saved tree stands for which agent and parameters: the parameter comparison behind the shipped trees
(``trees/<env>.json``) of :class:`~xaiframe_lmt.explainer.LMTExplainer`, and the agent fingerprint
(:mod:`xaiframe.core.fingerprint`, re-exported here)."""
from __future__ import annotations

import json
from typing import Any

from xaiframe.core.fingerprint import agent_fingerprint, fingerprint_matches, fingerprint_mismatch
from xaiframe.plugins import get_environment

__all__ = ["agent_fingerprint", "fingerprint_matches", "fingerprint_mismatch", "json_roundtrip", "env_lmt_defaults",
           "same_value"]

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
