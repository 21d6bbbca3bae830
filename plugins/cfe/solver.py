"""The per-leaf counterfactual problem (Paper E eq. 1 and 2) and its exact solver.

Inside leaf ``l`` the surrogate is linear, ``y' = W x' + b``, and the feasible
set is a polytope: the leaf's region (thresholds on its path) intersected
with the input bounds is a box, and the action bounds ``a_lo <= W x' + b <=
a_hi`` add a few half-spaces. With ``d = x' - x`` in units of each feature's
range and output changes in units of each action's range, the objective is

    cost(d) = w_dist * D(d)  -/+  w_out * ||y' - y_ref||^2  +  w_sparse * ||d||_0

with ``-`` and ``y_ref = b(x)`` for the plain counterfactual (eq. 1, push the
action away) and ``+`` and ``y_ref = Y`` for the requested contrast (eq. 2,
pull it towards ``Y``; eq. 2 prints the sign as ``-``, but the text asks for
the output "as close as possible to Y").

Why enumeration, and why it is exact. Fix the support ``S`` (the features
allowed to change; the L0 term is then a constant) and, for ``D = L1``, the
sign of every change (an orthant, on which the L1 term is linear). On that
piece the cost is a quadratic function of ``d_S`` over a polytope. The
minimum of *any* quadratic over a polytope lies in the relative interior of
some face and is the unique stationary point of the quadratic on that face's
affine hull (a flat or descending direction inside the face would lead to a
lower-dimensional face with the same or a lower cost). So enumerating the
faces (active sets of box and output-bound constraints), solving one small
KKT system per face and keeping the feasible points finds the global minimum
-- no iterations, no local minima, no tolerances to tune, and all of it
vectorised. In the default mode the quadratic is concave (``-||.||^2``), and
only vertices can be minima, which shortens the list to the box corners plus
the vertices where an action bound or a validity hyperplane (below) is
active; box corners need no solve at all. Faces touching ``d_j = 0`` belong
to a smaller support and are covered there. A generic NLP solver (e.g.
SLSQP) would iterate per leaf and can stop in a local minimum of the
non-convex default objective. The one term outside the exact solve is eq.
4's output sparsity in contrast mode: it is piecewise constant and only
re-ranks the candidates.

Validity as a constraint. Taken alone, eq. 1 is ill-posed for gentle leaf
functions: when the distance term outweighs the output term near ``x``,
the infimum is approached by vanishing changes, i.e. no counterfactual at
all (eq. 2 likewise when staying put is cheapest). So the leaf problem also
requires the *surrogate* to predict a valid change: ``|y'_o - y_o| >= tau *
range_o`` for some ``o`` (a union of half-spaces). In contrast mode,
validity means the normalised distance to ``Y`` shrank by ``tau``, a ball
in output space; the solve uses its tightest linear relaxation, a progress
of at least ``tau`` along the direction from ``y`` to ``Y`` (one
half-space that contains the ball; identical to it for one action up to
overshooting the target). Each adds a hyperplane whose faces are
enumerated like the others (at most one such row active at a time).
The result is the nearest state where the tree predicts the required
change, moved further only where the extra change of action pays for the
extra distance. Candidates the tree does not predict valid are kept as a
fallback (the black box may disagree with the tree) but ranked last.

The sparsity term is handled by enumerating supports of at most
``max_changed`` features (``||d||_0`` is what makes the problem
combinatorial); explanations changing more features than that are not
considered, which is also what keeps them readable.

``norm='l2sq'`` replaces the L1 distance by the squared Euclidean one (still
a quadratic, so the same exact enumeration applies; the plain Euclidean norm
is not quadratic and is not offered).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations, product
from typing import Sequence

import numpy as np

__all__ = ["Objective", "box_vertex_choices", "supports", "face_candidates", "canonical_groups", "NORMS"]

NORMS = ("l1", "l2sq")


@dataclass(frozen=True)
class Objective:
    """Weights and scales of eq. 1 / eq. 2, evaluated on candidate states (rows)."""

    distance_weight: float
    output_weight: float
    sparsity_weight: float
    norm: str
    in_scale: np.ndarray  # (m,) feature ranges: distances are measured in these units
    out_scale: np.ndarray  # (n_out,) action ranges
    contrast: bool = False  # False: eq. 1 (push away from y_ref); True: eq. 2 (pull towards y_ref)
    #: the validity threshold tau (a fraction of each action's range); also where eq. 4's sparsity(y')
    #: counts an output as changed
    output_change_fraction: float = 0.1
    #: weight of eq. 4's sparsity(y') in contrast mode (None: ``sparsity_weight``); piecewise constant, so
    #: the exact solve ignores it and it only re-ranks the candidates
    output_sparsity_weight: float | None = None

    def distance(self, D: np.ndarray) -> np.ndarray:
        """Distance term of changes ``D`` (..., m) in feature units."""
        dn = D / self.in_scale
        if self.norm == "l1":
            return np.abs(dn).sum(axis=-1)
        return np.square(dn).sum(axis=-1)

    def n_changed(self, D: np.ndarray) -> np.ndarray:
        return (np.abs(D / self.in_scale) > 1e-12).sum(axis=-1)

    def cost(self, D: np.ndarray, Yc: np.ndarray, y_ref: np.ndarray, y_fact: np.ndarray) -> np.ndarray:
        """Full objective for state changes ``D`` (..., m) with outputs ``Yc`` (..., n_out)."""
        out = np.square((Yc - y_ref) / self.out_scale).sum(axis=-1)
        cost = self.distance_weight * self.distance(D) + self.sparsity_weight * self.n_changed(D)
        if self.contrast:
            moved = (np.abs((Yc - y_fact) / self.out_scale) > self.output_change_fraction).sum(axis=-1)
            w_out_sparse = self.sparsity_weight if self.output_sparsity_weight is None else self.output_sparsity_weight
            return cost + self.output_weight * out + w_out_sparse * moved
        return cost - self.output_weight * out

    def quadratic(self, W: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``H, g`` of the smooth part ``0.5 d'Hd + g'd`` for ``y' - y_ref = W d + e`` (no L1 term)."""
        A = W / self.out_scale[:, None]
        en = e / self.out_scale
        sign = 1.0 if self.contrast else -1.0
        H = 2.0 * sign * self.output_weight * (A.T @ A)
        g = 2.0 * sign * self.output_weight * (A.T @ en)
        if self.norm == "l2sq":
            H = H + np.diag(2.0 * self.distance_weight / np.square(self.in_scale))
        return H, g

    def direction(self, y_fact: np.ndarray, y_ref: np.ndarray) -> np.ndarray:
        """Unit vector from the factual action towards the target, in range-normalised units."""
        v = (y_ref - y_fact) / self.out_scale
        n = np.linalg.norm(v)
        return v / n if n > 0 else v

    def change(self, Yc: np.ndarray, y_fact: np.ndarray, y_ref: np.ndarray) -> np.ndarray:
        """How far outputs ``Yc`` moved, as a fraction of the ranges: away from ``y_fact`` (the largest
        single action change), or in contrast mode towards the target ``y_ref`` (how much the
        range-normalised Euclidean distance to the target shrank)."""
        if self.contrast:
            gap0 = np.linalg.norm((y_fact - y_ref) / self.out_scale)
            return gap0 - np.linalg.norm((Yc - y_ref) / self.out_scale, axis=-1)
        return np.max(np.abs(Yc - y_fact) / self.out_scale, axis=-1)

    def progress(self, Yc: np.ndarray, y_fact: np.ndarray, y_ref: np.ndarray) -> np.ndarray:
        """Contrast mode: progress along the direction from ``y_fact`` to the target (>= :meth:`change`)."""
        return ((Yc - y_fact) / self.out_scale) @ self.direction(y_fact, y_ref)

    def valid(self, Yc: np.ndarray, y_fact: np.ndarray, y_ref: np.ndarray, rtol: float = 0.0) -> np.ndarray:
        """Validity: :meth:`change` reaches the threshold ``output_change_fraction``."""
        return self.change(Yc, y_fact, y_ref) >= self.output_change_fraction * (1 - rtol)

    @property
    def vertices_only(self) -> bool:
        """True when the per-piece quadratic is concave, so only vertices can be minima."""
        return (not self.contrast) and self.norm == "l1"


