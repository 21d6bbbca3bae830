"""Scene drawings for the operator views, both environments in one import: the pendulum, the vessel in its harbour.

Both functions follow :attr:`xaiframe.EnvSpec.draw_scene`'s contract,
``draw_scene(ax, states, actions, step, overlay=None)``: ``states`` and
``actions`` are the episode's observations and physical actions (rows in step
order), ``step`` is the row to draw, and ``overlay`` an optional
``(state, action)`` drawn over it in a second colour (counterfactual views,
thesis Fig. 12b). They draw on a matplotlib Axes and never open a window.

Each drawing lives with its environment (:mod:`xaiframe_envs.pendulum`,
:mod:`xaiframe_envs.docking.scene`), their colours in :mod:`xaiframe_envs.scene_style`
(Okabe–Ito, colour-blind safe: the actual system in blue/black, forces in
vermillion, the counterfactual in reddish purple, dashed). The environments
import those modules, not this one, so the pendulum never needs the docking
package.
"""
from __future__ import annotations

from .docking.scene import DOCKING_GROUPS, docking_pose, draw_docking
from .pendulum import PENDULUM_GROUPS, draw_pendulum

__all__ = ["PENDULUM_GROUPS", "DOCKING_GROUPS", "draw_pendulum", "draw_docking", "docking_pose"]
