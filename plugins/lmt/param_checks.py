"""Checks of :class:`~xaiframe_lmt.explainer.LMTExplainer`'s structured parameters (feature groups, output
weights, extra states): each bad value gets a ``ValueError`` naming it, before any work."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from xaiframe.core.explainer import check_number_param, short_repr
from xaiframe.core.limits import MAX_SAMPLES

from .ofs import check_feature_items

__all__ = ["MIN_OUTPUT_WEIGHT", "MAX_OUTPUT_WEIGHT", "check_feature_groups", "check_output_weights",
           "check_extra_states"]

#: range of one output weight: the weights rescale the normalised outputs, so beyond this the split loss over- or
#: underflows long before the weight means anything
MIN_OUTPUT_WEIGHT, MAX_OUTPUT_WEIGHT = 1e-6, 1e6


def check_feature_groups(groups: Any) -> None:
    """``{"Group": ["feature", ...], ...}``: a non-empty mapping of names to non-empty feature lists."""
    if not isinstance(groups, Mapping) or not groups:
        raise ValueError(f"feature_groups must be None or a non-empty mapping group name -> features, "
                         f"got {short_repr(groups)}")
    for name, members in groups.items():
        if not (isinstance(name, str) and name.strip()):
            raise ValueError(f"feature_groups: group names must be non-empty strings, got {short_repr(name)}")
        check_feature_items(members, f"feature_groups group {name!r}", allow_empty=False)


def check_output_weights(w: Any) -> None:
    """None, ``{"output": weight}`` or one weight per output; each a number in the weight range."""
    if w is None:
        return
    if isinstance(w, Mapping):
        items = list(w.items())
        for k, _ in items:
            if not (isinstance(k, str) and k):
                raise ValueError(f"output_weights: keys must be output names, got {short_repr(k)}")
    elif isinstance(w, (list, tuple, np.ndarray)) and not (isinstance(w, np.ndarray) and w.ndim != 1):
        if len(w) == 0:
            raise ValueError("output_weights must be None, a mapping output -> weight or one weight per output, "
                             "got an empty list")
        items = [(str(i), v) for i, v in enumerate(w)]
    else:
        raise ValueError(f"output_weights must be None, a mapping output -> weight or a list of one weight per "
                         f"output, got {short_repr(w)}")
    for k, v in items:
        check_number_param(v, f"output_weights[{k}]", MIN_OUTPUT_WEIGHT, MAX_OUTPUT_WEIGHT)


def check_extra_states(X: Any) -> None:
    """None or a non-empty 2-D array of finite numbers (its width is checked against the black box in fit)."""
    if X is None:
        return
    if isinstance(X, (str, bytes, Mapping)):
        raise ValueError(f"extra_states must be None or a 2-D array of states, got {short_repr(X)}")
    try:
        arr = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"extra_states must be None or a 2-D array of numbers, got {short_repr(X)}") from None
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"extra_states must be a non-empty 2-D array (n_states, n_features), got shape {arr.shape}")
    if arr.shape[0] > MAX_SAMPLES:
        raise ValueError(f"extra_states has {arr.shape[0]:,} states, more than {MAX_SAMPLES:,}")
    if not np.isfinite(arr).all():
        i = int(np.argmax(~np.isfinite(arr).all(axis=1)))
        raise ValueError(f"extra_states row {i} is not finite: {short_repr(arr[i].tolist())}")
