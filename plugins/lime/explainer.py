"""LIME for regression, one local linear model per output (Paper B §3.2; SPEC §4).

``lime.lime_tabular.LimeTabularExplainer`` in regression mode, with Paper B's
setup: ``num_samples = 5000`` perturbations per explanation and a background
of ``n_background = 2000`` states inside the valid ranges (drawn with
``data.domain.sample_states``), explained once per output.

Attributions: with ``discretize_continuous=True`` (LIME's default and Paper
B's setup: features are binned into quartiles of the background) LIME fits a
ridge model on "is in the same bin as x" indicators, which are all 1 at ``x``;
with ``False`` it fits on standardised features ``z``. In both cases the
attribution of feature ``f`` is ``coef_f · z_f(x)`` (``z = 1`` for the bins),
so ``base_values + attributions.sum(axis=1)`` equals LIME's own local
prediction ``extras["local_prediction"]`` — an additive reading of LIME's
coefficients. LIME is not efficient: that local prediction generally differs
from the black box's output (``prediction``), and ``extras["score"]`` (the
weighted R² of the local fit) says how well the local model fits.

Time budget: with ``time_budget_s`` (seconds, or ``"auto"`` = the domain's
control period) the neighbourhood is drawn in batches by LIME's own sampler
until the budget ends (at most ``num_samples``, at least
:func:`min_budget_samples`), and the local model is fitted here: the same
kernel, distances and ridge (alpha 1, weighted, intercept) as LIME's, on all
outputs at once. ``extras`` then carry ``time_budget_s``, ``elapsed_s``,
``budget_met`` and ``quality = {"n_samples", "r2", "coef_std_error"}``: the
weighted R² of each output's fit and the standard error of each coefficient
(a heteroscedasticity-robust HC1 sandwich of the weighted ridge, in the
units of the coefficients). ``None`` (the default) is LIME's own path.

Backends: ``backend="native"`` (the default) is LIME's estimator written here in
numpy, ``backend="lime"`` is the lime package itself (bit-identical to calling
``LimeTabularExplainer.explain_instance`` with the same seeded ``RandomState``;
lime is imported on ``fit`` only then). Both use the same configuration: the
exponential kernel ``sqrt(exp(-d² / w²))`` on Euclidean distances in LIME's
interpretable space, ``w = 0.75 · sqrt(n_features)`` unless ``kernel_width``;
the quartile or decile bins of the background (``np.percentile``, repeated
edges merged, ``searchsorted`` to bin); bin values drawn with the
background's bin frequencies and mapped back to states by LIME's truncated
normal per bin (the bin's mean and standard deviation, truncated to the
bin's edges; a bin whose edges coincide gives LIME's standardised edge, as
lime does); without discretization standard normal perturbations scaled by
the background's standard deviation around its mean (or ``x``); all
features used (LIME's ``feature_selection="none"``); a ridge with alpha 1
and intercept weighted by the kernel. Where they differ: lime's
``explain_instance`` handles one output at a time and draws a new
neighbourhood (and evaluates the black box) for each; the wrapper replays
one ``RandomState`` so every output sees the same draws, but lime still
redraws and undiscretizes them per output (its per-row ``truncnorm`` is most
of its time). The native backend draws ONE neighbourhood per explanation for
all outputs, vectorised (bins by inverse-CDF on cumulative frequencies, the
truncated normal by inverse-CDF sampling with ``ndtr``/``ndtri``, flipped to
the lower tail for accuracy), evaluates the black box once and solves the
weighted ridge of all outputs at once through the normal equations
(:func:`weighted_ridge`). It draws from numpy's ``Generator`` rather than
LIME's ``RandomState``, so per seed its numbers differ from lime's; over
seeds they agree in distribution (tests/test_lime_native.py checks the mean
coefficients over 40 seeds).

Seeding: LIME draws perturbations from one ``RandomState``. Each explanation
reseeds it from ``(random_state, x)``, (the native backend seeds a ``Generator`` the same way), so the result depends only on the state
and the parameters, not on how many explanations came before; every output of
one state shares the same perturbations (the black box is evaluated once per
state, not once per output).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.budget import Deadline, budget_extras, check_budget_param, control_period_of, resolve_budget, within_budget
from xaiframe.core.explainer import (Explainer, ExplainerTags, FitData, check_bool_param, check_choice_param,
                                check_int_param, check_number_param, check_seed_param)
from xaiframe.core.explanation import AttributionExplanation
from xaiframe.core.limits import MAX_SAMPLES
from xaiframe.core.seeding import state_seed

__all__ = ["LimeExplainer", "MIN_KERNEL_WIDTH", "MAX_KERNEL_WIDTH", "min_budget_samples", "weighted_ridge"]

_DISCRETIZERS = ("quartile", "decile", "entropy")
_BACKENDS = ("native", "lime")
_PERCENTILES = {"quartile": [25, 50, 75], "decile": [10, 20, 30, 40, 50, 60, 70, 80, 90]}
#: kernel widths LIME can use: distances are in standardised units (about 1 per feature), so a width outside
#: this range gives every sample the same weight or none at all (weights underflow to zero and the fit fails)
MIN_KERNEL_WIDTH, MAX_KERNEL_WIDTH = 1e-3, 1e6
#: with a budget: fewest samples per batch after the first (smaller batches cost more in call overhead than they add)
LIME_MIN_BATCH = 20
#: with a budget: seconds kept back for the final fit and its standard errors
LIME_FIT_RESERVE_S = 0.001
#: with a budget: the measured cost per sample is inflated by this before deciding whether a batch fits
LIME_COST_MARGIN = 1.1


class _SharedNeighbourhood:
    """The black box as LIME's ``predict_fn`` for one output, evaluating each neighbourhood only once."""

    def __init__(self, black_box: BlackBox) -> None:
        self.black_box = black_box
        self.X: np.ndarray | None = None
        self.Y: np.ndarray | None = None

    def output(self, k: int):
        def predict(X: np.ndarray) -> np.ndarray:
            if self.X is None or self.X.shape != X.shape or not np.array_equal(self.X, X):
                self.X, self.Y = np.array(X, dtype=np.float64), self.black_box(X)
            return self.Y[:, k]

        return predict


