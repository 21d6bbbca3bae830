"""Faithfulness and robustness of attributions, measured on the black box for one explained state.

Every metric here asks the *black box* (never a surrogate) whether an
attribution ``phi`` (``(n_outputs, n_features)``, one row per output) says
what the policy does around the state ``x``. They are meant to run after a
step's timed explanations, so they never count towards an explainer's latency.

Common random numbers
---------------------
All randomness of one state comes from :func:`draw_perturbations` (seeded by
:func:`step_seed`, i.e. :func:`xaiframe.core.seeding.state_seed` of the metric seed
and the state). :func:`evaluate_state` takes ``{method: attributions}`` and
uses the *same* subsets and perturbations for every method at that state, and
evaluates the method-independent perturbed states once for all of them: a
difference between two methods at one step is never a difference of draws.

Conventions
-----------
``b`` is the *baseline*: the background mean ``E[x]`` (the caller passes it;
``background.mean(axis=0)`` of the explainers' background states).
"Removing" feature ``i`` means setting ``x_i := b_i`` - the question Kernel
SHAP answers, so ``phi_i`` is read as feature ``i``'s contribution relative to
``b``. ``r`` = feature ranges (``state_high - state_low``), ``R_o`` = output
ranges (``action_high - action_low``; default 1). ``f_o`` is output ``o`` of
the black box. ``Δf_o(x') = f_o(x) - f_o(x')``.

Metrics (per output ``o``; ``combined`` = the mean over outputs, NaN outputs
left out, unless said otherwise)

``correlation`` - faithfulness correlation (Bhatt et al. 2020)
    ``pearson_j( sum_{i in S_j} phi_oi , Δf_o(x with S_j removed) )`` over
    subsets ``S_j``. Subsets: every non-empty proper subset when there are at
    most ``n_subsets`` of them (``2^n - 2``: all 6 on the pendulum), else
    ``n_subsets`` (default 100) random masks with each feature in with
    probability 1/2 (empty and full masks redrawn). In [-1, 1]; higher is
    better; NaN when either side is constant.
``infidelity`` - infidelity (Yeh et al. 2019)
    ``E_I[(I^T phi~_o - Δf_o(x - I))^2] / R_o^2`` over ``n_perturbations``
    (default 100) perturbations ``I``; ``phi~ = phi`` read in the units of
    ``I`` as below. Two documented perturbation distributions:

    * ``"removal"`` (default): ``I = s * u * (x - b)``, ``s_i ~ Bernoulli(1/2)``
      (at least one feature), ``u_i ~ U(0, 1)``: a random subset moved a
      random part of the way to the baseline; ``I^T phi~ = sum_i s_i u_i phi_i``
      (no division; bounded for every method). For exact Kernel SHAP of a
      linear model the infidelity is 0.
    * ``"gaussian"``: ``I = sigma * r * eps``, ``eps ~ N(0, 1)`` per
      feature, ``sigma = infidelity_sigma`` (default 0.1 = 10 % of each
      feature's range). ``phi`` is read as the linear model it implies
      around ``b``: ``phi~_i = phi_i / (x_i - b_i)`` (0 where
      ``|x_i - b_i| <= 1e-9 r_i``), so ``I^T phi~ = sum_i I_i phi_i/(x_i-b_i)``.
      For exact Kernel SHAP of a linear model, ``phi~ = w`` and the
      infidelity is 0 too. Caveat: an attribution that does not vanish as
      ``x_i -> b_i`` (LIME's binned weights, the LMT's ``w x`` read against
      the mean) implies a huge slope there, and the mean is dominated by such
      features (pendulum, 20 agent states: SHAP 2.7e2, LIME 8.1e3 in
      fractions of the range squared) - hence not the default.

    Lower is better, 0 = exact. Scale matters (an attribution of the right
    shape but half the size is unfaithful), so ``infidelity_scaled`` is
    given too: ``min_{beta >= 0} E[(beta I^T phi~ - Δf)^2] / E[Δf^2]``,
    in [0, 1] (1: explains nothing, as ``phi = 0`` or a sign-flipped ``phi``
    do, since ``beta`` may not flip the sign); it compares methods whose
    attributions are normalised (the LMT's ``w x / sum|w x|``) with
    those in action units. The draws ``eps`` / ``s, u`` are shared by all methods.
``deletion`` - deletion (MoRF) curve, ROAD-style without retraining
    Features are removed cumulatively (replaced by ``b``) in order of
    ``|phi_o|``, largest first (ties: lower index first): ``x^(0) = x``,
    ``x^(k)`` = ``x`` with the top ``k`` removed. The step ``k`` gives the
    black box's change ``m_k = f_o(x^(k-1)) - f_o(x^(k))``, signed by what
    the attribution claimed: ``c_k = sign(phi_o,(k)) m_k``. The curve is
    ``E_k = sum_{j <= k} c_j`` and the score its normalised area
    ``deletion = (1/n) sum_{k=1..n} E_k / sum_k |m_k|`` in [-1, 1]; higher is
    better. Exact attributions of an additive model give the largest value any
    ordering of those features can reach (1 when one feature carries
    everything; ``(n+1)/(2n)`` when all carry the same); a random ordering with
    right signs scores less on average, a reversed one less still, and
    sign-flipped attributions score the negative. NaN when the output does
    not move along the path. ``n_outputs * n_features`` evaluations per method.
``max_sensitivity`` - max-sensitivity (Yeh et al. 2019), level ``"full"`` only
    ``max_j ||phi_o(x + d_j) - phi_o(x)||_2 / ||phi_o(x)||_2`` over
    ``n_sensitivity`` (default 10) draws ``d_j ~ U[-rho r, rho r]`` per feature
    (an L-infinity ball of radius ``rho = sensitivity_radius``, default 0.05 of
    each feature's range; perturbed states are not clipped to the valid
    ranges). Relative, so the attribution's scale drops out; lower is more
    robust; ``combined = max_j mean_o(...)`` (the worst draw over the outputs
    together, not the mean of per-output maxima). Needs the explainer itself
    (``state -> attributions``) and re-explains ``n_sensitivity`` states per
    method and step: for an explainer ``phi(x) = A x`` it is
    ``max_j ||A d_j|| / ||A x||`` (``max_j ||d_j|| / ||x||`` for ``phi = c x``).
    Sign-invariant: robustness, not faithfulness.

Action-relative smoothness, :func:`action_smoothness` (no black box, a whole episode's arrays)
    per consecutive steps ``t`` of an episode and output ``o``:
    ``dphi_t = sum_f |phin_t - phin_{t-1}|`` (``phin``: the row divided by its
    L1 norm, as in ``summary.json``; 0..2) and ``da_t = |a_t - a_{t-1}| / R_o``.
    ``tracking`` = ``pearson_t(dphi_t, da_t)``: does the explanation move when
    the action moves (higher = follows the policy; a calm explanation of a
    chattering policy scores about 0, so faithfully following chatter is
    *not* penalised); ``change_per_action`` = ``median_t dphi_t / da_t`` over
    steps with ``da_t >= min_action_change`` (default 1e-3): explanation
    change per unit of action change (descriptive, not better when lower);
    ``still_change`` = mean ``dphi_t`` over steps with ``da_t <
    still_threshold`` (default 0.01 = 1 % of the range): movement with no
    reason in the action, lower is better (NaN when no such step).
    ``combined``: the mean over outputs (tracking, change_per_action) and
    the pooled mean (still_change).

Levels and cost
---------------
``"fast"``: correlation, infidelity, deletion - black-box calls only, one
batched call per state for all methods together:
``1 + n_subsets' + n_perturbations + n_methods * n_outputs * n_features`` rows
(``n_subsets'`` = min(n_subsets, 2^n - 2)). ``"full"`` adds max-sensitivity:
``n_sensitivity`` re-explanations per method (as slow as the explainer).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Literal, Mapping, Sequence

import numpy as np

from xaiframe.core.seeding import state_seed

__all__ = ["FaithfulnessConfig", "StateDraws", "StateResult", "LEVELS", "step_seed", "draw_perturbations",
           "evaluate_state", "faithfulness_correlation", "infidelity", "deletion_orders", "deletion_states",
           "deletion_score", "max_sensitivity", "action_smoothness", "aggregate", "FAST_METRICS", "FULL_METRICS"]

LEVELS = ("fast", "full")
#: metric names of each level (``"full"`` includes the ``"fast"`` ones)
FAST_METRICS = ("correlation", "infidelity", "infidelity_scaled", "deletion")
FULL_METRICS = FAST_METRICS + ("max_sensitivity",)


@dataclass(frozen=True)
class FaithfulnessConfig:
    """Parameters of the metrics (defaults as in the module docstring)."""

    level: Literal["fast", "full"] = "fast"
    n_subsets: int = 100
    n_perturbations: int = 100
    infidelity_perturbation: Literal["gaussian", "removal"] = "removal"
    infidelity_sigma: float = 0.1
    n_sensitivity: int = 10
    sensitivity_radius: float = 0.05

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"level must be one of {LEVELS}, got {self.level!r}")
        if self.infidelity_perturbation not in ("gaussian", "removal"):
            raise ValueError(f"infidelity_perturbation must be 'gaussian' or 'removal', got "
                             f"{self.infidelity_perturbation!r}")
        for name in ("n_subsets", "n_perturbations", "n_sensitivity"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 2:
                raise ValueError(f"{name} must be an integer >= 2, got {v!r}")
        for name in ("infidelity_sigma", "sensitivity_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True)
class StateDraws:
    """The random numbers of one state, shared by every method (common random numbers).

    ``subsets`` ``(n_subsets', n_features)`` bool (True = removed);
    ``noise`` ``(n_perturbations, n_features)``: ``eps`` (gaussian) or ``s*u``
    (removal); ``sensitivity`` ``(n_sensitivity, n_features)`` in units of
    ``rho * r`` (uniform in [-1, 1]).
    """

    seed: int
    subsets: np.ndarray
    noise: np.ndarray
    sensitivity: np.ndarray


@dataclass
class StateResult:
    """Metrics of every method at one state.

    ``methods[name][metric]`` = ``{"per_output": [...], "combined": v}``.
    ``n_evaluations`` / ``n_calls``: black-box rows / calls spent;
    ``n_explanations``: re-explanations (max-sensitivity); ``seconds``:
    wall time of the whole evaluation (fast part, and per method the
    max-sensitivity part in ``seconds_sensitivity``).
    """

    seed: int
    level: str
    methods: dict[str, dict[str, dict[str, Any]]]
    n_evaluations: int
    n_calls: int
    n_explanations: int
    seconds: float
    seconds_sensitivity: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return _plain(asdict(self))


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


# ---------------------------------------------------------------------------- draws
def step_seed(random_state: int, x: np.ndarray) -> int:
    """The metric seed of state ``x``: :func:`xaiframe.core.seeding.state_seed` (depends on the state, not call order)."""
    return state_seed(random_state, x)


def draw_perturbations(seed: int, n_features: int, config: FaithfulnessConfig = FaithfulnessConfig()) -> StateDraws:
    """All random numbers of one state, from ``seed`` alone (same seed -> identical draws)."""
    n = int(n_features)
    if n < 1:
        raise ValueError("n_features must be >= 1")
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    rng_sub, rng_inf, rng_ms = rng.spawn(3)
    n_proper = 2 ** n - 2 if n < 62 else None
    if n == 1:
        subsets = np.ones((1, 1), dtype=bool)  # the only removal there is
    elif n_proper is not None and n_proper <= config.n_subsets:
        subsets = np.array([[(k >> i) & 1 for i in range(n)] for k in range(1, 2 ** n - 1)], dtype=bool)
    else:
        subsets = rng_sub.random((config.n_subsets, n)) < 0.5
        for _ in range(1000):
            bad = ~subsets.any(axis=1) | subsets.all(axis=1)
            if not bad.any():
                break
            subsets[bad] = rng_sub.random((int(bad.sum()), n)) < 0.5
    if config.infidelity_perturbation == "gaussian":
        noise = rng_inf.standard_normal((config.n_perturbations, n))
    else:
        s = rng_inf.random((config.n_perturbations, n)) < 0.5
        empty = ~s.any(axis=1)
        s[empty, rng_inf.integers(0, n, size=int(empty.sum()))] = True
        noise = s * rng_inf.random((config.n_perturbations, n))
    sensitivity = rng_ms.uniform(-1.0, 1.0, size=(config.n_sensitivity, n))
    return StateDraws(int(seed), subsets, noise, sensitivity)


# ---------------------------------------------------------------------------- pure metrics
def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation; NaN when either side is constant (up to rounding: spread <= 1e-12 of its size)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    da, db = a - a.mean(), b - b.mean()
    sa, sb = math.sqrt(float(da @ da)), math.sqrt(float(db @ db))
    if len(a) < 2 or sa <= 1e-12 * math.sqrt(len(a)) * float(np.abs(a).max()) \
            or sb <= 1e-12 * math.sqrt(len(b)) * float(np.abs(b).max()):
        return float("nan")
    return float(np.clip((da @ db) / (sa * sb), -1.0, 1.0))


def _combined(values: Sequence[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def faithfulness_correlation(phi: np.ndarray, subsets: np.ndarray, delta_f: np.ndarray) -> list[float]:
    """Per output ``pearson(subsets @ phi_o, delta_f[:, o])``; ``delta_f`` = ``f(x) - f(x_S removed)``."""
    phi = np.atleast_2d(np.asarray(phi, dtype=np.float64))
    pred = subsets.astype(np.float64) @ phi.T  # (n_subsets, n_outputs)
    return [_pearson(pred[:, o], delta_f[:, o]) for o in range(phi.shape[0])]


def infidelity(pred: np.ndarray, delta_f: np.ndarray, output_range: np.ndarray) -> tuple[list[float], list[float]]:
    """``(raw, scaled)`` per output from ``pred = I^T phi~`` and ``delta_f = f(x) - f(x - I)``, both ``(n, n_out)``."""
    raw, scaled = [], []
    for o in range(delta_f.shape[1]):
        p, d = pred[:, o], delta_f[:, o]
        raw.append(float(np.mean((p - d) ** 2)) / float(output_range[o]) ** 2)
        dd = float(d @ d)
        if dd <= 0.0:
            scaled.append(float("nan"))
            continue
        pp = float(p @ p)
        beta = max(0.0, float(p @ d) / pp) if pp > 0 else 0.0
        scaled.append(float(min(1.0, float(np.sum((beta * p - d) ** 2)) / dd)))
    return raw, scaled


def deletion_orders(phi: np.ndarray) -> np.ndarray:
    """Per output the feature order of the deletion curve: ``|phi|`` descending, ties by lower index."""
    phi = np.atleast_2d(np.asarray(phi, dtype=np.float64))
    return np.argsort(-np.abs(phi), axis=1, kind="stable")


def deletion_states(x: np.ndarray, baseline: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``(n_outputs * n_features, n_features)``: ``x^(k)``, k = 1..n, per output's order."""
    n_out, n = order.shape
    X = np.repeat(x[None, :], n_out * n, axis=0).reshape(n_out, n, n)
    for o in range(n_out):
        for k in range(n):
            X[o, k:, order[o, k]] = baseline[order[o, k]]
    return X.reshape(n_out * n, n)


def deletion_score(phi: np.ndarray, order: np.ndarray, f_x: np.ndarray, f_path: np.ndarray) -> list[float]:
    """Per output the normalised signed deletion area; ``f_path`` ``(n_outputs, n_features, n_outputs)``."""
    phi = np.atleast_2d(np.asarray(phi, dtype=np.float64))
    n_out, n = phi.shape
    out = []
    for o in range(n_out):
        f = np.concatenate([[f_x[o]], f_path[o, :, o]])
        m = f[:-1] - f[1:]
        total = float(np.abs(m).sum())
        if total <= 1e-12 * max(1.0, float(np.abs(f).max())):
            out.append(float("nan"))
            continue
        c = np.sign(phi[o, order[o]]) * m
        out.append(float(np.cumsum(c).sum() / (n * total)))
    return out


def max_sensitivity(explain: Callable[[np.ndarray], np.ndarray], x: np.ndarray, phi_x: np.ndarray,
                    deltas: np.ndarray) -> tuple[list[float], float]:
    """``(per_output, combined)`` max relative change of ``explain`` over the states ``x + deltas[j]``."""
    phi_x = np.atleast_2d(np.asarray(phi_x, dtype=np.float64))
    norms = np.sqrt((phi_x ** 2).sum(axis=1))
    rel = np.full((len(deltas), phi_x.shape[0]), np.nan)
    for j, d in enumerate(deltas):
        y = x + d
        y.setflags(write=False)
        phi_y = np.atleast_2d(np.asarray(explain(y), dtype=np.float64)).reshape(phi_x.shape)
        diff = np.sqrt(((phi_y - phi_x) ** 2).sum(axis=1))
        rel[j] = np.where(norms > 0, diff / np.where(norms > 0, norms, 1.0), np.where(diff > 0, np.inf, 0.0))
    per_output = [float(np.nanmax(rel[:, o])) if len(rel) else float("nan") for o in range(rel.shape[1])]
    combined = float(np.nanmax(np.nanmean(rel, axis=1))) if len(rel) else float("nan")
    return per_output, combined


# ---------------------------------------------------------------------------- one state, every method
def evaluate_state(
    black_box: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    attributions: Mapping[str, np.ndarray],
    baseline: np.ndarray,
    feature_range: np.ndarray,
    *,
    output_range: np.ndarray | None = None,
    config: FaithfulnessConfig = FaithfulnessConfig(),
    seed: int | None = None,
    random_state: int = 0,
    draws: StateDraws | None = None,
    explainers: Mapping[str, Callable[[np.ndarray], np.ndarray]] | None = None,
) -> StateResult:
    """Every metric of ``config.level`` for every method's attributions at state ``x``.

    ``black_box(X)``: ``(n, n_features) -> (n, n_outputs)`` (an
    :class:`xaiframe.BlackBox` or any callable); ``attributions``:
    ``{method: (n_outputs, n_features)}``; ``baseline``: the background mean;
    ``feature_range`` / ``output_range``: ``high - low`` (zero or
    non-finite entries count as 1). Randomness: ``draws`` if given, else
    :func:`draw_perturbations` of ``seed`` (default
    ``step_seed(random_state, x)``) - identical for every method. Level
    ``"full"`` needs ``explainers`` = ``{method: state -> attributions}``
    for the methods to re-explain (methods without one get NaN
    max-sensitivity). All black-box rows of the fast metrics go in one call.
    """
    t0 = time.perf_counter()
    x = np.asarray(x, dtype=np.float64).ravel()
    n = x.shape[0]
    baseline = np.asarray(baseline, dtype=np.float64).ravel()
    fr = _ranges(feature_range, n, "feature_range")
    if baseline.shape != (n,) or not np.all(np.isfinite(baseline)):
        raise ValueError(f"baseline must be {n} finite values, got shape {baseline.shape}")
    phis = {}
    for name, a in attributions.items():
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        if a.shape[1] != n or not np.all(np.isfinite(a)):
            raise ValueError(f"attributions of {name!r} must be finite with {n} features per output, got {a.shape}")
        phis[name] = a
    if draws is None:
        draws = draw_perturbations(step_seed(random_state, x) if seed is None else seed, n, config)
    # ---- the one batched call: x, subsets, infidelity perturbations, every method's deletion path
    X_sub = np.where(draws.subsets, baseline[None, :], x[None, :])
    if config.infidelity_perturbation == "gaussian":
        I = draws.noise * (config.infidelity_sigma * fr)[None, :]
    else:
        I = draws.noise * (x - baseline)[None, :]
    X_inf = x[None, :] - I
    orders = {name: deletion_orders(a) for name, a in phis.items()}
    X_del = [deletion_states(x, baseline, orders[name]) for name in phis]
    X = np.concatenate([x[None, :], X_sub, X_inf, *X_del])
    Y = np.asarray(black_box(X), dtype=np.float64)
    if Y.ndim == 1:
        Y = Y[:, None]
    n_calls, n_eval = 1, len(X)
    n_out = Y.shape[1]
    orng = _ranges(output_range, n_out, "output_range") if output_range is not None else np.ones(n_out)
    f_x = Y[0]
    i0 = 1
    d_sub = f_x[None, :] - Y[i0:i0 + len(X_sub)]
    i0 += len(X_sub)
    d_inf = f_x[None, :] - Y[i0:i0 + len(X_inf)]
    i0 += len(X_inf)
    methods: dict[str, dict[str, dict[str, Any]]] = {}
    for name, a in phis.items():
        if a.shape[0] != n_out:
            raise ValueError(f"attributions of {name!r} have {a.shape[0]} outputs, the black box {n_out}")
        f_path = Y[i0:i0 + n_out * n].reshape(n_out, n, n_out)
        i0 += n_out * n
        corr = faithfulness_correlation(a, draws.subsets, d_sub)
        if config.infidelity_perturbation == "gaussian":
            gap = x - baseline
            ok = np.abs(gap) > 1e-9 * fr
            slope = np.divide(a, gap[None, :], out=np.zeros_like(a), where=ok[None, :])
            pred = I @ slope.T
        else:
            pred = draws.noise @ a.T
        raw, scaled = infidelity(pred, d_inf, orng)
        dele = deletion_score(a, orders[name], f_x, f_path)
        methods[name] = {
            "correlation": {"per_output": corr, "combined": _combined(corr)},
            "infidelity": {"per_output": raw, "combined": _combined(raw)},
            "infidelity_scaled": {"per_output": scaled, "combined": _combined(scaled)},
            "deletion": {"per_output": dele, "combined": _combined(dele)},
        }
    t_fast = time.perf_counter() - t0
    n_expl = 0
    secs: dict[str, float] = {}
    if config.level == "full":
        deltas = draws.sensitivity * (config.sensitivity_radius * fr)[None, :]
        for name, a in phis.items():
            fn = (explainers or {}).get(name)
            t1 = time.perf_counter()
            if fn is None:
                per, comb = [float("nan")] * n_out, float("nan")
            else:
                per, comb = max_sensitivity(fn, x, a, deltas)
                n_expl += len(deltas)
            secs[name] = time.perf_counter() - t1
            methods[name]["max_sensitivity"] = {"per_output": per, "combined": comb}
    return StateResult(draws.seed, config.level, methods, n_eval, n_calls, n_expl,
                       t_fast + sum(secs.values()), secs)


def _ranges(r: Any, n: int, what: str) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64).ravel()
    if r.shape == (1,) and n != 1:
        r = np.repeat(r, n)
    if r.shape != (n,):
        raise ValueError(f"{what} must have {n} entries, got shape {r.shape}")
    return np.where(np.isfinite(r) & (r > 0), r, 1.0)


