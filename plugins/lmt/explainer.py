"""``LMTExplainer``: the linear model tree as a real-time explainer (plugin name ``lmt``).

``fit`` samples states from the environment (``sample_states``) and mixes in
states from the agent's own trajectories (Paper D §5.2: 80 % random, 20 %
trajectory), labels them with the black box and builds the tree (optionally
iteratively, Paper C Algorithm 2, and/or as the best of several seeded
trees). It then measures held-out fidelity (Paper C Table 7 form) on fresh
states and on trajectory states not used for training. ``explain`` reads one
state's leaf, decision path, leaf functions and eq. 8 / eq. 12 attributions
straight off the tree: microseconds per step.

A saved tree can be used instead of fitting (``tree_path``). For an
environment that ships a tree (``trees/<env>.json``) built with this class's
default parameters for the very agent being explained (checked with a
fingerprint of the agent's actions on probe states), the default ``fit``
loads it instead of rebuilding. The defaults are the environment's own
(``EnvSpec.explainer_defaults["lmt"]`` over this class's), as ``compare``
builds the explainer. A loaded tree's held-out states never include its
training rows (:mod:`xaiframe_lmt.heldout`). With ``on_policy`` the tree is
fitted where the agent goes (:mod:`xaiframe_lmt.on_policy`).

Time budget: ``time_budget_s`` (seconds, or ``"auto"`` = the domain's control
period) changes nothing in the answer, a tree look-up being microseconds:
the explanation only reports it (``time_budget_s``, ``elapsed_s``,
``budget_met`` and ``quality = {"in_budget"}``, see :mod:`xaiframe.core.budget`),
so every built-in answers the same questions about its deadline.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np

from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.budget import (Deadline, budget_extras, check_budget_param, control_period_of, resolve_budget,
                                  within_budget)
from xaiframe.core.explainer import (Explainer, ExplainerTags, FitData, check_bool_param, check_choice_param,
                                     check_int_param, check_number_param, check_path_param, check_seed_param)
from xaiframe.core.explanation import AttributionExplanation
from xaiframe.core.jit import warm_kernels
from xaiframe.core.limits import MAX_ITERATIONS, MAX_JOBS, MAX_LEAVES, MAX_SAMPLES, MAX_TREES
from xaiframe.plugins import get_environment

from .attributions import CompiledTree, FeatureGroups, StateKernel, explain_packed
from .fidelity import fidelity_table, format_fidelity
from .heldout import decode_row_hashes, drop_training_rows, encode_row_hashes, held_out_rng, row_hashes
from .iterative import build_iteratively
from .ofs import check_feature_items, check_ofs_spec, parse_ofs, resolve_features
from .on_policy import build_on_policy, check_on_policy, resolve_on_policy
from .param_checks import (MAX_OUTPUT_WEIGHT, MIN_OUTPUT_WEIGHT, check_extra_states, check_feature_groups,
                           check_output_weights)
from .rules import leaf_function_text
from .serialize import check_tree_file, load_tree, save_tree
from .shipped import (agent_fingerprint, env_lmt_defaults, find_shipped_tree, fingerprint_matches, json_roundtrip,
                      same_value)
from .tree import MAX_THRESHOLDS, LinearModelTree

__all__ = ["LMTExplainer", "SHIPPED_TREE_DIR", "TREE_AFFECTING_PARAMS", "MAX_EXTRA_COPIES", "MIN_OUTPUT_WEIGHT",
           "MAX_OUTPUT_WEIGHT", "agent_fingerprint", "fingerprint_matches", "json_roundtrip", "shipped_tree"]

SHIPPED_TREE_DIR = Path(__file__).parent / "trees"
#: parameters that change which tree ``fit`` builds (the shipped tree must match them)
TREE_AFFECTING_PARAMS = ("max_leaves", "min_samples_leaf", "n_samples", "ofs", "exclude_features", "iterations",
                         "n_trees", "random_state", "n_thresholds", "n_thresholds_psv", "jitter", "multi_output",
                         "trajectory_fraction", "test_fraction", "output_weights", "on_policy")
#: the parameters a shipped tree must match: all of those but ``random_state``. A shipped tree was built with its
#: own seed (in its metadata) and stands for the agent whatever seed a run uses; ``use_shipped=False`` builds one
#: from ``random_state`` (for docking an on-policy build of minutes)
SHIPPED_MATCH_PARAMS = tuple(k for k in TREE_AFFECTING_PARAMS if k != "random_state")
#: share of trajectory states in the fidelity test set, whatever the training mix (Paper D §5.2: 80 % random)
TEST_TRAJECTORY_SHARE = 0.2
#: most times one extra state may be counted (itself plus neighbours or copies)
MAX_EXTRA_COPIES = 10_000


def _test_trajectory_count(n_random: int) -> int:
    return int(round(n_random * TEST_TRAJECTORY_SHARE / (1.0 - TEST_TRAJECTORY_SHARE)))


class LMTExplainer(Explainer):
    """Linear model tree surrogate; attributions from the leaf functions (Paper A eq. 8, Paper C eq. 11-12).

    Parameters: ``tree_path`` (load a saved tree instead of fitting),
    ``max_leaves``, ``min_samples_leaf``, ``n_samples`` (random states drawn
    with ``sample_states``; trajectory states are added on top to make up
    ``trajectory_fraction`` of the training data; the test data is always 80 %
    random, 20 % trajectory), ``ofs`` (ordered feature
    splitting, feature names allowed, see ``xaiframe_lmt.ofs``),
    ``exclude_features``, ``iterations`` (Algorithm 2 rounds; 1 = build once),
    ``n_trees`` (seeded trees, best on validation kept), ``n_jobs``,
    ``random_state``, ``feature_groups`` (``{"Distance": ["x~", "y~"]}``),
    ``n_thresholds`` / ``n_thresholds_psv`` (``T_s`` / ``T_psv``), ``jitter``,
    ``multi_output`` (``"joint"`` / ``"separate"``), ``test_fraction``
    (held-out test states relative to ``n_samples``), ``output_weights``
    (``{"a2": 4, ...}`` or one number per output: that output's share of the
    joint split loss; unnamed outputs weigh 1), ``clip_to_action_range``
    (predictions clipped to the environment's action bounds, default on),
    ``use_shipped`` (allow the shipped tree for default parameters, at any ``random_state``), ``progress``;
    ``extra_states`` (states added to the training data, labelled by the black
    box: the untrusted states of a run, see ``xaiframe_lmt.repair``), each
    counted ``extra_copies`` times: itself plus ``extra_copies - 1`` neighbours
    drawn around it with a standard deviation of ``extra_radius`` times each
    used feature's spread over the random training states (exact copies when
    ``extra_radius`` is 0); ``time_budget_s`` (None, seconds or ``"auto"``: the
    explanation reports elapsed time against it; read at explain time);
    ``on_policy`` (None/False: off; True or a mapping of
    ``xaiframe_lmt.on_policy.OnPolicySpec`` fields: the trajectory rows of the
    training data are replaced by the agent's own and perturbed rollouts, with
    refinement rounds where the tree misses on them; needs an environment; the
    ``n_samples`` random states stay; ``training_provenance_`` and
    ``on_policy_`` record where every row came from).

    ``validate_params()`` checks every parameter before any work: counts are
    integers within ``xaiframe.core.limits`` (``max_leaves`` 1..``MAX_LEAVES``,
    ``min_samples_leaf`` and ``n_samples`` 1..``MAX_SAMPLES``, ``iterations``
    1..``MAX_ITERATIONS``, ``n_trees`` 1..``MAX_TREES``, ``n_jobs`` None or a
    non-zero integer within ±``MAX_JOBS``), ``n_thresholds`` /
    ``n_thresholds_psv`` 2..``xaiframe_lmt.tree.MAX_THRESHOLDS``, ``jitter`` in
    [0, 0.5], the fractions in [0, 1), ``random_state`` None or 0..2**32 - 1,
    output weights in [``MIN_OUTPUT_WEIGHT``, ``MAX_OUTPUT_WEIGHT``], flags
    true/false, ``multi_output`` a known mode, ``tree_path`` an existing file,
    and ``ofs`` / ``exclude_features`` / ``feature_groups`` / ``output_weights``
    well formed, ``time_budget_s`` None, ``"auto"`` or a number in (0, 3600]. Whether the names in them exist is checked in ``fit``.
    """

    name: ClassVar[str] = "lmt"
    tags: ClassVar[ExplainerTags] = ExplainerTags(kind="attribution", surrogate=True, model_agnostic=True,
                                                   deterministic=True, efficiency=False, light=True)

    def __init__(self, tree_path: str | None = None, max_leaves: int = 128, min_samples_leaf: int = 20,
                 n_samples: int = 40_000, ofs: Any = None, exclude_features: Sequence[str] | None = None,
                 iterations: int = 1, n_trees: int = 1, n_jobs: int | None = 1, random_state: int | None = 0,
                 feature_groups: Mapping[str, Sequence[str]] | None = None, n_thresholds: int = 64,
                 n_thresholds_psv: int = 16, jitter: float = 0.02, multi_output: str = "joint",
                 trajectory_fraction: float = 0.2, test_fraction: float = 0.2,
                 output_weights: Mapping[str, float] | Sequence[float] | None = None,
                 clip_to_action_range: bool = True, use_shipped: bool = True, progress: bool = False,
                 extra_states: Any = None, extra_copies: int = 1, extra_radius: float = 0.0,
                 time_budget_s: float | str | None = None, on_policy: bool | Mapping[str, Any] | None = None) -> None:
        self.tree_path = tree_path
        self.max_leaves = max_leaves
        self.min_samples_leaf = min_samples_leaf
        self.n_samples = n_samples
        self.ofs = ofs
        self.exclude_features = exclude_features
        self.iterations = iterations
        self.n_trees = n_trees
        self.n_jobs = n_jobs
        self.random_state = random_state
        self.feature_groups = feature_groups
        self.n_thresholds = n_thresholds
        self.n_thresholds_psv = n_thresholds_psv
        self.jitter = jitter
        self.multi_output = multi_output
        self.trajectory_fraction = trajectory_fraction
        self.test_fraction = test_fraction
        self.output_weights = output_weights
        self.clip_to_action_range = clip_to_action_range
        self.use_shipped = use_shipped
        self.progress = progress
        self.extra_states = extra_states
        self.extra_copies = extra_copies
        self.extra_radius = extra_radius
        self.time_budget_s = time_budget_s
        self.on_policy = on_policy

    # ------------------------------------------------------------ params
    def _validate_params(self) -> None:
        check_path_param(self.tree_path, "tree_path")
        check_tree_file(self.tree_path, "tree_path")
        check_int_param(self.max_leaves, "max_leaves", 1, MAX_LEAVES)
        check_int_param(self.min_samples_leaf, "min_samples_leaf", 1, MAX_SAMPLES)
        check_int_param(self.n_samples, "n_samples", 1, MAX_SAMPLES)
        check_ofs_spec(self.ofs, "ofs")
        if self.exclude_features is not None:
            check_feature_items(self.exclude_features, "exclude_features")
        check_int_param(self.iterations, "iterations", 1, MAX_ITERATIONS)
        check_int_param(self.n_trees, "n_trees", 1, MAX_TREES)
        if self.n_jobs is not None:
            check_int_param(self.n_jobs, "n_jobs", -MAX_JOBS, MAX_JOBS)
            if self.n_jobs == 0:
                raise ValueError("n_jobs must be None or a non-zero integer (joblib: -1 = every core), got 0")
        check_seed_param(self.random_state)
        if self.feature_groups is not None:
            check_feature_groups(self.feature_groups)
        check_int_param(self.n_thresholds, "n_thresholds", 2, MAX_THRESHOLDS)
        check_int_param(self.n_thresholds_psv, "n_thresholds_psv", 2, MAX_THRESHOLDS)
        check_number_param(self.jitter, "jitter", 0.0, 0.5)
        check_choice_param(self.multi_output, "multi_output", ("joint", "separate"))
        check_number_param(self.trajectory_fraction, "trajectory_fraction", 0.0, 1.0, high_open=True)
        check_number_param(self.test_fraction, "test_fraction", 0.0, 1.0, high_open=True)
        check_output_weights(self.output_weights)
        for name in ("clip_to_action_range", "use_shipped", "progress"):
            check_bool_param(getattr(self, name), name)
        check_extra_states(self.extra_states)
        check_int_param(self.extra_copies, "extra_copies", 1, MAX_EXTRA_COPIES)
        check_number_param(self.extra_radius, "extra_radius", 0.0, 1.0)
        check_budget_param(self.time_budget_s)
        check_on_policy(self.on_policy)
        if self.on_policy not in (None, False) and int(self.iterations) > 1:
            raise ValueError("on_policy has its own refinement rounds (on_policy={'rounds': N}); use iterations=1 "
                             "with it")
        if self.extra_states is not None:
            n = len(self.extra_states)
            if n * int(self.extra_copies) > MAX_SAMPLES:
                raise ValueError(f"extra_states: {n:,} states x extra_copies {self.extra_copies:,} exceed "
                                 f"{MAX_SAMPLES:,} training states")
            if self.tree_path is not None:
                raise ValueError("extra_states are training data for a tree to build; they cannot be used with "
                                 "tree_path (a loaded tree is not rebuilt)")

    def _validate_names(self, feature_names: tuple[str, ...], output_names: tuple[str, ...]) -> None:
        excl = resolve_features(self.exclude_features or [], feature_names, "exclude_features")
        if len(set(excl)) >= len(feature_names):
            raise ValueError(f"exclude_features leaves no feature to build on (features: {', '.join(feature_names)})")
        parse_ofs(self.ofs, feature_names, excl)
        if self.feature_groups is not None:
            FeatureGroups(self.feature_groups, tuple(feature_names))
        w = self._weights_for(output_names)
        if w is not None and len(w) != len(output_names):
            raise ValueError(f"output_weights has {len(w)} weights for {len(output_names)} outputs "
                             f"({', '.join(output_names)})")

    def _weights_for(self, output_names: Sequence[str]) -> list[float] | None:
        w = self.output_weights
        if w is None:
            return None
        if isinstance(w, Mapping):
            unknown = sorted(set(map(str, w)) - set(output_names))
            if unknown:
                raise ValueError(f"lmt: output_weights names unknown outputs {unknown}; outputs: {list(output_names)}")
            return [float(w.get(o, 1.0)) for o in output_names]
        return list(w)

    def make_tree(self, feature_names: Sequence[str], output_names: Sequence[str], seed: int | None,
                  output_bounds: tuple[Any, Any] | None = None) -> LinearModelTree:
        """The unfitted builder with this explainer's tree parameters."""
        return LinearModelTree(output_weights=self._weights_for(output_names), output_bounds=output_bounds,
                               max_leaves=self.max_leaves, min_samples_leaf=self.min_samples_leaf,
                               n_thresholds=self.n_thresholds, n_thresholds_psv=self.n_thresholds_psv,
                               jitter=self.jitter, ofs=self.ofs, exclude_features=self.exclude_features,
                               multi_output=self.multi_output, n_trees=self.n_trees, n_jobs=self.n_jobs,
                               feature_names=feature_names, output_names=output_names, random_state=seed,
                               progress=self.progress)

    def _default_params(self, env_name: str | None = None) -> bool:
        """Whether the tree-affecting parameters are the defaults: the environment's own LMT defaults
        (``EnvSpec.defaults_for``) over this class's, as ``compare --env`` builds it."""
        defaults = type(self)(**env_lmt_defaults(env_name, type(self))).get_params()
        mine = self.get_params()
        return all(same_value(json_roundtrip(mine[k]), json_roundtrip(defaults[k])) for k in SHIPPED_MATCH_PARAMS)

    # --------------------------------------------------------------- data
    def _datasets(self, black_box: BlackBox, data: FitData, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Train / validation / test states (random + trajectory mix) labelled by the black box."""
        dom = data.domain
        n_rand = int(self.n_samples)
        traj = data.trajectory_states
        traj = np.zeros((0, black_box.n_features)) if traj is None else np.atleast_2d(np.asarray(traj, dtype=np.float64))
        # the last test_fraction of the trajectory states (later episodes) is held out for testing
        n_traj_test = int(round(len(traj) * self.test_fraction)) if len(traj) > 1 else 0
        traj_train, traj_test = traj[:len(traj) - n_traj_test], traj[len(traj) - n_traj_test:]
        frac = float(self.trajectory_fraction)
        want = int(round(n_rand * frac / (1.0 - frac))) if frac > 0 else 0
        if len(traj_train) > want:
            traj_train = traj_train[np.sort(rng.choice(len(traj_train), want, replace=False))]
        X_train = np.concatenate([np.atleast_2d(dom.sample_states(n_rand, rng)), traj_train])
        n_test = max(1, int(round(n_rand * self.test_fraction))) if self.test_fraction > 0 else max(1, n_rand // 5)
        want_t = _test_trajectory_count(n_test) if frac > 0 else 0
        if len(traj_test) > want_t:
            traj_test = traj_test[np.sort(rng.choice(len(traj_test), want_t, replace=False))]
        X_test = np.concatenate([np.atleast_2d(dom.sample_states(n_test, rng)), traj_test])
        out = {"X_train": X_train, "X_test": X_test}
        if self.iterations > 1 or self.n_trees > 1:
            out["X_val"] = np.atleast_2d(dom.sample_states(n_test, rng))
        for k in list(out):
            out["Y" + k[1:]] = black_box(out[k])
        return out

    # ---------------------------------------------------------------- fit
    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        rng = np.random.default_rng(self.random_state)
        fn, on = black_box.feature_names, black_box.output_names
        self._weights_for(on)  # unknown output names fail before any work
        bounds = self._action_bounds(data.domain, len(on))
        self.source_ = "fitted"
        self.shipped_skipped_: str | None = None
        self.history_ = []
        self.n_extra_ = 0
        self.n_test_dropped_ = 0
        self.on_policy_: dict[str, Any] | None = None
        self.training_provenance_: dict[str, np.ndarray] | None = None
        tree = None
        if self.tree_path is not None:
            tree, meta = load_tree(self.tree_path, with_metadata=True)
            self.source_ = "loaded"
        elif (self.use_shipped and data.env_name and self.extra_states is None
              and self._default_params(data.env_name)):
            tree, meta = self._shipped(black_box, data)
        if tree is not None:
            if tuple(tree.feature_names_) != fn or tuple(tree.output_names_) != on:
                raise ValueError(f"lmt: tree {self.tree_path or self.shipped_path_} has features "
                                 f"{tree.feature_names_} -> {tree.output_names_}, but the black box has {fn} -> {on}")
            self.tree_metadata_ = meta
            sets = self._datasets_test_only(black_box, data, meta)
            self.training_rows_ = meta.get("training_rows")
        else:
            self.tree_metadata_ = {}
            sets = self._datasets(black_box, data, rng)
            seed = None if self.random_state is None else int(self.random_state)
            n_rand = int(self.n_samples)
            spec = resolve_on_policy(self.on_policy)
            if spec is not None:  # on-policy rows take the trajectory rows' place (those stay test states)
                sets["X_train"], sets["Y_train"] = sets["X_train"][:n_rand], sets["Y_train"][:n_rand]
            if self.extra_states is not None:
                # drawn after (and apart from) the training and test states, so those are the same as without extras
                X_e = self._extra_training_states(black_box, sets["X_train"][:n_rand], fn)
                sets["X_train"] = np.concatenate([sets["X_train"], X_e])
                sets["Y_train"] = np.concatenate([sets["Y_train"], black_box(X_e)])
                self.n_extra_ = int(len(X_e))
            # rows a caller could hand in again as trajectory states: their hashes keep a reload's held-out set clean
            # (on-policy rows need none: their episode seeds lie in a range no run or fit episode uses)
            self.training_rows_ = encode_row_hashes(sets["X_train"][n_rand:])
            if spec is not None:
                env = self._rollout_env(data)
                frozen = resolve_features(self.exclude_features or [], fn, "exclude_features")
                res = build_on_policy(black_box, env, lambda: self.make_tree(fn, on, seed, bounds), spec, seed,
                                      sets["X_train"], sets["Y_train"], frozen=frozen, progress=self.progress)
                tree = res.tree
                self.history_ = res.history
                self.best_iteration_ = res.best_round
                self.training_provenance_ = {"kind": res.data.kind, "seed": res.data.seed, "step": res.data.step,
                                             "row_hash": row_hashes(res.data.X)}
                self.on_policy_ = {"spec": res.spec, "best_round": res.best_round, "rows": res.data.summary()}
                sets["X_train"] = res.data.X
            elif self.iterations > 1:
                env = None
                if data.env_name:
                    try:
                        env = get_environment(data.env_name).make_env()
                    except Exception:  # noqa: BLE001 - rollouts are optional
                        env = None
                res = build_iteratively(black_box, data.domain, lambda: self.make_tree(fn, on, seed, bounds),
                                        sets["X_train"], sets["Y_train"], sets["X_val"], sets["Y_val"],
                                        int(self.iterations), max(1, int(self.n_samples) // 4), rng, env=env,
                                        rollouts=3 if env is not None else 0, progress=self.progress)
                tree = res.best
                self.history_ = [vars(r) for r in res.history]
                self.best_iteration_ = res.best_iteration
            elif self.n_trees > 1:
                tree = self.make_tree(fn, on, seed, bounds).fit(sets["X_train"], sets["Y_train"], sets["X_val"],
                                                                sets["Y_val"])
            else:
                tree = self.make_tree(fn, on, seed, bounds).fit(sets["X_train"], sets["Y_train"])
        tree.set_params(output_bounds=bounds)  # a loaded tree follows this explainer's setting too
        self.tree_model_ = tree
        self.n_train_ = int(len(sets.get("X_train", ())))
        dom = data.domain
        self.fidelity_ = fidelity_table(sets["Y_test"], tree.predict(sets["X_test"]), on, dom.action_low,
                                        dom.action_high, tree.structure())
        self._test = (sets["X_test"], sets["Y_test"], np.asarray(dom.action_low), np.asarray(dom.action_high))
        self.control_period_s_ = control_period_of(dom)
        self._compile()

    @property
    def test_states_(self) -> np.ndarray:
        """The held-out states the fidelity table was measured on (for a loaded tree: never its training rows)."""
        self._check_fitted()
        return self._test[0]

    def test_fidelity(self, tree: LinearModelTree) -> dict[str, Any]:
        """Fidelity of another tree (e.g. the one before a repair) on this explainer's held-out test states."""
        self._check_fitted()
        X, Y, low, high = self._test
        return fidelity_table(Y, tree.predict(X), self.output_names_, low, high, tree.structure())

    def _extra_training_states(self, black_box: BlackBox, X_random: np.ndarray, fn: Sequence[str]) -> np.ndarray:
        """``extra_states`` checked against the black box's features, each with ``extra_copies - 1`` copies or neighbours."""
        X = validate_states(self.extra_states, fn, what="extra_states")
        k = int(self.extra_copies)
        if k == 1:
            return X
        reps = np.repeat(X, k - 1, axis=0)
        radius = float(self.extra_radius)
        if radius > 0:
            # the jitter's own stream: the random training/test states do not depend on it
            rng = np.random.default_rng([0 if self.random_state is None else int(self.random_state), 7_001])
            scale = radius * X_random.std(axis=0)
            excl = resolve_features(self.exclude_features or [], fn, "exclude_features")
            scale[list(excl)] = 0.0  # features the tree never uses keep their value (e.g. a contact flag)
            reps = reps + rng.normal(size=reps.shape) * scale
            reps = np.clip(reps, np.minimum(X_random.min(axis=0), X.min(axis=0)),
                           np.maximum(X_random.max(axis=0), X.max(axis=0)))
        return np.concatenate([X, reps])

    def _action_bounds(self, domain: Any, n_outputs: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The environment's action range when clipping is on and the domain declares one."""
        if not self.clip_to_action_range:
            return None
        low, high = getattr(domain, "action_low", None), getattr(domain, "action_high", None)
        if low is None or high is None:
            return None
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        if low.shape != (n_outputs,) or high.shape != (n_outputs,):
            return None
        return low, high

    def _datasets_test_only(self, black_box: BlackBox, data: FitData, meta: Mapping[str, Any]
                            ) -> dict[str, np.ndarray]:
        """Held-out states of a loaded tree: never its training rows (see :mod:`xaiframe_lmt.heldout`).

        Random states from the held-out stream (not ``default_rng(random_state)``, which a build draws its
        training states from); trajectory states from the last ``test_fraction`` of the given ones (the part a
        build holds out), minus any row whose hash the tree's ``training_rows`` metadata lists.
        """
        rng = held_out_rng(self.random_state)
        n_test = max(1, int(round(int(self.n_samples) * (self.test_fraction or 0.2))))
        X = [np.atleast_2d(data.domain.sample_states(n_test, rng))]
        self.n_test_dropped_ = 0
        if data.trajectory_states is not None and len(data.trajectory_states):
            traj = np.atleast_2d(np.asarray(data.trajectory_states, dtype=np.float64))
            n_tail = int(round(len(traj) * (self.test_fraction or 0.2))) if len(traj) > 1 else len(traj)
            traj = traj[len(traj) - n_tail:]
            rows = meta.get("training_rows")
            try:
                hashes = decode_row_hashes(rows) if rows is not None else None
            except ValueError as exc:
                raise ValueError(f"lmt: tree {self.tree_path or self.shipped_path_}: {exc}") from None
            traj, self.n_test_dropped_ = drop_training_rows(traj, hashes)
            want = _test_trajectory_count(n_test) if self.trajectory_fraction > 0 else 0
            if len(traj) > want:
                traj = traj[np.sort(rng.choice(len(traj), want, replace=False))]
            X.append(traj)
        X_test = np.concatenate(X)
        return {"X_test": X_test, "Y_test": black_box(X_test)}

    def _rollout_env(self, data: FitData) -> Any:
        """An environment to roll the agent in for ``on_policy``: the fit domain when it is one, else a new one."""
        dom = data.domain
        if all(hasattr(dom, a) for a in ("reset", "step", "unscale_action", "action_low", "action_high")):
            return dom
        if data.env_name:
            try:
                return get_environment(data.env_name).make_env()
            except Exception as exc:  # noqa: BLE001 - named below
                raise ValueError(f"lmt: on_policy needs an environment to roll the agent in; {data.env_name!r} "
                                 f"gave none ({exc})") from None
        raise ValueError("lmt: on_policy needs an environment to roll the agent in: fit on an environment "
                         "(FitData(domain=env)) or name one (FitData(env_name=...))")

    def _shipped(self, black_box: BlackBox, data: FitData) -> tuple[LinearModelTree | None, dict[str, Any]]:
        tree, meta, path, why = find_shipped_tree(SHIPPED_TREE_DIR, data.env_name, self.get_params(),
                                                  SHIPPED_MATCH_PARAMS, black_box, self.name)
        if why is not None:
            # said, not silent: building instead can take minutes (docking's tree: 12 of them)
            self.shipped_skipped_ = f"{path}: not used, {why}; building a tree instead"
            warnings.warn(f"{self.name}: the shipped tree {self.shipped_skipped_}", UserWarning, stacklevel=2)
        if tree is None:
            return None, {}
        self.source_ = "shipped"
        self.shipped_path_ = str(path)
        return tree, meta

    def _compile(self) -> None:
        tree = self.tree_model_
        self.trees_ = list(tree.trees_)
        self._joint = tree.tree_ is not None
        self._compiled = [CompiledTree(t, tree.feature_names_) for t in self.trees_]
        self._groups = FeatureGroups(self.feature_groups, tree.feature_names_) if self.feature_groups else None
        self._n_features = len(tree.feature_names_)
        b = tree.bounds()  # writable float64 copies: the kernel takes them as they are, every call
        self._bounds = None if b is None else (np.array(b[0], dtype=np.float64), np.array(b[1], dtype=np.float64))
        self._packed: Any = None  # the trees packed for the kernels, on first use (that imports numba)
        # the kernels compile (or load) now, at fit/load, not in the first explanation the runner or live mode records
        warm_kernels(lambda w: explain_packed(self._packed_trees(), w, self._bounds, denominators=True),
                     np.zeros((1, self._n_features)))
        self._state = StateKernel(self._packed_trees(), self._bounds, self._groups)  # the per-step call
        warm_kernels(self._state, np.zeros((1, self._n_features)))

    def _packed_trees(self) -> Any:
        if self._packed is None:
            from .attribution_kernels import pack_trees  # lazy: numba, when the tree is fitted or loaded, not at start-up

            self._packed = pack_trees(self.trees_)
        return self._packed

    # ----------------------------------------------------------- explain
    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        if self.time_budget_s is None:
            return self._explain_tree(x)
        budget = resolve_budget(self.time_budget_s, self.control_period_s_)
        if budget is None:
            return self._explain_tree(x)
        deadline = Deadline(budget)
        expl = self._explain_tree(x)
        elapsed = deadline.elapsed()
        met = within_budget(budget, elapsed)
        expl.extras.update(budget_extras(budget, elapsed, met, {"in_budget": bool(elapsed <= budget)}))
        return expl

    def _explain_tree(self, x: np.ndarray) -> AttributionExplanation:
        # one compiled call on the row: the same bits as explain_arrays/explain_batch (see attribution_kernels)
        W, b, I, pred, comb, g_att, g_comb, flags = self._state(x[None])
        T, O = len(self.trees_), len(b)
        if flags[-1]:  # sum |w x| overflowed (or is NaN)
            raise ValueError(_overflow_message(x))
        if self._joint:
            leaf_out: Any = flags[0]
            path: Any = self._compiled[0].path(leaf_out)
        else:
            leaf_out = flags[:T]
            path = [ct.path(lf) for ct, lf in zip(self._compiled, leaf_out)]
        extras: dict[str, Any] = {"leaf": leaf_out, "path": path, "coef": W, "intercept": b, "combined": comb,
                                  "constant_leaf": [v != 0 for v in flags[T:T + O]],
                                  "zero_attribution": [v != 0 for v in flags[T + O:T + 2 * O]],
                                  "saturated": [v != 0 for v in flags[T + 2 * O:T + 3 * O]],
                                  "prediction_source": "lmt"}
        if self._groups is not None:
            extras["groups"] = {"names": list(self._groups.names), "attributions": g_att, "combined": g_comb}
        return AttributionExplanation(self.name, x, I, b, self.feature_names_, self.output_names_,
                                      prediction=pred, extras=extras)

    def explain_arrays(self, X: Any) -> dict[str, np.ndarray]:
        """Vectorised explanation of many states as arrays (leaf, prediction, attributions, combined, ...)."""
        self._check_fitted()
        arr = validate_states(X, self.feature_names_)
        out = explain_packed(self._packed_trees(), arr, self._bounds)
        if self._groups is not None:
            out["group_attributions"] = self._groups.apply(out["attributions"])
            out["group_combined"] = self._groups.apply_combined(out["combined"])
        return out

    def explain_batch(self, X: Any) -> list[AttributionExplanation]:
        """Explain each row of ``X``: the tree work is vectorised, then one record per state."""
        self._check_fitted()
        arr = validate_states(X, self.feature_names_)
        budget = resolve_budget(self.time_budget_s, self.control_period_s_)
        deadline = Deadline(budget)
        a = explain_packed(self._packed_trees(), arr, self._bounds, denominators=True)
        # the records are built from these arrays: one vectorised finiteness check stands for explain()'s per record
        finite = (np.isfinite(a["attributions"]).all(axis=(1, 2)) & np.isfinite(a["base_values"]).all(axis=1)
                  & np.isfinite(a["prediction"]).all(axis=1))
        overflow = ~(a["denominator"] < _INF).all(axis=1)  # as explain(): sum |w x| overflowed (or is NaN)
        if overflow.any():
            raise ValueError(_overflow_message(arr[int(np.flatnonzero(overflow)[0])]))
        leaves = a["leaf"].tolist()
        sats = a["saturated"].tolist()
        consts = a["constant_leaf"].tolist()
        zeros = a["zero_attribution"].tolist()
        if self._groups is not None:
            g_att = self._groups.apply(a["attributions"])
            g_comb = self._groups.apply_combined(a["combined"])
            g_names = list(self._groups.names)
        out = []
        for i in range(len(arr)):
            if self._joint:
                leaf: Any = leaves[i][0]
                path: Any = self._compiled[0].path(leaf)
            else:
                leaf = leaves[i]
                path = [ct.path(v) for ct, v in zip(self._compiled, leaf)]
            extras: dict[str, Any] = {
                "leaf": leaf, "path": path, "coef": a["coef"][i], "intercept": a["base_values"][i],
                "combined": a["combined"][i], "constant_leaf": consts[i], "zero_attribution": zeros[i],
                "saturated": sats[i], "prediction_source": "lmt"}
            if self._groups is not None:
                extras["groups"] = {"names": list(g_names), "attributions": g_att[i], "combined": g_comb[i]}
            out.append(AttributionExplanation(self.name, arr[i], a["attributions"][i], a["base_values"][i],
                                              self.feature_names_, self.output_names_, prediction=a["prediction"][i],
                                              extras=extras))
            if not finite[i]:
                self._checked(out[-1])  # raises ValueError("lmt: ...") naming the problem
        if budget is not None and out:
            each = deadline.elapsed() / len(out)  # the vectorised work shared evenly: each record's own time
            met = within_budget(budget, each)
            for e in out:
                e.extras.update(budget_extras(budget, each, met, {"in_budget": bool(each <= budget)}))
        return out

    # ------------------------------------------------------------- saving
    def save_fitted(self, path_prefix: Path | str) -> dict[str, Any]:
        """Write the fitted tree to ``f"{path_prefix}.tree.json"``; return ``{"tree_path": ..., ...}`` to reload it.

        Works for built, loaded and shipped trees alike (the file is a copy, so
        a run folder holds everything it needs). Passing the returned
        parameters back (over this explainer's others) loads the tree instead
        of building it: ``fit`` then needs no trajectory states and only
        labels the fidelity test states; explanations are bit-for-bit the
        same (the JSON floats round-trip exactly). The returned dict also
        carries the settings that change explanations of a loaded tree
        (``clip_to_action_range``, ``feature_groups``), so a reload from it
        alone over the environment's defaults is equivalent.
        """
        self._check_fitted()
        path = Path(f"{path_prefix}.tree.json")
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"saved_by": f"{type(self).__name__}.save_fitted", "source": self.source_,
                "explainer_params": {k: json_roundtrip(v) for k, v in self.get_params().items()},
                "fidelity": self.fidelity_, "n_train": self.n_train_, "history": self.history_}
        if self.training_rows_ is not None:
            meta["training_rows"] = self.training_rows_
        if self.on_policy_ is not None:
            meta["on_policy"] = self.on_policy_
        if self.tree_metadata_:
            meta["original_metadata"] = {k: v for k, v in self.tree_metadata_.items()
                                         if k not in ("agent_fingerprint", "training_rows")}
        save_tree(path, self.tree_model_, metadata=meta)
        out: dict[str, Any] = {"tree_path": str(path), "clip_to_action_range": bool(self.clip_to_action_range)}
        if self.feature_groups is not None:
            groups = json_roundtrip(self.feature_groups)
            if isinstance(groups, dict):
                out["feature_groups"] = groups
        if self.time_budget_s is not None:
            out["time_budget_s"] = self.time_budget_s
        return out

    # ---------------------------------------------------------- reporting
    def summary_extras(self) -> dict[str, Any]:
        self._check_fitted()
        info: dict[str, Any] = {"source": self.source_, "n_train": self.n_train_}
        if self.source_ == "loaded":
            info["path"] = str(self.tree_path)
        elif self.source_ == "shipped":
            info["path"] = self.shipped_path_
        else:
            info["fit_time_s"] = float(getattr(self.tree_model_, "fit_time_s_", float("nan")))
        if self.shipped_skipped_:
            info["shipped_skipped"] = self.shipped_skipped_
        if self.history_:
            info["iterations"] = self.history_
        if self.on_policy_ is not None:
            info["on_policy"] = self.on_policy_
        if self.n_test_dropped_:
            info["held_out_rows_dropped"] = self.n_test_dropped_  # trajectory rows the loaded tree was trained on
        return {"fidelity": self.fidelity_, "tree": info}

    def surrogate_black_box(self) -> BlackBox:
        """The tree as a BlackBox, so it can drive the system itself (``evaluate-agent --driver lmt``)."""
        self._check_fitted()
        return BlackBox.from_callable(self.tree_model_.predict, self.feature_names_, self.output_names_, name="LMT")

    def fidelity_text(self) -> str:
        self._check_fitted()
        return format_fidelity(self.fidelity_)

    @staticmethod
    def format_explanation(expl: AttributionExplanation, env: Any = None) -> str:
        """Developer view of one explanation: state, path, leaf functions and attributions."""
        ex = expl.extras
        lines = ["state: " + ", ".join(f"{f}={v:.4g}" for f, v in zip(expl.feature_names, expl.state))]
        paths = ex["path"] if isinstance(ex["leaf"], list) else [ex["path"]]
        leaves = ex["leaf"] if isinstance(ex["leaf"], list) else [ex["leaf"]]
        for lf, path in zip(leaves, paths):
            steps = " -> ".join(f"{s['feature']} {'<=' if s['went_left'] else '>'} {s['threshold']:.4g}" for s in path)
            lines.append(f"leaf {lf}: root -> {steps or '(root is the leaf)'}")
        for o, name in enumerate(expl.output_names):
            lines.append(leaf_function_text(np.asarray(ex["coef"])[o], float(expl.base_values[o]), expl.feature_names,
                                            name, 4) + f"   (= {expl.prediction[o]:.4g}"
                         + (", clipped to the action range)" if ex.get("saturated", [False] * (o + 1))[o] else ")"))
            if ex["constant_leaf"][o]:
                lines.append(f"  {name}: constant leaf function - no feature attribution")
            else:
                lines.append(f"  {name} attributions: " + ", ".join(
                    f"{f} {v:+.3f}" for f, v in zip(expl.feature_names, expl.attributions[o])))
        lines.append("combined (eq. 12): " + ", ".join(f"{f} {v:.3f}" for f, v in zip(expl.feature_names, ex["combined"])))
        if "groups" in ex:
            lines.append("groups: " + ", ".join(f"{g} {v:.3f}" for g, v in zip(ex["groups"]["names"],
                                                                              ex["groups"]["combined"])))
        return "\n".join(lines)


def shipped_tree(env_name: str | None, black_box: BlackBox) -> tuple[LinearModelTree | None, str | None]:
    """The tree ``compare --env ENV`` gives ``lmt`` for this agent, when the environment ships one that fits:
    built with the environment's LMT defaults for this agent (its fingerprint). ``(tree, None)``, or ``(None,
    why)``: ``why`` says what does not fit, ``None`` when the environment ships no tree. Other explainers that
    search a tree (``cfe``) use it to work on the same tree as ``lmt``."""
    params = LMTExplainer(**env_lmt_defaults(env_name, LMTExplainer)).get_params()
    tree, _meta, path, why = find_shipped_tree(SHIPPED_TREE_DIR, env_name, params, SHIPPED_MATCH_PARAMS, black_box)
    return tree, (None if why is None else f"{path}: {why}")


_INF = float("inf")


def _overflow_message(x: np.ndarray) -> str:
    state = ", ".join(f"{v:.3g}" for v in np.asarray(x).tolist()[:12])
    return (f"lmt: the leaf function overflows at the state ({state}): its terms w_f x_f exceed the float range, so "
            "eq. 8 has no finite attributions there (the state is far outside anything the tree was built on)")


