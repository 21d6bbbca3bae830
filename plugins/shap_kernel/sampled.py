"""Anytime Kernel SHAP: coalitions in batches until a deadline, with a standard error per attribution.

``shap.KernelExplainer`` cannot stop at a deadline, so the budgeted path of
:class:`~xaiframe_shap.explainer.KernelShapExplainer` uses this
estimator of the same game: ``v(S) = Σ_k w_k f(x_S, c_k)`` over the weighted
k-means centres ``c_k`` (features outside ``S`` take the centre's values), the
Shapley values being the solution of Kernel SHAP's weighted least squares

    min_φ Σ_S k(S) (v(S) - v(∅) - 1_S·φ)²   subject to   Σ φ = f(x) - E[f],
    k(S) = (M - 1) / (C(M, |S|) |S| (M - |S|)).

Work, in order, each step only if the clock allows (the first is the minimum
done whatever the budget):

1. the ``2M`` coalitions of size 1 and ``M - 1`` (the largest kernel weights,
   about 40 % of the total for nine features), evaluated exactly. With
   ``M <= 3`` that is every coalition and the answer is exact;
2. if the remaining ``2^M - 2 - 2M`` coalitions fit in what is left of the
   budget (timed from step 1), all of them: the exact answer, the same
   values as shap's full enumeration;
3. otherwise (or when ``max_coalitions`` is below ``2^M - 2``; ``None`` is
   shap's ``"auto"``, ``2M + 2048``) pairs ``(S, complement of S)`` of the sizes ``2 .. M-2``, ``S``
   drawn from the Shapley kernel restricted to those sizes (antithetic
   sampling: the pair's errors largely cancel), in batches sized by the
   measured cost per coalition, until the next batch would not fit (at least
   :data:`MIN_PAIRS` pairs). The sampled sizes enter the regression with their
   total kernel weight ``W_R`` split evenly over the pairs.

Without a budget (``Deadline(None)``: the native backend's sampled mode) all pairs go in one batch.
:class:`ExactKernelShap` is the native backend's exact path: the same solution as step 2 for every
coalition, precomputed as a linear map of the coalition values (:func:`exact_map`).

The efficiency constraint is enforced exactly by the Lagrangian solution
``φ = A⁻¹(b - ν1)``. The standard error is the leverage-corrected (HC3) sandwich
estimate: with the constrained inverse ``P = A⁻¹ - A⁻¹11ᵀA⁻¹ / 1ᵀA⁻¹1`` a
perturbation of the sampled part moves ``φ`` by ``P (db - dA φ)``, whose
per-pair terms are ``u_i = W_R (z e + z̄ ē) / 2`` (``e`` the residuals), so
``Cov(φ) ≈ P Cov(u) P / n_pairs``, each pair's residuals first divided by
``I - H`` (its block of the hat matrix) so that few pairs do not make it too
small; the pairs are independent draws and the enumerated coalitions add no
variance. ``benchmarks/bench_time_budget.py``
checks it against full enumeration on docking.

Determinism: pair ``i`` is drawn from row ``i`` of one generator stream
(``M + 1`` uniforms: one picks the size, ``M`` order the features), so the
pairs do not depend on how batches were cut; only how many there are
depends on the clock.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from math import comb
from typing import Any, Callable

import numpy as np

from xaiframe.core.budget import Deadline

__all__ = ["AnytimeKernelShap", "AnytimeResult", "ExactKernelShap", "MIN_PAIRS", "MAX_BATCH_PAIRS", "EXACT_MARGIN",
           "varying_features", "kernel_weight", "exact_map", "shap_order_coalitions"]

#: sampled pairs evaluated whatever the budget (the standard error needs a few replicates)
MIN_PAIRS = 8
#: most pairs per black-box call, so the cost estimate is refreshed as the work goes on
MAX_BATCH_PAIRS = 64
#: seconds kept back for the final solve and standard error (measured: ~0.2 ms for nine features)
SOLVE_RESERVE_S = 0.0005
#: full enumeration is chosen only when its estimated time is this many times below what is left
EXACT_MARGIN = 1.5
#: the per-coalition cost estimate is inflated by this before deciding whether more work fits
COST_MARGIN = 1.1


@dataclass
class AnytimeResult:
    """Attributions ``(n_outputs, n_features)``, their standard errors and what was done."""

    attributions: np.ndarray
    std_errors: np.ndarray
    exact: bool
    n_coalitions: int
    n_varying: int

    def quality(self) -> dict[str, Any]:
        """The ``quality`` dict of the explanation's extras."""
        se = self.std_errors
        per_output = np.sqrt(np.mean(se ** 2, axis=1)) if se.size else np.zeros(se.shape[0])
        return {"exact": bool(self.exact), "n_coalitions": int(self.n_coalitions),
                "std_error": float(np.sqrt(np.mean(se ** 2))) if se.size else 0.0,
                "std_error_per_output": [float(v) for v in per_output]}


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
    """The game of one fitted background; :meth:`explain` runs the budgeted estimate for one state."""

    def __init__(self, black_box: Callable[[np.ndarray], np.ndarray], background: np.ndarray, weights: np.ndarray,
                 expected_value: np.ndarray) -> None:
        self.black_box = black_box
        self.background = np.asarray(background, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        self.weights = w / w.sum()
        self.expected_value = np.asarray(expected_value, dtype=np.float64).reshape(-1)
        self.se_method = "hc3"

    # ------------------------------------------------------------------ game
    def values(self, x: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """``v(S) - E[f]`` for each row of ``masks`` (``(n, n_features)`` bool, True = from ``x``): ``(n, n_outputs)``."""
        n, d = masks.shape
        k = len(self.background)
        X = np.where(masks[:, None, :], x[None, None, :], self.background[None, :, :]).reshape(n * k, d)
        Y = np.asarray(self.black_box(X), dtype=np.float64).reshape(n, k, -1)
        return np.einsum("nko,k->no", Y, self.weights) - self.expected_value

    # ---------------------------------------------------------------- explain
    def explain(self, x: np.ndarray, fx: np.ndarray, deadline: Deadline, rng: np.random.Generator,
                max_coalitions: int | None = None) -> AnytimeResult:
        """The estimate for state ``x`` (``fx = f(x)``) within ``deadline``; ``max_coalitions`` caps the work."""
        d = len(x)
        n_out = len(self.expected_value)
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

        cost = _Cost()
        if n_all <= 2 * m:  # m <= 3: the first step is everything
            Z = _all_coalitions(m)
            y = cost.run(lambda: self.values(x, full(Z)), len(Z))
            phi_v, _ = _solve(Z.astype(np.float64), y, kernel_weight(m, Z.sum(axis=1)), delta)
            phi[:, idx] = phi_v.T
            return AnytimeResult(phi, se, True, n_all, m)

        eye = np.eye(m, dtype=bool)
        Z_e = np.concatenate([eye, ~eye])
        y_e = cost.run(lambda: self.values(x, full(Z_e)), len(Z_e))
        rest = n_all - len(Z_e)
        # the exact answer only with room to spare: one slow batch of all of them cannot be cut short
        if cap >= n_all and cost.fits(rest, (deadline.remaining() - SOLVE_RESERVE_S) / EXACT_MARGIN):
            Z_r = _all_coalitions(m)
            Z_r = Z_r[(Z_r.sum(axis=1) > 1) & (Z_r.sum(axis=1) < m - 1)]  # the step-1 values are reused
            y_r = cost.run(lambda: self.values(x, full(Z_r)), len(Z_r))
            Z, y = np.concatenate([Z_e, Z_r]), np.concatenate([y_e, y_r])
            phi_v, _ = _solve(Z.astype(np.float64), y, kernel_weight(m, Z.sum(axis=1)), delta)
            phi[:, idx] = phi_v.T
            return AnytimeResult(phi, se, True, n_all, m)

        sizes = np.arange(2, m - 1)
        size_w = (m - 1.0) / (sizes * (m - sizes))
        w_r = float(size_w.sum())
        cdf = np.cumsum(size_w) / w_r
        max_pairs = max(MIN_PAIRS, (cap - len(Z_e)) // 2)
        # without a budget (the native backend's sampled mode) nothing needs cutting short: one call for all pairs
        batch_cap = MAX_BATCH_PAIRS if deadline.budget_s is not None else max_pairs
        Zs, ys = [], []
        n_pairs = 0
        while n_pairs < max_pairs:
            room = cost.how_many(deadline.remaining() - SOLVE_RESERVE_S) // 2  # pairs that fit
            if n_pairs >= MIN_PAIRS and room < 1:
                break
            # half of what fits (at least one pair), so a batch slower than its estimate cannot overrun by much
            b = min(max((room + 1) // 2, 1, MIN_PAIRS - n_pairs), batch_cap, max_pairs - n_pairs)
            U = rng.random((b, m + 1))
            s = sizes[np.minimum(np.searchsorted(cdf, U[:, 0], side="right"), len(sizes) - 1)]
            rank = np.argsort(np.argsort(U[:, 1:], axis=1), axis=1)
            z = rank < s[:, None]
            Z_b = np.concatenate([z, ~z])  # the b coalitions, then their complements
            y_b = cost.run(lambda: self.values(x, full(Z_b)), len(Z_b))
            Zs.append(Z_b)
            ys.append(y_b)
            n_pairs += b
        # coalitions of a pair: z in the first half of its batch, the complement in the second
        z_s = np.concatenate([Z[: len(Z) // 2] for Z in Zs]).astype(np.float64)
        zc_s = np.concatenate([Z[len(Z) // 2:] for Z in Zs]).astype(np.float64)
        y_s = np.concatenate([y[: len(y) // 2] for y in ys])
        yc_s = np.concatenate([y[len(y) // 2:] for y in ys])
        Z = np.concatenate([Z_e.astype(np.float64), z_s, zc_s])
        y = np.concatenate([y_e, y_s, yc_s])
        w = np.concatenate([np.full(len(Z_e), 1.0 / m), np.full(2 * n_pairs, w_r / (2 * n_pairs))])
        phi_v, P = _solve(Z, y, w, delta)
        var = _pair_variance(phi_v, P, z_s, zc_s, y_s, yc_s, w_r, self.se_method)
        phi[:, idx] = phi_v.T
        se[:, idx] = np.sqrt(np.maximum(var, 0.0)).T
        return AnytimeResult(phi, se, False, len(Z_e) + 2 * n_pairs, m)


class _Cost:
    """Measured seconds per coalition (black box included) and what fits in a time."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.coalitions = 0
        self.last = 0.0

    def run(self, work: Callable[[], np.ndarray], n: int) -> np.ndarray:
        clock = Deadline(None)
        out = work()
        t = clock.elapsed()
        self.seconds += t
        self.coalitions += n
        self.last = t / max(n, 1)
        return out

    def per_coalition(self) -> float:
        """Seconds per coalition: the slower of the average and the last batch, with a margin."""
        return COST_MARGIN * max(self.seconds / max(self.coalitions, 1), self.last)

    def how_many(self, seconds: float) -> int:
        if seconds <= 0:
            return 0
        per = self.per_coalition()
        return int(seconds / per) if per > 0 and np.isfinite(seconds) else 1 << 30

    def fits(self, n: int, seconds: float) -> bool:
        return n * self.per_coalition() <= seconds


def _pair_variance(phi: np.ndarray, P: np.ndarray, z: np.ndarray, zc: np.ndarray, y: np.ndarray, yc: np.ndarray,
                   w_r: float, method: str = "hc3") -> np.ndarray:
    """Variance ``(m, n_out)`` of the estimate from the sampled pairs' scatter.

    ``"sandwich"`` is the plain delta-method estimate; ``"hc3"`` (the default) first divides each pair's
    residuals by ``I - H`` (its 2x2 block of the hat matrix), the leverage correction that makes the sandwich
    close to a leave-one-pair-out jackknife. The plain one is too small with few pairs (measured on docking:
    true error / estimate median 1.65 with 8 pairs, 1.23 with 17); HC3 stays within 0.5-1.3 from 8 pairs on.
    """
    n = len(z)
    e, ec = y - z @ phi, yc - zc @ phi  # (n, n_out) residuals
    if method == "hc3":
        omega = w_r / (2 * n)
        # the pair's 2x2 hat block H = omega [z; zc] P [z; zc]^T; residuals corrected by (I - H)^-1
        Zp = np.stack([z, zc], axis=1)  # (n, 2, m)
        H = omega * np.einsum("nam,mk,nbk->nab", Zp, P, Zp)
        E = np.stack([e, ec], axis=1)  # (n, 2, n_out)
        E = np.linalg.solve(np.eye(2)[None] - H, E)
        e, ec = E[:, 0], E[:, 1]
    u = 0.5 * w_r * (z[:, :, None] * e[:, None, :] + zc[:, :, None] * ec[:, None, :])  # (n, m, n_out)
    u = u - u.mean(axis=0)
    Q = np.einsum("jk,iko->ijo", P, u)
    return np.einsum("ijo,ijo->jo", Q, Q) / ((n - 1) * n)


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
