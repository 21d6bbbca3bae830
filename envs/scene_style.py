"""What the operator-view drawings share: the Okabe–Ito colours and the check of the step to draw.

Colour-blind safe (Okabe–Ito): the actual system in blue/black, forces in
vermillion, the counterfactual in reddish purple. Used by
:func:`xaiframe_envs.pendulum.draw_pendulum`, :func:`xaiframe_envs.docking.scene.draw_docking` and
:func:`xaiframe_envs.docking.fidelity.path_comparison_figure`. No matplotlib here.
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ROD", "FORCE", "OVERLAY", "WATER", "LAND", "BERTH", "PATH", "step_row"]

#: the actual system: the pendulum's rod, the vessel's hull
ROD = "#0072B2"
#: forces and torques (and a surrogate path that failed)
FORCE = "#D55E00"
#: the counterfactual, drawn over the actual system
OVERLAY = "#CC79A7"
#: harbour water, land and the berth outline
WATER = "#EAF3FA"
LAND = "#CFC6B4"
BERTH = "#009E73"
#: the path travelled so far
PATH = "#56B4E9"


def step_row(states: Any, step: int) -> np.ndarray:
    """``states[step]`` of a 2-D ``(steps, features)`` array; ``ValueError`` for another shape or a step outside."""
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"states must be a 2-D array (steps, features), got shape {s.shape}")
    if not 0 <= step < len(s):
        raise ValueError(f"step {step} is outside the {len(s)} states given")
    return s[step]
