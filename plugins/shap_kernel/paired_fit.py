"""The regression step of the paired Kernel SHAP estimators (:mod:`xaiframe_shap.estimators`): the constrained
weighted least squares on the pairs' odd parts, its HC3-type standard error, and the ``cubic`` regression
adjustment (three-way terms of the largest attributions in the fit, exact Shapley values of the fitted cubic plus
Kernel SHAP of the residual; no extra black-box rows, efficiency exact)."""
from __future__ import annotations

from itertools import combinations
from math import comb

import numpy as np

__all__ = ["CHUNK", "CUBIC_RIDGE", "MAX_TRIPLES", "TRIPLE_SHARE", "constrained_inverse", "constrained_solve", "fit_cubic",
           "fit_paired", "influence", "n_screened", "split_pairs", "stratum_spread"]

#: pairs per block when the standard error is accumulated
CHUNK = 2048
#: ``cubic``: the ridge on the triple terms, relative to the mean diagonal of the linear block
CUBIC_RIDGE = 1e-2
#: ``cubic``: most triple terms (CPU and memory: the regression is ``m + T`` wide)
MAX_TRIPLES = 800
#: ``cubic``: triple terms at most this share of the pairs drawn (the rest of the fit's degrees of freedom)
TRIPLE_SHARE = 0.35