# ---------------------------------------------------------------------------- many states
def aggregate(results: Sequence[StateResult]) -> dict[str, Any]:
    """Mean over states of every metric, per method (per output and combined), plus the cost per state.

    ``{"states", "level", "cost": {"evaluations_per_state", "seconds_per_state", "explanations_per_state"},
    "methods": {name: {metric: {"per_output": [...], "combined": v, "n": states with a finite combined}}}}``;
    NaN values are left out of the means.
    """
    out: dict[str, Any] = {"states": len(results), "level": results[0].level if results else None, "methods": {}}
    if not results:
        return out
    out["cost"] = {
        "evaluations_per_state": float(np.mean([r.n_evaluations for r in results])),
        "calls_per_state": float(np.mean([r.n_calls for r in results])),
        "explanations_per_state": float(np.mean([r.n_explanations for r in results])),
        "seconds_per_state": float(np.mean([r.seconds for r in results])),
    }
    names = list(results[0].methods)
    for name in names:
        entry = {}
        for metric in results[0].methods[name]:
            per = np.array([r.methods[name][metric]["per_output"] for r in results], dtype=np.float64)
            comb = np.array([r.methods[name][metric]["combined"] for r in results], dtype=np.float64)
            with np.errstate(all="ignore"):
                per_mean = [_combined(per[:, o]) for o in range(per.shape[1])]
            entry[metric] = {"per_output": per_mean, "combined": _combined(comb), "n": int(np.isfinite(comb).sum())}
        out["methods"][name] = entry
    return out


