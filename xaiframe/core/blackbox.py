"""BlackBox: the policy being explained, as a validated, batched float64 function.

Every explainer talks to the agent through this one type. It takes states of
shape ``(n, n_features)`` (a single state ``(n_features,)`` is promoted) and
returns actions ``(n, n_outputs)`` in physical units. Input is checked before
the model sees it, so a wrong width, NaN, inf, complex or non-numeric input
fails with a message that names the feature and the row instead of silently
producing garbage; the model's output is checked the same way (shape, and
finite values, naming the output and the row).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

__all__ = ["BlackBox", "validate_states"]


#: dtype kinds accepted as states or model outputs: float, signed/unsigned int, bool (and objects that convert)
_NUMERIC_KINDS = "fiub"
_F64 = np.dtype(np.float64)


def _as_float_array(X: Any, what: str) -> np.ndarray:
    """``X`` as a float64 array; complex, string, datetime and other non-numeric input raise ``ValueError``.

    NumPy would otherwise drop a complex number's imaginary part with only a
    warning, or parse an array of strings.
    """
    if type(X) is np.ndarray and X.dtype == _F64:  # the hot path: already float64
        return X
    if np.ma.isMaskedArray(X):  # its masked entries hold whatever memory held: fill or drop them first
        raise ValueError(f"{what} must be a plain array, got a masked array; use X.filled(value) or drop the "
                         "masked rows")
    arr = X if isinstance(X, np.ndarray) else None
    if arr is None:
        try:
            arr = np.asarray(X)
        except (TypeError, ValueError, OverflowError) as exc:  # ragged nested lists, ints beyond int64
            raise ValueError(f"{what} must be numeric, got {type(X).__name__}: {exc}") from None
    kind = arr.dtype.kind
    if kind == "c":
        raise ValueError(f"{what} must be real numbers, got complex values ({arr.dtype}); "
                         "take .real explicitly if the imaginary part is meant to be dropped")
    if kind not in _NUMERIC_KINDS and kind != "O":
        raise ValueError(f"{what} must be numeric, got {type(X).__name__} of dtype {arr.dtype}")
    try:
        out = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:  # e.g. 10**400 does not fit a float
        raise ValueError(f"{what} must be numeric, got {type(X).__name__}: {exc}") from None
    return out


_isfinite = math.isfinite


def _all_finite(arr: np.ndarray) -> bool:
    # a few values (one state, one action): plain Python is 3x faster than np.isfinite(arr).all()
    if arr.size <= 64:
        return all(map(_isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


def validate_states(X: Any, feature_names: Sequence[str], what: str = "states") -> np.ndarray:
    """Return ``X`` as a C-contiguous float64 ``(n, n_features)`` array or raise ``ValueError``."""
    n_features = len(feature_names)
    arr = _as_float_array(X, what)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise ValueError(f"{what} must have shape (n, {n_features}), got {arr.shape}")
    if arr.shape[1] != n_features:
        raise ValueError(
            f"{what} must have {n_features} features ({', '.join(feature_names)}), got width {arr.shape[1]}"
        )
    if not _all_finite(arr):
        row, col = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"{what} {'contain' if what.endswith('s') else 'contains'} a non-finite value ({arr[row, col]}) in feature "
            f"'{feature_names[col]}' at row {row}"
        )
    return np.ascontiguousarray(arr)


class BlackBox:
    """A batched function states -> actions with feature and output names.

    Build one with :meth:`from_callable`, :meth:`from_torch` or :meth:`from_sb3`.
    ``n_calls`` and ``n_evaluations`` count model calls and states evaluated,
    which explainers and benchmarks report.
    """

    def __init__(
        self,
        fn: Callable[[np.ndarray], np.ndarray],
        feature_names: Sequence[str],
        output_names: Sequence[str],
        name: str = "black box",
    ) -> None:
        if not callable(fn):
            raise TypeError(f"the black box's model must be callable, got {type(fn).__name__}")
        for names, what in ((feature_names, "feature_names"), (output_names, "output_names")):
            if isinstance(names, (str, bytes)) or not all(isinstance(n, str) and n for n in names):
                raise TypeError(f"{what} must be a sequence of non-empty strings (not one string), got {names!r}")
        self._fn = fn
        self.feature_names = tuple(feature_names)
        self.output_names = tuple(output_names)
        self.name = name
        self.n_calls = 0
        self.n_evaluations = 0
        if len(set(self.feature_names)) != len(self.feature_names):
            raise ValueError(f"feature names must be unique, got {self.feature_names}")
        if len(set(self.output_names)) != len(self.output_names):
            raise ValueError(f"output names must be unique, got {self.output_names}")

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    @property
    def n_outputs(self) -> int:
        return len(self.output_names)

    def __call__(self, X: Any) -> np.ndarray:
        return self.evaluate_valid(validate_states(X, self.feature_names))

    predict = __call__

    def evaluate_valid(self, arr: np.ndarray) -> np.ndarray:
        """The black box on states that :func:`validate_states` already returned for these feature names.

        For explainers that validated a state once and evaluate it again (a per-step call where the input
        check is a tenth of a small agent's time); the output is checked as in ``__call__``. Anything else
        (lists, other dtypes, unchecked values) must go through ``__call__``.
        """
        out = _as_float_array(self._fn(arr), f"{self.name} output")
        if out.ndim == 1 and self.n_outputs == 1 and out.shape[0] == arr.shape[0]:
            out = out[:, None]
        if out.shape != (arr.shape[0], self.n_outputs):
            raise ValueError(
                f"{self.name} returned shape {out.shape}, expected {(arr.shape[0], self.n_outputs)}"
            )
        if not _all_finite(out):
            row, col = np.argwhere(~np.isfinite(out))[0]
            raise ValueError(
                f"{self.name} returned a non-finite value ({out[row, col]}) for output "
                f"'{self.output_names[col]}' at row {row}"
            )
        self.n_calls += 1
        self.n_evaluations += arr.shape[0]
        return out

    def __repr__(self) -> str:
        return f"BlackBox({self.name!r}, features={list(self.feature_names)}, outputs={list(self.output_names)})"

    # ------------------------------------------------------------------ adapters
    @classmethod
    def from_callable(
        cls,
        fn: Callable[[np.ndarray], np.ndarray],
        feature_names: Sequence[str],
        output_names: Sequence[str],
        name: str = "callable",
    ) -> "BlackBox":
        """Wrap a plain Python function of a ``(n, n_features)`` float64 array."""
        return cls(fn, feature_names, output_names, name=name)

    @classmethod
    def from_torch(
        cls,
        module: Any,
        feature_names: Sequence[str],
        output_names: Sequence[str],
        output_transform: Callable[[np.ndarray], np.ndarray] | None = None,
        name: str = "torch module",
    ) -> "BlackBox":
        """Wrap a ``torch.nn.Module`` (evaluated in float32 under ``no_grad``).

        ``output_transform`` post-processes the network output in NumPy, e.g.
        clipping to [-1, 1] and scaling to physical units.
        """
        import torch

        module.eval()
        try:
            dtype = next(module.parameters()).dtype
        except StopIteration:
            dtype = torch.float32

        np_dtype = torch.empty(0, dtype=dtype).numpy().dtype

        def fn(X: np.ndarray) -> np.ndarray:
            # a cast copy: the runner hands out read-only states, which torch would warn about sharing
            Xc = X.astype(np_dtype) if X.dtype != np_dtype or not X.flags.writeable else X
            with torch.no_grad():
                out = module(torch.from_numpy(Xc)).double().numpy()
            return output_transform(out) if output_transform is not None else out

        return cls(fn, feature_names, output_names, name=name)

    @classmethod
    def from_sb3(
        cls,
        model: Any,
        feature_names: Sequence[str] | None = None,
        output_names: Sequence[str] | None = None,
        scale: Callable[[np.ndarray], np.ndarray] | None = None,
        name: str = "stable-baselines3 policy",
    ) -> "BlackBox":
        """Wrap a stable-baselines3 model: its deterministic action, clipped to the action space.

        ``scale`` maps the clipped action to physical units (for xaiframe
        environments, ``env.scale_action``); default names are ``s0..`` / ``a0..``.
        """
        space = model.action_space
        low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
        n_out = int(np.prod(space.shape))
        n_in = int(np.prod(model.observation_space.shape))
        feature_names = tuple(feature_names or (f"s{i}" for i in range(n_in)))
        output_names = tuple(output_names or (f"a{i}" for i in range(n_out)))

        def fn(X: np.ndarray) -> np.ndarray:
            action, _ = model.predict(X.astype(np.float32), deterministic=True)
            action = np.clip(np.asarray(action, dtype=np.float64).reshape(len(X), n_out), low, high)
            return scale(action) if scale is not None else action

        return cls(fn, feature_names, output_names, name=name)
