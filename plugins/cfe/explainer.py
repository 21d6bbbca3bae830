"""``cfe``: counterfactual explanations located by a linear model tree, confirmed by the black box (Paper E).

"If state s had been Δs different, action a would have been Δa different."
The LMT only *locates* the counterfactual state (leaves in tree-distance
order, Algorithm 2; an exact solve of eq. 1 or eq. 2 inside each leaf); the
black box is queried there and its own action is what the explanation
reports, so the explanation is always true of the black box. A
counterfactual is *valid* when the black box's action really changed by at
least ``validity_threshold`` of an action's range (towards the target, in
contrast mode), and *feasible* when it satisfies every known constraint.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Sequence

import numpy as np

from xaiframe import (BlackBox, Counterfactual, CounterfactualExplanation, Explainer, ExplainerTags, FitData,
                      validate_states)

from .constraints import check_consistent, enforce, max_residual, resolve_constraints
from .feature_maps import resolve_feature_map
from .search import Evaluation, LeafIndex
from .solver import NORMS, Objective

__all__ = ["CounterfactualExplainer"]


class CounterfactualExplainer(Explainer):
    """Counterfactuals from a linear model tree (Paper E, Algorithms 1-2, eq. 1-5).

    Parameters (defaults in brackets):

    num_exp [1]: how many valid counterfactuals to return (from different leaves), best first.
    validity_threshold [0.1]: a counterfactual is valid when the black box's action changed by at
        least this fraction of some action's range (``action_high - action_low``); in contrast mode,
        when its normalised distance to the target shrank by at least this much.
    distance_weight [1.0], output_weight [1.0], sparsity_weight [0.05]: weights of eq. 1's terms.
        Distances are in units of each feature's range, output changes in units of each action's
        range, sparsity counts changed features (eq. 3; in contrast mode also outputs moved by more
        than ``validity_threshold``, eq. 4), so the defaults are comparable across systems.
    norm ['l1']: the distance ``|x - x'|``: ``'l1'`` (sum of range-scaled absolute changes, which
        favours few large changes) or ``'l2sq'`` (squared Euclidean).
    max_features_changed [2]: supports enumerated by the exact solver; counterfactuals changing
        more features are not considered (see :mod:`xaiframe_cfe.solver`). Two keeps explanations
        short and the search in real time; 3 costs about ten times more on a 9-feature, 5-action tree.
    max_leaves_searched [64]: the search limit; if no valid counterfactual is found in this many
        leaves, the explanation says so (``found=False`` and a message).
    candidates_per_leaf [3]: best surrogate candidates per leaf confirmed with the black box.
    target [None]: the requested contrast of eq. 2, "why this action and not ``target``?", an
        action vector in physical units inside the action bounds; also ``explain(x, target=...)``.
    constraints [None]: relations between features enforced in the search (names from
        :data:`xaiframe_cfe.constraints.CONSTRAINTS`, e.g. ``'pendulum_circle'``, or objects).
    check_constraints [None]: relations only checked; they set the ``feasible`` flag.
    constraint_tol [1e-6]: residual up to which a constraint counts as satisfied.
    feature_map [None]: build the tree and search in engineered features (a name from
        :data:`xaiframe_cfe.feature_maps.FEATURE_MAPS`, e.g. ``'pendulum_angle'``, or an object); the
        black box is always queried in its own features.
    tree_path [None]: a saved tree (``xaiframe_lmt`` JSON) to use instead of fitting one; it must be in
        the same space the search runs in (engineered when ``feature_map`` is set).
    max_leaves [64], min_samples_leaf [20]: the linear model tree built in ``fit``.
    n_samples [20000]: states drawn with ``data.domain.sample_states`` (plus the trajectory states)
        and labelled by the black box to build the tree.
    random_state [0]: seeds the sampling and the tree.
    progress [False]: show tree-building progress on stderr.
    """

    name: ClassVar[str] = "cfe"
    tags: ClassVar[ExplainerTags] = ExplainerTags(kind="counterfactual", surrogate=True, deterministic=True,
                                                  model_agnostic=True)

    def __init__(self, num_exp: int = 1, validity_threshold: float = 0.1, distance_weight: float = 1.0,
                 output_weight: float = 1.0, sparsity_weight: float = 0.05, norm: str = "l1",
                 max_features_changed: int = 2, max_leaves_searched: int = 64, candidates_per_leaf: int = 3,
                 target: Any = None, constraints: Any = None, check_constraints: Any = None,
                 constraint_tol: float = 1e-6, feature_map: Any = None, tree_path: str | None = None,
                 max_leaves: int = 64, min_samples_leaf: int = 20, n_samples: int = 20000,
                 random_state: int | None = 0, progress: bool = False) -> None:
        self.num_exp = num_exp
        self.validity_threshold = validity_threshold
        self.distance_weight = distance_weight
        self.output_weight = output_weight
        self.sparsity_weight = sparsity_weight
        self.norm = norm
        self.max_features_changed = max_features_changed
        self.max_leaves_searched = max_leaves_searched
        self.candidates_per_leaf = candidates_per_leaf
        self.target = target
        self.constraints = constraints
        self.check_constraints = check_constraints
        self.constraint_tol = constraint_tol
        self.feature_map = feature_map
        self.tree_path = tree_path
        self.max_leaves = max_leaves
        self.min_samples_leaf = min_samples_leaf
        self.n_samples = n_samples
        self.random_state = random_state
        self.progress = progress

    # ------------------------------------------------------------ validation
    def _validate_params(self) -> None:
        def pos_int(name: str, minimum: int = 1) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
                raise ValueError(f"{name} must be an int >= {minimum}, got {v!r}")

        def nonneg(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")

        for n in ("num_exp", "max_features_changed", "max_leaves_searched", "candidates_per_leaf", "max_leaves",
                  "min_samples_leaf"):
            pos_int(n)
        pos_int("n_samples", 0)
        for n in ("distance_weight", "output_weight", "sparsity_weight"):
            nonneg(n)
        nonneg("validity_threshold")
        if not 0 < self.validity_threshold <= 1:
            raise ValueError(f"validity_threshold is a fraction of each action's range in (0, 1], "
                             f"got {self.validity_threshold!r}")
        nonneg("constraint_tol")
        if self.constraint_tol == 0:
            raise ValueError("constraint_tol must be > 0")
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        if self.output_weight == 0:
            raise ValueError("output_weight must be > 0: without it nothing pushes the action to change")

    def _check_target(self, target: Any) -> np.ndarray:
        n_out = len(self.output_names_)
        try:
            t = np.asarray(target, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"target must be an action vector of {n_out} numbers, got {target!r}") from None
        if t.shape != (n_out,):
            raise ValueError(f"target must have {n_out} entries ({', '.join(self.output_names_)}), got {t.size}")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"target must be finite, got {t.tolist()}")
        out = (t < self.action_low_) | (t > self.action_high_)
        if out.any():
            o = int(np.flatnonzero(out)[0])
            raise ValueError(f"impossible target: {self.output_names_[o]}={t[o]:g} lies outside the action bounds "
                             f"[{self.action_low_[o]:g}, {self.action_high_[o]:g}]; the black box cannot produce it")
        return t

    # ---------------------------------------------------------------- fitting
    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        dom = data.domain
        names = black_box.feature_names
        m, n_out = black_box.n_features, black_box.n_outputs
        s_lo, s_hi = (np.asarray(dom.state_low, dtype=np.float64), np.asarray(dom.state_high, dtype=np.float64))
        a_lo, a_hi = (np.asarray(dom.action_low, dtype=np.float64), np.asarray(dom.action_high, dtype=np.float64))
        if s_lo.shape != (m,) or s_hi.shape != (m,) or not (np.all(np.isfinite(s_lo)) and np.all(np.isfinite(s_hi))):
            raise ValueError(f"data.domain.state_low/high must be {m} finite bounds (the search box)")
        if a_lo.shape != (n_out,) or a_hi.shape != (n_out,) or not np.all(np.isfinite(a_lo) & np.isfinite(a_hi)):
            raise ValueError(f"data.domain.action_low/high must be {n_out} finite bounds")
        if np.any(a_hi <= a_lo):
            raise ValueError("every action needs a range action_high > action_low (validity is a fraction of it)")
        self.action_low_, self.action_high_ = a_lo, a_hi
        self.state_low_, self.state_high_ = s_lo, s_hi
        self.target_ = None if self.target is None else self._check_target(self.target)
        units = tuple(getattr(dom, "feature_units", ()) or ())
        self.feature_units_ = units if len(units) == m else ("",) * m
        aunits = tuple(getattr(dom, "action_units", ()) or ())
        self.action_units_ = aunits if len(aunits) == n_out else ("",) * n_out

        self.map_ = resolve_feature_map(self.feature_map, names, s_lo, s_hi, self.feature_units_)
        self.constraints_ = resolve_constraints(self.constraints, names, "constraints")
        self.check_constraints_ = resolve_constraints(self.check_constraints, names, "check_constraints")

        rng = np.random.default_rng(self.random_state)
        parts = []
        if self.n_samples:
            parts.append(validate_states(dom.sample_states(int(self.n_samples), rng), names, "sampled states"))
        if data.trajectory_states is not None and len(data.trajectory_states):
            parts.append(validate_states(data.trajectory_states, names, "trajectory states"))
        X = np.concatenate(parts) if parts else np.zeros((0, m))
        every = self.constraints_ + self.check_constraints_
        if every:
            probe = X[np.linspace(0, len(X) - 1, min(len(X), 64)).astype(int)] if len(X) else \
                dom.sample_states(64, np.random.default_rng(self.random_state))
            check_consistent(every, np.atleast_2d(probe), s_lo, s_hi, float(self.constraint_tol))

        if self.map_ is not None:
            z_lo, z_hi, tree_names = self.map_.low, self.map_.high, self.map_.names
        else:
            z_lo, z_hi, tree_names = s_lo, s_hi, names
        tree_dims = len(tree_names)
        if self.tree_path is not None:
            tree = self._load_tree(self.tree_path, tree_names)
        else:
            if len(X) < 2 * self.min_samples_leaf:
                raise ValueError(f"need at least {2 * self.min_samples_leaf} states to build the tree, got {len(X)} "
                                 "(raise n_samples or pass trajectory states)")
            Y = black_box(X)
            Z = self.map_.forward(X) if self.map_ is not None else X
            tree = self._build_tree(Z, Y, tree_names)
        if tree.n_features != tree_dims or tree.n_outputs != n_out:
            raise ValueError(f"the tree maps {tree.n_features} -> {tree.n_outputs}, but the search needs "
                             f"{tree_dims} -> {n_out}" + (" (engineered features)" if self.map_ is not None else ""))
        self.tree_ = tree
        self.index_ = LeafIndex(tree, z_lo, z_hi, a_lo, a_hi)
        self.tree_low_, self.tree_high_ = z_lo, z_hi
        span = np.maximum(z_hi - z_lo, 1e-12)
        self._box_tol = 1e-9 * span
        self.objective_ = self._objective(contrast=False)
        self._stats = {"n": 0, "found": 0, "feasible": 0, "leaves": 0}

    def _objective(self, contrast: bool) -> Objective:
        return Objective(float(self.distance_weight), float(self.output_weight), float(self.sparsity_weight),
                         self.norm, np.maximum(self.tree_high_ - self.tree_low_, 1e-12),
                         self.action_high_ - self.action_low_, contrast=contrast,
                         output_change_fraction=float(self.validity_threshold))

    def _build_tree(self, Z: np.ndarray, Y: np.ndarray, names: Sequence[str]):
        from xaiframe_lmt.tree import LinearModelTree

        est = LinearModelTree(max_leaves=int(self.max_leaves), min_samples_leaf=int(self.min_samples_leaf),
                              feature_names=tuple(names), output_names=self.output_names_,
                              random_state=self.random_state, progress=bool(self.progress))
        return est.fit(Z, Y).tree_

    def _load_tree(self, path: Any, names: Sequence[str]):
        from xaiframe_lmt.serialize import load_tree

        if not isinstance(path, (str, Path)):
            raise ValueError(f"tree_path must be a path, got {path!r}")
        est = load_tree(path)
        if est.tree_ is None:
            raise ValueError(f"tree {path} holds one tree per output (multi_output='separate'); the counterfactual "
                             "search needs one joint tree")
        if tuple(est.feature_names_) != tuple(names) or tuple(est.output_names_) != tuple(self.output_names_):
            raise ValueError(f"tree {path} maps {tuple(est.feature_names_)} -> {tuple(est.output_names_)}, but the "
                             f"search runs on {tuple(names)} -> {tuple(self.output_names_)}"
                             + (" (the engineered features of the feature map)" if self.map_ is not None else ""))
        return est.tree_

    # ------------------------------------------------------------ explaining
    def explain(self, x: Any, target: Any = None) -> CounterfactualExplanation:
        """Counterfactuals for one state; ``target`` asks "why this action and not ``target``?" (eq. 2)."""
        self._check_fitted()
        arr = validate_states(x, self.feature_names_, what="state")
        if arr.shape[0] != 1:
            raise ValueError(f"explain takes one state, got {arr.shape[0]}; use explain_batch")
        return self._explain(arr[0], target=target)

    def _to_state(self, Z: np.ndarray) -> np.ndarray:
        return self.map_.inverse(Z) if self.map_ is not None else np.array(Z, dtype=np.float64)

    def _to_tree(self, X: np.ndarray) -> np.ndarray:
        return self.map_.forward(X) if self.map_ is not None else np.array(X, dtype=np.float64)

    def _explain(self, x: np.ndarray, target: Any = None) -> CounterfactualExplanation:
        bb = self.black_box_
        y = bb(x[None, :])[0]
        t = self._check_target(target) if target is not None else self.target_
        contrast = t is not None
        scale_out = self.action_high_ - self.action_low_
        tau = float(self.validity_threshold)
        z = self._to_tree(x[None, :])[0]
        extras: dict[str, Any] = {"mode": "contrast" if contrast else "counterfactual",
                                  "factual_leaf": self.index_.leaf_of(z), "leaves_searched": 0}
        if contrast:
            extras["target"] = t.tolist()
            gap0 = float(np.linalg.norm((y - t) / scale_out))
            if gap0 < tau:
                return self._record(CounterfactualExplanation(
                    self.name, x, y, [], self.feature_names_, self.output_names_, found=False,
                    message=(f"the black box's action is already within {tau:.0%} of the requested target "
                             f"(normalised distance {gap0:.3f}); there is no contrast to explain"),
                    extras=extras))
        objective = self._objective(contrast)
        y_ref = t if contrast else y

        def evaluate(Z: np.ndarray) -> Evaluation:
            X = self._to_state(Z)
            A = bb(X)
            cost = objective.cost(Z - z, A, y_ref, y)
            return Evaluation(X, A, objective.valid(A, y, y_ref), cost, objective.change(A, y, y_ref))

        project = None
        if self.constraints_:
            def project(Z, lo, hi):
                return enforce(Z, lo, hi, self.constraints_, self._to_state, self._to_tree,
                               float(self.constraint_tol), self._box_tol)

        res = self.index_.search(z, y, y_ref, objective, evaluate, int(self.num_exp), int(self.max_leaves_searched),
                                 int(self.max_features_changed), int(self.candidates_per_leaf), enforce=project,
                                 leaf0=extras["factual_leaf"])
        chosen = res.ranked(int(self.num_exp))
        found = bool(chosen)
        if not found and res.leaf:
            chosen = [int(np.argmax(res.change))]  # report the closest miss, marked invalid
        every = self.constraints_ + self.check_constraints_
        cfs, eng = [], []
        for i in chosen:
            xs, a = res.state[i], res.action[i]
            feasible = bool(max_residual(xs[None, :], every)[0] <= self.constraint_tol) if every else True
            cfs.append(Counterfactual(cf_state=xs, cf_action=a, delta_state=xs - x, delta_action=a - y,
                                      valid=res.valid[i], feasible=feasible, surrogate_action=res.surrogate_action[i],
                                      leaf=res.leaf[i], cost=res.cost[i]))
            eng.append({"tree_distance": res.level[i], "surrogate_cost": res.surrogate_cost[i],
                        "change": res.change[i]})
            if self.map_ is not None:
                zs = res.tree_state[i]
                eng[-1].update({"engineered_state": zs.tolist(), "engineered_delta": (zs - z).tolist()})
        extras.update({"leaves_searched": res.leaves_searched, "leaves_with_candidates": res.leaves_with_candidates,
                       "black_box_states": res.black_box_states, "details": eng,
                       "validity_threshold": tau})
        if self.map_ is not None:
            extras.update({"engineered_names": list(self.map_.names), "engineered_units": list(self.map_.units),
                           "engineered_factual": z.tolist()})
        message = ""
        if not found:
            what = "moved towards the target" if contrast else "changed"
            if res.leaf:
                message = (f"no valid counterfactual in the {res.leaves_searched} leaves searched "
                           f"(max_leaves_searched={self.max_leaves_searched}): the black box's action {what} by at "
                           f"most {max(res.change):.1%} of its range, below the validity threshold {tau:.0%}; "
                           "the closest miss is reported, marked invalid")
            else:
                message = (f"no admissible candidate in the {res.leaves_searched} leaves searched "
                           f"(max_leaves_searched={self.max_leaves_searched}): every leaf needed more than "
                           f"max_features_changed={self.max_features_changed} changes, lay outside the bounds "
                           "or could not satisfy the constraints")
        return self._record(CounterfactualExplanation(self.name, x, y, cfs, self.feature_names_, self.output_names_,
                                                      found=found, message=message, extras=extras))

    def _record(self, expl: CounterfactualExplanation) -> CounterfactualExplanation:
        s = self._stats
        s["n"] += 1
        s["found"] += bool(expl.found)
        s["feasible"] += bool(expl.found and expl.best is not None and expl.best.feasible)
        s["leaves"] += int(expl.extras.get("leaves_searched", 0))
        return expl

    def explain_target(self, x: Any, target: Sequence[float]) -> CounterfactualExplanation:
        """The requested contrast (eq. 2): "why this action and not ``target``?"."""
        return self.explain(x, target=target)

    # ----------------------------------------------------------- reporting
    def summary_extras(self) -> dict[str, Any]:
        """Validity and feasibility rates and mean leaves searched over the explanations since ``fit``."""
        if not hasattr(self, "_stats"):
            return {}
        s = self._stats
        n = s["n"]
        return {
            "validity_rate": s["found"] / n if n else float("nan"),
            "feasibility_rate": s["feasible"] / s["found"] if s["found"] else float("nan"),
            "leaves_searched": s["leaves"] / n if n else float("nan"),
            "tree_leaves": int(self.index_.n_leaves),
        }

    @staticmethod
    def format_explanation(expl: CounterfactualExplanation, env: Any = None) -> str:
        """Multi-line text for the CLI (see :func:`xaiframe_cfe.describe.format_explanation`)."""
        from .describe import format_explanation

        return format_explanation(expl, env)