# ----------------------------------------------------------------- enumerations
@lru_cache(maxsize=64)
def supports(m: int, s: int) -> np.ndarray:
    """All supports of size ``s`` among ``m`` features, ``(n, s)``."""
    return np.array(list(combinations(range(m), s)), dtype=np.int64).reshape(-1, s)


@lru_cache(maxsize=64)
def _membership(m: int, s: int) -> np.ndarray:
    """``(n_sup, m)`` bool: which features each support of size ``s`` contains."""
    sup = supports(m, s)
    mem = np.zeros((len(sup), m), dtype=bool)
    mem[np.repeat(np.arange(len(sup)), s), sup.ravel()] = True
    return mem


@lru_cache(maxsize=32)
def box_vertex_choices(m: int, max_changed: int) -> np.ndarray:
    """Box corners of every support of at most ``max_changed`` features, as codes ``(V, m)``.

    Code 0 keeps the feature, 1 moves it to the region's lower end, 2 to its upper end.
    """
    rows = []
    for s in range(1, min(max_changed, m) + 1):
        for sup in combinations(range(m), s):
            for bits in product((1, 2), repeat=s):
                r = np.zeros(m, dtype=np.int8)
                r[list(sup)] = bits
                rows.append(r)
    return np.array(rows, dtype=np.int8).reshape(-1, m)


