"""Known relations between state features (Paper E §4.2): checked on every counterfactual, optionally enforced.

A counterfactual that changes only ``x`` of the pendulum tip moves the tip off
its circle: a state the system can never be in. A constraint knows how far a
state is from satisfying it (``residual``) and how to move a state onto it
(``project``). Constraints are written against feature *names* and bound to a
black box's feature order with :meth:`bind`; the explainer accepts the
objects or the registered names in :data:`CONSTRAINTS` (so a JSON config or
``--set cfe.constraints='["pendulum_circle"]'`` can name them).

Enforcement (:func:`enforce`) alternates between the constraints'
projections and the leaf's box (cyclic projections; with a feature map, the
box lives in the engineered space and the constraints in the black box's),
and keeps a candidate only if it ends on every constraint within ``tol`` and
inside the box.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

__all__ = ["CircleConstraint", "FunctionConstraint", "BoundConstraint", "CONSTRAINTS", "PENDULUM_CIRCLE",
           "resolve_constraints", "enforce", "check_consistent", "max_residual"]


@dataclass(frozen=True)
class BoundConstraint:
    """A constraint resolved to column indices: ``residual(X) -> (n,)`` (0 = satisfied), ``project(X) -> X``."""

    name: str
    residual: Callable[[np.ndarray], np.ndarray]
    project: Callable[[np.ndarray], np.ndarray]


def _index(feature_names: Sequence[str], name: str, what: str) -> int:
    names = list(feature_names)
    if name not in names:
        raise ValueError(f"constraint {what} refers to feature {name!r}, which the black box does not have ({names})")
    return names.index(name)


@dataclass(frozen=True)
class CircleConstraint:
    """``a**2 + b**2 == radius**2``: two features are the coordinates of a point on a circle (pendulum tip)."""

    a: str = "x"
    b: str = "y"
    radius: float = 1.0

    @property
    def name(self) -> str:
        return f"{self.a}^2 + {self.b}^2 = {self.radius:g}^2"

    def bind(self, feature_names: Sequence[str]) -> BoundConstraint:
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"circle constraint radius must be positive, got {self.radius!r}")
        i, j = _index(feature_names, self.a, self.name), _index(feature_names, self.b, self.name)
        if i == j:
            raise ValueError(f"circle constraint needs two different features, got {self.a!r} twice")
        r2 = float(self.radius) ** 2

        def residual(X: np.ndarray) -> np.ndarray:
            return np.abs(X[:, i] ** 2 + X[:, j] ** 2 - r2)

        def project(X: np.ndarray) -> np.ndarray:
            X = np.array(X, dtype=np.float64)
            norm = np.hypot(X[:, i], X[:, j])
            at_origin = norm < 1e-300
            scale = self.radius / np.where(at_origin, 1.0, norm)
            X[:, i] = np.where(at_origin, self.radius, X[:, i] * scale)
            X[:, j] = np.where(at_origin, 0.0, X[:, j] * scale)
            return X

        return BoundConstraint(self.name, residual, project)


@dataclass(frozen=True)
class FunctionConstraint:
    """A general relation ``fn(X) == 0`` (``kind='eq'``) or ``fn(X) <= 0`` (``kind='le'``).

    ``fn`` maps states ``(n, n_features)`` in the black box's feature order to
    ``(n,)``. Projection is by Newton steps along a central-difference
    gradient (``x -= g(x) grad / |grad|^2``), which is what lets the search
    enforce it without knowing its form.
    """

    fn: Callable[[np.ndarray], np.ndarray]
    kind: str = "eq"
    label: str = "custom constraint"
    max_newton_steps: int = 30

    @property
    def name(self) -> str:
        return self.label

    def bind(self, feature_names: Sequence[str]) -> BoundConstraint:
        if self.kind not in ("eq", "le"):
            raise ValueError(f"constraint {self.label!r}: kind must be 'eq' or 'le', got {self.kind!r}")
        if not callable(self.fn):
            raise ValueError(f"constraint {self.label!r}: fn must be callable, got {type(self.fn).__name__}")
        m = len(feature_names)
        eq = self.kind == "eq"

        def value(X: np.ndarray) -> np.ndarray:
            v = np.asarray(self.fn(X), dtype=np.float64).reshape(-1)
            if v.shape != (len(X),):
                raise ValueError(f"constraint {self.label!r} returned shape {v.shape} for {len(X)} states")
            return v

        def residual(X: np.ndarray) -> np.ndarray:
            v = value(X)
            return np.abs(v) if eq else np.maximum(v, 0.0)

        def project(X: np.ndarray) -> np.ndarray:
            X = np.array(X, dtype=np.float64)
            for _ in range(self.max_newton_steps):
                v = value(X)
                act = np.abs(v) > 1e-13 if eq else v > 0
                if not act.any():
                    break
                Xa = X[act]
                h = 1e-6 * np.maximum(1.0, np.abs(Xa))
                grad = np.empty_like(Xa)
                for k in range(m):
                    up, dn = Xa.copy(), Xa.copy()
                    up[:, k] += h[:, k]
                    dn[:, k] -= h[:, k]
                    grad[:, k] = (value(up) - value(dn)) / (2 * h[:, k])
                g2 = np.einsum("ij,ij->i", grad, grad)
                step = np.where(g2 > 0, v[act] / np.where(g2 > 0, g2, 1.0), 0.0)
                X[act] = Xa - step[:, None] * grad
            return X

        return BoundConstraint(self.label, residual, project)


#: the pendulum tip lies on the unit circle (Paper E eq. 5, L = 1 m)
PENDULUM_CIRCLE = CircleConstraint("x", "y", 1.0)

#: constraints known by name
CONSTRAINTS: dict[str, object] = {"pendulum_circle": PENDULUM_CIRCLE}


def resolve_constraints(spec, feature_names: Sequence[str], what: str = "constraints") -> list[BoundConstraint]:
    """Bind ``None`` / a name / a constraint object / a list of those to ``feature_names``."""
    if spec is None:
        return []
    items = [spec] if isinstance(spec, str) or hasattr(spec, "bind") else list(spec)
    out = []
    for item in items:
        if isinstance(item, str):
            if item not in CONSTRAINTS:
                raise ValueError(f"unknown constraint {item!r} in {what}; known: {sorted(CONSTRAINTS)}")
            item = CONSTRAINTS[item]
        if not hasattr(item, "bind"):
            raise ValueError(f"{what} must be constraint names or objects with bind(feature_names), got {item!r}")
        out.append(item.bind(feature_names))
    return out


def _project_all(X: np.ndarray, constraints: Sequence[BoundConstraint], rounds: int = 3) -> np.ndarray:
    for _ in range(rounds if len(constraints) > 1 else 1):
        for c in constraints:
            X = c.project(X)
    return X


def max_residual(X: np.ndarray, constraints: Sequence[BoundConstraint]) -> np.ndarray:
    """Largest residual over the constraints per row (zeros without constraints)."""
    if not constraints:
        return np.zeros(len(X))
    return np.max(np.stack([c.residual(X) for c in constraints]), axis=0)


def enforce(Z: np.ndarray, lo: np.ndarray, hi: np.ndarray, constraints: Sequence[BoundConstraint],
            to_state: Callable[[np.ndarray], np.ndarray], to_tree: Callable[[np.ndarray], np.ndarray],
            tol: float, box_tol: np.ndarray, max_iter: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Move tree-space candidates ``Z`` onto the constraints while keeping them in their boxes ``[lo, hi]``.

    Cyclic projections: constraints (in the black box's space), then the box
    (in the tree's). Candidates that already satisfy everything are kept
    unchanged (a sparse change stays sparse); a candidate whose projections
    stop moving without satisfying both (its box misses the constraint set)
    is dropped early, and so is one still off after ``max_iter`` rounds
    (alternating projections converge slowly where the box only grazes the
    constraint set; the leaf's other candidates remain). Returns
    ``(Z_new, ok)``; rows with ``ok`` satisfy every constraint within ``tol``
    (in ``to_state(Z_new)``) and lie in their box within ``box_tol``.
    """
    Z = np.clip(np.array(Z, dtype=np.float64), lo, hi)
    out = Z.copy()
    ok = max_residual(to_state(Z), constraints) <= tol
    todo = np.flatnonzero(~ok)
    for _ in range(max_iter):
        if not len(todo):
            break
        X = _project_all(to_state(Z[todo]), constraints)
        Zp = to_tree(X)
        Zc = np.clip(Zp, lo[todo], hi[todo])
        done = np.all(np.abs(Zp - Zc) <= box_tol, axis=1) & (max_residual(X, constraints) <= tol)
        stalled = np.all(np.abs(Zc - Z[todo]) <= 1e-3 * box_tol, axis=1)
        out[todo[done]] = Zp[done]
        ok[todo[done]] = True
        Z[todo] = Zc
        todo = todo[~done & ~stalled]
    return out, ok


def check_consistent(constraints: Sequence[BoundConstraint], X: np.ndarray, low: np.ndarray, high: np.ndarray,
                     tol: float, max_iter: int = 100) -> None:
    """Raise ``ValueError`` when no state within ``[low, high]`` reachable from ``X`` satisfies all constraints."""
    if not constraints or not len(X):
        return
    X = np.clip(np.array(X, dtype=np.float64), low, high)
    span = np.maximum(high - low, 1e-12)
    for _ in range(max_iter):
        X = _project_all(X, constraints)
        inside = np.all((X >= low - 1e-9 * span) & (X <= high + 1e-9 * span), axis=1)
        if np.any(inside & (max_residual(X, constraints) <= tol)):
            return
        X = np.clip(X, low, high)
    worst = {c.name: float(np.min(c.residual(X))) for c in constraints}
    raise ValueError(
        "the constraints contradict each other or the state bounds: no state within the bounds satisfies all of "
        f"{[c.name for c in constraints]} (smallest residual of each after {max_iter} rounds of projection: {worst})")
