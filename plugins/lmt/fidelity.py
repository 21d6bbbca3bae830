"""How well the tree reproduces the black box: Paper C Table 7 on held-out data (SPEC §7).

Per output, the mean absolute error between tree and black box and its
standard deviation, in physical units and in % of the output's range; plus the
tree's structure statistics.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = ["fidelity_table", "format_fidelity"]


def fidelity_table(Y_true: np.ndarray, Y_tree: np.ndarray, output_names: Sequence[str], low: np.ndarray,
                   high: np.ndarray, structure: dict[str, int] | None = None) -> dict[str, Any]:
    """``{"outputs": {name: {"mae", "mae_pct", "std", "std_pct"}}, "n_test", + structure}``.

    ``std`` is the standard deviation of the absolute error (as in Paper C
    Table 7); percentages are of ``high - low``.
    """
    Y_true = np.asarray(Y_true, dtype=np.float64)
    Y_tree = np.asarray(Y_tree, dtype=np.float64)
    if Y_true.shape != Y_tree.shape or Y_true.ndim != 2 or Y_true.shape[1] != len(output_names):
        raise ValueError(f"fidelity: shapes {Y_true.shape} / {Y_tree.shape} do not match {len(output_names)} outputs")
    rng_ = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    err = np.abs(Y_tree - Y_true)
    mae, std = err.mean(axis=0), err.std(axis=0)
    pct = np.where(rng_ > 0, 100.0 / np.where(rng_ > 0, rng_, 1.0), np.nan)
    out: dict[str, Any] = {"outputs": {
        name: {"mae": float(mae[o]), "mae_pct": float(mae[o] * pct[o]), "std": float(std[o]),
               "std_pct": float(std[o] * pct[o])} for o, name in enumerate(output_names)},
        "n_test": int(len(Y_true))}
    if structure:
        out.update({k: int(structure[k]) for k in ("leaves", "min_depth", "max_depth", "prediction_functions")
                    if k in structure})
    return out


def format_fidelity(fid: dict[str, Any], units: Sequence[str] | None = None) -> str:
    """The fidelity table as text, Paper C Table 7 style."""
    names = list(fid["outputs"])
    units = list(units) if units else [""] * len(names)
    lines = [f"{'output':<14}{'mean abs. error':>24}{'error std':>24}", "-" * 62]
    for name, unit in zip(names, units):
        v = fid["outputs"][name]
        label = f"{name} ({unit})" if unit else name
        lines.append(f"{label:<14}{v['mae']:>12.4g} ({v['mae_pct']:6.2f} %){v['std']:>12.4g} ({v['std_pct']:6.2f} %)")
    if "leaves" in fid:
        lines.append(f"structure: {fid['leaves']} leaves, leaf depth {fid['min_depth']}-{fid['max_depth']}, "
                     f"{fid.get('prediction_functions', '?')} prediction functions; {fid.get('n_test', '?')} test states")
    return "\n".join(lines)
