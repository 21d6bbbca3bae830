"""Kernel SHAP on a k-means summarised background (Paper B §3.3; SPEC §4).

Two backends compute the same attributions. ``backend="native"`` (the default) is xaiframe's own Kernel SHAP
(:mod:`xaiframe_shap.sampled`): when every coalition fits ``nsamples`` the exact weighted least-squares
solution, a fixed linear map of the coalition values precomputed at fit, applied to the outputs of *one*
batched black-box call (every coalition row with every background centre; ``f(x)`` is a one-row call, as in
shap, since a float32 model's output for a row may change in the last bit with its batch); the same values as shap's full enumeration (tested to 1e-9 relative). Otherwise
the estimator of :mod:`xaiframe_shap.estimators` that measured best per black-box row
(:func:`~xaiframe_shap.estimators.default_estimator`: each background centre's game on its own paired,
size-stratified draw without replacement, with the cubic regression adjustment and the centre's null players
(features equal to ``x``'s) left out; ``nsamples × n_background`` black-box rows, seeded per state as below;
see docs/benchmarks.md, "Shapley estimators per black-box row").
``backend="shap"`` is the ``shap.KernelExplainer`` wrapper described next, kept as the reference. Feature
selection (``l1_reg`` other than false) is shap's own: with it the native backend hands the explanation to
shap (``extras["backend"]`` says which one ran).

``shap.KernelExplainer`` estimates Shapley values by a weighted linear
regression over feature coalitions, "removing" a feature by replacing it with
background values. The background is ``n_background_states`` states drawn
with ``data.domain.sample_states`` (uniform over the valid ranges, the same
kind of background LIME gets) and summarised by ``shap.kmeans`` into
``n_background`` weighted centres, as in Paper B, to keep the cost at
``nsamples × n_background`` black-box evaluations per explanation.

Agent trajectory states (``data.trajectory_states``) are *not* used by
default: the base value ``E[f]`` should not depend on which episodes happened
to be run, and Paper B's background is "states inside the valid ranges". Set
``use_trajectory_states=True`` to add them to the states being summarised.

All outputs are explained by one ``shap_values`` call. With ``M`` features
Kernel SHAP enumerates all ``2^M - 2`` coalitions once ``nsamples`` reaches
that number (``"auto"`` = ``2M + 2048`` does for M ≤ 11: the pendulum's 3 and
docking's 9 features), and the result is then the exact Shapley value of the
background-marginalised game. Efficiency holds in every case:
attributions sum to ``f(x) - E[f]``.

Time budget: with ``time_budget_s`` (seconds, or ``"auto"`` = the domain's
control period) explanations come from :mod:`xaiframe_shap.sampled`
instead of shap: the exact answer when every coalition fits in the budget
(the same values as shap's enumeration), else pairs of a kernel-drawn coalition
and its complement, each with one background centre, sampled in batches until
the predicted cost of the next batch and of the final solve no longer fits, with a standard error
per attribution. Under ``"auto"`` the estimator *aims* at :data:`~xaiframe.core.budget.AUTO_BUDGET_FRACTION`
(80 %) of the period (:func:`~xaiframe.core.budget.aim_budget`), leaving the rest to the runner's own
work in the step; ``time_budget_s`` and ``budget_met`` stay the period's. ``extras`` then carry
``time_budget_s``, ``elapsed_s``, ``budget_met``, ``budget_target_s`` (the time aimed at),
``budget_auto_fraction`` (0.8 under ``"auto"``, 1.0 for a number) and ``quality = {"exact",
"n_coalitions", "std_error", "std_error_per_output", "n_pairs", "n_rows", "minimum_only",
"minimum_fits"}`` (``n_coalitions`` in coalitions over the whole background: black-box rows / ``k``;
``minimum_fits`` false, with a ``budget_note``, when the budget cannot hold even the minimum estimate,
which is then the answer; see :mod:`xaiframe.core.budget`). ``None`` (the default) is the shap path below.

Seeding: shap samples coalitions with NumPy's global generator. Each
explanation seeds it from ``(random_state, x)`` and restores the previous
global state afterwards, so an explanation depends only on the state and the
parameters, not on call order (``explain`` and ``explain_batch`` agree).
"""
from __future__ import annotations

import os
import re
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.budget import (AUTO_BUDGET_FRACTION, Deadline, aim_budget, budget_extras, check_budget_param, control_period_of,
                                  resolve_budget, within_budget)
from xaiframe.core.explainer import (Explainer, ExplainerTags, FitData, check_bool_param, check_int_param,
                                check_choice_param, check_number_param, check_seed_param, short_repr)
