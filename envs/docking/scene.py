"""The docking operator view (:attr:`xaiframe.EnvSpec.draw_scene`): the vessel in its harbour, on a matplotlib Axes.

:func:`draw_docking` follows ``draw_scene(ax, states, actions, step, overlay=None)`` (see
:mod:`xaiframe_envs.scenes`); it never opens a window. :func:`docking_pose` turns observations into world
poses, for this view and the browser's (:mod:`xaiframe_envs.docking.scene_web`).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..scene_style import BERTH, FORCE, LAND, OVERLAY, PATH, ROD, WATER, step_row
from .dynamics import THRUSTER_POSITIONS, TUNNEL_ANGLE_DEG
from .harbour import default_harbour

__all__ = ["DOCKING_GROUPS", "draw_docking", "docking_pose"]

#: compressed features of the docking operator view (Paper C Table 4, SPEC §3)
DOCKING_GROUPS: dict[str, list[str]] = {"Distance": ["x~", "y~"], "Heading": ["psi~"],
                                        "Obstacle": ["d_obs", "psi~_obs"], "Velocity": ["u", "v", "r"]}


def docking_pose(obs: Any, berth: Sequence[float] | None = None) -> np.ndarray:
    """World pose ``(x north, y east, psi)`` rows from observations ``[x~, y~, psi~, ...]`` (any leading shape).

    ``x~, y~`` is the vector from the vessel to the berth in the body frame, so
    ``position = berth - R(psi) [x~, y~]`` with ``psi = psi_berth + psi~``.
    """
    o = np.asarray(obs, dtype=np.float64)
    if berth is None:
        berth = default_harbour().berth
    bx, by, bpsi = (float(v) for v in berth)
    psi = bpsi + o[..., 2]
    c, s = np.cos(psi), np.sin(psi)
    dx = c * o[..., 0] - s * o[..., 1]
    dy = s * o[..., 0] + c * o[..., 1]
    return np.stack([bx - dx, by - dy, psi], axis=-1)


def _thruster_arrows(ax: Any, pose: np.ndarray, action: np.ndarray, positions: np.ndarray, tunnel_deg: float,
                     metres_per_kn: float, colour: str, style: str = "-") -> None:
    x, y, psi = (float(v) for v in pose)
    c, s = math.cos(psi), math.sin(psi)
    forces = (action[0], action[1], action[2])
    angles = (math.radians(action[3]), math.radians(action[4]), math.radians(tunnel_deg))
    for (lx, ly), f, ang in zip(positions.tolist(), forces, angles):
        ox, oy = x + c * lx - s * ly, y + s * lx + c * ly
        bx, by = f * math.cos(ang) * metres_per_kn, f * math.sin(ang) * metres_per_kn
        ex, ey = ox + c * bx - s * by, oy + s * bx + c * by
        ax.plot([oy], [ox], marker="o", color=colour, markersize=4, zorder=6)
        if abs(f) * metres_per_kn < 1e-6:
            continue
        ax.annotate("", xy=(ey, ex), xytext=(oy, ox), zorder=6,
                    arrowprops=dict(arrowstyle="-|>,head_width=0.3,head_length=0.6", color=colour, lw=2.5,
                                    ls=style, shrinkA=0, shrinkB=0))


def _inset_corner(view: tuple[float, float, float], keep: np.ndarray) -> tuple[int, int]:
    """The view corner ``(right?, top?)`` farthest from every point of ``keep`` (north, east rows)."""
    cx, cy, half = view
    best, corner = -1.0, (1, 1)
    for ix in (0, 1):
        for iy in (0, 1):
            e, n = cy + (2 * ix - 1) * half * 0.55, cx + (2 * iy - 1) * half * 0.55  # the inset's centre
            d = float(np.min(np.hypot(keep[:, 1] - e, keep[:, 0] - n)))
            if d > best:
                best, corner = d, (ix, iy)
    return corner


def _close_up(ax: Any, harbour: Any, poses: np.ndarray, action: np.ndarray, positions: np.ndarray, tunnel: float,
              corner: tuple[int, int], overlay: tuple[Any, Any] | None, half_m: float = 60.0) -> None:
    """An inset around the vessel (north up, 120 m wide) where the thruster arrows are large enough to read."""
    from matplotlib.patches import Polygon

    x, y = poses[-1, 0], poses[-1, 1]
    ix, iy = corner
    size = 0.46
    ins = ax.inset_axes((0.02 + ix * (0.96 - size), 0.02 + iy * (0.96 - size), size, size))
    ins.set_facecolor(WATER)
    for poly in harbour.obstacles.values():
        ins.add_patch(Polygon(poly[:, ::-1], closed=True, fc=LAND, ec="#8C7F66", lw=1))
    ins.plot(poses[:, 1], poses[:, 0], color=PATH, lw=2)
    ins.add_patch(Polygon(harbour.hull_world(*poses[-1])[:, ::-1], closed=True, fc=ROD, ec="black", lw=1,
                          alpha=0.9, zorder=4))
    _thruster_arrows(ins, poses[-1], action, positions, tunnel, 0.5, FORCE)  # 100 kN = 50 m
    if overlay is not None:
        cpose = docking_pose(np.asarray(overlay[0], dtype=np.float64)[:3], harbour.berth)
        ins.add_patch(Polygon(harbour.hull_world(*cpose)[:, ::-1], closed=True, fill=False, ec=OVERLAY, lw=2,
                              ls="--", zorder=5))
        _thruster_arrows(ins, cpose, np.asarray(overlay[1], dtype=np.float64).reshape(-1), positions, tunnel, 0.5,
                         OVERLAY, style="--")
    ins.set_xlim(y - half_m, y + half_m)
    ins.set_ylim(x - half_m, x + half_m)
    ins.set_aspect("equal")
    ins.set_xticks([])
    ins.set_yticks([])
    for s in ins.spines.values():
        s.set_edgecolor("#555555")
    ins.text(0.03, 0.97, "thrust · 100 kN = 50 m", transform=ins.transAxes, fontsize=7, va="top",
             color="#333333")


def draw_docking(ax: Any, states: Any, actions: Any, step: int, overlay: tuple[Any, Any] | None = None,
                 margin_m: float = 120.0, inset: bool = True) -> None:
    """The harbour from above (north up): quay and shore, the berth, the path so far, the hull and its thrusters.

    Thruster forces are arrows from each thruster along its thrust direction,
    scaled so 100 kN is 12 % of the view width; with ``inset`` (default) they
    are drawn instead in a close-up of the vessel (120 m wide, 100 kN = 50 m)
    in the corner farthest from the episode's path and the berth, where they
    are large enough to read. The view frames the whole episode, so the frames
    of an animation share one map. A 100 m scale bar replaces axis ticks.
    """
    from matplotlib.patches import Polygon

    harbour, positions, tunnel = default_harbour(), THRUSTER_POSITIONS, TUNNEL_ANGLE_DEG
    all_states = np.asarray(states, dtype=np.float64)
    step_row(all_states, step)
    a = np.asarray(actions, dtype=np.float64).reshape(len(all_states), -1)[step]
    # the view frames the whole episode (and the berth), so an animation's frames share one map
    episode_poses = docking_pose(all_states[:, :3], harbour.berth)
    poses = episode_poses[: step + 1]
    pose = poses[-1]
    pts = [episode_poses[:, :2], np.array([harbour.berth[:2]])]
    if overlay is not None:
        pts.append(docking_pose(np.asarray(overlay[0], dtype=np.float64)[None, :3], harbour.berth)[:, :2])
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0) - margin_m, allp.max(axis=0) + margin_m
    cx, cy = (lo + hi) / 2
    half = max(hi[0] - lo[0], hi[1] - lo[1], 2 * margin_m) / 2
    ax.set_facecolor(WATER)
    for poly in harbour.obstacles.values():
        ax.add_patch(Polygon(poly[:, ::-1], closed=True, fc=LAND, ec="#8C7F66", lw=1, zorder=1))
    berth_hull = harbour.hull_world(*harbour.berth)
    ax.add_patch(Polygon(berth_hull[:, ::-1], closed=True, fill=False, ec=BERTH, lw=2, ls="--", zorder=2))
    ax.plot(poses[:, 1], poses[:, 0], color=PATH, lw=2, zorder=3)
    ax.add_patch(Polygon(harbour.hull_world(*pose)[:, ::-1], closed=True, fc=ROD, ec="black", lw=1, zorder=4,
                         alpha=0.9))
    scale = 0.12 * 2 * half / 100.0
    if not inset:  # with the close-up the arrows are drawn there, where they can be read
        _thruster_arrows(ax, pose, a, positions, tunnel, scale, FORCE)
    if overlay is not None:
        cpose = docking_pose(np.asarray(overlay[0], dtype=np.float64)[:3], harbour.berth)
        ax.add_patch(Polygon(harbour.hull_world(*cpose)[:, ::-1], closed=True, fill=False, ec=OVERLAY, lw=2.5,
                             ls="--", zorder=5))
        if not inset:
            _thruster_arrows(ax, cpose, np.asarray(overlay[1], dtype=np.float64).reshape(-1), positions, tunnel,
                             scale, OVERLAY, style="--")
    ax.set_aspect("equal")
    ax.set_xlim(cy - half, cy + half)
    ax.set_ylim(cx - half, cx + half)
    ax.set_xticks([])
    ax.set_yticks([])
    corner = _inset_corner((cx, cy, half), np.vstack(pts)) if inset else (1, 1)
    if inset:
        _close_up(ax, harbour, poses, a, positions, tunnel, corner, overlay)
    # 100 m scale bar at the bottom and the north arrow at the top, on the side the close-up leaves free
    left = not (corner == (0, 0))
    bx0 = cy - half + 0.06 * half if left else cy + half - 0.06 * half - 100.0
    by0 = cx - half + 0.08 * half
    ax.plot([bx0, bx0 + 100.0], [by0, by0], color="black", lw=3, zorder=7)
    ax.text(bx0 + 50.0, by0 + 0.04 * half, "100 m", ha="center", va="bottom", fontsize=9, zorder=7)
    right = not (corner == (1, 1))
    ax.text(cy + half - 0.06 * half if right else cy - half + 0.06 * half, cx + half - 0.1 * half, "N ↑",
            ha="right" if right else "left", va="top", fontsize=10, zorder=7)
