"""A readable text form of a linear model tree: its rules and leaf functions.

::

    |--- theta_dot <= 0.512
    |   |--- y <= -0.031
    |   |   |--- leaf 3 (n=812): torque = +1.92 x -0.41 y +0.03 theta_dot -0.12

Like scikit-learn's ``export_text`` but with the linear function of each leaf.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .structure import TreeArrays
from .tree import LinearModelTree

__all__ = ["leaf_function_text", "tree_text", "export_text"]


def leaf_function_text(coef: np.ndarray, intercept: float, feature_names: Sequence[str], output: str,
                       decimals: int = 3) -> str:
    """``output = +w1 f1 +w2 f2 ... +c`` (zero coefficients left out; a constant leaf reads ``output = c``)."""
    terms = [f"{w:+.{decimals}g} {f}" for w, f in zip(coef, feature_names) if w != 0.0]
    return f"{output} = " + " ".join(terms + [f"{intercept:+.{decimals}g}"])


def tree_text(tree: TreeArrays, feature_names: Sequence[str], output_names: Sequence[str],
              decimals: int = 3, max_depth: int | None = None) -> str:
    """Rules of one tree, depth-first, left (``<=``) before right (``>``)."""
    lines: list[str] = []

    def walk(node: int, indent: str) -> None:
        f = int(tree.feature[node])
        if f < 0:
            funcs = "; ".join(leaf_function_text(tree.coef[node, o], float(tree.intercept[node, o]), feature_names,
                                                 output_names[o], decimals) for o in range(tree.n_outputs))
            lines.append(f"{indent}|--- leaf {node} (n={int(tree.n_samples[node])}): {funcs}")
            return
        if max_depth is not None and tree.depth[node] >= max_depth:
            lines.append(f"{indent}|--- ... subtree of node {node} ({int(tree.n_samples[node])} samples)")
            return
        t = float(tree.threshold[node])
        name = feature_names[f]
        lines.append(f"{indent}|--- {name} <= {t:.{decimals}g}")
        walk(int(tree.left[node]), indent + "|   ")
        lines.append(f"{indent}|--- {name} >  {t:.{decimals}g}")
        walk(int(tree.right[node]), indent + "|   ")

    walk(0, "")
    return "\n".join(lines)


def export_text(est: LinearModelTree, decimals: int = 3, max_depth: int | None = None) -> str:
    """The whole fitted estimator as text (one block per tree in separate mode)."""
    est.check_fitted()
    if est.tree_ is not None:
        return tree_text(est.tree_, est.feature_names_, est.output_names_, decimals, max_depth)
    return "\n\n".join(f"tree for {o}:\n" + tree_text(t, est.feature_names_, [o], decimals, max_depth)
                       for t, o in zip(est.trees_, est.output_names_))
