"""Algorithm 1 of Paper E: search the leaves in tree-distance order, confirm every candidate with the black box.

:class:`LeafIndex` holds what is computed once per tree: the leaf ordering
(:mod:`.ordering`), every leaf's box (region on its path intersected with the
input bounds, right branches nudged past their threshold so the box's points
really reach the leaf), its linear function and its range over the box,
which action bounds can be active in it (a leaf whose outputs stay within
the bounds over its whole box needs no output faces) or whether the bounds
exclude it entirely (:mod:`.boxes`). For a state outside the input bounds the
boxes of the leaves the search visits are recomputed with the bounds widened
to contain it (:meth:`LeafIndex.boxes_for`).

:meth:`LeafIndex.search` walks the ordered leaves in growing batches (4, 8,
16, ...), solves every leaf of a batch exactly (:mod:`.solver`; all leaves of
a batch together, one vectorised pass per support size), optionally pushes
the candidates onto user constraints, keeps the best few per leaf and sends
them to the black box in *one* call. It stops as soon as ``num_exp`` leaves
gave a valid counterfactual or ``max_leaves`` leaves were searched — or,
given a :class:`~xaiframe.core.budget.Deadline`, when the next batch would not fit
in what is left of it (timed per leaf from the batches so far; a batch is cut
to what fits): the result is then ``complete=False`` with the best of the
leaves searched so far. The first batch is searched whatever the budget,
unless the deadline has already passed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from xaiframe.core.budget import Deadline

from .boxes import LeafBoxes, prepare_boxes, region_boxes
from .ordering import LeafOrder
from .solver import Objective, box_vertex_choices, face_candidates

__all__ = ["LeafIndex", "Evaluation", "SearchResult", "top_per_group"]

#: leaves solved before the first black-box call; later batches double
FIRST_BATCH = 4
#: with a deadline: the measured seconds per leaf are inflated by this before deciding what fits
LEAF_COST_MARGIN = 1.2
#: with a deadline: seconds kept back for building the explanation after the search
SEARCH_RESERVE_S = 0.0003


@dataclass
class Evaluation:
    """What the caller's black-box step returns for a batch of candidate (tree-space) states."""

    states: np.ndarray  # (n, n_features) in the black box's space
    actions: np.ndarray  # (n, n_outputs) the black box's actions there
    valid: np.ndarray  # (n,) bool
    cost: np.ndarray  # (n,) objective with the black box's action in place of the leaf's
    change: np.ndarray  # (n,) how far the black box moved, as a fraction (for messages)


@dataclass
class SearchResult:
    """Per leaf searched: the best candidate's data; ``best`` indexes the chosen valid ones, best first."""

    leaf: list[int] = field(default_factory=list)
    level: list[int] = field(default_factory=list)
    tree_state: list[np.ndarray] = field(default_factory=list)
    surrogate_action: list[np.ndarray] = field(default_factory=list)
    surrogate_cost: list[float] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    change: list[float] = field(default_factory=list)
    leaves_searched: int = 0
    leaves_with_candidates: int = 0
    black_box_states: int = 0
    #: leaves the search would have gone through (the ordered leaves up to ``max_leaves``)
    leaves_total: int = 0
    #: False when a deadline stopped the search before its own end
    complete: bool = True
    #: per entry: which stage found it, ``"tree"`` (the leaf's own function) or ``"correction"`` (:mod:`.correction`)
    stage: list[str] = field(default_factory=list)
    #: black-box states the correction stage queried (included in ``black_box_states``) and the leaves it tried
    correction_states: int = 0
    corrected_leaves: int = 0
    #: the leaf boxes the search used (:meth:`LeafIndex.boxes_for`) and each ordered leaf's tree distance
    boxes: LeafBoxes | None = None
    level_of: dict = field(default_factory=dict)

    def ranked(self, num_exp: int) -> list[int]:
        """Indices of the ``num_exp`` best valid entries (lowest black-box cost first)."""
        idx = [i for i, v in enumerate(self.valid) if v]
        return sorted(idx, key=lambda i: (self.cost[i], i))[:num_exp]


