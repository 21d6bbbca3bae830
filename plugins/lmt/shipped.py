"""Which saved tree stands for which agent and parameters: the agent fingerprint and the parameter comparison
behind the shipped trees (``trees/<env>.json``) of :class:`~xaiframe_lmt.explainer.LMTExplainer`."""
from __future__ import annotations

import json
from typing import Any

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.plugins import get_environment

__all__ = ["agent_fingerprint", "fingerprint_matches", "json_roundtrip", "env_lmt_defaults", "same_value"]

_FINGERPRINT_SEED = 20240601
_FINGERPRINT_N = 64


def agent_fingerprint(black_box: BlackBox, domain: Any) -> dict[str, Any]:
    """Probe states (fixed seed) and the black box's actions there: identifies an agent without its files."""
    X = np.atleast_2d(domain.sample_states(_FINGERPRINT_N, np.random.default_rng(_FINGERPRINT_SEED)))
    return {"states": X.tolist(), "actions": black_box(X).tolist()}


def fingerprint_matches(fp: Any, black_box: BlackBox, atol: float = 1e-5) -> bool:
    try:
        X = np.asarray(fp["states"], dtype=np.float64)
        A = np.asarray(fp["actions"], dtype=np.float64)
        return bool(X.ndim == 2 and X.shape[1] == black_box.n_features and
                    np.allclose(black_box(X), A, atol=atol, rtol=0))
    except (KeyError, TypeError, ValueError):
        return False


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
