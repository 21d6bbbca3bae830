"""Anytime Kernel SHAP: coalitions sampled in batches until a deadline, with a standard error per attribution.

``shap.KernelExplainer`` cannot stop at a deadline, so the budgeted path of
:class:`~xaiframe_shap.explainer.KernelShapExplainer` uses this
estimator of the same game: ``v(S) = Σ_k w_k f(x_S, c_k)`` over the weighted
k-means centres ``c_k`` (features outside ``S`` take the centre's values), the
Shapley values being the solution of Kernel SHAP's weighted least squares

    min_φ Σ_S k(S) (v(S) - v(∅) - 1_S·φ)²   subject to   Σ φ = f(x) - E[f],
    k(S) = (M - 1) / (C(M, |S|) |S| (M - |S|)).

The unit of work is one *black-box row*: a coalition over the whole background costs ``k`` rows (100
by default), which made the old first phase (the ``2M`` singletons and complements and 8 pairs over every
centre, 3 800 rows for Hopper's 11 features) alone overrun an 8 ms control period. Two designs:

* ``"full"`` (the old one, made budget-aware): every coalition over every centre; the ``2M`` coalitions of
  size 1 and ``M - 1`` exactly, then pairs ``(S, N∖S)`` of the sizes ``2 .. M-2`` drawn from the kernel
  restricted to those sizes. Per black-box row the more accurate of the two on the MuJoCo agents, but its
  minimum is ``full_min_coalitions(M) · k`` rows;
* ``"rows"``: a *sampled pair* is ``(S, N∖S, c)``, a coalition, its complement and one centre ``c`` drawn
  with probability ``w_c``: two rows. Its responses ``y(S) = f(x_S, c) - f(c) - |S|/M (E[f] - f(c))`` are
  unbiased for ``v(S) - v(∅)`` (``f(c)`` is computed once at fit; the last term has mean zero over ``c``
  and removes the centre's own offset). Stratified: stratum ``A_j`` is the singleton pair ``({j}, N∖{j})``
  for each feature ``j`` (kernel weight ``2 / M`` each, pairs differing only in the centre), stratum ``B``
  the sizes ``2 .. M-2`` drawn from the kernel; pairs are shared in kernel-weight proportion, at least two
  per ``A_j``. Its minimum (:func:`min_pairs`, 33 pairs = 66 rows for Hopper) fits almost any budget.

Which design, in order, each step only if the clock allows:

1. with a cost model from an earlier call (``c0 + c1 · rows`` per black-box call, :class:`_Cost`, scaled by
   how this call's first batch compares): the exact answer (every coalition over every centre, ``(2^M - 2)
   k`` rows) if it fits what is left :data:`EXACT_MARGIN` times over, else ``"full"`` if its minimum takes at
   most :data:`FULL_SHARE` of what is left, else ``"rows"``. With ``M <= 3`` always the exact answer;
2. ``"rows"``: its minimum, timed (the first call's only cost measurement), then the exact answer or
   ``"full"`` by the same tests, else its minimum is solved with its standard error (the solve timed too):
   an unbiased minimum estimate;
3. more pairs in batches, each :data:`GROW_SHARE` (0.5 before the model is calibrated) of what the
   *predicted* cost says still fits: the black box's ``(c0 + c1 · rows)`` times :data:`COST_MARGIN`
   plus the final solve's cost, ``t_solve(n) = t0 + r (n - n0)`` with ``t0`` this call's minimum solve and
   ``r`` the per-pair solve cost learnt from earlier calls (the first call assumes it all proportional, ``t0 /
   n0``). It stops when fewer than :data:`MIN_BATCH_PAIRS` pairs fit (a call has a fixed cost). Then the
   final solve. ``"full"`` grows the same way, two coalitions over every centre per pair, reserving
   :data:`FULL_SOLVE_GROWTH` times its minimum's solve.

``max_coalitions`` (``None`` is shap's ``"auto"``, ``2M + 2048``) caps the work at that many coalitions over
the whole background, i.e. that many times ``k`` rows. :attr:`AnytimeResult.minimum_only` says the budget
left no room beyond the minimum and :attr:`AnytimeResult.minimum_fits` whether the minimum itself finished
within the time aimed at: when it did not the explanation says so rather than pretend.

Without a budget (``Deadline(None)``) the ``"full"`` design with all pairs up to ``max_coalitions`` in one batch.
:class:`ExactKernelShap` is the native backend's exact path: the same solution as the exact step for every
coalition, precomputed as a linear map of the coalition values (:func:`exact_map`).

The efficiency constraint is enforced exactly by the Lagrangian solution
``φ = A⁻¹(b - ν1)``, whatever was sampled. The standard error is the leverage-corrected (HC3) sandwich
estimate: with the constrained inverse ``P = A⁻¹ - A⁻¹11ᵀA⁻¹ / 1ᵀA⁻¹1`` a
perturbation of the sampled part moves ``φ`` by ``P (db - dA φ)``, whose
per-pair terms are ``u_i = W (z e + z̄ ē) / 2`` (``e`` the residuals), so
``Cov(φ) ≈ P Cov(u) P / n_pairs``, each pair's residuals first divided by
``I - H`` (its block of the hat matrix) so that few pairs do not make it too
small; the pairs are independent draws. In ``"rows"`` the covariance is summed over the strata, each its
own sandwich (:func:`_strata_variance`); in ``"full"`` the enumerated coalitions add no variance.
``benchmarks/bench_time_budget.py`` checks it against full enumeration on docking, the fake-clock tests of
``tests/test_shap_budget_hopper.py`` at Hopper's size.

Determinism: each stratum's pairs are drawn in order from a generator stream of their own (the
state's seed), so the pairs do not depend on how batches were cut; only how many there are
(and which design) depends on the clock.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from math import comb
from typing import Any, Callable

import numpy as np

from xaiframe.core.budget import Deadline

__all__ = ["AnytimeKernelShap", "AnytimeResult", "ExactKernelShap", "MIN_PAIRS", "MIN_PAIRS_PER_FEATURE",
           "MIN_BATCH_PAIRS", "MAX_BATCH_PAIRS", "MIN_PAIRS_FULL", "MAX_BATCH_PAIRS_FULL", "FULL_SHARE",
           "EXACT_MARGIN", "COST_MARGIN", "min_pairs", "full_min_coalitions",
           "varying_features", "kernel_weight", "exact_map", "shap_order_coalitions"]

#: fewest sampled pairs of the minimum estimate (the standard error needs replicates)
MIN_PAIRS = 16
#: ... and at least this many per varying feature: the regression has ``M - 1`` free directions
MIN_PAIRS_PER_FEATURE = 3
#: fewest pairs of the sizes 2 .. M-2 (the singleton pairs: at least 2 per feature)
MIN_PAIRS_B = 8
#: a further batch is drawn only when at least this many pairs fit (each black-box call has a fixed cost)
MIN_BATCH_PAIRS = 16
#: most pairs per black-box call, so the cost estimate is refreshed as the work goes on
MAX_BATCH_PAIRS = 512
#: sampled pairs of the full-background design's minimum (beside its ``2M`` singletons and complements)
MIN_PAIRS_FULL = 8
#: most pairs per black-box call of the full-background design (``2 k`` rows each)
MAX_BATCH_PAIRS_FULL = 64
#: the full-background design is chosen when its minimum's predicted cost (with :data:`COST_MARGIN`) is at most
#: this share of what is left (measured on Hopper at 6.4 ms: it then runs in most steps of a calm machine and
#: gives way to ``"rows"`` under load, with no deadline missed; 0.5 left it unused there)
FULL_SHARE = 0.9
#: the full-background design's final solve is reserved as this many times its minimum's solve
FULL_SOLVE_GROWTH = 2.0
#: share of what is predicted to fit that one batch takes once the cost model is calibrated (a batch slower than
#: predicted, e.g. preempted on a loaded machine, then overruns by less)
GROW_SHARE = 0.75
#: the per-row cost is at least this share of the largest call's average (see :meth:`_Cost.model`)
LARGEST_CALL_SHARE = 0.7
#: full enumeration is chosen only when its estimated time is this many times below what is left
EXACT_MARGIN = 1.5
#: the predicted cost of more work (black box and solve) is inflated by this before deciding whether it fits
COST_MARGIN = 1.2


def full_min_coalitions(m: int) -> int:
    """Coalitions (each over every centre) of the full-background design's minimum."""
    return 2 * int(m) + 2 * MIN_PAIRS_FULL