from xaiframe.core.explanation import AttributionExplanation
from xaiframe.core.limits import MAX_SAMPLES
from xaiframe.core.seeding import state_seed

from .background import kmeans_background
from .estimators import default_estimator, per_background
from .sampled import AnytimeKernelShap, ExactKernelShap, varying_features

__all__ = ["KernelShapExplainer", "MAX_L1_ALPHA", "BACKENDS", "MAX_JOBS", "check_background_params"]

#: the ``backend`` choices: xaiframe's own estimator (the default) and the shap package
BACKENDS = ("native", "shap")

_NUM_FEATURES = re.compile(r"^num_features\((\d{1,9})\)$")
#: most threads ``n_jobs`` may ask for
MAX_JOBS = 64
#: fewest rows a thread gets: below it splitting the call costs more than it saves
MIN_ROWS_PER_JOB = 2048
#: largest Lasso alpha for ``l1_reg``: attributions are in action units, so a larger one zeroes them all
MAX_L1_ALPHA = 1e6


def check_background_params(n_background: Any, n_background_states: Any, use_trajectory_states: Any) -> None:
    """The k-means background's parameters as :class:`KernelShapExplainer` checks them; ``ValueError`` naming one.

    ``n_background`` and ``n_background_states`` integers from 1 to ``MAX_SAMPLES`` with ``n_background <=
    n_background_states``, ``use_trajectory_states`` true/false. ``shap_amortized`` builds this very background
    and checks its parameters here too (the same messages).
    """
    check_int_param(n_background, "n_background", 1, MAX_SAMPLES)
    check_int_param(n_background_states, "n_background_states", 1, MAX_SAMPLES)
    if n_background > n_background_states:
        raise ValueError(f"n_background={n_background} must not exceed "
                         f"n_background_states={n_background_states} (k-means needs k <= n)")
    check_bool_param(use_trajectory_states, "use_trajectory_states")


