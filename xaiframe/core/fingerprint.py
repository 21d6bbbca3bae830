"""An agent's fingerprint: its actions on fixed probe states, which identify it without its files.

Saved artifacts that only fit one agent (a shipped tree, amortized SHAP weights) store the fingerprint of the
agent they were built for; loading one checks it against the black box at hand. The check allows
:data:`FINGERPRINT_RTOL` of each output's scale: a float32 network's actions move in their last bits with the
BLAS thread count and the batch (docking: up to 8.4e-5 kN on actions of up to 100 kN, 1e-6 relative, between
torch on one thread and on two), while another agent differs in the first digits.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .blackbox import BlackBox

__all__ = ["FINGERPRINT_RTOL", "agent_fingerprint", "fingerprint_matches", "fingerprint_mismatch"]

_FINGERPRINT_SEED = 20240601
_FINGERPRINT_N = 64

#: largest accepted difference, relative to an output's largest recorded magnitude
FINGERPRINT_RTOL = 1e-4


def agent_fingerprint(black_box: BlackBox, domain: Any) -> dict[str, Any]:
    """Probe states (fixed seed, sampled from ``domain``) and the black box's actions there."""
    X = np.atleast_2d(domain.sample_states(_FINGERPRINT_N, np.random.default_rng(_FINGERPRINT_SEED)))
    return {"states": X.tolist(), "actions": black_box(X).tolist()}


def fingerprint_mismatch(fp: Any, black_box: BlackBox) -> str | None:
    """Why ``fp`` is not this black box's fingerprint (in words, with the largest difference), or ``None``."""
    try:
        X = np.asarray(fp["states"], dtype=np.float64)
        A = np.asarray(fp["actions"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        return "it has no readable fingerprint (probe states and actions)"
    if X.ndim != 2 or X.shape[1] != black_box.n_features or A.shape != (len(X), black_box.n_outputs):
        return (f"its fingerprint has states {X.shape} and actions {A.shape}, this agent takes "
                f"{black_box.n_features} features and gives {black_box.n_outputs} outputs")
    try:
        diff = np.abs(black_box(X) - A)
    except ValueError as exc:
        return f"this agent cannot act on its probe states ({exc})"
    scale = np.maximum(np.abs(A).max(axis=0, initial=0.0), 1e-12)
    rel = diff / scale
    if np.all(rel <= FINGERPRINT_RTOL):
        return None
    i, o = np.unravel_index(int(np.argmax(rel)), rel.shape)
    return (f"it was built for another agent: on its probe state {i} this agent's {black_box.output_names[o]!r} "
            f"differs by {diff[i, o]:.4g} ({100 * rel[i, o]:.3g} % of the output's scale {scale[o]:.4g}; "
            f"up to {100 * FINGERPRINT_RTOL:g} % is accepted)")


def fingerprint_matches(fp: Any, black_box: BlackBox) -> bool:
    """``fp`` is this black box's fingerprint (see :func:`fingerprint_mismatch`)."""
    return fingerprint_mismatch(fp, black_box) is None
