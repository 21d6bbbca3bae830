"""The harbour: obstacles as convex polygons, the berth, the hull outline, and the distance between them.

World frame: ``x`` north, ``y`` east [m] (as the vessel model). The berth is
the point of Paper B Table 2, ``(x_d, y_d) = (800, 517.8)``, with berth heading
0 (north), the vessel's starboard side facing the quay. The quay face lies
``BERTH_CLEARANCE`` metres off the hull's starboard side at the berth pose.

Obstacles (all convex, so distances and contact are exact and cheap):

* ``quay``: the berth quay, 400 m long, its face 15 m seaward of the shore line;
* ``shore``: the coast the quay belongs to, east of the harbour basin;
* ``south_mole``: a breakwater closing the basin to the south-east.

Geometry is precomputed once (edges with unit outward normals); the per-step
query :meth:`Harbour.clearance` is scalar ``math`` code: an obstacle is
skipped when a lower bound on its distance (the vessel centre's signed
distance minus the hull's circumscribed radius) already exceeds the best
distance found, so usually only one or two obstacles are examined exactly.
Contact means a hull vertex inside an obstacle or an obstacle vertex inside
the hull; with at most a few metres of motion per control period the first
overlap of two convex polygons is always of that kind.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .dynamics import VESSEL_BEAM, VESSEL_LENGTH

__all__ = ["BERTH_X", "BERTH_Y", "BERTH_PSI", "BERTH_CLEARANCE", "HULL_OUTLINE", "Harbour", "default_harbour"]

BERTH_X = 800.0
BERTH_Y = 517.8
BERTH_PSI = 0.0
#: gap between the hull's starboard side and the quay face at the berth pose [m]
BERTH_CLEARANCE = 6.0

_HL, _HB = VESSEL_LENGTH / 2.0, VESSEL_BEAM / 2.0
#: how far the quay face stands out of the shore line [m]
_QUAY_DEPTH = 15.0
#: hull outline in the body frame (x forward, y starboard) [m]: transom, parallel body, pointed bow; convex
HULL_OUTLINE = np.array([[-_HL, -_HB], [22.0, -_HB], [_HL, 0.0], [22.0, _HB], [-_HL, _HB]])


def _convex_edges(poly: np.ndarray) -> tuple[tuple[float, ...], ...]:
    """Edges ``(ax, ay, bx, by, nx, ny, ex, ey, len2)`` with unit outward normal ``n`` and ``e = b - a``."""
    p = np.asarray(poly, dtype=np.float64)
    area2 = float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
    if area2 == 0.0:
        raise ValueError("degenerate polygon")
    edges = []
    for i in range(len(p)):
        ax, ay = p[i]
        bx, by = p[(i + 1) % len(p)]
        ex, ey = bx - ax, by - ay
        ln = math.hypot(ex, ey)
        # outward normal: right of the edge for counter-clockwise (positive area) order in (x, y)
        nx, ny = (ey / ln, -ex / ln) if area2 > 0 else (-ey / ln, ex / ln)
        edges.append((float(ax), float(ay), float(bx), float(by), nx, ny, float(ex), float(ey), ex * ex + ey * ey))
    # convexity check: every vertex inside every edge's half-plane
    for e in edges:
        if np.any((p[:, 0] - e[0]) * e[4] + (p[:, 1] - e[1]) * e[5] > 1e-9):
            raise ValueError("obstacle polygons must be convex")
    return tuple(edges)


def _seg_dist2(px: float, py: float, e: tuple[float, ...]) -> tuple[float, float, float]:
    """Squared distance from ``p`` to segment ``e`` and the closest point on it."""
    ax, ay, _, _, _, _, ex, ey, l2 = e
    t = ((px - ax) * ex + (py - ay) * ey) / l2
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    qx, qy = ax + t * ex, ay + t * ey
    dx, dy = px - qx, py - qy
    return dx * dx + dy * dy, qx, qy


@dataclass
class Harbour:
    """Named convex obstacle polygons (world frame) and the hull outline (body frame)."""

    obstacles: dict[str, np.ndarray]
    hull: np.ndarray = field(default_factory=lambda: HULL_OUTLINE.copy())
    berth: tuple[float, float, float] = (BERTH_X, BERTH_Y, BERTH_PSI)

    def __post_init__(self) -> None:
        if not self.obstacles:
            raise ValueError("a harbour needs at least one obstacle")
        self.obstacles = {k: np.asarray(v, dtype=np.float64) for k, v in self.obstacles.items()}
        self._obs = [(_convex_edges(p), tuple(map(tuple, p.tolist()))) for p in self.obstacles.values()]
        self._hull_edges = _convex_edges(self.hull)
        self._hull_pts = tuple(map(tuple, self.hull.tolist()))
        self.hull_radius = float(np.max(np.hypot(self.hull[:, 0], self.hull[:, 1])))

    def hull_world(self, x: float, y: float, psi: float) -> np.ndarray:
        """The hull polygon at pose ``(x, y, psi)`` in world coordinates, shape ``(n_vertices, 2)``."""
        c, s = math.cos(psi), math.sin(psi)
        h = self.hull
        return np.stack([x + c * h[:, 0] - s * h[:, 1], y + s * h[:, 0] + c * h[:, 1]], axis=1)

    def clearance(self, x: float, y: float, psi: float) -> tuple[float, float, float, bool]:
        """Distance from the hull at pose ``(x, y, psi)`` to the closest obstacle.

        Returns ``(d_obs, qx, qy, contact)``: the distance [m] (0 on contact),
        the closest obstacle point in world coordinates and whether the hull
        touches or overlaps an obstacle.
        """
        c, s = math.cos(psi), math.sin(psi)
        hull = [(x + c * bx - s * by, y + s * bx + c * by) for bx, by in self._hull_pts]
        rad = self.hull_radius
        best2 = math.inf
        best = math.inf
        qx = qy = 0.0
        contact = False
        for edges, verts in self._obs:
            sd = max((x - e[0]) * e[4] + (y - e[1]) * e[5] for e in edges)
            if sd - rad >= best:
                continue
            # hull vertices against the obstacle
            for hx, hy in hull:
                inside = True
                for e in edges:
                    if (hx - e[0]) * e[4] + (hy - e[1]) * e[5] > 0.0:
                        inside = False
                        d2, cx, cy = _seg_dist2(hx, hy, e)
                        if d2 < best2:
                            best2, qx, qy = d2, cx, cy
                if inside:
                    return 0.0, hx, hy, True
            best = math.sqrt(best2)
            # obstacle vertices against the hull (in the body frame)
            for vx, vy in verts:
                dx, dy = vx - x, vy - y
                if dx * dx + dy * dy >= (best + rad) ** 2:
                    continue
                bx, by = c * dx + s * dy, -s * dx + c * dy
                inside = True
                for e in self._hull_edges:
                    if (bx - e[0]) * e[4] + (by - e[1]) * e[5] > 0.0:
                        inside = False
                        d2, _, _ = _seg_dist2(bx, by, e)
                        if d2 < best2:
                            best2, qx, qy = d2, vx, vy
                if inside:
                    return 0.0, vx, vy, True
            best = math.sqrt(best2)
        return best, qx, qy, contact


def default_harbour() -> Harbour:
    """The docking harbour: quay with the berth, the shore behind it and a breakwater to the south-east."""
    yq = BERTH_Y + _HB + BERTH_CLEARANCE  # quay face
    return Harbour(obstacles={
        "quay": np.array([[600.0, yq], [1000.0, yq], [1000.0, yq + _QUAY_DEPTH], [600.0, yq + _QUAY_DEPTH]]),
        "shore": np.array([[-200.0, yq + _QUAY_DEPTH], [1800.0, yq + _QUAY_DEPTH], [1800.0, yq + 1000.0],
                           [-200.0, yq + 1000.0]]),
        "south_mole": np.array([[300.0, yq - 150.0], [330.0, yq - 150.0], [330.0, yq + _QUAY_DEPTH],
                                [300.0, yq + _QUAY_DEPTH]]),
    })
