"""The search's second stage: when the tree's candidates fail on the black box, correct the leaf with its own values.

A candidate the black box does not confirm (its action at the candidate
changed by less than the validity threshold) shows that the leaf's linear
function is wrong about the black box there. The leaf's *box* may still be a
good place to look -- the search ranked it by tree distance -- but its
function is not. The correction replaces the function by a local linear
model of the black box at the failed candidate ``z_c``: the level is the
black box's action there, ``A_c``, and the slopes are forward finite
differences (one black-box call with ``m`` states, a step of
:data:`FD_STEP` of each feature's range, towards the inside of the box). The
leaf's problem is then solved again, exactly as for the tree's own function
(:meth:`~xaiframe_cfe.search.LeafIndex.candidates`: same box, supports,
action bounds and constraints), and its best candidates are confirmed on
the black box (the solve aims :data:`AIM_MARGIN` past the threshold, since the model is only
approximately the black box). A round that fails linearises again at its closest miss
(Newton's method with the leaf's box as the trust region), up to ``rounds``
times per leaf. Leaves are corrected in the order the search ranked them,
at most ``max_leaves`` of them, and only the ones whose tree candidate
failed. With a :class:`~xaiframe.core.budget.Deadline`, a round is started
only when the rounds so far say it fits in what is left.

Why finite differences and not just the observed residual: a leaf can be
wrong in its slopes, not only in its level (it may even use the wrong
feature); shifting its intercept by ``A_c - W z_c`` keeps the wrong
slopes. Every query is counted (``correction_states``, included in
``black_box_states``); what the correction reports is, like everything the
search reports, the black box's own action.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from xaiframe.core.budget import Deadline

from .boxes import LeafBoxes, prepare_boxes
from .search import Evaluation, SearchResult, top_per_group
from .solver import Objective

__all__ = ["AIM_MARGIN", "CORRECTION_RESERVE_S", "FD_STEP", "ROUND_COST_MARGIN", "correct"]

#: finite-difference step, as a fraction of each feature's range
FD_STEP = 0.01
#: the local model is only approximately the black box: its solve aims this fraction past the validity threshold
AIM_MARGIN = 0.05
#: with a deadline: the measured seconds per round are inflated by this before deciding whether one more fits
ROUND_COST_MARGIN = 1.5
#: with a deadline: seconds kept back for building the explanation after the correction
CORRECTION_RESERVE_S = 0.0003


def _local_model(index, leaf: int, z: np.ndarray, zc: np.ndarray, ac: np.ndarray, objective: Objective,
                 evaluate: Callable[[np.ndarray], Evaluation], lo: np.ndarray, hi: np.ndarray
                 ) -> tuple[LeafBoxes, int]:
    """A one-leaf :class:`LeafBoxes` with the black box's local linear model at ``zc``; and the queries spent."""
    m, n_out = len(zc), len(ac)
    step = FD_STEP * objective.in_scale
    h = np.where(zc + step <= hi, step, np.where(zc - step >= lo, -step, 0.5 * (lo + hi) - zc))
    probe = np.where(np.abs(h) > 0, 1.0, 0.0)
    rows = np.flatnonzero(probe)
    J = np.zeros((n_out, m))
    if len(rows):
        P = np.repeat(zc[None, :], len(rows), axis=0)
        P[np.arange(len(rows)), rows] += h[rows]
        A = evaluate(P).actions
        J[:, rows] = ((A - ac) / h[rows, None]).T
    one = LeafBoxes(np.full((1, m), np.nan), np.full((1, m), np.nan), np.zeros(1, dtype=bool),
                    np.full((1, n_out), np.nan), np.full((1, n_out), np.nan), np.zeros((1, n_out), dtype=bool),
                    np.zeros((1, n_out), dtype=bool), J[None], (ac - J @ zc)[None])
    s_lo, s_hi = index.search_bounds(z)
    prepare_boxes(one, np.zeros(1, dtype=np.int64), index.region_lo[[leaf]], index.region_hi[[leaf]], s_lo, s_hi,
                  index.out_low, index.out_high, index.out_tol)
    return one, len(rows)