@dataclass(frozen=True)
class _Group:
    """Active-set patterns of one shape: ``f`` free coordinates, ``k`` active output bounds."""

    f: int
    k: int
    free_pos: np.ndarray  # (P, f) positions inside the support
    fix_state: np.ndarray  # (P, s) 0 free, 1 at lower end, 2 at upper end
    face_sel: np.ndarray  # (P, k) indices into the leaf's list of output faces
    sigma: np.ndarray  # (P, f) sign of each free change (L1 orthant), 0 when not needed

    @property
    def selector(self) -> np.ndarray:
        """``(P, f, s)``: one-hot rows picking each pattern's free positions out of the support."""
        sel = self.__dict__.get("_selector")
        if sel is None:
            (P, f), s = self.free_pos.shape, self.fix_state.shape[1]
            sel = np.zeros((P, f, s))
            if f:
                sel[np.repeat(np.arange(P), f), np.tile(np.arange(f), P), self.free_pos.ravel()] = 1.0
            object.__setattr__(self, "_selector", sel)
        return sel


def canonical_groups(s: int, face_group: Sequence[int], face_validity: Sequence[bool], vertices_only: bool,
                     l1: bool) -> tuple[tuple["_Group", ...], np.ndarray]:
    """:func:`_groups` for hyperplanes in any order: ``(groups, perm)``, ``perm[face_sel]`` are row indices.

    The patterns only depend on how many bound and validity rows each output
    has, not on which output it is, so rows are put in a canonical order
    (outputs sorted by that signature) before the cached enumeration.
    """
    g = np.asarray(face_group, dtype=np.int64).reshape(-1)
    v = np.asarray(face_validity, dtype=bool).reshape(-1)
    key = (s, g.tobytes(), v.tobytes(), vertices_only, l1)
    hit = _CANONICAL.get(key)
    if hit is not None:
        return hit
    if len(_CANONICAL) > 8192:
        _CANONICAL.clear()
    _CANONICAL[key] = out = _canonical_groups(s, g, v, vertices_only, l1)
    return out


_CANONICAL: dict = {}


