"""The Surrogate protocol: a global, interpretable model of the black box.

scikit-learn conventions: ``__init__`` only stores parameters, ``fit(X, Y)``
returns ``self``, learned attributes end in ``_``, randomness comes from
``random_state``. The linear model tree (``xaiframe_lmt``) is the built-in one.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Surrogate"]


@runtime_checkable
class Surrogate(Protocol):
    def fit(self, X: np.ndarray, Y: np.ndarray) -> "Surrogate": ...

    def predict(self, X: np.ndarray) -> np.ndarray: ...

    def get_params(self, deep: bool = True) -> dict[str, Any]: ...
