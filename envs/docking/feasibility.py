"""Feasibility of docking counterfactuals: the obstacle features must agree with the pose.

``d_obs`` and ``psi~_obs`` are not free features: they follow from the pose
``(x~, y~, psi~)`` and the harbour. A counterfactual that moves the vessel
into the quay while keeping ``d_obs`` at 260 m describes a state the vessel
can never be in (Paper E §4). :data:`OBSTACLE_CONSISTENCY` recomputes the
clearance from the counterfactual's pose and flags the state infeasible when
the two differ by more than a tolerance. It is a *check* constraint for the
counterfactual explainer (``check_constraints``): it sets the ``feasible``
flag on every explanation without steering the search.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .harbour import Harbour, default_harbour

__all__ = ["ObstacleConsistency", "OBSTACLE_CONSISTENCY", "pose_from_observation"]


def pose_from_observation(obs: np.ndarray, berth: Sequence[float]) -> tuple[float, float, float]:
    """World pose ``(x, y, psi)`` of the vessel whose observation starts with ``x~, y~, psi~``."""
    xt, yt, head = float(obs[0]), float(obs[1]), float(obs[2])
    psi = berth[2] + head
    c, s = math.cos(psi), math.sin(psi)
    dx, dy = c * xt - s * yt, s * xt + c * yt  # berth minus vessel, world frame
    return berth[0] - dx, berth[1] - dy, psi


@dataclass(frozen=True)
class _Bound:
    name: str
    residual: Callable[[np.ndarray], np.ndarray]
    project: Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ObstacleConsistency:
    """``|d_obs - clearance(pose)| <= tolerance_m`` (and no contact hidden by the features)."""

    tolerance_m: float = 1.0
    harbour: Harbour | None = None

    @property
    def name(self) -> str:
        return f"d_obs agrees with the pose within {self.tolerance_m:g} m"

    def bind(self, feature_names: Sequence[str]) -> _Bound:
        names = list(feature_names)
        missing = [f for f in ("x~", "y~", "psi~", "d_obs") if f not in names]
        if missing:
            raise ValueError(f"obstacle consistency needs features {missing}, the black box has {names}")
        ix = [names.index(f) for f in ("x~", "y~", "psi~")]
        i_d = names.index("d_obs")
        harbour = self.harbour or default_harbour()
        berth = tuple(float(v) for v in harbour.berth)
        tol = float(self.tolerance_m)

        def residual(X: np.ndarray) -> np.ndarray:
            X = np.atleast_2d(np.asarray(X, dtype=np.float64))
            out = np.empty(len(X))
            for k, row in enumerate(X):
                d_geo = harbour.clearance(*pose_from_observation(row[ix], berth))[0]
                out[k] = max(0.0, abs(row[i_d] - d_geo) - tol)
            return out

        def project(X: np.ndarray) -> np.ndarray:
            X = np.array(X, dtype=np.float64)
            for row in X:  # put d_obs where the pose says it is
                row[i_d] = harbour.clearance(*pose_from_observation(row[ix], berth))[0]
            return X

        return _Bound(self.name, residual, project)


#: the default check for docking counterfactuals
OBSTACLE_CONSISTENCY = ObstacleConsistency()