def _canonical_groups(s: int, g: np.ndarray, v: np.ndarray, vertices_only: bool,
                      l1: bool) -> tuple[tuple["_Group", ...], np.ndarray]:
    if not len(g):
        return _groups(s, (), (), vertices_only, l1), np.zeros(0, dtype=np.int64)
    outs, inv = np.unique(g, return_inverse=True)
    n_val = np.bincount(inv, weights=v, minlength=len(outs))
    n_all = np.bincount(inv, minlength=len(outs))
    perm = np.lexsort((v, inv, n_val[inv], n_all[inv]))
    gs = inv[perm]
    labels = np.cumsum(np.r_[0, gs[1:] != gs[:-1]])
    return _groups(s, tuple(int(x) for x in labels), tuple(bool(x) for x in v[perm]), vertices_only, l1), perm


@lru_cache(maxsize=4096)
def _groups(s: int, face_outputs: tuple[int, ...], face_validity: tuple[bool, ...], vertices_only: bool,
            l1: bool) -> tuple[_Group, ...]:
    """Every face of a support's polytope except the plain box corners, grouped by shape.

    Rows of one output are parallel, so at most one per output is active; a
    vertex of one piece of the validity union has at most one validity row.
    """
    face_sets: dict[int, list[tuple[int, ...]]] = {}
    for k in range(0, min(s, len(face_outputs)) + 1):
        face_sets[k] = [c for c in combinations(range(len(face_outputs)), k)
                        if len({face_outputs[i] for i in c}) == k and sum(face_validity[i] for i in c) <= 1]
    groups = []
    for f in range(0, s + 1):
        ks = [f] if vertices_only else list(range(0, min(f, len(face_outputs)) + 1))
        for k in ks:
            if f == 0 and k == 0:
                continue  # box corners: enumerated without a solve
            if k not in face_sets or not face_sets[k]:
                continue
            need_sigma = l1 and f > k
            rows = []
            for free in combinations(range(s), f):
                fixed = [p for p in range(s) if p not in free]
                for sides in product((1, 2), repeat=len(fixed)):
                    state = np.zeros(s, dtype=np.int8)
                    state[fixed] = sides
                    for faces in face_sets[k]:
                        for sig in (product((-1, 1), repeat=f) if need_sigma else [(0,) * f]):
                            rows.append((free, state, faces, sig))
            if not rows:
                continue
            groups.append(_Group(
                f, k,
                np.array([r[0] for r in rows], dtype=np.int64).reshape(len(rows), f),
                np.array([r[1] for r in rows], dtype=np.int8).reshape(len(rows), s),
                np.array([r[2] for r in rows], dtype=np.int64).reshape(len(rows), k),
                np.array([r[3] for r in rows], dtype=np.float64).reshape(len(rows), f),
            ))
    return tuple(groups)