def correct(index, res: SearchResult, z: np.ndarray, y_fact: np.ndarray, y_ref: np.ndarray, objective: Objective,
            evaluate: Callable[[np.ndarray], Evaluation], num_exp: int, max_changed: int, candidates_per_leaf: int,
            rounds: int, max_leaves: int,
            enforce: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
            deadline: Deadline | None = None) -> SearchResult:
    """Correct the failed leaves of ``res`` (in its order) until ``num_exp`` leaves are valid; appends to ``res``.

    ``index`` is the :class:`~xaiframe_cfe.search.LeafIndex` that produced
    ``res``; the other arguments are those of its ``search``. Entries found
    here have ``stage == "correction"``; ``res.complete`` turns False when
    the deadline stops the stage before its own end.
    """
    n_valid = len({res.leaf[i] for i, v in enumerate(res.valid) if v})
    failed = [i for i, v in enumerate(res.valid) if not v and res.stage[i] == "tree"]
    if n_valid >= num_exp or not failed or rounds < 1 or max_leaves < 1:
        return res
    bx = res.boxes if res.boxes is not None else index.boxes
    # the solve aims a little past the threshold; the black box's confirmation uses the caller's objective
    aim = replace(objective, output_change_fraction=objective.output_change_fraction * (1.0 + AIM_MARGIN))
    spent, n_rounds = 0.0, 0
    for i in failed[:max_leaves]:
        if n_valid >= num_exp:
            break
        leaf = int(res.leaf[i])
        zc, ac, best_change = res.tree_state[i], res.action[i], res.change[i]
        lo, hi = bx.lo[leaf], bx.hi[leaf]
        res.corrected_leaves += 1
        for _ in range(rounds):
            if deadline is not None:
                left = deadline.remaining() - CORRECTION_RESERVE_S
                if left <= 0 or (n_rounds and left < ROUND_COST_MARGIN * spent / n_rounds):
                    res.complete = False
                    return res
            clock = Deadline(None)
            one, n_probe = _local_model(index, leaf, z, zc, ac, objective, evaluate, lo, hi)
            res.black_box_states += n_probe
            res.correction_states += n_probe
            Z, P, cost, pv, _ = index.candidates(z, np.zeros(1, dtype=np.int64), y_ref, y_fact, aim,
                                                 max_changed, keep_best=candidates_per_leaf, bx=one)
            if enforce is not None and len(Z):
                Z, ok = enforce(Z, one.lo[P], one.hi[P])
                Z, P = Z[ok], P[ok]
                Yc = index.predict_in(Z, P, one)
                keep = objective.n_changed(Z - z) > 0
                Z, P, Yc = Z[keep], P[keep], Yc[keep]
                cost = aim.cost(Z - z, Yc, y_ref, y_fact)
                pv = aim.valid(Yc, y_fact, y_ref, rtol=1e-9)
            # only what the local model predicts valid, and not the point that already failed
            fresh = pv & ~np.all(np.abs(Z - zc) <= 1e-12 * (1 + np.abs(zc)), axis=1) if len(Z) else pv
            Z, P, cost = Z[fresh], P[fresh], cost[fresh]
            if not len(Z):
                spent += clock.elapsed()
                n_rounds += 1
                break  # the black box's local model sees no valid change inside this leaf's box
            sel = top_per_group(P, cost, Z, candidates_per_leaf)
            Z, cost = Z[sel], cost[sel]
            ev = evaluate(Z)
            res.black_box_states += len(Z)
            res.correction_states += len(Z)
            spent += clock.elapsed()
            n_rounds += 1
            if ev.valid.any():
                rows = np.flatnonzero(ev.valid)
                j = rows[np.lexsort((rows, ev.cost[rows]))[0]]
                _append(res, index, leaf, Z[j], cost[j], ev, j)
                n_valid += 1
                break
            j = int(np.argmax(ev.change))
            if ev.change[j] <= best_change:
                break  # no progress: the black box does not follow the local model here
            zc, ac, best_change = Z[j], ev.actions[j], float(ev.change[j])
    return res


def _append(res: SearchResult, index, leaf: int, zs: np.ndarray, model_cost: float, ev: Evaluation, j: int) -> None:
    """One confirmed counterfactual of the correction stage; its surrogate action is the tree's own there."""
    res.leaf.append(leaf)
    res.level.append(int(res.level_of.get(leaf, -1)))
    res.tree_state.append(zs)
    res.surrogate_action.append(index.predict_in(zs[None, :], np.array([leaf]))[0])
    res.surrogate_cost.append(float(model_cost))
    res.state.append(ev.states[j])
    res.action.append(ev.actions[j])
    res.valid.append(True)
    res.cost.append(float(ev.cost[j]))
    res.change.append(float(ev.change[j]))
    res.stage.append("correction")