def constrained_inverse(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For the normal matrix ``A`` of a fit under ``Σ θ = c``: ``(P, g)`` with ``θ = P b + g c`` (``b`` the
    right-hand side), ``P`` the constrained inverse."""
    ones = np.ones(len(A))
    A_inv = np.linalg.pinv(A, hermitian=True)
    a1 = A_inv @ ones
    denom = float(ones @ a1)
    return A_inv - np.outer(a1, a1) / denom, a1 / denom


def constrained_solve(Z: np.ndarray, y: np.ndarray, w: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``min Σ w (y - Zφ)²`` with ``Σ φ = delta`` exactly: ``(φ (m, n_out), P (m, m))``, ``P`` the constrained inverse."""
    P, g = constrained_inverse(Z.T @ (w[:, None] * Z))
    phi = P @ (Z.T @ (w[:, None] * y)) + np.outer(g, delta)
    phi += (delta - phi.sum(axis=0)) / len(phi)  # rounding: efficiency to the last bit
    return phi, P


def fit_paired(drawn: list[list[np.ndarray]], values: list[list[np.ndarray]], W: np.ndarray, cap: np.ndarray, m: int,
         delta: np.ndarray, with_var: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """The stratified regression over what was drawn: ``(φ (m, n_out), P, variance (m, n_out), exact)``."""
    Zs, ys, ws = [], [], []
    for h, d in enumerate(drawn):
        if not d:
            continue
        z = np.concatenate(d)
        n = len(z)
        vz, vc = split_pairs(values[h], d)
        Zs.append(np.concatenate([z, ~z]).astype(np.float64))
        ys.append(np.concatenate([vz, vc]))
        ws.append(np.full(2 * n, W[h] / (2.0 * n)))
    Z, y, w = np.concatenate(Zs), np.concatenate(ys), np.concatenate(ws)
    phi, P = constrained_solve(Z, y, w, delta)
    n_have = np.array([sum(len(z) for z in d) for d in drawn])
    exact = bool(np.all(n_have >= cap))
    if not with_var:
        return phi, P, np.zeros_like(phi), exact
    per_pair: dict[int, np.ndarray] = {}  # each sampled stratum's covariance of one pair's influence
    for h, d in enumerate(drawn):
        n = int(n_have[h])
        if n < 2 or n >= cap[h]:
            continue  # enumerated: no sampling variance; a single pair: below
        z = np.concatenate(d).astype(np.float64)
        vz, vc = split_pairs(values[h], d)
        s1 = np.zeros((m, phi.shape[1]))
        s2 = np.zeros((m, m, phi.shape[1]))
        for a in range(0, n, CHUNK):  # in chunks: (n, m, n_out) influences of a large draw would not fit memory
            u = influence(z[a:a + CHUNK], vz[a:a + CHUNK], vc[a:a + CHUNK], phi)
            s1 += u.sum(axis=0)
            for o in range(u.shape[2]):  # one BLAS product per output (einsum would not use BLAS here)
                s2[:, :, o] += u[:, :, o].T @ u[:, :, o]
        per_pair[h] = (s2 - np.einsum("io,jo->ijo", s1, s1) / n) / (n - 1)
    # a stratum sampled with one pair has no spread of its own: it gets the widest per-pair spread measured
    widest = max(per_pair.values(), key=lambda c: float(np.trace(c.sum(axis=2)))) if per_pair else None
    cov = np.zeros((m, m, phi.shape[1]))
    for h in range(len(drawn)):
        n = int(n_have[h])
        if n < 1 or n >= cap[h]:
            continue
        c = per_pair.get(h, widest)
        if c is None:
            return phi, P, np.full_like(phi, np.nan), exact  # nothing sampled twice: no error estimate
        cov += (W[h] / 2.0) ** 2 * (1.0 - n / float(cap[h])) * c / n
    var = np.einsum("ai,ijo,aj->ao", P, cov, P)
    return phi, P, var, exact


def n_screened(m: int, n_pairs: int) -> int:
    """Features whose triples enter the ``cubic`` fit: the most ``r`` with ``C(r, 3)`` within the caps."""
    most = min(MAX_TRIPLES, int(TRIPLE_SHARE * n_pairs))
    r = 0
    while r < m and comb(r + 1, 3) <= most:
        r += 1
    return r if r >= 3 else 0


def fit_cubic(drawn: list[list[np.ndarray]], values: list[list[np.ndarray]], W: np.ndarray, cap: np.ndarray, m: int,
               delta: np.ndarray, with_var: bool = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, np.ndarray]:
    """The ``cubic`` regression: ``(φ (m, n_out), None, variance (m, n_out), exact, S_h per stratum)``.

    Only a pair's *odd* part ``o(x) = (v(z) - v(z̄)) / 2`` (``x = 2z - 1`` in ±1 coding) enters Kernel SHAP's
    paired regression: its even part is absorbed by the efficiency constraint. The Shapley value of a Walsh
    term ``Π_{j∈T} x_j`` is ``2 / |T|`` for each ``j ∈ T`` when ``|T|`` is odd and zero when even, so the odd
    part's degree-1 terms carry the linear attribution and its degree-3 terms are the first that the
    linear fit leaks (paired Kernel SHAP is exact up to order 2). Here ``o`` is fitted (stratum weights
    ``W_h / n_h`` per pair, the triples ridge-shrunk by :data:`CUBIC_RIDGE`) on ``x`` and the triples of
    the ``r`` features with the largest linear attribution (``C(r, 3) ≤`` :data:`MAX_TRIPLES` and
    :data:`TRIPLE_SHARE` × pairs) under ``Σ a + Σ b = o(1) = δ / 2``; ``φ = 2a + (2/3) Σ_{T∋i} b_T``.

    By Frisch-Waugh this is ``Shapley(ĝ) + KernelSHAP(v - ĝ)`` for the fitted cubic ``ĝ`` (a regression
    adjustment / control variate that costs no rows): efficient, exact for games whose odd part has no
    terms above degree 3 and, since Kernel SHAP is exact when every coalition is in, exact when enumerated
    whatever ``ĝ``. The standard error is the stratified sandwich of the joint fit with each residual
    divided by ``1 - h`` (its leverage: the in-sample residuals of a wide fit are too small otherwise).
    """
    keep = [h for h, d in enumerate(drawn) if d]
    n_h = np.array([sum(len(z) for z in d) for d in drawn], dtype=np.int64)
    exact = bool(np.all(n_h >= cap))
    n_out = len(delta)
    zs, os_, ws, hs = [], [], [], []
    for h in keep:
        z = np.concatenate(drawn[h])
        vz, vc = split_pairs(values[h], drawn[h])
        zs.append(z)
        os_.append(0.5 * (vz - vc))
        ws.append(np.full(len(z), W[h] / len(z)))
        hs.append(np.full(len(z), h))
    X = 2.0 * np.concatenate(zs) - 1.0
    o, w, hh = np.concatenate(os_), np.concatenate(ws), np.concatenate(hs)
    n = len(X)
    sampled = n_h < cap
    r = 0 if exact else n_screened(m, n)

    def solve(F: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray]:
        A = F.T @ (w[:, None] * F)
        if ridge > 0 and F.shape[1] > m:
            A[m:, m:] += ridge * float(np.trace(A[:m, :m])) / m * np.eye(F.shape[1] - m)
        P, g = constrained_inverse(A)
        return P @ (F.T @ (w[:, None] * o)) + np.outer(g, 0.5 * delta), P

    theta, P = solve(X, 0.0)
    G = 2.0 * np.eye(m)
    F = X
    if r:
        top = np.sort(np.argsort(-np.abs(theta).sum(axis=1), kind="stable")[:r])
        T = np.array(list(combinations(top.tolist(), 3)), dtype=np.int64)
        F = np.hstack([X, X[:, T[:, 0]] * X[:, T[:, 1]] * X[:, T[:, 2]]])
        G = np.zeros((m, F.shape[1]))
        G[:, :m] = 2.0 * np.eye(m)
        for j, t in enumerate(T):
            G[t, m + j] = 2.0 / 3.0
        theta, P = solve(F, CUBIC_RIDGE)
    phi = G @ theta
    phi += (delta - phi.sum(axis=0)) / m  # rounding: efficiency to the last bit
    spread = np.zeros(len(drawn))
    var = np.zeros_like(phi)
    if not with_var:
        return phi, None, var, exact, spread
    M = G @ P  # φ's sensitivity to the normal equations' right-hand side
    s1 = np.zeros((len(drawn), m, n_out))  # per stratum: sums and sums of squares of a pair's influence on φ
    s2 = np.zeros((len(drawn), m, n_out))
    for a in range(0, n, CHUNK):
        Fa = F[a:a + CHUNK]
        lev = np.clip(w[a:a + CHUNK] * np.einsum("ij,jk,ik->i", Fa, P, Fa, optimize=True), 0.0, 0.9)
        e = (o[a:a + CHUNK] - Fa @ theta) / (1.0 - lev)[:, None]
        u = (Fa @ M.T)[:, :, None] * e[:, None, :]  # (pairs, m, n_out)
        ha = hh[a:a + CHUNK]
        for h in np.unique(ha):
            sel = u[ha == h]
            s1[h] += sel.sum(axis=0)
            s2[h] += (sel * sel).sum(axis=0)
    per = {}
    for h in range(len(drawn)):
        k = int(n_h[h])
        if k >= 2 and sampled[h]:
            per[h] = np.maximum(s2[h] - s1[h] ** 2 / k, 0.0) / (k - 1)
            spread[h] = float(np.sqrt(np.mean(per[h])))
    # a stratum sampled with one pair has no spread of its own: it gets the widest per-pair spread measured
    widest = max(per.values(), key=lambda c: float(c.sum())) if per else None
    for h in range(len(drawn)):
        k = int(n_h[h])
        if k < 1 or not sampled[h]:
            continue
        c = per.get(h, widest)
        if c is None:
            return phi, None, np.full_like(phi, np.nan), exact, spread
        var += W[h] ** 2 * (1.0 - k / float(cap[h])) * c / k
    return phi, None, var, exact, spread


def split_pairs(values: list[np.ndarray], drawn: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The values of the drawn coalitions and of their complements, batch by batch (each batch is ``[z; z̄]``)."""
    vz, vc = [], []
    for v, z in zip(values, drawn):
        vz.append(v[: len(z)])
        vc.append(v[len(z):])
    return np.concatenate(vz), np.concatenate(vc)


def influence(z: np.ndarray, vz: np.ndarray, vc: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """A pair's term ``z e + z̄ ē`` of the normal equations at ``φ``: ``(n, m, n_out)``."""
    zc = 1.0 - z
    e, ec = vz - z @ phi, vc - zc @ phi
    return z[:, :, None] * e[:, None, :] + zc[:, :, None] * ec[:, None, :]


def stratum_spread(drawn: list[list[np.ndarray]], values: list[list[np.ndarray]], phi: np.ndarray, P: np.ndarray,
                    m: int) -> np.ndarray:
    """``S_h``: the root mean square (over features and outputs) spread of ``P u`` within each stratum."""
    out = np.zeros(len(drawn))
    for h, d in enumerate(drawn):
        if sum(len(z) for z in d) < 2:
            continue
        z = np.concatenate(d).astype(np.float64)
        vz, vc = split_pairs(values[h], d)
        u = np.einsum("ij,njo->nio", P, influence(z, vz, vc, phi))
        out[h] = float(np.sqrt(np.mean(np.var(u, axis=0, ddof=1))))
    return out