def min_pairs(m: int) -> int:
    """Sampled pairs of the minimum estimate for ``m`` varying features (step 1)."""
    return max(MIN_PAIRS, MIN_PAIRS_PER_FEATURE * int(m))


@dataclass
class AnytimeResult:
    """Attributions ``(n_outputs, n_features)``, their standard errors and what was done."""

    attributions: np.ndarray
    std_errors: np.ndarray
    exact: bool
    n_coalitions: int
    n_varying: int
    #: sampled pairs ``(S, N∖S, centre)``; 0 when exact
    n_pairs: int = 0
    #: black-box rows evaluated (the one-row ``f(x)`` call is the caller's)
    n_rows: int = 0
    #: the budget had no room beyond the minimum estimate (step 1)
    minimum_only: bool = False
    #: the minimum estimate (step 1 and its solve) finished within the budget
    minimum_fits: bool = True
    #: ``"rows"`` (pairs with one centre each), ``"full"`` (coalitions over every centre) or ``"exact"``
    design: str = "exact"

    def quality(self) -> dict[str, Any]:
        """The ``quality`` dict of the explanation's extras."""
        se = self.std_errors
        per_output = np.sqrt(np.mean(se ** 2, axis=1)) if se.size else np.zeros(se.shape[0])
        return {"exact": bool(self.exact), "n_coalitions": int(self.n_coalitions),
                "std_error": float(np.sqrt(np.mean(se ** 2))) if se.size else 0.0,
                "std_error_per_output": [float(v) for v in per_output],
                "n_pairs": int(self.n_pairs), "n_rows": int(self.n_rows),
                "minimum_only": bool(self.minimum_only), "minimum_fits": bool(self.minimum_fits),
                "design": self.design}