class LimeExplainer(Explainer):
    """LIME attributions ``(n_outputs, n_features)``, one regression explanation per output.

    Parameters
    ----------
    num_samples:
        perturbations per explanation (5000 in Paper B).
    n_background:
        states drawn with ``sample_states``: LIME's training data (means, standard deviations, bins).
    use_trajectory_states:
        also add ``data.trajectory_states`` to the background when given (default off, so the
        background is "states inside the valid ranges" as in Paper B and the same for every run).
    kernel_width:
        width of LIME's exponential kernel; ``None`` is LIME's default ``0.75 · sqrt(n_features)``.
    discretize_continuous:
        bin features (LIME's default, used in Paper B) or fit on standardised features.
    discretizer:
        ``"quartile"``, ``"decile"`` or ``"entropy"`` (used when discretizing).
    sample_around_instance:
        draw perturbations around ``x`` rather than around the background mean (only without
        discretization; LIME's default is ``False``).
    random_state:
        ``None`` or a non-negative int; seeds the background and the perturbations.
    backend:
        ``"native"`` (default: LIME's estimator in numpy, one neighbourhood for all outputs) or
        ``"lime"`` (the lime package, as Paper B ran it); see the module docstring.
    time_budget_s:
        ``None`` (no budget: LIME's ``explain_instance``), a number of seconds per explanation or
        ``"auto"`` (the domain's control period; no budget when unknown): samples are drawn in
        batches until the budget ends, ``num_samples`` at most (see the module docstring). Read at
        explain time, so ``set_params`` on a fitted explainer works.

    ``validate_params()`` checks them before any work: ``num_samples`` and ``n_background`` integers from 2
    to ``xaiframe.core.limits.MAX_SAMPLES``, ``kernel_width`` None or a number in
    [:data:`MIN_KERNEL_WIDTH`, :data:`MAX_KERNEL_WIDTH`], the flags true/false, ``discretizer`` a known one
    (``"entropy"`` only without discretization: it needs class labels, which regression does not have),
    ``random_state`` None or 0..2**32 - 1, ``backend`` ``"native"`` or ``"lime"``, ``time_budget_s`` None, ``"auto"`` or a number in (0, 3600].
    """

    name = "lime"
    tags = ExplainerTags(kind="attribution", needs_background=True, deterministic=True,
                         model_agnostic=True, efficiency=False, surrogate=False)

    def __init__(self, num_samples: int = 5000, n_background: int = 2000, use_trajectory_states: bool = False,
                 kernel_width: float | None = None, discretize_continuous: bool = True,
                 discretizer: str = "quartile", sample_around_instance: bool = False,
                 random_state: int | None = None, time_budget_s: float | str | None = None,
                 backend: str = "native") -> None:
        self.num_samples = num_samples
        self.n_background = n_background
        self.use_trajectory_states = use_trajectory_states
        self.kernel_width = kernel_width
        self.discretize_continuous = discretize_continuous
        self.discretizer = discretizer
        self.sample_around_instance = sample_around_instance
        self.random_state = random_state
        self.time_budget_s = time_budget_s
        self.backend = backend

    # ------------------------------------------------------------ validation
    def _validate_params(self) -> None:
        check_int_param(self.num_samples, "num_samples", 2, MAX_SAMPLES)
        check_int_param(self.n_background, "n_background", 2, MAX_SAMPLES)
        for pname in ("use_trajectory_states", "discretize_continuous", "sample_around_instance"):
            check_bool_param(getattr(self, pname), pname)
        if self.kernel_width is not None:
            check_number_param(self.kernel_width, "kernel_width", MIN_KERNEL_WIDTH, MAX_KERNEL_WIDTH)
        check_choice_param(self.discretizer, "discretizer", _DISCRETIZERS)
        if self.discretizer == "entropy" and self.discretize_continuous:
            raise ValueError("discretizer 'entropy' needs class labels, which LIME's regression mode does not have; "
                             "use 'quartile' or 'decile' (or discretize_continuous=False)")
        check_seed_param(self.random_state)
        check_choice_param(self.backend, "backend", _BACKENDS)
        check_budget_param(self.time_budget_s)

    # ---------------------------------------------------------------- fitting
    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        rng = np.random.default_rng(self.random_state)
        states = data.sample_background(self.n_background, rng, include_trajectories=self.use_trajectory_states)
        self.background_ = states
        self.control_period_s_ = control_period_of(data.domain)
        if self.backend == "native":
            self.native_ = _NativeNeighbourhood(
                states, kernel_width=self.kernel_width, discretizer=self.discretizer if self.discretize_continuous
                else None, sample_around_instance=bool(self.sample_around_instance))
            return
        from lime.lime_tabular import LimeTabularExplainer

        # one RandomState shared by LIME's sampler, discretizer and base; reseeded per explanation
        self._rs = np.random.RandomState(0)
        self.lime_ = LimeTabularExplainer(
            states, mode="regression", feature_names=list(black_box.feature_names),
            kernel_width=None if self.kernel_width is None else float(self.kernel_width),
            discretize_continuous=bool(self.discretize_continuous), discretizer=self.discretizer,
            sample_around_instance=bool(self.sample_around_instance), feature_selection="none",
            random_state=self._rs,
        )
        self._predict = _SharedNeighbourhood(black_box)

    # -------------------------------------------------------------- explaining
    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        budget = resolve_budget(self.time_budget_s, self.control_period_s_)
        if budget is not None:
            return self._explain_budgeted(x, budget)
        if self.backend == "native":
            return self._explain_native(x)
        if self.random_state is not None:
            self._rs.seed(state_seed(self.random_state, x))
        else:
            self._rs.seed(np.random.SeedSequence().generate_state(1)[0])
        n_out, n_feat = len(self.output_names_), len(self.feature_names_)
        attributions = np.zeros((n_out, n_feat))
        intercepts = np.zeros(n_out)
        scores = np.zeros(n_out)
        local_pred = np.zeros(n_out)
        state = self._rs.get_state()
        for k in range(n_out):
            self._rs.set_state(state)  # the same neighbourhood for every output
            exp = self.lime_.explain_instance(x, self._predict.output(k), num_features=n_feat,
                                              num_samples=int(self.num_samples))
            z = np.asarray(exp.domain_mapper.scaled_row, dtype=np.float64)
            for f, coef in exp.local_exp[1]:
                attributions[k, f] = coef * z[f]
            intercepts[k] = float(exp.intercept[1])
            scores[k] = float(exp.score)
            local_pred[k] = float(np.ravel(exp.local_pred)[0])
        prediction = np.asarray(self._predict.Y[0], dtype=np.float64)  # row 0 of LIME's neighbourhood is x itself
        return AttributionExplanation(
            method=self.name,
            state=x,
            attributions=attributions,
            base_values=intercepts,
            feature_names=self.feature_names_,
            output_names=self.output_names_,
            prediction=prediction,
            extras={"score": scores.tolist(), "local_prediction": local_pred.tolist(),
                    "num_samples": int(self.num_samples)},
        )

    def _explain_budgeted(self, x: np.ndarray, budget: float) -> AttributionExplanation:
        """LIME's neighbourhood drawn in batches until ``budget`` seconds end, fitted here with its quality."""
        deadline = Deadline(budget)
        draw = self._sampler(x)
        cap = int(self.num_samples)
        n_min = min(cap, min_budget_samples(len(self.feature_names_)))
        rows, ys, ws = [], [], []
        n, z0 = 0, None
        cost = _BatchCost()
        while n < cap:
            if n >= n_min:
                room = cost.how_many(deadline.remaining() - LIME_FIT_RESERVE_S)
                if room < LIME_MIN_BATCH:
                    break
                b = min(max(room // 2, LIME_MIN_BATCH), cap - n)  # half of what fits: a slow batch cannot overrun
            else:
                b = n_min
            clock = Deadline(None)
            scaled, inverse, kernel_fn = draw(b + (n > 0))
            if n > 0:  # every call's row 0 is x itself: keep it once
                scaled, inverse = scaled[1:], inverse[1:]
            if z0 is None:
                z0 = scaled[0].copy()
            d = np.sqrt(((scaled - z0) ** 2).sum(axis=1))
            ws.append(np.asarray(kernel_fn(d), dtype=np.float64))
            ys.append(self.black_box_(inverse))
            rows.append(scaled)
            cost.add(len(scaled), clock.elapsed())
            n += len(scaled)
        Z, Y, w = np.concatenate(rows), np.concatenate(ys), np.concatenate(ws)
        coef, intercept, r2, se = weighted_ridge(Z, Y, w, alpha=1.0)
        attributions = coef * z0[None, :]
        local_pred = intercept + coef @ z0
        prediction = np.asarray(Y[0], dtype=np.float64)
        extras: dict[str, Any] = {"score": r2.tolist(), "local_prediction": local_pred.tolist(), "num_samples": int(n)}
        quality = {"n_samples": int(n), "r2": r2.tolist(), "coef_std_error": se.tolist()}
        elapsed = deadline.elapsed()
        extras.update(budget_extras(budget, elapsed, within_budget(budget, elapsed), quality))
        return AttributionExplanation(method=self.name, state=x, attributions=attributions, base_values=intercept,
                                      feature_names=self.feature_names_, output_names=self.output_names_,
                                      prediction=prediction, extras=extras)

    def _seed_for(self, x: np.ndarray) -> int:
        if self.random_state is not None:
            return state_seed(self.random_state, x)
        return int(np.random.SeedSequence().generate_state(1)[0])

    def _sampler(self, x: np.ndarray):
        """``draw(n) -> (interpretable rows scaled as LIME scales them, states, kernel)``, row 0 = ``x``, seeded."""
        if self.backend == "native":
            native, rng = self.native_, np.random.default_rng(self._seed_for(x))
            return lambda n: (*native.draw(rng, x, n), native.kernel)
        self._rs.seed(self._seed_for(x))
        lime = self.lime_
        lime_draw = lime._LimeTabularExplainer__data_inverse  # LIME's sampler: (interpretable rows, states)
        mean, scale, kernel_fn = lime.scaler.mean_, lime.scaler.scale_, lime.base.kernel_fn

        def draw(n: int):
            data, inverse = lime_draw(x, n)
            return (data - mean) / scale, inverse, kernel_fn

        return draw

    def _explain_native(self, x: np.ndarray) -> AttributionExplanation:
        """One neighbourhood of ``num_samples`` for all outputs, one forward, one ridge solve for all outputs."""
        native = self.native_
        Z, inverse = native.draw(np.random.default_rng(self._seed_for(x)), x, int(self.num_samples))
        Y = np.asarray(self.black_box_(inverse), dtype=np.float64)
        z0 = Z[0]
        w = native.kernel(np.sqrt(((Z - z0) ** 2).sum(axis=1)))
        coef, intercept, r2, _ = weighted_ridge(Z, Y, w, alpha=1.0, std_errors=False)
        return AttributionExplanation(
            method=self.name, state=x, attributions=coef * z0[None, :], base_values=intercept,
            feature_names=self.feature_names_, output_names=self.output_names_,
            prediction=Y[0].copy(),  # row 0 of the neighbourhood is x itself
            extras={"score": r2.tolist(), "local_prediction": (intercept + coef @ z0).tolist(),
                    "num_samples": int(self.num_samples)})

    def summary_extras(self) -> dict[str, Any]:
        if not hasattr(self, "background_"):
            return {}
        out = {"num_samples": int(self.num_samples), "n_background": int(len(self.background_)),
               "discretize_continuous": bool(self.discretize_continuous), "backend": self.backend}
        if self.time_budget_s is not None:
            out["time_budget_s"] = self.time_budget_s
        return out


class _NativeNeighbourhood:
    """LIME's tabular sampler and kernel in numpy, fitted on the background (``LimeTabularExplainer``'s statistics).

    ``draw(rng, x, n)`` returns ``(Z, states)``: ``Z`` the interpretable rows as LIME scales them (bin indicators
    with discretization, standardised features without), ``states`` the perturbed states; row 0 is ``x``.
    """

    def __init__(self, background: np.ndarray, kernel_width: float | None, discretizer: str | None,
                 sample_around_instance: bool) -> None:
        X = np.asarray(background, dtype=np.float64)
        n, m = X.shape
        self.width = float(np.sqrt(m) * 0.75 if kernel_width is None else kernel_width)
        self.discretized = discretizer is not None
        self.around = sample_around_instance
        # sklearn's StandardScaler(with_mean=False): mean_, and scale_ = std with (near-)constant features set to 1
        self.mean = X.mean(axis=0)
        var = X.var(axis=0)
        eps = np.finfo(np.float64).eps
        constant = var <= n * eps * var + (n * self.mean * eps) ** 2
        self.scale = np.where(constant, 1.0, np.sqrt(var))
        if not self.discretized:
            return
        qts = [np.unique(np.percentile(X[:, f], _PERCENTILES[discretizer])) for f in range(m)]
        self.qts = qts
        nb = max(len(q) for q in qts) + 1
        lo, hi = np.zeros((m, nb)), np.zeros((m, nb))  # the truncated normal's standardised edges per (feature, bin)
        mu, sd = np.zeros((m, nb)), np.ones((m, nb))
        cum = np.full((m, nb), 2.0)  # cumulative bin frequencies (2 = never reached)
        vals = np.zeros((m, nb), dtype=np.int64)
        for f in range(m):
            q, col = qts[f], X[:, f]
            b = np.searchsorted(q, col)
            mins = np.r_[col.min(), q]
            maxs = np.r_[q, col.max()]
            for v in range(len(q) + 1):
                sel = col[b == v]
                mu[f, v] = np.mean(sel) if len(sel) else 0.0
                sd[f, v] = (np.std(sel) if len(sel) else 0.0) + 0.00000000001
                lo[f, v] = (mins[v] - mu[f, v]) / sd[f, v]
                hi[f, v] = (maxs[v] - mu[f, v]) / sd[f, v]
            values, counts = np.unique(b, return_counts=True)
            vals[f, :len(values)] = values
            cum[f, :len(values)] = np.cumsum(counts / counts.sum())
            cum[f, len(values) - 1] = 1.0
        from scipy.special import ndtr

        self._cum, self._vals, self._nb = cum, vals, nb
        self._mu, self._sd = mu.ravel(), sd.ravel()
        self._lo = lo.ravel()
        self._degenerate = (lo == hi).ravel()  # lime keeps the standardised edge for these
        flip = lo > 0  # sample the upper tail as the mirrored lower tail: ndtr is exact there
        self._sign = np.where(flip, -1.0, 1.0).ravel()
        self._plo = ndtr(np.where(flip, -hi, lo)).ravel()
        self._pspan = (ndtr(np.where(flip, -lo, hi)) - ndtr(np.where(flip, -hi, lo))).ravel()
        self._zlo, self._zhi = lo.ravel(), hi.ravel()
        self._offset = (np.arange(m) * nb)[None, :]

    def kernel(self, d: np.ndarray) -> np.ndarray:
        return np.sqrt(np.exp(-(d ** 2) / self.width ** 2))

    def bins_of(self, X: np.ndarray) -> np.ndarray:
        return np.stack([np.searchsorted(q, X[..., f]) for f, q in enumerate(self.qts)], axis=-1)

    def undiscretize(self, rng: np.random.Generator, bins: np.ndarray) -> np.ndarray:
        """States for bin indices ``(n, m)``: LIME's truncated normal per bin, by inverse-CDF sampling."""
        from scipy.special import ndtri

        k = bins + self._offset
        p = self._plo[k] + rng.random(bins.shape) * self._pspan[k]
        z = np.clip(self._sign[k] * ndtri(p), self._zlo[k], self._zhi[k])
        out = self._mu[k] + self._sd[k] * z
        if self._degenerate.any():
            out = np.where(self._degenerate[k], self._lo[k], out)
        return out

    def draw(self, rng: np.random.Generator, x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=np.float64)
        if not self.discretized:
            states = rng.standard_normal((n, len(x))) * self.scale + (x if self.around else self.mean)
            states[0] = x
            return (states - self.mean) / self.scale, states
        u = rng.random((n, len(x)))
        idx = (u[:, :, None] >= self._cum[None, :, :]).sum(axis=2)
        bins = np.take_along_axis(self._vals[None, :, :], idx[:, :, None], axis=2)[:, :, 0]
        Z = (bins == self.bins_of(x)[None, :]).astype(np.float64)
        Z[0] = 1.0
        states = self.undiscretize(rng, bins)
        states[0] = x
        return Z, states


class _BatchCost:
    """Seconds per batch of ``b`` samples as ``c0 + c1 b`` (LIME's sampler costs milliseconds per call)."""

    def __init__(self) -> None:
        self.sizes: list[int] = []
        self.times: list[float] = []

    def add(self, b: int, seconds: float) -> None:
        self.sizes.append(b)
        self.times.append(seconds)

    def how_many(self, seconds: float) -> int:
        """Samples one more batch can have to take at most ``seconds`` (0 if not even a call fits)."""
        b, t = np.asarray(self.sizes, dtype=np.float64), np.asarray(self.times, dtype=np.float64)
        if len(b) >= 2 and np.ptp(b) > 0:
            c1, c0 = np.polyfit(b, t, 1)
            c1 = max(c1, 0.5 * float(np.max(t / b)) / len(b))
            c0 = max(c0, 0.0)
        else:  # one size seen: half the time per call, half per sample
            c0, c1 = 0.5 * float(t.mean()), 0.5 * float((t / b).mean())
        c0, c1 = LIME_COST_MARGIN * c0, LIME_COST_MARGIN * c1
        if seconds <= c0 or c1 <= 0:
            return 0
        return int((seconds - c0) / c1)


def min_budget_samples(n_features: int) -> int:
    """Samples drawn whatever the budget: enough for a fit with standard errors (``4 (M + 1)``, at least 50)."""
    return max(4 * (n_features + 1), 50)


def weighted_ridge(Z: np.ndarray, Y: np.ndarray, w: np.ndarray, alpha: float = 1.0, std_errors: bool = True
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """sklearn's ``Ridge(alpha, fit_intercept=True)`` with ``sample_weight`` for every column of ``Y`` at once.

    Returns ``(coef (n_out, m), intercept (n_out,), weighted R² (n_out,), coefficient standard errors
    (n_out, m))``; the errors are the HC1 sandwich ``G⁻¹ (Σ w² e² z zᵀ) G⁻¹ · n / (n - m - 1)`` with
    ``G = Zcᵀ W Zc + alpha I`` on the weighted-centred data (robust to the unequal noise a local
    linear fit of a non-linear policy has); ``None`` with ``std_errors=False``.
    """
    sw = w.sum()
    zbar = (w @ Z) / sw
    ybar = (w @ Y) / sw
    Zc, Yc = Z - zbar, Y - ybar
    WZ = Zc * w[:, None]
    G = Zc.T @ WZ + alpha * np.eye(Z.shape[1])
    if not std_errors:
        beta = np.linalg.solve(G, WZ.T @ Yc)  # (m, n_out): every output in one solve
    else:
        G_inv = np.linalg.inv(G)
        beta = G_inv @ (WZ.T @ Yc)  # (m, n_out)
    coef = beta.T
    intercept = ybar - zbar @ beta
    resid = Yc - Zc @ beta
    ss_res = w @ resid ** 2
    ss_tot = w @ Yc ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.where(ss_res > 0, 0.0, 1.0))
    if not std_errors:
        return coef, intercept, r2, None
    n, m = Z.shape
    dof = n / max(n - m - 1, 1)
    se = np.empty_like(coef)
    for o in range(Y.shape[1]):
        S = WZ * resid[:, o:o + 1]  # rows w e z
        cov = G_inv @ (S.T @ S) @ G_inv * dof
        se[o] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return coef, intercept, r2, se
