"""The docking scene for the browser (:attr:`xaiframe.EnvSpec.scene` / ``scene_shapes``): JSON shapes, no matplotlib.

The same picture as :func:`xaiframe_envs.docking.scene.draw_docking`, drawn by the page
from plain shapes: the harbour from above, north up (page ``x`` = east, page
``y`` = north, metres), the quay, shore and south mole as land, the berth as a
dashed hull outline; per step the vessel's hull at its pose, the path so far
(a ``trace``), the line to the closest obstacle point (what ``d_obs``
measures) and each thruster's force as an arrow along its thrust direction
(100 kN = 50 m, as the static views' close-up). The static scene asks for a
close-up view following the vessel, where the arrows are large enough to read.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from .dynamics import THRUSTER_POSITIONS, TUNNEL_ANGLE_DEG
from .harbour import default_harbour
from .scene import docking_pose

__all__ = ["docking_scene", "docking_scene_shapes", "METRES_PER_KN"]

#: arrow length per kN of thrust (100 kN = 50 m)
METRES_PER_KN = 0.5
_HARBOUR = default_harbour()


def _pt(north: float, east: float) -> list[float]:
    """World (north, east) to page (x = east, y = north), rounded to centimetres (smaller JSON)."""
    return [round(float(east), 2), round(float(north), 2)]


def _poly(rows: np.ndarray) -> list[list[float]]:
    return [_pt(n, e) for n, e in np.asarray(rows, dtype=np.float64).tolist()]


def docking_scene(meta: dict | None = None, start_distance_m: float = 400.0) -> dict:
    """Static geometry: land (quay, shore, mole) and the berth, framed around the berth's start area."""
    bx, by, _ = _HARBOUR.berth
    quay_face = float(np.min(_HARBOUR.obstacles["quay"][:, 1]))
    d = float(start_distance_m)
    x0, x1 = by - d - 30.0, quay_face + 90.0        # east: the water west of the quay and a strip of land
    y0, y1 = bx - d - 40.0, bx + d + 40.0           # north: the start area around the berth
    shapes: list[dict[str, Any]] = []
    for name, poly in _HARBOUR.obstacles.items():
        shapes.append({"type": "polygon", "points": _poly(poly), "role": "land", "width": 1})
    shapes.append({"type": "polygon", "points": _poly(_HARBOUR.hull_world(*_HARBOUR.berth)), "role": "berth",
                   "fill": "none", "width": 2, "dash": True})
    shapes.append({"type": "text", "x": round(by - 60.0, 2), "y": round(bx, 2), "text": "berth", "size": 12,
                   "anchor": "end", "role": "berth"})
    # 100 m scale bar in the lower left
    shapes.append({"type": "line", "x1": round(x0 + 20, 2), "y1": round(y0 + 25, 2), "x2": round(x0 + 120, 2),
                   "y2": round(y0 + 25, 2), "role": "label", "width": 3})
    shapes.append({"type": "text", "x": round(x0 + 70, 2), "y": round(y0 + 35, 2), "text": "100 m", "size": 11,
                   "anchor": "middle", "role": "label"})
    shapes.append({"type": "text", "x": round(x0 + 20, 2), "y": round(y1 - 30, 2), "text": "N ↑", "size": 13,
                   "anchor": "start", "role": "label"})
    return {"viewBox": [round(x0, 2), round(y0, 2), round(x1 - x0, 2), round(y1 - y0, 2)],
            "background": "water", "shapes": shapes, "closeup": {"trace": "path", "size": 180.0},
            "legend": [["agent", "vessel"], ["path", "path so far"], ["force", "thrust (100 kN = 50 m)"],
                       ["berth", "berth"], ["overlay", "counterfactual"]]}


def _thruster_arrows(pose: np.ndarray, action: np.ndarray, role: str, dash: bool) -> list[dict]:
    x, y, psi = (float(v) for v in pose)
    c, s = math.cos(psi), math.sin(psi)
    forces = (float(action[0]), float(action[1]), float(action[2]))
    angles = (math.radians(float(action[3])), math.radians(float(action[4])), math.radians(TUNNEL_ANGLE_DEG))
    out: list[dict] = []
    for (lx, ly), f, ang in zip(THRUSTER_POSITIONS.tolist(), forces, angles):
        ox, oy = x + c * lx - s * ly, y + s * lx + c * ly
        bx, by = f * math.cos(ang) * METRES_PER_KN, f * math.sin(ang) * METRES_PER_KN
        ex, ey = ox + c * bx - s * by, oy + s * bx + c * by
        p0, p1 = _pt(ox, oy), _pt(ex, ey)
        out.append({"type": "circle", "cx": p0[0], "cy": p0[1], "r": 1.8, "role": role})
        if abs(f) * METRES_PER_KN >= 0.05:
            out.append({"type": "arrow", "x1": p0[0], "y1": p0[1], "x2": p1[0], "y2": p1[1], "role": role,
                        "width": 3, "dash": dash})
    return out


def docking_scene_shapes(state: Any, action: Any, overlay: bool = False) -> list[dict]:
    """One step: the hull at the state's pose, its path point, the closest-obstacle line, the thruster forces."""
    s = np.asarray(state, dtype=np.float64).reshape(-1)
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    pose = docking_pose(s[:3], _HARBOUR.berth)
    hull = _poly(_HARBOUR.hull_world(*pose))
    shapes: list[dict] = []
    if overlay:
        shapes.append({"type": "polygon", "points": hull, "role": "overlay", "fill": "none", "width": 2.5,
                       "dash": True})
        return shapes + _thruster_arrows(pose, a, "overlay", True)
    here = _pt(pose[0], pose[1])
    shapes.append({"type": "trace", "id": "path", "x": here[0], "y": here[1], "role": "path", "width": 2})
    d, qx, qy, _ = _HARBOUR.clearance(*(float(v) for v in pose))
    if math.isfinite(d) and d > 0:
        q = _pt(qx, qy)
        shapes.append({"type": "line", "x1": here[0], "y1": here[1], "x2": q[0], "y2": q[1], "role": "guide",
                       "width": 1, "dash": True})
    shapes.append({"type": "polygon", "points": hull, "role": "agent", "width": 1, "opacity": 0.9})
    return shapes + _thruster_arrows(pose, a, "force", False)
