"""RGB top view of the docking scene: harbour, berth, vessel and thruster forces (for later visualisations).

North is up, east is right. Thruster forces are drawn as arrows from each
thruster's position, their length proportional to the force (100 kN = 30 m);
colours come from the colour-blind-safe Okabe–Ito palette.
"""
from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from .dynamics import THRUSTER_POSITIONS, TUNNEL_ANGLE_DEG
from .harbour import Harbour

__all__ = ["render_top_view"]

_WATER = (214, 234, 248)
_LAND = (170, 160, 140)
_HULL = (0, 114, 178)        # blue
_BERTH = (0, 158, 115)       # bluish green
_FORCE = (213, 94, 0)        # vermillion
_ARROW_M_PER_KN = 0.3


def render_top_view(harbour: Harbour, vessel_state: np.ndarray, action: np.ndarray, size: int = 512,
                    view_half_width: float = 450.0, center: tuple[float, float] | None = None) -> np.ndarray:
    """Draw the scene; returns a ``(size, size, 3)`` uint8 array.

    ``vessel_state`` is ``[x, y, psi, u, v, r]`` (world frame, x north), ``action``
    the physical ``[f1, f2, f3, a1, a2]`` (kN, deg). The view is centred on the
    berth unless ``center=(x, y)`` is given.
    """
    x, y, psi = (float(v) for v in np.asarray(vessel_state, dtype=np.float64)[:3])
    bx, by, bpsi = harbour.berth
    cx, cy = center if center is not None else (bx, by)
    scale = size / (2.0 * view_half_width)

    def px(wx: float, wy: float) -> tuple[float, float]:
        return ((wy - cy) * scale + size / 2.0, size / 2.0 - (wx - cx) * scale)

    img = Image.new("RGB", (size, size), _WATER)
    draw = ImageDraw.Draw(img)
    for poly in harbour.obstacles.values():
        draw.polygon([px(p[0], p[1]) for p in poly], fill=_LAND, outline=(90, 80, 70))
    berth_hull = harbour.hull_world(bx, by, bpsi)
    draw.polygon([px(p[0], p[1]) for p in berth_hull], outline=_BERTH, width=2)
    hull = harbour.hull_world(x, y, psi)
    draw.polygon([px(p[0], p[1]) for p in hull], fill=_HULL, outline=(0, 0, 0))
    a = np.asarray(action, dtype=np.float64)
    forces = (a[0], a[1], a[2])
    angles = (math.radians(a[3]), math.radians(a[4]), math.radians(TUNNEL_ANGLE_DEG))
    c, s = math.cos(psi), math.sin(psi)
    for (lx, ly), f, ang in zip(THRUSTER_POSITIONS.tolist(), forces, angles):
        ox, oy = x + c * lx - s * ly, y + s * lx + c * ly
        # arrow in the body frame along the thrust direction, scaled by the force
        fxb, fyb = f * math.cos(ang) * _ARROW_M_PER_KN, f * math.sin(ang) * _ARROW_M_PER_KN
        ex, ey = ox + c * fxb - s * fyb, oy + s * fxb + c * fyb
        draw.line([px(ox, oy), px(ex, ey)], fill=_FORCE, width=3)
        draw.ellipse([px(ex, ey)[0] - 3, px(ex, ey)[1] - 3, px(ex, ey)[0] + 3, px(ex, ey)[1] + 3], fill=_FORCE)
    return np.asarray(img, dtype=np.uint8)
