"""Leaf boxes for the counterfactual search: each leaf's region intersected with the search bounds, and its reach.

A leaf's *box* is its region (thresholds on its path; right branches nudged
past their threshold so the box's points really reach the leaf) intersected
with the search bounds. Over the box, the leaf's linear function has a
range (``ymin``, ``ymax``), from which follow which action bounds can be
active in it (``bound_up``/``bound_down``) and whether the bounds exclude it
entirely (``usable`` False).

Why per explanation. The search bounds are the domain's state box
(``state_low``/``state_high``), but an agent may go beyond the box its
states are sampled in (the docking agent turns and moves faster than
``psi~``/``u``/``v``/``r``'s box on almost every step). Clipping the boxes to
the domain's bounds alone would then force every counterfactual to pull
those features back into the box: a change nobody asked for, and on
docking more changes than ``max_features_changed`` allows, so no candidate at
all. :func:`prepare_boxes` therefore takes the bounds of one explanation:
the domain's, widened to contain the factual state (a feature the
counterfactual leaves alone may keep its value).

The same function prepares a leaf whose function is replaced by a local
linear model of the black box (``W``/``b`` given per leaf): the correction
stage of :mod:`.correction`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LeafBoxes", "prepare_boxes", "region_boxes"]


@dataclass
class LeafBoxes:
    """Per node (rows for leaves; NaN / False elsewhere): box, leaf function and what it can reach there."""

    lo: np.ndarray  # (n_nodes, m)
    hi: np.ndarray  # (n_nodes, m)
    usable: np.ndarray  # (n_nodes,) bool: the box is non-empty and the function reaches the action range in it
    ymin: np.ndarray  # (n_nodes, n_out) the leaf function's range over the box (NaN when not usable)
    ymax: np.ndarray
    bound_up: np.ndarray  # (n_nodes, n_out) bool: the upper action bound can be active in the leaf
    bound_down: np.ndarray
    W: np.ndarray  # (n_nodes, n_out, m) the leaf functions this search uses
    b: np.ndarray  # (n_nodes, n_out)

    def copy(self) -> LeafBoxes:
        return LeafBoxes(*(np.array(getattr(self, f)) for f in self.__dataclass_fields__))


def region_boxes(tree) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` (n_nodes, m) of every leaf's region, right branches nudged to the next float above."""
    n, m = tree.n_nodes, tree.n_features
    lo = np.full((n, m), np.nan)
    hi = np.full((n, m), np.nan)
    for leaf in tree.leaves:
        lo_r, hi_r = tree.region(int(leaf))
        # x_f > t on right branches: the smallest float above t still reaches the leaf
        lo[leaf] = np.where(np.isfinite(lo_r), np.nextafter(lo_r, np.inf), -np.inf)
        hi[leaf] = hi_r
    return lo, hi


def prepare_boxes(out: LeafBoxes, leaves: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray,
                  in_low: np.ndarray, in_high: np.ndarray, out_low: np.ndarray, out_high: np.ndarray,
                  out_tol: np.ndarray) -> LeafBoxes:
    """Fill ``out``'s rows ``leaves`` (in place) for the search bounds ``[in_low, in_high]``; returns ``out``.

    ``out.W``/``out.b`` must already hold the leaf functions; ``region_lo/hi`` are
    :func:`region_boxes` rows of the same leaves (one row per entry of ``leaves``).
    """
    leaves = np.asarray(leaves, dtype=np.int64)
    if not len(leaves):
        return out
    lo = np.maximum(region_lo, in_low)
    hi = np.minimum(region_hi, in_high)
    out.lo[leaves], out.hi[leaves] = lo, hi
    W, b = out.W[leaves], out.b[leaves]
    nonempty = ~np.any(lo > hi, axis=1)
    lo3, hi3 = lo[:, None, :], hi[:, None, :]
    with np.errstate(invalid="ignore"):
        ymin = b + np.minimum(W * lo3, W * hi3).sum(axis=2)
        ymax = b + np.maximum(W * lo3, W * hi3).sum(axis=2)
        # the leaf's function cannot produce an admissible action anywhere in its box
        excluded = np.any(ymin > out_high + out_tol, axis=1) | np.any(ymax < out_low - out_tol, axis=1)
    usable = nonempty & ~excluded
    out.usable[leaves] = usable
    out.ymin[leaves] = np.where(usable[:, None], ymin, np.nan)
    out.ymax[leaves] = np.where(usable[:, None], ymax, np.nan)
    out.bound_up[leaves] = usable[:, None] & (ymax > out_high + out_tol)
    out.bound_down[leaves] = usable[:, None] & (ymin < out_low - out_tol)
    return out
