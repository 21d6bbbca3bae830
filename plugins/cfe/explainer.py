"""``cfe``: counterfactual explanations located by a linear model tree, confirmed by the black box (Paper E).

"If state s had been Δs different, action a would have been Δa different."
The LMT only *locates* the counterfactual state (leaves in tree-distance
order, Algorithm 2; an exact solve of eq. 1 or eq. 2 inside each leaf); the
black box is queried there and its own action is what the explanation
reports, so the explanation is always true of the black box. A
counterfactual is *valid* when the black box's action really changed by at
least ``validity_threshold`` of an action's range (towards the target, in
contrast mode), and *feasible* when it satisfies every known constraint.

Only valid counterfactuals are reported. When the tree's candidates fail on
the black box, the failed leaves are solved again with a local linear model
of the black box in place of the leaf's function (:mod:`xaiframe_cfe.correction`;
``details[i]["stage"]`` says ``"tree"`` or ``"correction"``, and
``stage_black_box_states`` counts each stage's queries). When that fails
too, ``found=False``, no counterfactual, and a message that says why (the
budget, no admissible leaf, or none confirmed; ``extras["closest_miss"]``
tells how close the best miss came). The leaves' boxes are the domain's
state box widened to contain the factual state (:mod:`xaiframe_cfe.boxes`), so a
feature the counterfactual does not change keeps its value even where the
agent goes beyond the box its states are sampled in.

Time budget: with ``time_budget_s`` (seconds, or ``"auto"`` = the domain's
control period) the leaf search stops when its next batch of leaves would
not fit in the budget (see :meth:`xaiframe_cfe.search.LeafIndex.search`); the
best valid counterfactual found so far is returned (``found=False`` with a
message when there is none yet); the correction stage runs only on what is
left of the budget, a round at a time. ``extras`` then carry ``complete`` and
``time_budget_s``, ``elapsed_s``, ``budget_met``, ``quality = {"complete",
"leaves_searched", "leaves_total"}`` (:mod:`xaiframe.core.budget`). ``None`` (the
default) searches as before.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Sequence

import numpy as np

from xaiframe import (BlackBox, Counterfactual, CounterfactualExplanation, Explainer, ExplainerTags, FitData,
                      validate_states)
from xaiframe.core.budget import (Deadline, budget_extras, check_budget_param, control_period_of, resolve_budget,
                                  within_budget)
from xaiframe.core.explainer import (check_bool_param, check_choice_param, check_int_param, check_number_param,
                                     check_path_param, check_seed_param, short_repr)
from xaiframe.core.jit import warm_kernels
from xaiframe.core.limits import MAX_LEAVES, MAX_SAMPLES
from xaiframe_lmt.explainer import shipped_tree
from xaiframe_lmt.serialize import check_tree_file, load_tree, save_tree
from xaiframe_lmt.structure import TreeArrays
from xaiframe_lmt.tree import LinearModelTree

from .constraints import CONSTRAINTS, check_consistent, enforce, max_residual, resolve_constraints
from .correction import correct
from .describe import format_explanation as format_counterfactuals
from .feature_maps import FEATURE_MAPS, resolve_feature_map
from .search import Evaluation, LeafIndex
from .solver import NORMS, Objective

__all__ = ["CounterfactualExplainer", "MAX_FEATURES_CHANGED", "MAX_CANDIDATES_PER_LEAF", "MAX_WEIGHT",
           "MAX_CONSTRAINT_TOL", "MAX_CORRECTION_ROUNDS"]

#: the exact solver enumerates every box corner of up to this many changed features (3**k of them): beyond it a
#: search is no longer real time, and an explanation changing more features is no longer short
MAX_FEATURES_CHANGED = 10
#: black-box confirmations per leaf
MAX_CANDIDATES_PER_LEAF = 1_000
#: largest weight of an objective term (the terms are range-scaled, so weights compare with 1)
MAX_WEIGHT = 1e6
#: largest constraint residual still called "satisfied"
MAX_CONSTRAINT_TOL = 1e3
#: most correction rounds per leaf (each costs n_features + candidates_per_leaf black-box states)
MAX_CORRECTION_ROUNDS = 20
#: the parameters of the tree cfe builds: any of them set away from its default asks for that tree, not a shipped one
_TREE_PARAMS = ("max_leaves", "min_samples_leaf", "n_samples")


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
    use_shipped [True]: search the tree ``lmt`` uses when the environment ships one built for this agent
        (``xaiframe_lmt.shipped_tree``: docking's on-policy tree, off the agent at 10.5 % of 200 held-out
        factual states where a 64-leaf tree of sampled states was at 41 %), as long as no ``tree_path``, no
        feature map and the tree parameters below at their defaults ask for another tree; else build one.
    max_leaves [64], min_samples_leaf [20]: the linear model tree built in ``fit``.
    n_samples [20000]: states drawn with ``data.domain.sample_states`` (plus the trajectory states)
        and labelled by the black box to build the tree.
    random_state [0]: seeds the sampling and the tree.
    progress [False]: show tree-building progress on stderr.
    time_budget_s [None]: seconds per explanation, ``"auto"`` (the domain's control period; none when
        unknown) or None (no budget): the search stops early when the budget ends and says so
        (``complete: false``). Read at explain time, so ``set_params`` on a fitted explainer works.
    correction_rounds [2], correction_leaves [8]: when fewer than ``num_exp`` leaves gave a counterfactual
        the black box confirms, the failed leaves (up to ``correction_leaves`` of them, in the search's
        order) are solved again with a local linear model of the black box in place of the leaf's function,
        up to ``correction_rounds`` times each (:mod:`xaiframe_cfe.correction`); 0 turns the stage off.

    ``validate_params()`` checks all of them before any work: counts are integers (``num_exp`` and
    ``max_leaves_searched`` 1..``MAX_LEAVES`` with ``num_exp <= max_leaves_searched``,
    ``max_features_changed`` 1..:data:`MAX_FEATURES_CHANGED`, ``candidates_per_leaf``
    1..:data:`MAX_CANDIDATES_PER_LEAF`, ``max_leaves`` 1..``MAX_LEAVES``, ``min_samples_leaf`` 1..``MAX_SAMPLES``,
    ``n_samples`` 0..``MAX_SAMPLES``), weights finite in [0, :data:`MAX_WEIGHT`] (``output_weight`` > 0),
    ``validity_threshold`` in (0, 1], ``constraint_tol`` in (0, :data:`MAX_CONSTRAINT_TOL`], ``norm`` and the
    names of constraints and feature maps known (``feature_map`` None or ``"none"``: the black box's own
    features), ``target`` None or finite numbers, ``tree_path`` an existing file, ``random_state`` None or
    0..2**32 - 1, ``progress`` true/false, ``time_budget_s`` None, ``"auto"`` or a number in (0, 3600],
    ``correction_rounds`` 0..:data:`MAX_CORRECTION_ROUNDS`, ``correction_leaves`` 0..``MAX_LEAVES``. The target's
    length and bounds and the names inside constraints
    and maps need the black box and are checked in ``fit``.

    A ``tree_path`` tree over the black box's own features is used as it is even when a ``feature_map`` is
    set (an environment's default, e.g. the pendulum's ``"pendulum_angle"``): the map is then not applied and
    :meth:`summary_extras` says so (``"feature_map": None`` and a ``"note"``), so one ``--tree`` file serves
    both ``lmt`` and ``cfe``.
    """

    name: ClassVar[str] = "cfe"
    tags: ClassVar[ExplainerTags] = ExplainerTags(kind="counterfactual", surrogate=True, deterministic=True,
                                                  model_agnostic=True)

    def __init__(self, num_exp: int = 1, validity_threshold: float = 0.1, distance_weight: float = 1.0,
                 output_weight: float = 1.0, sparsity_weight: float = 0.05, norm: str = "l1",
                 max_features_changed: int = 2, max_leaves_searched: int = 64, candidates_per_leaf: int = 3,
                 target: Any = None, constraints: Any = None, check_constraints: Any = None,
                 constraint_tol: float = 1e-6, feature_map: Any = None, tree_path: str | None = None,
                 use_shipped: bool = True, max_leaves: int = 64, min_samples_leaf: int = 20, n_samples: int = 20000,
                 random_state: int | None = 0, progress: bool = False,
                 time_budget_s: float | str | None = None, correction_rounds: int = 2,
                 correction_leaves: int = 8) -> None:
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
        self.use_shipped = use_shipped
        self.max_leaves = max_leaves
        self.min_samples_leaf = min_samples_leaf
        self.n_samples = n_samples
        self.random_state = random_state
        self.progress = progress
        self.time_budget_s = time_budget_s
        self.correction_rounds = correction_rounds
        self.correction_leaves = correction_leaves

    # ------------------------------------------------------------ validation
    def _validate_params(self) -> None:
        check_int_param(self.num_exp, "num_exp", 1, MAX_LEAVES)
        check_number_param(self.validity_threshold, "validity_threshold", 0.0, 1.0, low_open=True)
        for n in ("distance_weight", "sparsity_weight"):
            check_number_param(getattr(self, n), n, 0.0, MAX_WEIGHT)
        check_number_param(self.output_weight, "output_weight", 0.0, MAX_WEIGHT, low_open=True)
        check_choice_param(self.norm, "norm", tuple(NORMS))
        check_int_param(self.max_features_changed, "max_features_changed", 1, MAX_FEATURES_CHANGED)
        check_int_param(self.max_leaves_searched, "max_leaves_searched", 1, MAX_LEAVES)
        if self.num_exp > self.max_leaves_searched:
            raise ValueError(f"num_exp={self.num_exp} must not exceed max_leaves_searched={self.max_leaves_searched} "
                             "(each counterfactual comes from a different leaf)")
        check_int_param(self.candidates_per_leaf, "candidates_per_leaf", 1, MAX_CANDIDATES_PER_LEAF)
        _check_target_param(self.target)
        _check_constraints_param(self.constraints, "constraints")
        _check_constraints_param(self.check_constraints, "check_constraints")
        check_number_param(self.constraint_tol, "constraint_tol", 0.0, MAX_CONSTRAINT_TOL, low_open=True)
        _check_feature_map_param(self.feature_map)
        check_path_param(self.tree_path, "tree_path")
        if self.tree_path is not None:
            check_tree_file(self.tree_path, "tree_path")
        check_int_param(self.max_leaves, "max_leaves", 1, MAX_LEAVES)
        check_int_param(self.min_samples_leaf, "min_samples_leaf", 1, MAX_SAMPLES)
        check_int_param(self.n_samples, "n_samples", 0, MAX_SAMPLES)
        check_seed_param(self.random_state)
        check_bool_param(self.progress, "progress")
        check_bool_param(self.use_shipped, "use_shipped")
        check_budget_param(self.time_budget_s)
        check_int_param(self.correction_rounds, "correction_rounds", 0, MAX_CORRECTION_ROUNDS)
        check_int_param(self.correction_leaves, "correction_leaves", 0, MAX_LEAVES)

    def _validate_names(self, feature_names: tuple[str, ...], output_names: tuple[str, ...]) -> None:
        if self.target is not None:
            n = np.asarray(self.target, dtype=np.float64).reshape(-1).size
            if n != len(output_names):
                raise ValueError(f"target must have {len(output_names)} entries ({', '.join(output_names)}), got {n}")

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

        self.map_ = resolve_feature_map(_map_spec(self.feature_map), names, s_lo, s_hi, self.feature_units_)
        self.constraints_ = resolve_constraints(self.constraints, names, "constraints")
        self.check_constraints_ = resolve_constraints(self.check_constraints, names, "check_constraints")
        self.map_note_ = ""

        loaded = None
        self.tree_source_ = "fitted"
        self.shipped_skipped_: str | None = None
        if self.tree_path is not None:
            loaded = self._load_tree(self.tree_path, names)
            self.tree_source_ = "loaded"
        elif self._wants_shipped(data):
            shipped, self.shipped_skipped_ = shipped_tree(data.env_name, black_box)
            if shipped is not None and shipped.tree_ is not None:
                loaded, self.tree_source_ = shipped, "shipped"
        rng = np.random.default_rng(self.random_state)
        parts = []
        if loaded is None:  # with a saved tree the states would only feed the consistency probe below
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
        if loaded is not None:
            tree_feats = tuple(loaded.feature_names_)
            if self.map_ is not None and tree_feats == tuple(names) and tree_feats != tuple(tree_names):
                # a tree over the black box's own features (e.g. the lmt's --tree): search there, without the map
                self.map_note_ = (f"the tree {self.tree_path} is over the black box's own features {list(names)}, "
                                  f"so the feature map ({self.map_.label}) is not used: the search runs in those "
                                  "features, where counterfactuals can break relations the map kept (see "
                                  "feasibility_rate; constraints=[...] enforces them)")
                self.map_ = None
                z_lo, z_hi, tree_names = s_lo, s_hi, names
                tree_dims = len(tree_names)
            self._check_tree_names(loaded, tree_names)
            tree = loaded.tree_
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
        self.control_period_s_ = control_period_of(dom)
        # the tree's compiled kernels (xaiframe_lmt.attribution_kernels) load now, not in the first explanation
        warm_kernels(lambda w: (tree.apply(w), tree.predict(w)), np.zeros((1, tree.n_features)))

    def _wants_shipped(self, data: FitData) -> bool:
        """No other tree asked for: an environment, no feature map, the tree parameters at their defaults."""
        if not (self.use_shipped and data.env_name and self.map_ is None):
            return False
        defaults = type(self)().get_params()
        return all(self.get_params()[k] == defaults[k] for k in _TREE_PARAMS)

    def _objective(self, contrast: bool) -> Objective:
        return Objective(float(self.distance_weight), float(self.output_weight), float(self.sparsity_weight),
                         self.norm, np.maximum(self.tree_high_ - self.tree_low_, 1e-12),
                         self.action_high_ - self.action_low_, contrast=contrast,
                         output_change_fraction=float(self.validity_threshold))

    def _build_tree(self, Z: np.ndarray, Y: np.ndarray, names: Sequence[str]) -> TreeArrays:
        """One joint LMT over the search space ``Z`` (``names``), labelled with the black box's actions ``Y``."""
        est = LinearModelTree(max_leaves=int(self.max_leaves), min_samples_leaf=int(self.min_samples_leaf),
                              feature_names=tuple(names), output_names=self.output_names_,
                              random_state=self.random_state, progress=bool(self.progress))
        return est.fit(Z, Y).tree_

    def _load_tree(self, path: Any, raw_names: Sequence[str]) -> LinearModelTree:
        """The saved estimator (one joint tree); its feature names are checked by :meth:`_check_tree_names`."""
        if not isinstance(path, (str, Path)):
            raise ValueError(f"tree_path must be a path, got {path!r}")
        est = load_tree(path)
        if est.tree_ is None:
            raise ValueError(f"tree {path} holds one tree per output (multi_output='separate'); the counterfactual "
                             "search needs one joint tree")
        return est

    def _check_tree_names(self, est: Any, names: Sequence[str]) -> None:
        if tuple(est.feature_names_) != tuple(names) or tuple(est.output_names_) != tuple(self.output_names_):
            raise ValueError(f"tree {self.tree_path} maps {tuple(est.feature_names_)} -> {tuple(est.output_names_)}, "
                             f"but the search runs on {tuple(names)} -> {tuple(self.output_names_)}"
                             + (" (the engineered features of the feature map; a tree over the black box's own "
                                f"features {tuple(self.feature_names_)} is used without the map)"
                                if self.map_ is not None else ""))

    # ------------------------------------------------------------ explaining
    def explain(self, x: Any, target: Any = None) -> CounterfactualExplanation:
        """Counterfactuals for one state; ``target`` asks "why this action and not ``target``?" (eq. 2)."""
        self._check_fitted()
        arr = validate_states(x, self.feature_names_, what="state")
        if arr.shape[0] != 1:
            raise ValueError(f"explain takes one state, got {arr.shape[0]}; use explain_batch")
        return self._checked(self._explain(arr[0], target=target))

    def _to_state(self, Z: np.ndarray) -> np.ndarray:
        return self.map_.inverse(Z) if self.map_ is not None else np.array(Z, dtype=np.float64)

    def _to_tree(self, X: np.ndarray) -> np.ndarray:
        return self.map_.forward(X) if self.map_ is not None else np.array(X, dtype=np.float64)

    def _explain(self, x: np.ndarray, target: Any = None) -> CounterfactualExplanation:
        budget = resolve_budget(self.time_budget_s, self.control_period_s_)
        if budget is None:
            return self._search(x, target, None)
        deadline = Deadline(budget)
        expl = self._search(x, target, deadline)
        ex = expl.extras
        complete = bool(ex.get("complete", True))
        ex["complete"] = complete
        quality = {"complete": complete, "leaves_searched": int(ex.get("leaves_searched", 0)),
                   "leaves_total": int(ex.get("leaves_total", 0))}
        elapsed = deadline.elapsed()
        ex.update(budget_extras(budget, elapsed, within_budget(budget, elapsed), quality))
        return expl

    def _search(self, x: np.ndarray, target: Any, deadline: Deadline | None) -> CounterfactualExplanation:
        """The counterfactual search for one state; ``deadline`` (or None) may stop it early."""
        bb = self.black_box_
        y = bb(x[None, :])[0]
        t = self._check_target(target) if target is not None else self.target_
        contrast = t is not None
        scale_out = self.action_high_ - self.action_low_
        tau = float(self.validity_threshold)
        z = self._to_tree(x[None, :])[0]
        leaf0 = self.index_.leaf_of(z)
        # the tree's own action at the factual state (clipped to the action range, as the lmt explainer clips): the
        # runner compares it with the black box's action to say whether the tree's picture here can be trusted
        surrogate_y = np.clip(self.index_.predict_in(z[None, :], np.array([leaf0]))[0], self.action_low_,
                              self.action_high_)
        extras: dict[str, Any] = {"mode": "contrast" if contrast else "counterfactual",
                                  "factual_leaf": leaf0, "surrogate_action": surrogate_y.tolist(),
                                  "leaves_searched": 0}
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
                                 leaf0=extras["factual_leaf"], deadline=deadline)
        tree_states = res.black_box_states
        if res.complete:
            correct(self.index_, res, z, y, y_ref, objective, evaluate, int(self.num_exp),
                    int(self.max_features_changed), int(self.candidates_per_leaf), int(self.correction_rounds),
                    int(self.correction_leaves), enforce=project, deadline=deadline)
        chosen = res.ranked(int(self.num_exp))
        found = bool(chosen)
        every = self.constraints_ + self.check_constraints_
        cfs, eng = [], []
        for i in chosen:  # only counterfactuals the black box confirmed
            xs, a = res.state[i], res.action[i]
            feasible = bool(max_residual(xs[None, :], every)[0] <= self.constraint_tol) if every else True
            cfs.append(Counterfactual(cf_state=xs, cf_action=a, delta_state=xs - x, delta_action=a - y,
                                      valid=res.valid[i], feasible=feasible, surrogate_action=res.surrogate_action[i],
                                      leaf=res.leaf[i], cost=res.cost[i]))
            eng.append({"tree_distance": res.level[i], "surrogate_cost": res.surrogate_cost[i],
                        "change": res.change[i], "stage": res.stage[i]})
            if self.map_ is not None:
                zs = res.tree_state[i]
                eng[-1].update({"engineered_state": zs.tolist(), "engineered_delta": (zs - z).tolist()})
        extras.update({"leaves_searched": res.leaves_searched, "leaves_with_candidates": res.leaves_with_candidates,
                       "black_box_states": res.black_box_states, "details": eng,
                       "stage_black_box_states": {"tree": tree_states, "correction": res.correction_states},
                       "corrected_leaves": res.corrected_leaves, "validity_threshold": tau})
        if not found and res.change:
            k = int(np.argmax(res.change))
            extras["closest_miss"] = {"leaf": res.leaf[k], "change": res.change[k], "stage": res.stage[k]}
        if deadline is not None:
            extras.update({"complete": bool(res.complete), "leaves_total": int(res.leaves_total)})
        if self.map_ is not None:
            extras.update({"engineered_names": list(self.map_.names), "engineered_units": list(self.map_.units),
                           "engineered_factual": z.tolist()})
        message = "" if found else self._none_found(res, contrast, tau, deadline)
        return self._record(CounterfactualExplanation(self.name, x, y, cfs, self.feature_names_, self.output_names_,
                                                      found=found, message=message, extras=extras))

    def _none_found(self, res: Any, contrast: bool, tau: float, deadline: Deadline | None) -> str:
        """Why no counterfactual is reported: the budget, no admissible leaf, or none the black box confirmed."""
        what = "moved towards the target" if contrast else "changed"
        tried = (f"; the local correction of {res.corrected_leaves} failed leaves ({res.correction_states} black-box "
                 "states) found none either" if res.corrected_leaves else "")
        miss = (f" (at the closest miss the black box's action {what} by {max(res.change):.1%} of its range, below "
                f"the validity threshold {tau:.0%})" if res.change else "")
        if not res.complete:
            return (f"the time budget ({deadline.budget_s * 1e3:.3g} ms) ended after {res.leaves_searched} of "
                    f"{res.leaves_total} leaves" + (f" and the correction of {res.corrected_leaves} failed leaves"
                                                    if res.corrected_leaves else "")
                    + f" with no counterfactual the black box confirms{miss}")
        if res.leaf:
            return (f"no valid counterfactual in the {res.leaves_searched} leaves searched "
                    f"(max_leaves_searched={self.max_leaves_searched}): the black box confirmed none of the "
                    f"{res.leaves_with_candidates} leaves' candidates{miss}{tried}")
        return (f"no admissible candidate in the {res.leaves_searched} leaves searched "
                f"(max_leaves_searched={self.max_leaves_searched}): every leaf needed more than "
                f"max_features_changed={self.max_features_changed} changes, lay outside the bounds "
                "or could not satisfy the constraints")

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
        out: dict[str, Any] = {
            "validity_rate": s["found"] / n if n else float("nan"),
            "feasibility_rate": s["feasible"] / s["found"] if s["found"] else float("nan"),
            "leaves_searched": s["leaves"] / n if n else float("nan"),
            "tree_leaves": int(self.index_.n_leaves),
            "tree_source": self.tree_source_,
            "feature_map": None if self.map_ is None else self.map_.label,
        }
        if self.map_note_:
            out["note"] = self.map_note_
        if self.shipped_skipped_:
            out["shipped_skipped"] = self.shipped_skipped_
        return out

    # ------------------------------------------------------------- saving
    def save_fitted(self, path_prefix: Path | str) -> dict[str, Any] | None:
        """Write the search tree to ``f"{path_prefix}.tree.json"``; return ``{"tree_path", "feature_map"}`` to reload.

        The tree is saved in the space the search runs in, and ``feature_map``
        is what matches it: the map's name when the tree is over engineered
        features (``"pendulum_angle"``), ``None`` when over the black box's
        own. Constraints, weights and the other search parameters come from
        this explainer's other parameters. A reload from it needs no
        trajectory states and builds nothing, and gives the same
        counterfactuals. ``None`` (refit) when the feature map is a custom
        object rather than a registered name (it cannot be written as JSON).
        """
        self._check_fitted()
        if self.map_ is None:
            fmap: Any = None
        else:
            fmap = _map_spec(self.feature_map)
            if not isinstance(fmap, str):
                return None
        path = Path(f"{path_prefix}.tree.json")
        path.parent.mkdir(parents=True, exist_ok=True)
        tree_names = self.map_.names if self.map_ is not None else self.feature_names_
        est = LinearModelTree.from_arrays(self.tree_, feature_names=tree_names, output_names=self.output_names_)
        save_tree(path, est, metadata={"saved_by": f"{type(self).__name__}.save_fitted", "feature_map": fmap,
                                       "space": "engineered" if self.map_ is not None else "raw",
                                       "black_box_features": list(self.feature_names_)})
        out: dict[str, Any] = {"tree_path": str(path), "feature_map": fmap}
        if self.time_budget_s is not None:
            out["time_budget_s"] = self.time_budget_s
        return out

    @staticmethod
    def format_explanation(expl: CounterfactualExplanation, env: Any = None) -> str:
        """Multi-line text for the CLI (see :func:`xaiframe_cfe.describe.format_explanation`)."""
        return format_counterfactuals(expl, env)