class KernelShapExplainer(Explainer):
    """Kernel SHAP attributions ``(n_outputs, n_features)`` relative to ``E[f]`` over a k-means background.

    Parameters
    ----------
    n_background:
        ``k`` of ``shap.kmeans``: number of weighted background centres (100 in Paper B).
    n_background_states:
        states drawn with ``sample_states`` and summarised by k-means.
    use_trajectory_states:
        also summarise ``data.trajectory_states`` when given (default off, see the module docstring).
    nsamples:
        ``"auto"`` or a positive int: coalitions evaluated per explanation (capped by shap at ``2^M - 2``).
    backend:
        ``"native"`` (the default: xaiframe's own estimator, see the module docstring) or ``"shap"`` (the
        ``shap.KernelExplainer`` wrapper, the reference). ``l1_reg`` other than false always runs shap.
    l1_reg:
        shap's feature selection: ``False``/``0`` (none; the default, as with full enumeration it is
        unnecessary and would bias the estimate), ``"num_features(k)"``, ``"aic"``, ``"bic"`` or a
        positive float (Lasso alpha).
    random_state:
        ``None`` or a non-negative int; seeds background sampling and coalition sampling.
    n_jobs:
        threads that share the native backend's exact evaluation, 1 to :data:`MAX_JOBS` (default 1). The
        coalition rows are split into ``n_jobs`` blocks evaluated at once; NumPy's and torch's kernels
        release the GIL, so 2 threads use 2 cores. The black box must be safe to call from several threads
        (the shipped agents and torch modules are; a plain Python function holding the GIL gains nothing).
        A float32 model's last bits may change with the block size, so attributions agree with
        ``n_jobs=1`` to float32 precision, not bitwise. Ignored by the shap backend and the sampled path.
    time_budget_s:
        ``None`` (no budget, shap's estimate), a number of seconds per explanation or ``"auto"`` (the
        domain's control period, of which the estimator aims at 80 %; no budget when unknown): the
        anytime estimator of :mod:`xaiframe_shap.sampled`, read at explain time (``set_params`` on a
        fitted explainer works). ``nsamples`` then caps the work at ``nsamples × n_background`` black-box
        rows (at least :func:`~xaiframe_shap.sampled.min_pairs` sampled pairs, two rows each, are
        evaluated whatever the budget).

    ``validate_params()`` checks them before any work: ``backend`` ``"native"`` or ``"shap"``, ``n_jobs`` an integer from 1 to :data:`MAX_JOBS`, ``n_background`` and ``n_background_states`` integers
    from 1 to ``xaiframe.core.limits.MAX_SAMPLES`` with ``n_background <= n_background_states``, ``nsamples``
    ``"auto"`` or an integer from 1 to ``MAX_SAMPLES``, ``l1_reg`` one of the forms above (``k >= 1``, alpha
    up to :data:`MAX_L1_ALPHA`), ``use_trajectory_states`` true/false, ``random_state`` None or 0..2**32 - 1,
    ``time_budget_s`` None, ``"auto"`` or a number in (0, 3600] (only with ``l1_reg`` false: the anytime
    estimator does no feature selection).
    ``num_features(k)`` with more than the black box's features fails in ``fit``.
    """

    name = "shap_kernel"
    tags = ExplainerTags(kind="attribution", needs_background=True, deterministic=True,
                         model_agnostic=True, efficiency=True, surrogate=False)

    def __init__(self, n_background: int = 100, n_background_states: int = 2000,
                 use_trajectory_states: bool = False, nsamples: int | str = "auto",
                 l1_reg: bool | float | str = False, random_state: int | None = None,
                 time_budget_s: float | str | None = None, backend: str = "native", n_jobs: int = 1) -> None:
        self.n_background = n_background
        self.n_background_states = n_background_states
        self.use_trajectory_states = use_trajectory_states
        self.nsamples = nsamples
        self.l1_reg = l1_reg
        self.random_state = random_state
        self.time_budget_s = time_budget_s
        self.backend = backend
        self.n_jobs = n_jobs

    # ------------------------------------------------------------ validation
    def _validate_params(self) -> None:
        check_choice_param(self.backend, "backend", BACKENDS)
        check_int_param(self.n_jobs, "n_jobs", 1, MAX_JOBS)
        check_background_params(self.n_background, self.n_background_states, self.use_trajectory_states)
        if not (isinstance(self.nsamples, str) and self.nsamples == "auto"):
            try:
                check_int_param(self.nsamples, "nsamples", 1, MAX_SAMPLES)
            except ValueError:
                raise ValueError(f"nsamples must be 'auto' or an integer from 1 to {MAX_SAMPLES:,}, "
                                 f"got {short_repr(self.nsamples)}") from None
        if self._l1_features() is None:
            raise ValueError(f"l1_reg must be false, 0, 'aic', 'bic', 'num_features(k)' with k >= 1 or a number "
                             f"in [0, {MAX_L1_ALPHA:g}] (Lasso alpha), got {short_repr(self.l1_reg)}")
        check_seed_param(self.random_state)
        check_budget_param(self.time_budget_s)
        if self.time_budget_s is not None and self._l1_features() is not None and not _no_l1(self.l1_reg):
            raise ValueError(f"time_budget_s={short_repr(self.time_budget_s)} needs l1_reg=False (the anytime "
                             f"estimator does no feature selection), got l1_reg={short_repr(self.l1_reg)}")

    def _l1_features(self) -> int | None:
        """0 for a valid ``l1_reg`` other than ``num_features(k)``, ``k`` for that one, ``None`` when invalid."""
        l1 = self.l1_reg
        if l1 is False or isinstance(l1, np.bool_) and not l1:
            return 0
        if isinstance(l1, str):
            if l1 in ("aic", "bic"):
                return 0
            m = _NUM_FEATURES.match(l1)
            return int(m.group(1)) if m and int(m.group(1)) >= 1 else None
        try:
            check_number_param(l1, "l1_reg", 0.0, MAX_L1_ALPHA)
        except ValueError:
            return None
        return 0

    def _validate_names(self, feature_names: tuple[str, ...], output_names: tuple[str, ...]) -> None:
        k = self._l1_features() or 0
        if k > len(feature_names):
            raise ValueError(f"l1_reg={self.l1_reg!r} selects more features than there are ({len(feature_names)})")

    # ---------------------------------------------------------------- fitting
    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        k = self._l1_features() or 0
        if k > black_box.n_features:
            raise ValueError(f"shap_kernel: l1_reg={self.l1_reg!r} selects more features than the black box has "
                             f"({black_box.n_features})")
        rng = np.random.default_rng(self.random_state)
        states = data.sample_background(self.n_background_states, rng, include_trajectories=self.use_trajectory_states)
        self.background_states_ = states
        self.backend_ = "shap" if self.backend == "shap" or not _no_l1(self.l1_reg) else "native"
        if self.backend_ == "shap":
            import shap

            self.background_ = shap.kmeans(states, int(self.n_background))
            self.explainer_ = shap.KernelExplainer(black_box, self.background_, link="identity")
            self.expected_value_ = np.atleast_1d(np.asarray(self.explainer_.expected_value, dtype=np.float64))
        else:  # E[f] as shap computes it: the weighted sum of the background's outputs
            self.background_ = kmeans_background(states, int(self.n_background))  # shap.kmeans, without shap
            w = np.asarray(self.background_.weights, dtype=np.float64)
            y0 = black_box(self.background_.data)
            self.background_outputs_ = np.asarray(y0, dtype=np.float64).reshape(len(w), -1)
            self.expected_value_ = np.sum((y0.T * (w / w.sum())).T, 0)
        self.n_features_ = black_box.n_features
        self.max_coalitions_ = 2 ** self.n_features_ - 2
        self.control_period_s_ = control_period_of(data.domain)
        self.anytime_ = AnytimeKernelShap(black_box, self.background_.data, self.background_.weights,
                                          self.expected_value_, getattr(self, "background_outputs_", None)
                                          if self.backend_ == "native" else None)
        if self.backend_ == "native":
            self.exact_ = ExactKernelShap(self.background_.data, self.background_.weights, self.expected_value_)
            if self.n_features_ > 1 and self._coalitions() >= self.max_coalitions_:
                # the map for the usual case, once: the features the background itself varies in
                self.exact_.prepare(varying_features(self.background_.data[0], self.background_.data))

    # -------------------------------------------------------------- explaining
    def _coalitions(self) -> int:
        wanted = 2 * self.n_features_ + 2048 if self.nsamples == "auto" else int(self.nsamples)
        return min(wanted, self.max_coalitions_)

    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        budget = resolve_budget(self.time_budget_s, self.control_period_s_)
        if budget is not None:
            return self._explain_budgeted(x, budget, aim_budget(self.time_budget_s, self.control_period_s_))
        if self.backend_ == "native":
            return self._explain_native(x)
        saved = np.random.get_state()
        try:
            if self.random_state is not None:
                np.random.seed(state_seed(self.random_state, x))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", category=DeprecationWarning)
                phi = self.explainer_.shap_values(x, nsamples=self.nsamples, l1_reg=self.l1_reg, silent=True)
        finally:
            np.random.set_state(saved)
        phi = np.asarray(phi, dtype=np.float64).reshape(self.n_features_, -1)  # (features, outputs)
        prediction = self.black_box_(x)[0]
        # shap drops features equal to every background value; M is what it actually explained
        m = int(getattr(self.explainer_, "M", self.n_features_))
        coalitions = int(self.explainer_.nsamples) if m > 1 else 0
        exact = m <= 1 or coalitions >= 2 ** m - 2
        return AttributionExplanation(
            method=self.name,
            state=x,
            attributions=phi.T,
            base_values=self.expected_value_,
            feature_names=self.feature_names_,
            output_names=self.output_names_,
            prediction=prediction,
            extras={"nsamples": coalitions, "exact_enumeration": exact, "n_varying_features": m,
                    "n_background": int(self.n_background), "backend": "shap"},
        )

    def _explain_native(self, x: np.ndarray) -> AttributionExplanation:
        """xaiframe's own Kernel SHAP: exact by one batched call and one matrix product, else paired sampling."""
        idx = self.exact_.varying(x)
        m = len(idx)
        wanted = 2 * m + 2048 if self.nsamples == "auto" else int(self.nsamples)
        if m > 1 and wanted >= 2 ** m - 2:
            prediction = self.black_box_(x[None, :])[0]  # one row, as shap: see ExactKernelShap
            phi_v = self.exact_.solve(self._evaluate(self.exact_.rows(x, idx)), prediction, idx)
            attributions = np.zeros((len(prediction), self.n_features_))
            attributions[:, idx] = phi_v.T
            coalitions, exact = 2 ** m - 2, True
        elif m > 1:  # more coalitions than nsamples: the measured-best estimator of estimators.py
            seed = None if self.random_state is None else state_seed(self.random_state, x)
            prediction = self.black_box_(x[None, :])[0]
            res = self._sampled(x, idx, prediction, wanted, np.random.default_rng(seed))
            attributions = np.zeros((len(prediction), self.n_features_))
            attributions[:, idx] = res.phi
            coalitions, exact = res.n_coalitions, res.exact
        else:  # nothing to enumerate (m <= 1): sampled.py's closed form
            prediction = self.black_box_(x[None, :])[0]
            res = self.anytime_.explain(x, prediction, Deadline(None), np.random.default_rng(0))
            attributions, coalitions, exact = res.attributions, res.n_coalitions, res.exact
        return AttributionExplanation(
            method=self.name, state=x, attributions=attributions, base_values=self.expected_value_,
            feature_names=self.feature_names_, output_names=self.output_names_, prediction=prediction,
            extras={"nsamples": int(coalitions), "exact_enumeration": bool(exact), "n_varying_features": m,
                    "n_background": int(self.n_background), "backend": "native"})

    def _sampled(self, x: np.ndarray, idx: np.ndarray, prediction: np.ndarray, n_coalitions: int,
                 rng: np.random.Generator):
        """:func:`~xaiframe_shap.estimators.per_background` on the varying features ``idx``, ``n_coalitions`` × k rows."""
        bg = self.background_.data
        y0 = self.background_outputs_

        def rows_game(masks: np.ndarray, rows: np.ndarray) -> np.ndarray:
            X = bg[rows].copy()
            X[:, idx] = np.where(masks, x[idx], X[:, idx])
            return np.asarray(self._evaluate(X), dtype=np.float64).reshape(len(X), -1) - y0[rows]

        deltas = np.asarray(prediction, dtype=np.float64)[None, :] - y0
        # a feature where a background state equals x is a null player of that state's game: no rows spent on it
        active = bg[:, idx] != x[idx][None, :]
        return per_background(default_estimator(len(idx)), rows_game, len(idx), self.background_.weights, deltas,
                              n_coalitions, rng, active=active)

    def _evaluate(self, rows: np.ndarray) -> np.ndarray:
        """The black box on ``rows``: one call, or ``n_jobs`` blocks at once on a thread pool."""
        n = int(self.n_jobs)
        if n == 1 or len(rows) < n * MIN_ROWS_PER_JOB:
            return self.black_box_(rows)
        pools = self.__dict__.setdefault("_pools", {})  # per process: a forked live worker makes its own
        pool = pools.get(os.getpid())
        if pool is None:
            pool = pools[os.getpid()] = ThreadPoolExecutor(n, thread_name_prefix="shap_kernel")
        return np.concatenate(list(pool.map(self.black_box_, np.array_split(rows, n))))

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_pools", None)  # threads do not travel (Ray, copies); the copy starts its own on first use
        return state

    def _explain_budgeted(self, x: np.ndarray, budget: float, target: float | None = None) -> AttributionExplanation:
        """The anytime estimate aiming at ``target`` seconds (default ``budget``), judged against ``budget``."""
        target = budget if target is None else float(target)
        deadline = Deadline(target)
        seed = None if self.random_state is None else state_seed(self.random_state, x)
        rng = np.random.default_rng(seed)
        prediction = self.black_box_(x[None, :])[0]
        cap = None if self.nsamples == "auto" else int(self.nsamples)
        res = self.anytime_.explain(x, prediction, deadline, rng, max_coalitions=cap)
        extras: dict[str, Any] = {"nsamples": res.n_coalitions, "exact_enumeration": res.exact,
                                  "n_varying_features": res.n_varying, "n_background": int(self.n_background)}
        elapsed = deadline.elapsed()
        extras.update(budget_extras(budget, elapsed, within_budget(budget, elapsed), res.quality()))
        extras["budget_target_s"] = target
        extras["budget_auto_fraction"] = AUTO_BUDGET_FRACTION if isinstance(self.time_budget_s, str) else 1.0
        if not res.minimum_fits:
            extras["budget_note"] = (f"the budget ({target * 1e3:.3g} ms aimed at) cannot hold the minimum estimate "
                                     f"({res.n_pairs} sampled pairs and their solve took {elapsed * 1e3:.3g} ms); "
                                     f"this is that minimum, over the budget")
        return AttributionExplanation(method=self.name, state=x, attributions=res.attributions,
                                      base_values=self.expected_value_, feature_names=self.feature_names_,
                                      output_names=self.output_names_, prediction=prediction, extras=extras)

    def summary_extras(self) -> dict[str, Any]:
        if not hasattr(self, "anytime_"):
            return {}
        out = {"n_background": int(self.n_background), "n_background_states": int(len(self.background_states_)),
               "coalitions_per_explanation": self._coalitions(),
               "exact_enumeration": self._coalitions() >= self.max_coalitions_,
               "expected_value": self.expected_value_.tolist(), "backend": self.backend_}
        if self.time_budget_s is not None:
            out["time_budget_s"] = self.time_budget_s
        return out


def _no_l1(l1: Any) -> bool:
    """``l1_reg`` switched off: ``False``, a NumPy false or the number 0."""
    if l1 is False or isinstance(l1, np.bool_) and not l1:
        return True
    return not isinstance(l1, (str, bool, np.bool_)) and isinstance(l1, (int, float, np.number)) and float(l1) == 0.0