# ---------------------------------------------------------------------------- along a trajectory
def action_smoothness(
    episodes: np.ndarray,
    attributions: np.ndarray,
    actions: np.ndarray,
    action_low: np.ndarray,
    action_high: np.ndarray,
    *,
    min_action_change: float = 1e-3,
    still_threshold: float = 0.01,
) -> dict[str, Any]:
    """Explanation change relative to action change over ordered steps (module docstring).

    ``attributions`` ``(T, n_outputs, n_features)``, ``actions`` ``(T, n_outputs)``,
    ``episodes`` ``(T,)``: consecutive rows of the same episode are steps.
    Returns ``{"tracking", "change_per_action", "still_change": {"per_output", "combined"}, "steps"}``.
    """
    phi = np.asarray(attributions, dtype=np.float64)
    a = np.asarray(actions, dtype=np.float64)
    ep = np.asarray(episodes)
    if phi.ndim != 3 or a.shape != phi.shape[:2] or ep.shape != (phi.shape[0],):
        raise ValueError(f"attributions (T, n_outputs, n_features), actions (T, n_outputs), episodes (T,): got "
                         f"{phi.shape}, {a.shape}, {ep.shape}")
    n_out = phi.shape[1]
    span = _ranges(np.asarray(action_high, dtype=np.float64) - np.asarray(action_low, dtype=np.float64), n_out,
                   "action range")
    norm = np.abs(phi).sum(axis=2, keepdims=True)
    phin = np.divide(phi, norm, out=np.zeros_like(phi), where=norm > 0)
    same = ep[1:] == ep[:-1] if len(ep) > 1 else np.zeros(0, dtype=bool)
    nan = float("nan")
    if not same.any():
        empty = {"per_output": [nan] * n_out, "combined": nan}
        return {"tracking": empty, "change_per_action": dict(empty), "still_change": dict(empty), "steps": 0}
    dphi = np.abs(phin[1:] - phin[:-1]).sum(axis=2)[same]  # (steps, n_out)
    da = (np.abs(a[1:] - a[:-1]) / span)[same]
    tracking, ratio, still = [], [], []
    for o in range(n_out):
        tracking.append(_pearson(dphi[:, o], da[:, o]) if len(da) > 1 else nan)
        moved = da[:, o] >= min_action_change
        ratio.append(float(np.median(dphi[moved, o] / da[moved, o])) if moved.any() else nan)
        calm = da[:, o] < still_threshold
        still.append(float(dphi[calm, o].mean()) if calm.any() else nan)
    calm_all = da < still_threshold
    return {
        "tracking": {"per_output": tracking, "combined": _combined(tracking)},
        "change_per_action": {"per_output": ratio, "combined": _combined(ratio)},
        "still_change": {"per_output": still, "combined": float(dphi[calm_all].mean()) if calm_all.any() else nan},
        "steps": int(same.sum()),
    }