def varying_features(x: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Indices of features where ``x`` differs from some background row (shap's ``varying_groups`` test)."""
    same = np.isclose(x[None, :], background, rtol=1e-05, atol=1e-08, equal_nan=True)
    return np.flatnonzero(~np.all(same, axis=0))


def kernel_weight(m: int, size: np.ndarray) -> np.ndarray:
    """Shapley kernel weight ``k(S)`` of one coalition of each given size (``0 < size < m``)."""
    size = np.asarray(size, dtype=np.int64)
    c = np.array([comb(m, int(s)) for s in range(m + 1)], dtype=np.float64)
    return (m - 1.0) / (c[size] * size * (m - size))


class AnytimeKernelShap:
    """The game of one fitted background; :meth:`explain` runs the budgeted estimate for one state.

    ``background_outputs`` (``f(c_k)``, ``(k, n_outputs)``) is computed here with one black-box call when not
    given. The per-pair cost of the final solve is learnt from call to call (``solve_rate``).
    """

    def __init__(self, black_box: Callable[[np.ndarray], np.ndarray], background: np.ndarray, weights: np.ndarray,
                 expected_value: np.ndarray, background_outputs: np.ndarray | None = None) -> None:
        self.black_box = black_box
        self.background = np.asarray(background, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        self.weights = w / w.sum()
        self.expected_value = np.asarray(expected_value, dtype=np.float64).reshape(-1)
        if background_outputs is None:
            background_outputs = black_box(self.background)
        self.background_outputs = np.asarray(background_outputs, dtype=np.float64).reshape(len(self.weights), -1)
        self._cdf = np.cumsum(self.weights)
        self._cdf /= self._cdf[-1]
        self.se_method = "hc3"
        #: seconds per pair of the final solve beyond the minimum estimate's (None: not measured yet)
        self.solve_rate: float | None = None
        #: the black box's ``(c0, c1)`` (seconds per call, per row) of the last call that measured it
        self.cost_prior: tuple[float, float] | None = None
        #: seconds of the full-background design's last final solve (reserved when choosing that design)
        self.solve_s = 0.0

    # ------------------------------------------------------------------ game
    def values(self, x: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """``v(S) - E[f]`` for each row of ``masks`` (``(n, n_features)`` bool, True = from ``x``): ``(n, n_outputs)``."""
        n, d = masks.shape
        k = len(self.background)
        X = np.where(masks[:, None, :], x[None, None, :], self.background[None, :, :]).reshape(n * k, d)
        Y = np.asarray(self.black_box(X), dtype=np.float64).reshape(n, k, -1)
        return np.einsum("nko,k->no", Y, self.weights) - self.expected_value

    def _pair_rows(self, x: np.ndarray, full_masks: np.ndarray, centres: np.ndarray, share: np.ndarray) -> np.ndarray:
        """The responses of the rows ``(full_masks[i], centres[i])``; ``share[i] = |S_i| / M``."""
        X = np.where(full_masks, x[None, :], self.background[centres])
        Y = np.asarray(self.black_box(X), dtype=np.float64).reshape(len(X), -1)
        f_c = self.background_outputs[centres]
        return Y - f_c - share[:, None] * (self.expected_value[None, :] - f_c)

    # ---------------------------------------------------------------- explain
    def explain(self, x: np.ndarray, fx: np.ndarray, deadline: Deadline, rng: np.random.Generator,
                max_coalitions: int | None = None) -> AnytimeResult:
        """The estimate for state ``x`` (``fx = f(x)``) within ``deadline``; ``max_coalitions`` caps the work.

        ``max_coalitions`` is in coalitions over the whole background (``k`` rows each, shap's ``nsamples``).
        """
        d = len(x)
        n_out = len(self.expected_value)
        k = len(self.background)
        delta = np.asarray(fx, dtype=np.float64).reshape(-1) - self.expected_value
        idx = varying_features(x, self.background)
        m = len(idx)
        phi = np.zeros((n_out, d))
        se = np.zeros((n_out, d))
        if m == 0:
            return AnytimeResult(phi, se, True, 0, 0)
        if m == 1:
            phi[:, idx[0]] = delta
            return AnytimeResult(phi, se, True, 0, 1)
        n_all = 2 ** m - 2
        cap = 2 * m + 2048 if max_coalitions is None else int(max_coalitions)  # None: shap's "auto"

        def full(z: np.ndarray) -> np.ndarray:
            out = np.zeros((len(z), d), dtype=bool)
            out[:, idx] = z
            return out

        def exact() -> AnytimeResult:
            Z = _all_coalitions(m)
            y = self.values(x, full(Z))
            phi_v, _ = _solve(Z.astype(np.float64), y, kernel_weight(m, Z.sum(axis=1)), delta)
            phi[:, idx] = phi_v.T
            return AnytimeResult(phi, se, True, n_all, m, 0, n_all * k, False, True)

        if n_all <= 2 * m:  # m <= 3: at most 6 coalitions over the background, the exact answer
            return exact()
        budgeted = deadline.budget_s is not None
        if not budgeted:  # no clock to keep: the full-background design, all its pairs in one batch
            return self._explain_full(x, idx, delta, deadline, rng, cap, _Cost(None), phi, se)
        if self.cost_prior is not None:  # what an earlier call measured says which design fits
            prior = _Cost(self.cost_prior)
            if cap >= n_all and prior.fits(n_all * k, deadline.remaining() / EXACT_MARGIN):
                return exact()
            if prior.fits(full_min_coalitions(m) * k, FULL_SHARE * (deadline.remaining() - self.solve_s)):
                return self._explain_full(x, idx, delta, deadline, rng, cap, prior, phi, se)

        # strata: A_j = the singleton pair ({j}, N∖{j}) for each j (kernel weight W_A / m each), B = the sizes
        # 2 .. M-2 (W_B); a stratum's pairs differ in the centre (and in B in the coalition)
        sizes = np.arange(2, m - 1)
        size_w = (m - 1.0) / (sizes * (m - sizes))
        w_a, w_b = 2.0, float(size_w.sum())  # sizes 1 and M-1: (M-1)/(M-1) each
        cdf = np.cumsum(size_w) / w_b
        max_pairs = max(min_pairs(m), cap * k // 2)
        share_a = w_a / (w_a + w_b)
        rng_a, rng_b = (np.random.default_rng(s) for s in rng.integers(0, 2 ** 63 - 1, size=2))
        eye = np.eye(m, dtype=bool)

        def split(n: int) -> tuple[int, int]:
            """Pairs in A (a multiple of M, at least 2 per feature) and in B for ``n`` pairs, in kernel proportion."""
            n_a = m * max(2, int(round(share_a * n / m)))
            return n_a, max(n - n_a, MIN_PAIRS_B)

        zs, ys, labels = [], [], []
        have = [0, 0]

        def batch(n: int) -> int:
            """Grow to :func:`split` ``(n)`` pairs; the pairs added."""
            n_a, n_b = split(n)
            da, db = max(n_a - have[0], 0), max(n_b - have[1], 0)
            j = (have[0] + np.arange(da)) % m  # A: feature j = i mod M, centre drawn
            ca = np.minimum(np.searchsorted(self._cdf, rng_a.random(da), side="right"), k - 1)
            U = rng_b.random((db, m + 2))
            sb = sizes[np.minimum(np.searchsorted(cdf, U[:, 0], side="right"), len(sizes) - 1)]
            cb = np.minimum(np.searchsorted(self._cdf, U[:, 1], side="right"), k - 1)
            zb = np.argsort(np.argsort(U[:, 2:], axis=1), axis=1) < sb[:, None]
            z = np.concatenate([eye[j], zb])
            c = np.concatenate([ca, cb])
            Z2 = np.concatenate([z, ~z])
            y2 = self._pair_rows(x, full(Z2), np.concatenate([c, c]), Z2.sum(axis=1) / m)
            b = len(z)
            zs.append(z), ys.append(y2.reshape(2, b, -1)), labels.append(np.concatenate([j, np.full(db, m)]))
            have[0] += da
            have[1] += db
            return da + db

        def solve() -> tuple[np.ndarray, np.ndarray]:
            z = np.concatenate(zs)
            y = np.concatenate(ys, axis=1)
            lab = np.concatenate(labels)
            n_h = np.bincount(lab, minlength=m + 1).astype(np.float64)
            w_h = np.append(np.full(m, w_a / m), w_b)  # each stratum's kernel weight
            omega = (w_h / (2.0 * np.maximum(n_h, 1.0)))[lab]  # a pair's rows' regression weight
            zf = z.astype(np.float64)
            p, P = _solve(np.concatenate([zf, 1.0 - zf]), np.concatenate([y[0], y[1]]), np.concatenate([omega, omega]),
                          delta)
            var = _strata_variance(p, P, zf, y[0], y[1], omega, 0.5 * w_h[lab], lab, self.se_method)
            return p, np.sqrt(np.maximum(var, 0.0))

        cost = _Cost(self.cost_prior)
        n0 = sum(split(min(min_pairs(m), max_pairs)))
        cost.run(lambda: batch(n0), 2 * n0)
        n_pairs = n0
        # the exact answer only with room to spare: one slow batch of all of them cannot be cut short
        if cap >= n_all and cost.fits(n_all * k, deadline.remaining() / EXACT_MARGIN):
            return exact()
        if self.cost_prior is None and cost.fits(full_min_coalitions(m) * k,
                                                 FULL_SHARE * (deadline.remaining() - self.solve_s)):
            return self._explain_full(x, idx, delta, deadline, rng, cap, cost, phi, se)
        clock = Deadline(None)
        phi_v, se_v = solve()
        t0 = clock.elapsed()
        minimum_fits = deadline.remaining() >= 0.0
        rate = self.solve_rate if self.solve_rate is not None else t0 / n0  # first call: all proportional
        while n_pairs < max_pairs:
            # pairs r with  cost(2r rows) + t0 + rate (n + r - n0) <= remaining
            left = deadline.remaining() - COST_MARGIN * (t0 + rate * (n_pairs - n0))
            room = cost.pairs_that_fit(left, COST_MARGIN * rate)
            if room < MIN_BATCH_PAIRS:
                break
            # with the cost model measured in this call or an earlier one GROW_SHARE of what fits (the margins
            # are in the prediction), else half of it: the first call's model, from one small batch, is the roughest
            share = GROW_SHARE if cost.calibrated() else 0.5
            b = min(max(int(share * room), MIN_BATCH_PAIRS), MAX_BATCH_PAIRS, max_pairs - n_pairs)
            target = n_pairs + b
            if sum(split(target)) <= n_pairs:
                break
            b = sum(split(target)) - n_pairs
            cost.run(lambda: batch(target), 2 * b)
            n_pairs += b
        if cost.measured():
            self.cost_prior = cost.model()
        minimum_only = n_pairs == n0 and n0 < max_pairs
        if n_pairs > n0:
            clock = Deadline(None)
            phi_v, se_v = solve()
            t1 = clock.elapsed()
            new = max(t1 - t0, 0.0) / (n_pairs - n0)
            self.solve_rate = new if self.solve_rate is None else max(new, 0.8 * self.solve_rate + 0.2 * new)
        phi[:, idx] = phi_v.T
        se[:, idx] = se_v.T
        n_rows = 2 * n_pairs
        return AnytimeResult(phi, se, False, int(round(n_rows / k)), m, n_pairs, n_rows, minimum_only, minimum_fits,
                             "rows")

    def _explain_full(self, x: np.ndarray, idx: np.ndarray, delta: np.ndarray, deadline: Deadline,
                      rng: np.random.Generator, cap: int, cost: "_Cost", phi: np.ndarray,
                      se: np.ndarray) -> AnytimeResult:
        """The full-background design (each coalition over every centre): see the module docstring."""
        d, m, k = len(x), len(idx), len(self.background)
        budgeted = deadline.budget_s is not None

        def full(z: np.ndarray) -> np.ndarray:
            out = np.zeros((len(z), d), dtype=bool)
            out[:, idx] = z
            return out

        sizes = np.arange(2, m - 1)
        size_w = (m - 1.0) / (sizes * (m - sizes))
        w_r = float(size_w.sum())
        cdf = np.cumsum(size_w) / w_r
        eye = np.eye(m, dtype=bool)
        Z_e = np.concatenate([eye, ~eye])
        max_pairs = max(MIN_PAIRS_FULL, (cap - len(Z_e)) // 2)
        Zs: list[np.ndarray] = []
        ys: list[np.ndarray] = []

        def draw(b: int) -> None:
            U = rng.random((b, m + 1))
            s = sizes[np.minimum(np.searchsorted(cdf, U[:, 0], side="right"), len(sizes) - 1)]
            z = np.argsort(np.argsort(U[:, 1:], axis=1), axis=1) < s[:, None]
            Z_b = np.concatenate([z, ~z])  # the b coalitions, then their complements
            Zs.append(Z_b)
            ys.append(self.values(x, full(Z_b)))

        def solve() -> tuple[np.ndarray, np.ndarray]:
            z_s = np.concatenate([Z[: len(Z) // 2] for Z in Zs]).astype(np.float64)
            zc_s = np.concatenate([Z[len(Z) // 2:] for Z in Zs]).astype(np.float64)
            y_s = np.concatenate([y[: len(y) // 2] for y in ys])
            yc_s = np.concatenate([y[len(y) // 2:] for y in ys])
            n = len(z_s)
            Z = np.concatenate([Z_e.astype(np.float64), z_s, zc_s])
            y = np.concatenate([y_e, y_s, yc_s])
            w = np.concatenate([np.full(len(Z_e), 1.0 / m), np.full(2 * n, w_r / (2 * n))])
            p, P = _solve(Z, y, w, delta)
            return p, np.sqrt(np.maximum(_pair_variance(p, P, z_s, zc_s, y_s, yc_s, w_r, self.se_method), 0.0))

        # the minimum: singletons, complements and MIN_PAIRS_FULL pairs (all pairs without a budget)
        n0 = MIN_PAIRS_FULL if budgeted else max_pairs
        y_e = cost.run(lambda: self.values(x, full(Z_e)), len(Z_e) * k)
        cost.run(lambda: draw(n0), 2 * n0 * k)
        n_pairs = n0
        clock = Deadline(None)
        phi_v, se_v = solve()
        t0 = clock.elapsed()
        minimum_fits = not budgeted or deadline.remaining() >= 0.0
        while budgeted and n_pairs < max_pairs:
            room = cost.pairs_that_fit(deadline.remaining() - COST_MARGIN * FULL_SOLVE_GROWTH * t0, 0.0) // k
            if room < 1:
                break
            share = GROW_SHARE if cost.calibrated() else 0.5  # less than all: a slow batch overruns less
            b = min(max(int(share * room), 1), MAX_BATCH_PAIRS_FULL, max_pairs - n_pairs)
            cost.run(lambda: draw(b), 2 * b * k)
            n_pairs += b
        if budgeted and cost.measured():
            self.cost_prior = cost.model()
        if n_pairs > n0:
            clock = Deadline(None)
            phi_v, se_v = solve()
            self.solve_s = max(clock.elapsed(), 0.5 * self.solve_s)
        else:
            self.solve_s = max(t0, 0.5 * self.solve_s)
        phi[:, idx] = phi_v.T
        se[:, idx] = se_v.T
        n_coal = len(Z_e) + 2 * n_pairs
        return AnytimeResult(phi, se, False, n_coal, m, n_pairs, n_coal * k, budgeted and n_pairs == n0 < max_pairs,
                             minimum_fits, "full")


class _Cost:
    """Measured black-box cost (row building included), ``c0 + c1 · rows`` per call, and what fits in a time.

    Two calls of different sizes give both terms. With one call so far the model is an earlier call's
    ``prior``, scaled by how much slower or faster this call's first batch was than it predicts (the load
    changes); without a prior everything is counted per row (``c0 = 0``), an over-estimate for large calls.
    """

    def __init__(self, prior: tuple[float, float] | None = None) -> None:
        self.calls: list[tuple[int, float]] = []
        self.prior = prior

    def run(self, work: Callable[[], Any], rows: int) -> Any:
        clock = Deadline(None)
        out = work()
        self.calls.append((int(rows), clock.elapsed()))
        return out

    def measured(self) -> bool:
        """Two calls of different sizes: the model is this call's own."""
        return len({r for r, _ in self.calls}) >= 2

    def calibrated(self) -> bool:
        """The model is measured, by this call or (scaled) by an earlier one."""
        return self.measured() or (self.prior is not None and bool(self.calls))

    def model(self) -> tuple[float, float]:
        """``(c0, c1)``: seconds per call and per row."""
        rows = np.array([r for r, _ in self.calls], dtype=np.float64)
        secs = np.array([t for _, t in self.calls], dtype=np.float64)
        avg = float(secs.sum() / max(rows.sum(), 1.0))
        if not self.measured():
            if self.prior is not None and not self.calls:
                return self.prior
            if self.prior is not None:
                c0, c1 = self.prior
                predicted = c0 + c1 * rows[-1]
                scale = secs[-1] / predicted if predicted > 0 else 1.0
                return c0 * scale, c1 * scale
            return 0.0, avg
        # per row: the slope between the smallest and the largest call, but at least LARGEST_CALL_SHARE of
        # the largest call's own average (a preempted small call must not make rows look free); per call: what
        # the calls then imply at most (a call slower than the line moves the whole model up)
        i, j = int(rows.argmin()), int(rows.argmax())
        c1 = max(float((secs[j] - secs[i]) / (rows[j] - rows[i])), LARGEST_CALL_SHARE * float(secs[j] / rows[j]))
        c0 = max(float(np.max(secs - c1 * rows)), 0.0)
        return c0, c1

    def seconds(self, rows: int) -> float:
        c0, c1 = self.model()
        return COST_MARGIN * (c0 + c1 * rows)

    def fits(self, rows: int, seconds: float) -> bool:
        return self.seconds(rows) <= seconds

    def pairs_that_fit(self, seconds: float, extra_per_pair: float = 0.0) -> int:
        """Pairs ``r`` (two rows each) of one call with ``seconds(2r) + r · extra_per_pair <= seconds``."""
        c0, c1 = self.model()
        per = COST_MARGIN * 2 * c1 + extra_per_pair
        left = seconds - COST_MARGIN * c0
        if left <= 0:
            return 0
        return int(left / per) if per > 0 and np.isfinite(left) else 1 << 30


def _pair_variance(phi: np.ndarray, P: np.ndarray, z: np.ndarray, zc: np.ndarray, y: np.ndarray, yc: np.ndarray,
                   w_r: float, method: str = "hc3") -> np.ndarray:
    """Variance ``(m, n_out)`` of the estimate from the sampled pairs' scatter.

    ``"sandwich"`` is the plain delta-method estimate; ``"hc3"`` (the default) first divides each pair's
    residuals by ``I - H`` (its 2x2 block of the hat matrix), the leverage correction that makes the sandwich
    close to a leave-one-pair-out jackknife. The plain one is too small with few pairs (measured on docking:
    true error / estimate median 1.65 with 8 pairs, 1.23 with 17); HC3 stays within 0.5-1.3 from 8 pairs on.

    With ``zc = 1 - z`` and ``P 1 = 0`` (the constrained inverse) a pair's term is ``P u = (W/2) P z (e - ē)``
    and its hat block is ``h [[1, -1], [-1, 1]]``, ``h = ω zᵀ P z``, whose correction divides ``e - ē`` by
    ``1 - 2h``: one ``(n, m) × (m, m)`` product in all, so the solve costs little next to the black box.
    """
    n = len(z)
    zP = z @ P  # (n, m); P symmetric
    diff = (y - yc) - (z - zc) @ phi  # e - ē, (n, n_out)
    if method == "hc3":
        h = (w_r / (2 * n)) * np.einsum("nm,nm->n", zP, z)
        diff = diff / np.maximum(1.0 - 2.0 * h, 1e-12)[:, None]
    Q = 0.5 * w_r * zP[:, :, None] * diff[:, None, :]  # (n, m, n_out): P u_i
    Q -= Q.mean(axis=0)
    return np.einsum("ijo,ijo->jo", Q, Q) / ((n - 1) * n)


def _strata_variance(phi: np.ndarray, P: np.ndarray, z: np.ndarray, y: np.ndarray, yc: np.ndarray,
                     omega: np.ndarray, half_w: np.ndarray, labels: np.ndarray, method: str = "hc3") -> np.ndarray:
    """Variance ``(m, n_out)`` of a stratified estimate: :func:`_pair_variance` within each stratum, summed.

    Pair ``i`` of stratum ``h = labels[i]`` has regression weight ``omega[i] = W_h / 2 n_h`` per row and
    ``half_w[i] = W_h / 2``; ``Cov φ = Σ_h Cov_h(P u) / n_h``, each stratum's pairs independent draws (a
    stratum of one pair adds nothing: no spread to measure; the caller keeps at least two).
    """
    zc = 1.0 - z
    zP = z @ P
    diff = (y - yc) - (z - zc) @ phi
    if method == "hc3":
        h = omega * np.einsum("nm,nm->n", zP, z)
        diff = diff / np.maximum(1.0 - 2.0 * h, 1e-12)[:, None]
    Q = (half_w[:, None] * zP)[:, :, None] * diff[:, None, :]  # (n, m, n_out): P u_i
    order = np.argsort(labels, kind="stable")
    lab = labels[order]
    Q = Q[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    n_h = np.diff(np.r_[starts, len(lab)]).astype(np.float64)
    s1 = np.add.reduceat(Q, starts, axis=0)
    s2 = np.add.reduceat(Q * Q, starts, axis=0)
    keep = n_h >= 2
    nh = n_h[keep][:, None, None]
    return np.sum((s2[keep] - s1[keep] ** 2 / nh) / ((nh - 1.0) * nh), axis=0)


def _all_coalitions(m: int) -> np.ndarray:
    """Every coalition but the empty and the full one, as ``(2^m - 2, m)`` bool rows."""
    codes = np.arange(1, 2 ** m - 1, dtype=np.int64)
    return ((codes[:, None] >> np.arange(m)) & 1).astype(bool)


def _solve(Z: np.ndarray, y: np.ndarray, w: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares ``y ≈ Z φ`` with ``Σ φ = delta`` exactly: ``(φ (m, n_out), P (m, m))``."""
    Z = np.asarray(Z, dtype=np.float64)
    A = Z.T @ (w[:, None] * Z)
    b = Z.T @ (w[:, None] * y)
    ones = np.ones(len(A))
    try:
        sol = np.linalg.solve(A, np.column_stack([ones, b]))
    except np.linalg.LinAlgError:
        sol = np.linalg.lstsq(A, np.column_stack([ones, b]), rcond=None)[0]
    a1, ab = sol[:, 0], sol[:, 1:]
    denom = float(ones @ a1)
    nu = (ones @ ab - delta) / denom
    phi = ab - np.outer(a1, nu)
    phi += (delta - phi.sum(axis=0)) / len(phi)  # rounding: the constraint holds to the last bit that matters
    try:
        A_inv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        A_inv = np.linalg.pinv(A)
    P = A_inv - np.outer(a1, a1) / denom
    return phi, P


# ------------------------------------------------------------------ exact enumeration as one linear map
def shap_order_coalitions(m: int) -> np.ndarray:
    """Every coalition but the empty and the full one, ``(2^m - 2, m)`` bool, in ``shap.KernelExplainer``'s order.

    Sizes ``1 .. ceil((m-1)/2)``, each size's subsets in ``itertools.combinations`` order, each followed by its
    complement when the complement has another size. The black box then sees the same rows in the same order
    as shap's full enumeration (the same float32 batch, so the same model outputs).
    """
    n_sizes, n_paired = (m - 1 + 1) // 2, (m - 1) // 2
    rows: list[np.ndarray] = []
    for size in range(1, n_sizes + 1):
        for inds in combinations(range(m), size):
            z = np.zeros(m, dtype=bool)
            z[list(inds)] = True
            rows.append(z)
            if size <= n_paired:
                rows.append(~z)
    return np.array(rows, dtype=bool).reshape(-1, m)


def exact_map(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Z, L, a)``: the exact Kernel SHAP solution as a fixed linear map of the coalition values.

    With every coalition enumerated (``Z``, shap's order) the constrained weighted least squares of
    :func:`_solve` is linear in the values: ``φ = L y + a δ`` for ``y = v(S) - E[f]`` (``(2^m - 2, n_out)``) and
    ``δ = f(x) - E[f]``, where ``L = (I - a1 1ᵀ / 1ᵀa1) A⁻¹ Zᵀ W`` and ``a = A⁻¹1 / 1ᵀA⁻¹1``, ``A = Zᵀ W Z``,
    ``W`` the Shapley kernel weights.
    """
    Z = shap_order_coalitions(m)
    Zf = Z.astype(np.float64)
    w = kernel_weight(m, Z.sum(axis=1))
    w = w / w.sum()
    A = Zf.T @ (w[:, None] * Zf)
    ones = np.ones(m)
    sol = np.linalg.solve(A, np.column_stack([ones, Zf.T * w]))  # [A⁻¹1 | A⁻¹ZᵀW]
    a1, B = sol[:, 0], sol[:, 1:]
    denom = float(ones @ a1)
    L = B - np.outer(a1, ones @ B) / denom
    return Z, L, a1 / denom


#: most index sets (which features vary) whose plans :class:`ExactKernelShap` keeps
MAX_PLANS = 8


class ExactKernelShap:
    """Exact Kernel SHAP of a weighted background: one batched black-box call and one matrix product per state.

    For the features that vary (``idx``, shap's test) a *plan* holds the evaluation rows' template (the
    background tiled once per coalition and where ``x`` goes) and ``G = L ⊗ w`` (the linear map of
    :func:`exact_map` folded with the background weights), so that with ``Y`` the model outputs of the
    ``(2^m - 2) k`` coalition rows

        ``φ = G Y - (L 1) E[f]ᵀ + a (f(x) - E[f])ᵀ``.

    ``f(x)`` is the caller's (a one-row call, as shap's): a float32 model's output for a row can change in the
    last bit with the batch it is in, which would move the attributions by more than 1e-9 relative.

    Plans are built on first use (the one for "every feature varies" by :meth:`prepare`, at fit) and cached.
    """

    def __init__(self, background: np.ndarray, weights: np.ndarray, expected_value: np.ndarray) -> None:
        self.background = np.ascontiguousarray(background, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        self.weights = w / w.sum()
        self.expected_value = np.asarray(expected_value, dtype=np.float64).reshape(-1)
        self._tol = 1e-08 + 1e-05 * np.abs(self.background)  # np.isclose's tolerance, once
        self._plans: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

    def varying(self, x: np.ndarray) -> np.ndarray:
        """:func:`varying_features` of a finite ``x`` (the same test, its tolerance precomputed)."""
        return np.flatnonzero(~np.all(np.abs(x - self.background) <= self._tol, axis=0))

    def n_rows(self, m: int) -> int:
        """Black-box rows per explanation with ``m`` varying features."""
        return (2 ** m - 2) * len(self.background)

    def prepare(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The plan ``(template, where_x, G, L1, a)`` for the varying features ``idx``."""
        idx = np.asarray(idx, dtype=np.int64)
        key = idx.tobytes()
        plan = self._plans.get(key)
        if plan is not None:
            return plan
        k, d = self.background.shape
        m = len(idx)
        Z, L, a = exact_map(m)
        n = len(Z)
        template = np.tile(self.background, (n, 1))
        full = np.zeros((n, d), dtype=bool)
        full[:, idx] = Z
        where_x = np.repeat(full, k, axis=0)
        G = np.ascontiguousarray((L[:, :, None] * self.weights[None, None, :]).reshape(m, n * k))
        plan = (template, where_x, G, L.sum(axis=1), a)
        if len(self._plans) >= MAX_PLANS:
            self._plans.pop(next(iter(self._plans)))
        self._plans[key] = plan
        return plan

    def rows(self, x: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """The evaluation rows for state ``x``: every coalition (shap's order) with every centre."""
        template, where_x = self.prepare(idx)[:2]
        X = template.copy()
        np.copyto(X, x, where=where_x)
        return X

    def solve(self, Y: np.ndarray, fx: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """``φ (m, n_out)`` from the outputs ``Y`` of :meth:`rows` and ``fx = f(x)``."""
        _, _, G, l1, a = self.prepare(idx)
        ev = self.expected_value
        delta = np.asarray(fx, dtype=np.float64).reshape(-1) - ev
        phi = G @ np.asarray(Y, dtype=np.float64) - np.outer(l1, ev) + np.outer(a, delta)
        phi += (delta - phi.sum(axis=0)) / len(phi)  # efficiency to the last bit, as shap's elimination has it
        return phi