# ---------------------------------------------------------------- linear algebra
def _solve_small(M: np.ndarray, r: np.ndarray, rel_tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """Solve a stack of small systems ``M x = r``; returns ``(x, ok)``, ``ok`` False where singular.

    Closed forms (Cramer's rule) for sizes 1-3, which are much faster than a
    LAPACK call per matrix; singularity is judged relative to the rows' norms.
    """
    q = M.shape[-1]
    scale = np.prod(np.linalg.norm(M, axis=-1), axis=-1)  # Hadamard bound on |det|
    if q == 1:
        det = M[..., 0, 0]
        ok = np.abs(det) > rel_tol * scale
        x = r / np.where(ok, det, 1.0)[..., None]
        return x, ok
    if q == 2:
        a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
        det = a * d - b * c
        ok = np.abs(det) > rel_tol * scale
        inv = 1.0 / np.where(ok, det, 1.0)
        x0 = (d * r[..., 0] - b * r[..., 1]) * inv
        x1 = (a * r[..., 1] - c * r[..., 0]) * inv
        return np.stack([x0, x1], axis=-1), ok
    if q == 3:
        c0 = np.cross(M[..., 1, :], M[..., 2, :])
        c1 = np.cross(M[..., 2, :], M[..., 0, :])
        c2 = np.cross(M[..., 0, :], M[..., 1, :])
        det = np.einsum("...i,...i->...", M[..., 0, :], c0)
        ok = np.abs(det) > rel_tol * scale
        inv = 1.0 / np.where(ok, det, 1.0)
        # inverse = [c0 c1 c2] / det (columns), so x = (c0 r0 + c1 r1 + c2 r2) / det
        x = (c0 * r[..., 0:1] + c1 * r[..., 1:2] + c2 * r[..., 2:3]) * inv[..., None]
        return x, ok
    sign, logdet = np.linalg.slogdet(M)
    ok = (sign != 0) & (logdet > np.log(rel_tol) + np.log(np.maximum(scale, 1e-300)))
    Ms = np.where(ok[..., None, None], M, np.eye(q))
    return np.linalg.solve(Ms, r[..., None])[..., 0], ok


# ------------------------------------------------------------------- the engine
def face_candidates(z: np.ndarray, lo: np.ndarray, hi: np.ndarray, W: np.ndarray, c0: np.ndarray,
                    y_ref: np.ndarray, objective: Objective, max_changed: int, face_rows: np.ndarray,
                    face_rhs: np.ndarray, face_group: Sequence[int], face_validity: Sequence[bool],
                    required: np.ndarray | None = None, sizes: Sequence[int] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate states from every face except the box corners (those: :func:`box_vertex_choices`).

    Vectorised over ``L`` leaves that share the same kind of faces: ``z`` is
    the state, ``[lo, hi]`` (L, m) the leaves' boxes, ``W`` (L, n_out, m) their
    coefficients, ``c0 = W z + b`` (L, n_out) their functions at ``z``. The
    hyperplanes ``face_rows @ d = face_rhs`` ((L, F, m), (L, F); ``d = x' - z``)
    are the linear constraints that can be active besides the box: action
    bounds and, flagged by ``face_validity``, validity thresholds. Rows of the
    same ``face_group`` are parallel (never active together). ``required``
    (L, m) or (m,) marks features that must change (the state lies outside the boxes
    there), one row per leaf or one for all; only supports containing them
    are enumerated; ``sizes`` limits
    the support sizes (default ``1..max_changed``). Returns
    ``(Z, leaf)``: candidate states (n, m), not yet checked against box and
    bounds (the caller does that), and the index of their leaf in ``0..L-1``.
    """
    L, m = lo.shape
    required = np.zeros((L, m), dtype=bool) if required is None else np.broadcast_to(required, (L, m))
    common = np.flatnonzero(required.all(axis=0))  # features every leaf needs changed
    n_req = required.sum(axis=1)
    Wf = np.asarray(face_rows, dtype=np.float64).reshape(L, -1, m)
    beta = np.asarray(face_rhs, dtype=np.float64).reshape(L, -1)
    lo_d, hi_d = lo - z, hi - z
    slack_all = 1e-9 * (hi - lo + 1.0)
    if not objective.vertices_only:
        H = np.empty((L, m, m))
        g = np.empty((L, m))
        for i in range(L):
            H[i], g[i] = objective.quadratic(W[i], c0[i] - y_ref)
    Zs, Ls = [], []
    for s in (range(1, min(max_changed, m) + 1) if sizes is None else sizes):
        if s < max(1, int(n_req.min())) or s > m:
            continue
        sup, member = supports(m, s), _membership(m, s)  # (n_sup, s), (n_sup, m)
        if len(common):
            keep = member[:, common].all(axis=1)
            sup, member = sup[keep], member[keep]
            if not len(sup):
                continue
        # a leaf's supports must contain the features it needs changed
        sup_ok = (required.astype(np.float64) @ (~member).T.astype(np.float64)) < 0.5  # (L, n_sup)
        # everything below works in support coordinates (s <= 3 columns instead of m)
        lo_s, hi_s = lo_d[:, sup], hi_d[:, sup]  # (L, n_sup, s)
        slack_s = slack_all[:, sup]
        R = np.moveaxis(Wf[:, :, sup], 1, 2)  # (L, n_sup, F, s): the hyperplanes on the support's columns
        # a hyperplane can only be active on a support whose box it crosses
        r_lo = np.minimum(R * lo_s[:, :, None, :], R * hi_s[:, :, None, :]).sum(axis=-1)
        r_hi = np.maximum(R * lo_s[:, :, None, :], R * hi_s[:, :, None, :]).sum(axis=-1)
        crosses = (r_lo <= beta[:, None, :]) & (beta[:, None, :] <= r_hi)  # (L, n_sup, F); NaN rows: False
        groups, perm = canonical_groups(s, face_group, face_validity, objective.vertices_only, objective.norm == "l1")
        for grp in groups:
            k, f = grp.k, grp.f
            face_sel = perm[grp.face_sel]  # (P, k) row indices
            alive = crosses[:, :, face_sel].all(axis=-1) if k else np.ones((L, len(sup), len(grp.fix_state)),
                                                                                  dtype=bool)
            alive &= sup_ok[:, :, None]
            lq, nq, pq = np.nonzero(alive)  # only (leaf, support, pattern) triples whose rows can be active
            if not len(lq):
                continue
            sel = grp.selector[pq]  # (Q, f, s) one-hot of the free positions
            state = grp.fix_state[pq]
            lo_q, hi_q = lo_s[lq, nq], hi_s[lq, nq]  # (Q, s)
            d_fix = np.where(state == 1, lo_q, np.where(state == 2, hi_q, 0.0))
            if k:
                Rk = R[lq, nq][np.arange(len(lq))[:, None], face_sel[pq]]  # (Q, k, s)
                N = np.einsum("qks,qfs->qkf", Rk, sel)
                r_out = beta[lq[:, None], face_sel[pq]] - np.einsum("qks,qs->qk", Rk, d_fix)
            if k == f:  # a vertex: the active hyperplanes fix the free coordinates
                sol, ok = _solve_small(N, r_out)
            else:  # a face: stationary point of the quadratic on its affine hull (KKT system)
                gfree = sup[nq[:, None], grp.free_pos[pq]]  # (Q, f) feature ids
                Hff = H[lq[:, None, None], gfree[:, :, None], gfree[:, None, :]]  # (Q, f, f)
                Hfs = H[lq[:, None, None], gfree[:, :, None], sup[nq][:, None, :]]  # (Q, f, s)
                grad = g[lq[:, None], gfree] + np.einsum("qfs,qs->qf", Hfs, d_fix)
                if objective.norm == "l1":
                    grad = grad + objective.distance_weight * grp.sigma[pq] / objective.in_scale[gfree]
                if k:
                    top = np.concatenate([Hff, np.swapaxes(N, -1, -2)], axis=-1)
                    bot = np.concatenate([N, np.zeros((len(lq), k, k))], axis=-1)
                    M = np.concatenate([top, bot], axis=-2)
                    rhs = np.concatenate([-grad, r_out], axis=-1)
                else:
                    M, rhs = Hff, -grad
                sol, ok = _solve_small(M, rhs)
                sol = sol[..., :f]
            # the fixed coordinates sit on the box by construction: only the solved ones can leave it
            d_s = d_fix + np.einsum("qf,qfs->qs", sol, sel)
            free = sel.sum(axis=1) > 0  # (Q, s)
            inside = (d_s >= lo_q - slack_s[lq, nq]) & (d_s <= hi_q + slack_s[lq, nq])
            ok &= np.all(inside | ~free, axis=-1)
            if not ok.any():
                continue
            Zq = np.repeat(z[None, :], int(ok.sum()), axis=0)
            Zq[np.arange(len(Zq))[:, None], sup[nq[ok]]] += d_s[ok]
            Zs.append(Zq)
            Ls.append(lq[ok])
    if not Zs:
        return np.zeros((0, m)), np.zeros(0, dtype=np.int64)
    return np.concatenate(Zs), np.concatenate(Ls)