# ------------------------------------------------------------------ parameter checks without the black box

def _map_spec(spec: Any) -> Any:
    """``feature_map`` with the string ``"none"`` (any case) read as ``None``: the black box's own features."""
    return None if isinstance(spec, str) and spec.strip().lower() == "none" else spec


def _check_feature_map_param(spec: Any) -> None:
    spec = _map_spec(spec)
    if spec is None:
        return
    if isinstance(spec, str):
        if spec not in FEATURE_MAPS:
            raise ValueError(f"unknown feature_map {short_repr(spec)}; known: {sorted(FEATURE_MAPS)} or None")
    elif not callable(getattr(spec, "bind", None)):
        raise ValueError(f"feature_map must be None, 'none', a name from {sorted(FEATURE_MAPS)} or an object with "
                         f"bind(...), got {short_repr(spec)}")


def _check_constraints_param(spec: Any, what: str) -> None:
    if spec is None:
        return
    if isinstance(spec, str) or callable(getattr(spec, "bind", None)):
        items = [spec]
    elif isinstance(spec, (list, tuple)):
        items = list(spec)
    else:
        raise ValueError(f"{what} must be None, a constraint name from {sorted(CONSTRAINTS)}, a constraint object "
                         f"or a list of those, got {short_repr(spec)}")
    for item in items:
        if isinstance(item, str):
            if item not in CONSTRAINTS:
                raise ValueError(f"{what}: unknown constraint {short_repr(item)}; known: {sorted(CONSTRAINTS)}")
        elif not callable(getattr(item, "bind", None)):
            raise ValueError(f"{what} must be constraint names or objects with bind(feature_names), "
                             f"got {short_repr(item)}")


def _check_target_param(target: Any) -> None:
    """None, one finite number (one-output systems) or a flat list of finite numbers; length checked at fit."""
    if target is None:
        return
    values = target.tolist() if isinstance(target, np.ndarray) else target
    if isinstance(values, (list, tuple)):
        if not values:
            raise ValueError("target must be None or an action vector, got an empty list")
    else:
        values = [values]
    for v in values:
        try:
            check_number_param(v, "target")
        except ValueError:
            raise ValueError(f"target must be None or an action vector of finite numbers, "
                             f"got {short_repr(target)}") from None
