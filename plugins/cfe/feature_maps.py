"""Engineered features (Paper E §4.1): build the tree and search in independent features, query the black box in its own.

The pendulum's ``(x, y)`` are ``(cos θ, sin θ)``: dependent, so a sparse
change of one of them leaves the circle. With the tree built on
``(θ, θ̇)`` every point of a leaf's box maps back to a physical state, and
the paper found every counterfactual feasible. A feature map provides the
forward map (black-box states to engineered features), its inverse, the
engineered features' names, units and bounds. The explainer accepts the
objects or the registered names in :data:`FEATURE_MAPS`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ["FeatureMap", "BoundFeatureMap", "PendulumAngleMap", "FEATURE_MAPS", "resolve_feature_map"]


@runtime_checkable
class FeatureMap(Protocol):
    """Binds to a black box's feature names and returns a :class:`BoundFeatureMap`."""

    def bind(self, feature_names: Sequence[str], state_low: np.ndarray, state_high: np.ndarray,
             feature_units: Sequence[str] | None = None) -> "BoundFeatureMap": ...


@dataclass(frozen=True)
class BoundFeatureMap:
    """A feature map resolved to a feature order: ``forward``/``inverse`` on row arrays, names, units, bounds."""

    label: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    forward: object  # Callable[[np.ndarray], np.ndarray]: (n, n_features) -> (n, n_engineered)
    inverse: object  # Callable[[np.ndarray], np.ndarray]: (n, n_engineered) -> (n, n_features)


@dataclass(frozen=True)
class PendulumAngleMap:
    """``(x, y, rest...) -> (theta, rest...)`` with ``theta = atan2(y, x)`` in ``[-pi, pi]``; inverse via cos/sin.

    ``x``/``y`` name the tip coordinates, ``angle`` the engineered feature
    (it replaces ``x``; ``y`` is dropped); the other features pass through.
    ``radius`` is the pendulum length the inverse puts the tip at.
    """

    x: str = "x"
    y: str = "y"
    angle: str = "theta"
    radius: float = 1.0

    def bind(self, feature_names: Sequence[str], state_low: np.ndarray, state_high: np.ndarray,
             feature_units: Sequence[str] | None = None) -> BoundFeatureMap:
        names = list(feature_names)
        for f in (self.x, self.y):
            if f not in names:
                raise ValueError(f"feature map {self!r} needs feature {f!r}; the black box has {names}")
        if self.x == self.y:
            raise ValueError("feature map needs two different tip coordinates")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"feature map radius must be positive, got {self.radius!r}")
        ix, iy = names.index(self.x), names.index(self.y)
        rest = [i for i in range(len(names)) if i not in (ix, iy)]
        units = list(feature_units) if feature_units else [""] * len(names)
        out_names = (self.angle, *[names[i] for i in rest])
        if len(set(out_names)) != len(out_names):
            raise ValueError(f"engineered feature name {self.angle!r} clashes with an existing feature")
        low = np.r_[-np.pi, np.asarray(state_low, dtype=np.float64)[rest]]
        high = np.r_[np.pi, np.asarray(state_high, dtype=np.float64)[rest]]
        n_in, r = len(names), float(self.radius)

        def forward(X: np.ndarray) -> np.ndarray:
            X = np.asarray(X, dtype=np.float64)
            return np.column_stack([np.arctan2(X[:, iy], X[:, ix]), X[:, rest]])

        def inverse(Z: np.ndarray) -> np.ndarray:
            Z = np.asarray(Z, dtype=np.float64)
            X = np.empty((len(Z), n_in))
            X[:, ix] = r * np.cos(Z[:, 0])
            X[:, iy] = r * np.sin(Z[:, 0])
            X[:, rest] = Z[:, 1:]
            return X

        return BoundFeatureMap(f"pendulum angle map ({self.x}, {self.y}) -> {self.angle}", out_names,
                               ("rad", *[units[i] for i in rest]), low, high, forward, inverse)


#: feature maps known by name
FEATURE_MAPS: dict[str, object] = {"pendulum_angle": PendulumAngleMap()}


def resolve_feature_map(spec, feature_names: Sequence[str], state_low: np.ndarray, state_high: np.ndarray,
                        feature_units: Sequence[str] | None = None) -> BoundFeatureMap | None:
    """Bind ``None`` / a registered name / a feature-map object to the black box's features."""
    if spec is None:
        return None
    if isinstance(spec, str):
        if spec not in FEATURE_MAPS:
            raise ValueError(f"unknown feature_map {spec!r}; known: {sorted(FEATURE_MAPS)}")
        spec = FEATURE_MAPS[spec]
    if not hasattr(spec, "bind"):
        raise ValueError(f"feature_map must be a name or an object with bind(...), got {spec!r}")
    bound = spec.bind(feature_names, state_low, state_high, feature_units=feature_units)
    if not (len(bound.names) == len(bound.low) == len(bound.high)) or np.any(np.asarray(bound.high) < bound.low):
        raise ValueError(f"feature map {bound.label!r} gave inconsistent names/bounds")
    return bound