class LeafIndex:
    """A fitted tree prepared for counterfactual search within the given input and action bounds."""

    def __init__(self, tree, in_low: np.ndarray, in_high: np.ndarray, out_low: np.ndarray,
                 out_high: np.ndarray) -> None:
        self.tree = tree
        self.in_low = np.asarray(in_low, dtype=np.float64)
        self.in_high = np.asarray(in_high, dtype=np.float64)
        self.out_low = np.asarray(out_low, dtype=np.float64)
        self.out_high = np.asarray(out_high, dtype=np.float64)
        m, n_out = tree.n_features, tree.n_outputs
        if self.in_low.shape != (m,) or self.in_high.shape != (m,):
            raise ValueError(f"input bounds must have {m} entries (the tree's features), got {self.in_low.shape}")
        if self.out_low.shape != (n_out,) or self.out_high.shape != (n_out,):
            raise ValueError(f"action bounds must have {n_out} entries (the tree's outputs), got {self.out_low.shape}")
        self.order = LeafOrder.from_tree(tree)
        self.W = np.asarray(tree.coef, dtype=np.float64)
        self.b = np.asarray(tree.intercept, dtype=np.float64)
        self.out_tol = 1e-9 * np.maximum(self.out_high - self.out_low, 1.0)
        n = tree.n_nodes
        self.region_lo, self.region_hi = region_boxes(tree)
        self.boxes = LeafBoxes(np.full((n, m), np.nan), np.full((n, m), np.nan), np.zeros(n, dtype=bool),
                               np.full((n, n_out), np.nan), np.full((n, n_out), np.nan),
                               np.zeros((n, n_out), dtype=bool), np.zeros((n, n_out), dtype=bool), self.W, self.b)
        leaves = np.asarray(tree.leaves, dtype=np.int64)
        self._prepare(self.boxes, leaves, self.in_low, self.in_high)

    def _prepare(self, bx: LeafBoxes, leaves: np.ndarray, in_low: np.ndarray, in_high: np.ndarray) -> LeafBoxes:
        return prepare_boxes(bx, leaves, self.region_lo[leaves], self.region_hi[leaves], in_low, in_high,
                             self.out_low, self.out_high, self.out_tol)

    # the boxes for states inside the search bounds (the attributes the tests and callers read)
    lo = property(lambda self: self.boxes.lo)
    hi = property(lambda self: self.boxes.hi)
    usable = property(lambda self: self.boxes.usable)
    ymin = property(lambda self: self.boxes.ymin)
    ymax = property(lambda self: self.boxes.ymax)
    bound_up = property(lambda self: self.boxes.bound_up)
    bound_down = property(lambda self: self.boxes.bound_down)

    def search_bounds(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The search bounds of one explanation: the input bounds widened to contain the factual ``z``."""
        return np.minimum(self.in_low, z), np.maximum(self.in_high, z)

    def boxes_for(self, z: np.ndarray, leaves: np.ndarray) -> LeafBoxes:
        """The leaf boxes of an explanation at ``z`` (see :mod:`.boxes`): the precomputed ones when ``z`` lies
        inside the input bounds, else ``leaves``' rows recomputed for the bounds widened to contain ``z``."""
        if np.all(z >= self.in_low) and np.all(z <= self.in_high):
            return self.boxes
        lo, hi = self.search_bounds(z)
        bx = self.boxes.copy()
        return self._prepare(bx, np.asarray(leaves, dtype=np.int64), lo, hi)

    @property
    def n_leaves(self) -> int:
        return self.order.n_leaves

    def leaf_of(self, z: np.ndarray) -> int:
        return int(self.tree.apply(np.asarray(z, dtype=np.float64)[None, :])[0])

    # ------------------------------------------------------------ candidates
    def candidates(self, z: np.ndarray, leaves: np.ndarray, y_ref: np.ndarray, y_fact: np.ndarray,
                   objective: Objective, max_changed: int, keep_best: int = 1, bx: LeafBoxes | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Feasible candidate states of ``leaves`` with their leaf position and surrogate cost.

        Returns ``(Z, pos, cost, predicted_valid, used)``: ``used`` are the
        usable ones of ``leaves``, ``Z`` (n, m) candidates inside their leaf's
        box and the action bounds, ``pos`` the index into ``used``, ``cost``
        eq. 1/2 with the leaf's prediction, ``predicted_valid`` whether the
        leaf function predicts a valid change there. The unchanged state
        itself is excluded.

        Supports are enumerated by size, smallest first. A leaf stops growing
        its supports once it has ``keep_best`` predicted-valid candidates
        cheaper than a lower bound on any candidate with one more changed
        feature (``sparsity_weight * size`` + the distance to the box on the
        features that must change - the largest output term the leaf can
        reach); what is skipped could never rank among its best ``keep_best``.
        ``bx`` are the leaf boxes and functions to use (default: the precomputed ones, :meth:`boxes_for`).
        """
        bx = self.boxes if bx is None else bx
        m = len(z)
        leaves = np.asarray(leaves, dtype=np.int64)
        leaves = leaves[bx.usable[leaves]] if len(leaves) else leaves
        empty = (np.zeros((0, m)), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0, dtype=bool), leaves)
        if not len(leaves):
            return empty
        L = len(leaves)
        lo, hi = bx.lo[leaves], bx.hi[leaves]
        required = (z < lo) | (z > hi)  # (L, m): features that must change to enter the leaf
        n_req = required.sum(axis=1)
        faces = self._faces(z, leaves, y_fact, y_ref, objective, bx)
        bound = self._cost_bound(z, leaves, y_fact, y_ref, objective, bx)  # (L,) without the sparsity term
        C = box_vertex_choices(m, max_changed)
        size = (C > 0).sum(axis=1)
        alive = np.ones(L, dtype=bool)
        out = [[] for _ in range(4)]
        for s in range(1, min(max_changed, m) + 1):
            idx = np.flatnonzero(alive & (n_req <= s))
            if len(idx):
                Cs = C[size == s]
                Zc = np.where(Cs[None] == 1, lo[idx, None, :], np.where(Cs[None] == 2, hi[idx, None, :], z))
                misses = (Cs == 0).astype(np.float64) @ required[idx].T.astype(np.float64)  # (V_s, |idx|)
                Li, Vi = np.nonzero(misses.T < 0.5)
                Zs, Ps = [Zc[Li, Vi]], [idx[Li]]
                Zf, Pf = self._face_candidates(z, leaves, idx, faces, y_ref, objective, s, bx)
                Zs.append(Zf)
                Ps.append(Pf)
                Zn, Pn, cn, vn = self._admissible(np.concatenate(Zs), np.concatenate(Ps), leaves, z, y_ref, y_fact,
                                                  objective, bx)
                for lst, v in zip(out, (Zn, Pn, cn, vn)):
                    lst.append(v)
            if s == min(max_changed, m):
                break
            # prune: the keep_best-th best predicted-valid cost per leaf against the next size's bound
            P_all, c_all, v_all = (np.concatenate(out[i]) if out[i] else np.zeros(0) for i in (1, 2, 3))
            kth = np.full(L, np.inf)
            if len(P_all):
                v_all = v_all.astype(bool)
                Pv, cv = P_all[v_all].astype(np.int64), c_all[v_all]
                order = np.lexsort((cv, Pv))
                Pv, cv = Pv[order], cv[order]
                starts = np.r_[0, np.flatnonzero(Pv[1:] != Pv[:-1]) + 1]
                rank = np.arange(len(Pv)) - np.repeat(starts, np.diff(np.r_[starts, len(Pv)]))
                at = rank == keep_best - 1
                kth[Pv[at]] = cv[at]
            alive &= ~(bound + objective.sparsity_weight * (s + 1) > kth)
            if not alive.any():
                break
        if not out[0]:
            return empty
        Z, P, cost, pv = (np.concatenate(v) for v in out)
        return Z, P.astype(np.int64), cost, pv.astype(bool), leaves

    def _cost_bound(self, z, leaves, y_fact, y_ref, objective: Objective, bx: LeafBoxes) -> np.ndarray:
        """A lower bound on any candidate's cost in each leaf, before the sparsity term."""
        lo, hi = bx.lo[leaves], bx.hi[leaves]
        gap = np.maximum(lo - z, 0.0) + np.maximum(z - hi, 0.0)  # distance to the box, per feature
        dist = objective.distance(gap)
        if objective.contrast:
            return objective.distance_weight * dist  # the output and output-sparsity terms are >= 0
        ymax = np.minimum(bx.ymax[leaves], self.out_high)
        ymin = np.maximum(bx.ymin[leaves], self.out_low)
        reach = np.maximum(np.abs(ymax - y_fact), np.abs(ymin - y_fact)) / objective.out_scale
        return objective.distance_weight * dist - objective.output_weight * np.square(reach).sum(axis=1)

    def _faces(self, z, leaves, y_fact, y_ref, objective: Objective, bx: LeafBoxes) -> dict:
        """Hyperplanes (in ``d = x' - z``) that can bound each leaf's problem, as padded arrays.

        The action bounds that the leaf's function can cross, and the validity
        rows (eq. 1: ``y'_o = y_o +- tau * range_o``; eq. 2: progress ``tau``
        towards the target) that cross the leaf's box.
        """
        n_out = len(y_fact)
        W, b = bx.W[leaves], bx.b[leaves]  # (L, n_out, m), (L, n_out)
        c0 = np.einsum("lom,m->lo", W, z) + b
        lo, hi = bx.lo[leaves], bx.hi[leaves]
        tau = objective.output_change_fraction
        rows = [W, W]
        rhs = [self.out_high - c0, self.out_low - c0]
        active = [bx.bound_up[leaves], bx.bound_down[leaves]]
        group = [np.arange(n_out), np.arange(n_out)]
        validity = [np.zeros(2 * n_out, dtype=bool)]
        if not objective.contrast:
            for sign in (1.0, -1.0):
                v = y_fact + sign * tau * objective.out_scale
                rows.append(W)
                rhs.append(v - c0)
                active.append((v > bx.ymin[leaves]) & (v < bx.ymax[leaves])
                              & (v >= self.out_low) & (v <= self.out_high))
                group.append(np.arange(n_out))
            validity.append(np.ones(2 * n_out, dtype=bool))
        else:
            u = objective.direction(y_fact, y_ref) / objective.out_scale
            row = np.einsum("o,lom->lm", u, W)  # progress is row @ d + u @ (c0 - y)
            val = tau - (c0 - y_fact) @ u
            span_lo = np.minimum(row * (lo - z), row * (hi - z)).sum(axis=1)
            span_hi = np.maximum(row * (lo - z), row * (hi - z)).sum(axis=1)
            rows.append(row[:, None, :])
            rhs.append(val[:, None])
            active.append(((span_lo < val) & (val < span_hi))[:, None])
            group.append(np.array([-1]))
            validity.append(np.ones(1, dtype=bool))
        return {"W": W, "c0": c0, "rows": np.concatenate(rows, axis=1), "rhs": np.concatenate(rhs, axis=1),
                "active": np.concatenate(active, axis=1), "group": np.concatenate(group),
                "validity": np.concatenate(validity)}

    def _face_candidates(self, z, leaves, idx, faces: dict, y_ref, objective: Objective, s: int, bx: LeafBoxes):
        """Face solutions with supports of size ``s`` for leaves ``leaves[idx]``."""
        m = len(z)
        lo, hi = bx.lo[leaves], bx.hi[leaves]
        act = faces["active"]
        required = (z < lo) | (z > hi)
        Zs, Ps = [np.zeros((0, m))], [np.zeros(0, dtype=np.int64)]
        # one call for all leaves over the union of their hyperplanes: rows a leaf does not have get a NaN
        # right-hand side and never count as crossing, so no pattern uses them for that leaf
        union = act[idx].any(axis=0)
        if not union.any() and objective.vertices_only:
            return np.concatenate(Zs), np.concatenate(Ps)
        rhs_m = np.where(act[idx][:, union], faces["rhs"][idx][:, union], np.nan)
        Zf, lf = face_candidates(z, lo[idx], hi[idx], faces["W"][idx], faces["c0"][idx], y_ref, objective, s,
                                 faces["rows"][idx][:, union], rhs_m, faces["group"][union], faces["validity"][union],
                                 required[idx], sizes=(s,))
        good = np.all(np.isfinite(Zf), axis=1)
        Zs.append(Zf[good])
        Ps.append(idx[lf[good]])
        return np.concatenate(Zs), np.concatenate(Ps)

    def _admissible(self, Z, P, leaves, z, y_ref, y_fact, objective, bx: LeafBoxes):
        """Keep candidates inside their box and the action bounds (clamped against rounding), with costs."""
        lo, hi = bx.lo[leaves[P]], bx.hi[leaves[P]]
        span = np.maximum(self.in_high - self.in_low, 1e-12)
        tol = 1e-9 * span
        inside = np.all((Z >= lo - tol) & (Z <= hi + tol), axis=1)
        Z = np.clip(Z, lo, hi)
        Yc = self.predict_in(Z, leaves[P], bx)
        within = np.all((Yc >= self.out_low - self.out_tol) & (Yc <= self.out_high + self.out_tol), axis=1)
        D = Z - z
        moved = objective.n_changed(D) > 0
        keep = inside & within & moved
        Z, P, D, Yc = Z[keep], P[keep], D[keep], Yc[keep]
        predicted_valid = objective.valid(Yc, y_fact, y_ref, rtol=1e-9)
        return Z, P, objective.cost(D, Yc, y_ref, y_fact), predicted_valid

    def predict_in(self, Z: np.ndarray, leaves: np.ndarray, bx: LeafBoxes | None = None) -> np.ndarray:
        """Leaf-function outputs of rows ``Z`` using the given leaves' functions (not ``apply``; ``bx``'s
        functions when given, else the tree's)."""
        W, b = (self.W, self.b) if bx is None else (bx.W, bx.b)
        leaves = np.asarray(leaves, dtype=np.int64)
        out = np.empty((len(Z), W.shape[1]))
        if len(Z) <= 64:
            return np.einsum("nof,nf->no", W[leaves], Z, out=out) + b[leaves]
        order = np.argsort(leaves, kind="stable")
        cuts = np.flatnonzero(np.diff(leaves[order])) + 1
        for idx in np.split(order, cuts):  # one matrix product per leaf
            leaf = leaves[idx[0]]
            out[idx] = Z[idx] @ W[leaf].T + b[leaf]
        return out

    # ---------------------------------------------------------------- search
    def search(self, z: np.ndarray, y_fact: np.ndarray, y_ref: np.ndarray, objective: Objective,
               evaluate: Callable[[np.ndarray], Evaluation], num_exp: int, max_leaves: int,
               max_changed: int, candidates_per_leaf: int,
               enforce: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
               leaf0: int | None = None, deadline: Deadline | None = None) -> SearchResult:
        """Algorithm 1: ordered leaves, exact per-leaf solve, black-box confirmation, until ``num_exp`` valid.

        With ``deadline`` the search also stops (``complete=False``) when the next batch would not fit in it.
        """
        res = SearchResult()
        leaf0 = self.leaf_of(z) if leaf0 is None else int(leaf0)
        order, levels = self.order.order(leaf0, max_leaves)
        res.leaves_total = int(len(order))
        level_of = dict(zip(order.tolist(), levels.tolist()))
        res.level_of = level_of
        bx = res.boxes = self.boxes_for(z, order)
        pos, batch, n_valid_leaves = 0, FIRST_BATCH, 0
        spent = 0.0
        while pos < len(order) and n_valid_leaves < num_exp:
            take = batch
            if deadline is not None:
                left = deadline.remaining() - SEARCH_RESERVE_S
                if pos:
                    take = min(batch, int(left / (LEAF_COST_MARGIN * spent / pos)) if spent > 0 else batch)
                elif left <= 0:
                    take = 0
                if take < 1:
                    res.complete = False
                    break
            clock = Deadline(None) if deadline is not None else None
            chunk = order[pos:pos + take]
            pos += len(chunk)
            batch *= 2
            res.leaves_searched += len(chunk)
            Z, P, cost, pv, leaves = self.candidates(z, chunk, y_ref, y_fact, objective, max_changed,
                                                     keep_best=candidates_per_leaf, bx=bx)
            if enforce is not None and len(Z):
                Z, ok = enforce(Z, bx.lo[leaves[P]], bx.hi[leaves[P]])
                Z, P = Z[ok], P[ok]
                D = Z - z
                moved = objective.n_changed(D) > 0
                Z, P, D = Z[moved], P[moved], D[moved]
                Yc = self.predict_in(Z, leaves[P])
                cost = objective.cost(D, Yc, y_ref, y_fact)
                pv = objective.valid(Yc, y_fact, y_ref, rtol=1e-9)
            if not len(Z):
                if clock is not None:
                    spent += clock.elapsed()
                continue
            sel = top_per_group(P, cost, Z, candidates_per_leaf, pv)
            Z, P, cost = Z[sel], P[sel], cost[sel]
            ev = evaluate(Z)
            res.black_box_states += len(Z)
            surrogate = self.predict_in(Z, leaves[P])
            # one entry per leaf: its best valid candidate, else (for the report) its best one
            for p in np.unique(P):
                rows = np.flatnonzero(P == p)
                valid_rows = rows[ev.valid[rows]]
                pick = valid_rows if len(valid_rows) else rows
                i = pick[np.lexsort((pick, ev.cost[pick]))[0]] if len(valid_rows) else pick[np.argmax(ev.change[pick])]
                leaf = int(leaves[p])
                res.leaf.append(leaf)
                res.level.append(int(level_of[leaf]))
                res.tree_state.append(Z[i])
                res.surrogate_action.append(surrogate[i])
                res.surrogate_cost.append(float(cost[i]))
                res.state.append(ev.states[i])
                res.action.append(ev.actions[i])
                res.valid.append(bool(ev.valid[i]))
                res.cost.append(float(ev.cost[i]))
                res.change.append(float(ev.change[i]))
                res.stage.append("tree")
                res.leaves_with_candidates += 1
                n_valid_leaves += bool(ev.valid[i])
            if clock is not None:
                spent += clock.elapsed()
        return res


def top_per_group(group: np.ndarray, cost: np.ndarray, Z: np.ndarray, k: int,
                   preferred: np.ndarray | None = None) -> np.ndarray:
    """Indices of the ``k`` best distinct rows of every group: ``preferred`` rows first, then by cost."""
    pref = np.zeros(len(cost), dtype=bool) if preferred is None else preferred
    order = np.lexsort((np.arange(len(cost)), cost, ~pref, group))
    g, Zs = group[order], Z[order]
    same_group = np.r_[False, g[1:] == g[:-1]]
    duplicate = same_group & np.r_[False, np.all(np.abs(Zs[1:] - Zs[:-1]) <= 1e-12 * (1 + np.abs(Zs[1:])), axis=1)]
    order, g = order[~duplicate], g[~duplicate]
    starts = np.r_[0, np.flatnonzero(g[1:] != g[:-1]) + 1]
    rank = np.arange(len(g)) - np.repeat(starts, np.diff(np.r_[starts, len(g)]))
    return order[rank < k]
