"""Shapley-value estimators of one cooperative game at a fixed number of coalition evaluations.

A *game* is a callable ``game(masks) -> values``: ``masks`` ``(n, m)`` bool (True = the feature comes from the
explained state), ``values`` ``(n, n_out)`` = ``v(S) - v(∅)``; ``delta = v(N) - v(∅)`` is given. Every
estimator here spends at most ``n_coalitions`` game rows (the budget the benchmark holds equal; one row costs
``k`` black-box rows with a ``k``-state background), returns ``φ`` ``(n_out, m)`` with ``Σ φ = delta`` exactly
and a standard error per attribution, and depends on nothing but the generator it is given.

``kernel`` / ``leverage`` / ``neyman`` (:func:`stratified_kernel_shap`) are one estimator with three ways of
sharing the budget among coalition sizes. Kernel SHAP's weighted least squares ``min Σ k(S)(v(S) - 1_S·φ)²``
with ``Σ φ = delta`` (solved exactly by the Lagrangian) is written as a sum over *strata*, the size pairs
``{s, m - s}``; each stratum's term is estimated from distinct coalitions drawn uniformly *without replacement*
in complementary pairs ``(S, N∖S)`` (paired sampling, Covert & Lee 2021: the pair makes the regression exact
for games with interactions of order ≤ 2) and weighted by the stratum's total kernel weight over the number
drawn. A stratum whose share of the budget covers all of its coalitions is enumerated and adds no variance.

* ``kernel``: shares ∝ the strata's kernel weight (Kernel SHAP's own sampling distribution, stratified);
* ``leverage``: equal shares per size (Musco & Witter, ICLR 2025: the leverage scores of Kernel SHAP's
  regression are equal within a size and sum to the same value for every size, so leverage-score sampling
  without replacement draws sizes uniformly);
* ``neyman``: a pilot of :data:`PILOT_SHARE` of the budget with ``leverage`` shares, then the rest allocated
  ∝ ``W_h S_h`` (Neyman's optimal allocation: ``W_h`` the stratum weight, ``S_h`` the spread of its pairs'
  influence on ``φ`` measured on the pilot), the variance-minimising split for this game.

The standard error is the stratified sandwich: ``Cov φ = P (Σ_h W_h² (1 - n_h/N_h) Cov_h(u) / n_h) P`` with ``u``
a pair's influence ``z e + z̄ ē`` (``e`` the residuals of the fit) and ``P`` the constrained inverse; enumerated
strata add nothing (finite-population correction).

``cubic``: the ``neyman`` draw with a regression adjustment (:func:`fit_cubic`): the pairs' odd parts are
fitted on the linear terms plus the triple interactions of the features with the largest attributions (±1
coding, triples ridge-shrunk), and ``φ`` is the exact Shapley value of that cubic, which equals the cubic's
Shapley value plus Kernel SHAP of the residual game (Frisch-Waugh): a control variate for the order-3
interactions that paired Kernel SHAP leaks, fitted on the coalitions already evaluated (no extra rows),
efficient and exact when enumerated. The Neyman allocation then uses the residuals' spreads.

Null players (``active`` of :func:`estimate` / :func:`per_background`): a feature equal to a background row's
value cannot change that row's game; its attribution there is 0 and that row's game is played on the others
(fewer strata, smaller regressions; the budget a small row cannot use goes to the other rows).

``permutation`` (:func:`antithetic_permutation_shap`): the average marginal contribution along random feature
orders, each order followed by its reverse (antithetic: exact for order-2 games too). An order costs ``m - 1``
rows (``v(∅)`` and ``v(N)`` are known); efficiency holds for each order; the standard error is the spread of
the order pairs' estimates.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import combinations
from math import comb

import numpy as np

from xaiframe.core.budget import Deadline

from .paired_fit import fit_cubic, fit_paired, stratum_spread

__all__ = [
    "COST_MARGIN",
    "ESTIMATORS",
    "MAX_FEATURES",
    "PILOT_SHARE",
    "EstimateResult",
    "Game",
    "RowsGame",
    "antithetic_permutation_shap",
    "default_estimator",
    "estimate",
    "per_background",
    "stratified_kernel_shap",
]

Game = Callable[[np.ndarray], np.ndarray]

#: the estimator names :func:`estimate` accepts
ESTIMATORS = ("kernel", "leverage", "neyman", "cubic", "permutation")
#: share of the budget the ``neyman`` pilot spends (with ``leverage`` shares) before re-allocating the rest
PILOT_SHARE = 0.3
#: most players: a coalition is drawn as ``m`` uniforms, and beyond this the regression's m×m solve dominates
MAX_FEATURES = 2000
#: the first phase's cost per pair is inflated by this before deciding how much more fits a deadline
COST_MARGIN = 1.2


@dataclass
class EstimateResult:
    """``φ`` ``(n_out, m)``, its standard errors, the game rows spent and whether the answer is exact."""

    phi: np.ndarray
    std_errors: np.ndarray
    n_coalitions: int
    exact: bool
    #: the deadline stopped the draw before ``n_coalitions`` was reached
    budget_limited: bool = False


# ------------------------------------------------------------------------------------------ strata
#: stratum sizes are capped here (C(105, 52) ~ 1e30 does not fit an int64; no budget comes near 2^40 pairs)
MAX_STRATUM = 1 << 40


def _strata(m: int) -> list[tuple[int, int, float]]:
    """``(s, n_pairs_total, kernel_weight_total)`` of each size pair ``{s, m - s}``, ``1 <= s <= m / 2``."""
    out = []
    for s in range(1, m // 2 + 1):
        w_size = (m - 1.0) / (s * (m - s))  # total kernel weight of one size: C(m,s) k(s)
        if 2 * s == m:
            out.append((s, min(comb(m, s) // 2, MAX_STRATUM), w_size))
        else:
            out.append((s, min(comb(m, s), MAX_STRATUM), 2.0 * w_size))
    return out


def _water_fill(target: np.ndarray, cap: np.ndarray, total: int) -> np.ndarray:
    """Integer counts ``≤ cap`` summing to ``min(total, Σ cap)``, proportional to ``target`` among the uncapped."""
    n = np.zeros(len(cap), dtype=np.int64)
    free = np.ones(len(cap), dtype=bool)
    left = min(int(total), int(cap.sum()))
    target = np.maximum(np.asarray(target, dtype=np.float64), 1e-300)
    while left > 0 and free.any():
        share = left * target[free] / target[free].sum()
        idx = np.flatnonzero(free)
        over = share >= cap[idx] - n[idx]
        if over.any():  # strata that the share would fill are enumerated; the rest is shared again
            fill = idx[over]
            left -= int((cap[fill] - n[fill]).sum())
            n[fill] = cap[fill]
            free[fill] = False
            continue
        base = np.floor(share).astype(np.int64)
        n[idx] += base
        left -= int(base.sum())
        if left > 0:  # largest remainders
            order = np.argsort(-(share - base), kind="stable")[:left]
            n[idx[order]] += 1
            left = 0
    return n


def _draw_pairs(m: int, s: int, n: int, total: int, rng: np.random.Generator, seen: set[bytes]) -> np.ndarray:
    """``n`` distinct coalitions of size ``s`` (one per complementary pair, not in ``seen``), ``(n, m)`` bool."""
    if n <= 0:
        return np.zeros((0, m), dtype=bool)
    if n + len(seen) >= total and total <= 1 << 20:  # the whole stratum (or what is left of it): enumerate
        rows = []
        for c in combinations(range(m), s):
            if 2 * s == m and 0 not in c:
                continue  # a self-complementary size: one of each pair, the one holding feature 0
            z = np.zeros(m, dtype=bool)
            z[list(c)] = True
            if np.packbits(z).tobytes() not in seen:
                rows.append(z)
        out = np.array(rows, dtype=bool).reshape(-1, m)
        return out[rng.permutation(len(out))[:n]]
    out = []
    while len(out) < n:
        k = max(2 * (n - len(out)), 8)
        rank = np.argsort(rng.random((k, m)), axis=1)
        z = np.zeros((k, m), dtype=bool)
        np.put_along_axis(z, rank[:, :s], True, axis=1)
        if 2 * s == m:
            z[~z[:, 0]] = ~z[~z[:, 0]]  # the pair's representative holds feature 0
        for row in z:
            key = np.packbits(row).tobytes()
            if key not in seen:
                seen.add(key)
                out.append(row)
                if len(out) == n:
                    break
    return np.array(out, dtype=bool)


# ------------------------------------------------------------------------------------------ regression


def _check(m: int, n_coalitions: int, delta: np.ndarray) -> None:
    if not 2 <= m <= MAX_FEATURES:
        raise ValueError(f"the game must have 2 to {MAX_FEATURES} players, got {m}")
    if int(n_coalitions) < 1:
        raise ValueError(f"n_coalitions must be a positive integer, got {n_coalitions}")
    if not np.all(np.isfinite(delta)):
        raise ValueError("delta = v(N) - v(∅) must be finite")


class _Design:
    """One game's stratified draw: the coalitions drawn per stratum, their values, and the regression on them."""

    def __init__(self, game: Game, m: int, delta: np.ndarray, rng: np.random.Generator, cubic: bool = False,
                 index: np.ndarray | None = None) -> None:
        self.game, self.m, self.delta, self.rng, self.cubic = game, m, delta, rng, cubic
        self.index = np.arange(m) if index is None else index  # the players' columns in the caller's game
        strata = _strata(m)
        self.s = np.array([h[0] for h in strata])
        self.cap = np.array([h[1] for h in strata], dtype=np.int64)  # pairs in each stratum
        self.W = np.array([h[2] for h in strata])
        self.sizes_n = np.where(2 * self.s == m, 1.0, 2.0)  # sizes per stratum: the leverage (per size) share
        self.seen: list[set[bytes]] = [set() for _ in strata]
        self.drawn: list[list[np.ndarray]] = [[] for _ in strata]
        self.values: list[list[np.ndarray]] = [[] for _ in strata]

    def have(self) -> np.ndarray:
        """Pairs drawn so far in each stratum."""
        return np.array([sum(len(z) for z in d) for d in self.drawn], dtype=np.int64)

    def shares(self, allocation: str) -> np.ndarray:
        """The strata's relative shares of the budget under a fixed allocation."""
        return self.W if allocation == "kernel" else self.sizes_n

    def draw(self, counts: np.ndarray) -> None:
        """Draw ``counts[h]`` more distinct pairs in each stratum ``h`` and evaluate them (one game call each)."""
        for h, z in self.propose(counts):
            batch = np.concatenate([z, ~z])
            self.accept(h, z, np.asarray(self.game(batch), dtype=np.float64).reshape(len(batch), -1))

    def propose(self, counts: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """``counts[h]`` more distinct pairs per stratum, not yet evaluated: ``[(h, z)]``, each pair ``z`` and ``~z``."""
        out = []
        for h, c in enumerate(counts):
            if c > 0:
                z = _draw_pairs(self.m, int(self.s[h]), int(c), int(self.cap[h]), self.rng, self.seen[h])
                for row in z:
                    self.seen[h].add(np.packbits(row).tobytes())
                out.append((h, z))
        return out

    def accept(self, h: int, z: np.ndarray, values: np.ndarray) -> None:
        """Record the values ``(2n, n_out)`` of the pairs ``z`` (then their complements) of stratum ``h``."""
        self.drawn[h].append(z)
        self.values[h].append(values)

    def fit(self, with_var: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """The stratified regression over what was drawn: ``(φ (m, n_out), P, variance (m, n_out), exact)``."""
        if self.cubic:
            return fit_cubic(self.drawn, self.values, self.W, self.cap, self.m, self.delta, with_var)[:4]
        return fit_paired(self.drawn, self.values, self.W, self.cap, self.m, self.delta, with_var)

    def spread(self) -> np.ndarray:
        """``S_h`` per stratum on a pilot fit; strata with fewer than two pairs get the largest one measured."""
        if self.cubic:
            spread = fit_cubic(self.drawn, self.values, self.W, self.cap, self.m, self.delta, True)[4]
        else:
            phi, P = self.fit()[:2]
            spread = stratum_spread(self.drawn, self.values, phi, P, self.m)
        fallback = float(np.max(spread)) if np.any(spread > 0) else 1.0
        return np.where(self.have() >= 2, np.maximum(spread, 1e-12 * fallback), fallback)

    def result(self) -> EstimateResult:
        phi, _, var, exact = self.fit(with_var=True)
        return EstimateResult(phi.T, np.sqrt(np.maximum(var, 0.0)).T, 2 * int(self.have().sum()), exact)


def stratified_kernel_shap(game: Game, m: int, delta: np.ndarray, n_coalitions: int, rng: np.random.Generator,
                           allocation: str = "leverage") -> EstimateResult:
    """Paired, size-stratified Kernel SHAP without replacement (see the module docstring) in ``n_coalitions`` rows.

    ``allocation="cubic"``: the ``neyman`` draw with the cubic regression adjustment of :func:`fit_cubic`.
    """
    delta = np.asarray(delta, dtype=np.float64).reshape(-1)
    _check(m, n_coalitions, delta)
    _check_allocation(allocation)
    d = _Design(game, m, delta, rng, cubic=allocation == "cubic")
    pairs_budget = max(int(n_coalitions) // 2, 1)
    if allocation in ("neyman", "cubic") and pairs_budget < d.cap.sum():
        d.draw(np.minimum(_water_fill(d.sizes_n, d.cap, _pilot_pairs(pairs_budget, len(d.cap), m)), pairs_budget))
        d.draw(_top_up(d.W * d.spread(), d.cap, d.have(), pairs_budget))
    else:
        d.draw(_water_fill(d.shares(allocation), d.cap, pairs_budget))
    return d.result()


def _check_allocation(allocation: str) -> None:
    if allocation not in ("kernel", "leverage", "neyman", "cubic"):
        raise ValueError(f"allocation must be 'kernel', 'leverage', 'neyman' or 'cubic', got {allocation!r}")


def _top_up(target: np.ndarray, cap: np.ndarray, have: np.ndarray, total: int) -> np.ndarray:
    """Pairs to add so the counts approach the allocation ∝ ``target`` (total ``total``) without exceeding it."""
    ideal = _water_fill(target, cap, total)
    extra = np.maximum(ideal - have, 0)
    left = max(int(total) - int(have.sum()), 0)
    if extra.sum() > left:  # the pilot overshot some cells: share what is left in proportion to the shortfalls
        extra = _water_fill(extra.astype(np.float64), cap - have, left)
    return extra


def _pilot_pairs(pairs_budget: int, n_strata: int, m: int) -> int:
    """Pairs of the ``neyman`` pilot: :data:`PILOT_SHARE` of the budget, at least two per stratum and ``2m`` in all.

    ``2m``: every design keeps at least the pilot, and with fewer than about ``m`` pairs its regression is
    singular (measured at 105 players: 104 pilot pairs and no top-up gave a relative error of 2.6).
    """
    return min(max(int(PILOT_SHARE * pairs_budget), 2 * n_strata, 2 * m), pairs_budget)


# ------------------------------------------------------------------------------------------ permutations
def antithetic_permutation_shap(game: Game, m: int, delta: np.ndarray, n_coalitions: int,
                                rng: np.random.Generator) -> EstimateResult:
    """Antithetic permutation sampling: order pairs (π, reversed π) within ``n_coalitions`` rows (``m - 1`` per order)."""
    delta = np.asarray(delta, dtype=np.float64).reshape(-1)
    _check(m, n_coalitions, delta)
    n_pairs = max(int(n_coalitions) // (2 * (m - 1)), 1)
    n_out = len(delta)
    tri = np.tril(np.ones((m - 1, m), dtype=bool))  # prefix j holds the first j + 1 features of the order
    orders = np.empty((2 * n_pairs, m), dtype=np.int64)
    orders[0::2] = np.argsort(rng.random((n_pairs, m)), axis=1)
    orders[1::2] = orders[0::2, ::-1]  # each order followed by its reverse
    masks = np.zeros((2 * n_pairs, m - 1, m), dtype=bool)
    np.put_along_axis(masks, np.broadcast_to(orders[:, None, :], masks.shape), np.broadcast_to(tri, masks.shape),
                      axis=2)
    v = np.asarray(game(masks.reshape(-1, m)), dtype=np.float64).reshape(2 * n_pairs, m - 1, -1)
    chain = np.concatenate([np.zeros((2 * n_pairs, 1, n_out)), v, np.broadcast_to(delta, (2 * n_pairs, 1, n_out))],
                           axis=1)  # v(∅) = 0 .. v(N) = delta along each order
    marg = np.diff(chain, axis=1)  # (orders, position, n_out): the marginal of orders[:, j]
    per_order = np.zeros((2 * n_pairs, m, n_out))
    np.put_along_axis(per_order, np.broadcast_to(orders[:, :, None], marg.shape), marg, axis=1)
    est = 0.5 * (per_order[0::2] + per_order[1::2])  # (n_pairs, m, n_out)
    phi = est.mean(axis=0)
    se = est.std(axis=0, ddof=1) / np.sqrt(n_pairs) if n_pairs > 1 else np.full_like(phi, np.nan)
    return EstimateResult(phi.T, se.T, 2 * n_pairs * (m - 1), False)


def default_estimator(m: int) -> str:
    """The estimator used for a game of ``m`` players by :func:`per_background` in ``shap_kernel``'s sampled mode.

    Chosen by ``benchmarks/bench_shapley_estimators.py`` (docs/benchmarks.md): ``cubic`` per background row had
    the lowest error measured at 17 players (HalfCheetah, exact reference: 0.27× / 0.20× of ``neyman/bg``'s
    error at 2 000 / 20 000 coalitions); below 3 players it is ``neyman`` (no triples to fit).
    """
    if m < 2:
        raise ValueError(f"a game needs at least 2 players, got {m}")
    return "cubic" if m >= 3 else "neyman"


def estimate(name: str, game: Game, m: int, delta: np.ndarray, n_coalitions: int,
             rng: np.random.Generator, active: np.ndarray | None = None) -> EstimateResult:
    """Run the estimator ``name`` (one of :data:`ESTIMATORS`) on the game.

    ``active`` ``(m,)`` bool: the caller's promise that the other players are null (their feature equals
    every background value, so including it changes no coalition's value); they get exactly 0 and the game
    is played on the active ones. ``None``: all are active.
    """
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; expected one of {', '.join(ESTIMATORS)}")
    if active is not None:
        idx = np.flatnonzero(np.asarray(active, dtype=bool).reshape(m))
        delta = np.asarray(delta, dtype=np.float64).reshape(-1)
        if len(idx) < m:
            _check(m, n_coalitions, delta)
            if len(idx) <= 1:
                return _trivial(m, idx, delta)

            def sub(masks: np.ndarray, idx=idx) -> np.ndarray:
                return game(_embed(masks, idx, m))

            r = estimate(name, sub, len(idx), delta, n_coalitions, rng)
            return EstimateResult(_expand(r.phi, idx, m), _expand(r.std_errors, idx, m), r.n_coalitions, r.exact,
                                  r.budget_limited)
    if name == "permutation":
        return antithetic_permutation_shap(game, m, delta, n_coalitions, rng)
    return stratified_kernel_shap(game, m, delta, n_coalitions, rng, allocation=name)


def _embed(masks: np.ndarray, idx: np.ndarray, m: int) -> np.ndarray:
    """Coalitions over the active players ``idx`` as coalitions of all ``m`` (the null players never in)."""
    full = np.zeros((len(masks), m), dtype=bool)
    full[:, idx] = masks
    return full


def _expand(a: np.ndarray, idx: np.ndarray, m: int) -> np.ndarray:
    """``(n_out, len(idx))`` attributions of the active players as ``(n_out, m)``, zeros for the null ones."""
    out = np.zeros((a.shape[0], m))
    out[:, idx] = a
    return out


def _trivial(m: int, idx: np.ndarray, delta: np.ndarray) -> EstimateResult:
    """At most one active player: it gets ``delta`` (efficiency), the null players 0; exact, no rows."""
    phi = np.zeros((len(delta), m))
    if len(idx):
        phi[:, idx[0]] = delta
    else:  # no player moves the game, so delta should be 0: shared evenly, efficiency still exact
        phi[:] = (delta / m)[:, None]
    return EstimateResult(phi, np.zeros_like(phi), 0, True)


# ------------------------------------------------------------------------------------------ per background row
RowsGame = Callable[[np.ndarray, np.ndarray], np.ndarray]


def per_background(name: str, rows_game: RowsGame, m: int, weights: np.ndarray, deltas: np.ndarray,
                   n_coalitions: int, rng: np.random.Generator, deadline: Deadline | None = None,
                   active: np.ndarray | None = None) -> EstimateResult:
    """``φ = Σ_k w_k φ_k``, each background row's game ``v_k(S) = f(x_S, c_k) - f(c_k)`` estimated on its own draw.

    ``rows_game(masks, rows)`` is ``f(x_S, c_rows) - f(c_rows)`` ``(n, n_out)`` (one black-box row per
    coalition; ``rows`` ``(n,)`` the background row of each mask), ``deltas[k] = f(x) - f(c_k)``. At the
    black-box rows of ``n_coalitions`` shared coalitions (``n × k`` rows) every row's game gets ``n``
    coalitions of its own: the same cost, but the rows' sampling errors are independent instead of the shared
    draw's, which are correlated across rows (the same coalitions miss the same interactions). With ``neyman``
    and ``cubic`` the strata of all rows are allocated jointly (``n_kh ∝ w_k W_h S_kh`` after a pilot), so rows
    whose game is nearly additive (a centre close to ``x``) give their budget to the others. ``kernel``,
    ``leverage``, ``neyman`` and ``cubic`` make one ``rows_game`` call per phase for all rows. Efficiency holds
    for each row, hence for the mix; the variances add with weights ``w_k²``. The result's ``n_coalitions`` is
    in shared-coalition units (single-row evaluations / ``k``), the benchmark's currency.

    ``active`` ``(k, m)`` bool: ``active[k, i]`` False is the caller's promise that player ``i`` is null in row
    ``k``'s game (``x_i`` equals ``c_k``'s value: putting it in a coalition changes no input). Row ``k``'s game
    is then played on its active players only (the null ones get exactly 0, no rows are spent on them; a row
    with at most one active player is exact for free), and the rows' pairs budget (``n_coalitions / 2`` each)
    is shared over all rows: what a small row cannot use (its game enumerated) goes to the others. ``None``:
    all active. On Ant with contact forces (105 observations) a row has 34-51 active players.

    ``deadline`` (:class:`xaiframe.core.budget.Deadline`; not for ``permutation``): the draw is made in two
    phases, the first (:data:`PILOT_SHARE` of the budget, at least two pairs per stratum: the minimum done
    whatever the deadline) timed, the second cut to the pairs that the measured cost says fit in what is left
    (with :data:`COST_MARGIN`); ``budget_limited`` then says whether it was cut.
    """
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) < 1 or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights must be finite, non-negative and not all zero")
    w = w / w.sum()
    deltas = np.asarray(deltas, dtype=np.float64).reshape(len(w), -1)
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; expected one of {', '.join(ESTIMATORS)}")
    _check(m, n_coalitions, deltas)
    act = np.ones((len(w), m), dtype=bool) if active is None else np.asarray(active, dtype=bool).reshape(len(w), m)
    seeds = rng.integers(0, 2 ** 63 - 1, size=len(w))  # one stream per row: the same answer whatever the order
    if name == "permutation":
        if deadline is not None:
            raise ValueError("a deadline needs a stratified estimator ('kernel', 'leverage', 'neyman' or 'cubic')")
        results = []
        for k in range(len(w)):
            idx = np.flatnonzero(act[k])
            if len(idx) <= 1:
                results.append(_trivial(m, idx, deltas[k]))
                continue

            def one_row(z: np.ndarray, k=k, idx=idx) -> np.ndarray:
                return rows_game(_embed(z, idx, m), np.full(len(z), k))

            r = antithetic_permutation_shap(one_row, len(idx), deltas[k], n_coalitions,
                                            np.random.default_rng(int(seeds[k])))
            results.append(EstimateResult(_expand(r.phi, idx, m), _expand(r.std_errors, idx, m), r.n_coalitions,
                                          False))
    else:
        results = _joint_designs(name, rows_game, m, w, deltas, n_coalitions, seeds, deadline, act)
    phi = sum(w[k] * r.phi for k, r in enumerate(results))
    var = sum((w[k] * r.std_errors) ** 2 for k, r in enumerate(results))
    spent = sum(r.n_coalitions for r in results)
    return EstimateResult(phi, np.sqrt(var), int(round(spent / len(w))), all(r.exact for r in results),
                          any(r.budget_limited for r in results))


def _evaluate_all(designs: list[_Design], proposals: list[list[tuple[int, np.ndarray]]], rows_game: RowsGame,
                  rows: list[int], m: int) -> None:
    """Evaluate every design's proposed pairs in one ``rows_game`` call and hand each its values.

    ``designs[j]`` plays background row ``rows[j]`` on its players ``designs[j].index`` of the ``m``.
    """
    masks, which, spans = [], [], []
    for j, props in enumerate(proposals):
        for h, z in props:
            batch = np.concatenate([z, ~z])
            masks.append(_embed(batch, designs[j].index, m))
            which.append(np.full(len(batch), rows[j]))
            spans.append((j, h, z, len(batch)))
    if not masks:
        return
    values = np.asarray(rows_game(np.concatenate(masks), np.concatenate(which)), dtype=np.float64)
    values = values.reshape(sum(sp[3] for sp in spans), -1)
    at = 0
    for j, h, z, n in spans:
        designs[j].accept(h, z, values[at:at + n])
        at += n


def _joint_designs(name: str, rows_game: RowsGame, m: int, w: np.ndarray, deltas: np.ndarray, n_coalitions: int,
                   seeds: np.ndarray, deadline: Deadline | None = None,
                   act: np.ndarray | None = None) -> list[EstimateResult]:
    """Each row's design; ``neyman``/``cubic``: the pilot per row, then the rest of all rows' budget over (row, stratum)."""
    if act is None:
        act = np.ones((len(w), m), dtype=bool)
    results: list[EstimateResult | None] = [None] * len(w)
    rows, designs = [], []
    for k in range(len(w)):
        idx = np.flatnonzero(act[k])
        if len(idx) <= 1:
            results[k] = _trivial(m, idx, deltas[k])
        else:
            rows.append(k)
            designs.append(_Design(lambda z: None, len(idx), deltas[k], np.random.default_rng(int(seeds[k])),
                                   cubic=name == "cubic", index=idx))
    if not designs:
        return results
    pairs_budget = max(int(n_coalitions) // 2, 1)
    total = pairs_budget * len(w)  # every row's pairs, the trivial rows' too (they spend none)
    caps = [d.cap for d in designs]
    cap_all = np.concatenate(caps)
    adaptive = name in ("neyman", "cubic")
    split = np.cumsum([len(c) for c in caps])[:-1]

    def expand(d: _Design, r: EstimateResult) -> EstimateResult:
        return EstimateResult(_expand(r.phi, d.index, m), _expand(r.std_errors, d.index, m), r.n_coalitions,
                              r.exact)

    def fixed_shares(d: _Design) -> np.ndarray:
        sh = d.sizes_n if adaptive else d.shares(name)
        return sh / sh.sum()  # each row the same total share; capped (enumerated) rows pass the rest on

    one_phase = total >= cap_all.sum() or not adaptive
    if one_phase and deadline is None:
        counts = _water_fill(np.concatenate([fixed_shares(d) for d in designs]), cap_all, total)
        _evaluate_all(designs, [d.propose(c) for d, c in zip(designs, np.split(counts, split))], rows_game, rows, m)
        for k, d in zip(rows, designs):
            results[k] = expand(d, d.result())
        return results
    first = [np.minimum(_water_fill(fixed_shares(d), d.cap, _pilot_pairs(pairs_budget, len(d.cap), d.m)),
                        pairs_budget) for d in designs]
    clock = Deadline(None)
    _evaluate_all(designs, [d.propose(f) for d, f in zip(designs, first)], rows_game, rows, m)
    have_now = int(sum(int(f.sum()) for f in first))
    per_pair = clock.elapsed() / max(have_now, 1)
    limited = False
    if deadline is not None:  # what the first phase's cost says fits in what is left
        fit = int(max(deadline.remaining(), 0.0) / max(COST_MARGIN * per_pair, 1e-12))
        limited = have_now + fit < min(total, int(cap_all.sum()))
        total = min(total, have_now + fit)
    if adaptive:
        target = np.concatenate([w[k] * d.W * d.spread() for k, d in zip(rows, designs)])  # (row, stratum)
    else:
        target = np.concatenate([fixed_shares(d) for d in designs])
    have = np.concatenate([d.have() for d in designs])
    extra = _top_up(target, cap_all, have, total)
    _evaluate_all(designs, [d.propose(e) for d, e in zip(designs, np.split(extra, split))], rows_game, rows, m)
    for k, d in zip(rows, designs):
        results[k] = expand(d, d.result())
        results[k].budget_limited = limited
    return results
