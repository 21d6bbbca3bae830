"""Scene drawings for the operator views: the pendulum's rod and torque, the vessel in its harbour.

Both functions follow :attr:`xaiframe.EnvSpec.draw_scene`'s contract,
``draw_scene(ax, states, actions, step, overlay=None)``: ``states`` and
``actions`` are the episode's observations and physical actions (rows in step
order), ``step`` is the row to draw, and ``overlay`` an optional
``(state, action)`` drawn over it in a second colour (counterfactual views,
thesis Fig. 12b). They draw on a matplotlib Axes and never open a window.

Colours are Okabe–Ito (colour-blind safe): the actual system in blue/black,
forces in vermillion, the counterfactual in reddish purple, dashed.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

__all__ = ["PENDULUM_GROUPS", "DOCKING_GROUPS", "draw_pendulum", "draw_docking", "docking_pose"]

#: compressed features of the pendulum operator view: the angle is carried by (x, y) together
PENDULUM_GROUPS: dict[str, list[str]] = {"Angle": ["x", "y"], "Angular velocity": ["theta_dot"]}
#: compressed features of the docking operator view (Paper C Table 4, SPEC §3)
DOCKING_GROUPS: dict[str, list[str]] = {"Distance": ["x~", "y~"], "Heading": ["psi~"],
                                        "Obstacle": ["d_obs", "psi~_obs"], "Velocity": ["u", "v", "r"]}

_ROD = "#0072B2"
_FORCE = "#D55E00"
_OVERLAY = "#CC79A7"
_WATER = "#EAF3FA"
_LAND = "#CFC6B4"
_BERTH = "#009E73"
_PATH = "#56B4E9"


def _row(states: Any, step: int) -> np.ndarray:
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"states must be a 2-D array (steps, features), got shape {s.shape}")
    if not 0 <= step < len(s):
        raise ValueError(f"step {step} is outside the {len(s)} states given")
    return s[step]


# --------------------------------------------------------------------------- pendulum
def _pendulum_tip(state: np.ndarray) -> tuple[float, float]:
    """Plot coordinates of the tip: upright (theta = 0) is up, positive theta turns counter-clockwise.

    Not projected onto the unit circle: an infeasible counterfactual (x² + y² ≠ 1, Paper E §4) shows as a
    rod that is too long or too short against the dotted circle.
    """
    return -float(state[1]), float(state[0])


def _torque_arc(ax: Any, torque: float, max_torque: float, radius: float, colour: str, style: str = "-",
                label: str | None = None) -> None:
    """An arc around the pivot whose length shows |torque|, arrow head in its direction (CCW = positive)."""
    frac = min(abs(torque) / max_torque, 1.0) if max_torque > 0 else 0.0
    if frac < 1e-3:
        ax.plot([0], [-radius], marker="o", color=colour, markersize=4)
        return
    span = math.radians(270.0) * frac  # centred below the pivot: the upright rod stays in the gap
    start = -math.pi / 2 - math.copysign(span / 2, torque)
    t = start + np.linspace(0.0, math.copysign(span, torque), 60)
    xs, ys = radius * np.cos(t), radius * np.sin(t)
    ax.plot(xs[:-3], ys[:-3], color=colour, lw=3, ls=style, solid_capstyle="butt", label=label)
    ax.annotate("", xy=(xs[-1], ys[-1]), xytext=(xs[-4], ys[-4]),
                arrowprops=dict(arrowstyle="-|>,head_width=0.5,head_length=0.9", color=colour, lw=3))


def draw_pendulum(ax: Any, states: Any, actions: Any, step: int, overlay: tuple[Any, Any] | None = None,
                  max_torque: float = 2.0) -> None:
    """The pendulum at ``states[step]``: rod from the pivot, the torque as an arc, the tip's recent trace."""
    s = _row(states, step)
    a = np.asarray(actions, dtype=np.float64).reshape(len(np.asarray(states)), -1)[step]
    all_states = np.asarray(states, dtype=np.float64)
    ax.set_aspect("equal")
    ax.set_xlim(-1.35, 1.35)
    ax.set_ylim(-1.35, 1.35)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.add_patch(_circle((0, 0), 1.0, fill=False, ec="#DDDDDD", lw=1, ls=":"))
    # recent tip trace: where the rod has been over the last 10 steps
    lo = max(0, step - 10)
    trace = np.array([_pendulum_tip(r) for r in all_states[lo:step + 1]])
    if len(trace) > 1:
        ax.plot(trace[:, 0], trace[:, 1], color=_ROD, alpha=0.35, lw=2)
    tx, ty = _pendulum_tip(s)
    ax.plot([0, tx], [0, ty], color=_ROD, lw=7, solid_capstyle="round", label="actual")
    ax.plot([tx], [ty], marker="o", color=_ROD, markersize=12)
    _torque_arc(ax, float(a[0]), max_torque, 0.28, _FORCE)
    if overlay is not None:
        cs = np.asarray(overlay[0], dtype=np.float64)
        ca = np.asarray(overlay[1], dtype=np.float64).reshape(-1)
        ox, oy = _pendulum_tip(cs)
        ax.plot([0, ox], [0, oy], color=_OVERLAY, lw=5, ls=(0, (3, 1.5)), label="counterfactual")
        ax.plot([ox], [oy], marker="o", color=_OVERLAY, markersize=10)
        _torque_arc(ax, float(ca[0]), max_torque, 0.42, _OVERLAY, style="--")
        ax.text(0.0, -1.22, f"torque {float(a[0]):+.2f} N·m", color=_FORCE, ha="right", fontsize=10)
        ax.text(0.08, -1.22, f"counterfactual {float(ca[0]):+.2f} N·m", color=_OVERLAY, ha="left", fontsize=10)
    else:
        ax.text(0.0, -1.22, f"torque {float(a[0]):+.2f} N·m", color=_FORCE, ha="center", fontsize=10)
    ax.plot([0], [0], marker="o", color="#333333", markersize=8)


def _circle(xy: Sequence[float], r: float, **kw: Any) -> Any:
    from matplotlib.patches import Circle

    return Circle(xy, r, **kw)


# --------------------------------------------------------------------------- docking
def _docking_geometry() -> tuple[Any, np.ndarray, float]:
    from .docking.dynamics import THRUSTER_POSITIONS, TUNNEL_ANGLE_DEG
    from .docking.harbour import default_harbour

    return default_harbour(), THRUSTER_POSITIONS, TUNNEL_ANGLE_DEG


def docking_pose(obs: Any, berth: Sequence[float] | None = None) -> np.ndarray:
    """World pose ``(x north, y east, psi)`` rows from observations ``[x~, y~, psi~, ...]`` (any leading shape).

    ``x~, y~`` is the vector from the vessel to the berth in the body frame, so
    ``position = berth - R(psi) [x~, y~]`` with ``psi = psi_berth + psi~``.
    """
    o = np.asarray(obs, dtype=np.float64)
    if berth is None:
        berth = _docking_geometry()[0].berth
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
    ins.set_facecolor(_WATER)
    for poly in harbour.obstacles.values():
        ins.add_patch(Polygon(poly[:, ::-1], closed=True, fc=_LAND, ec="#8C7F66", lw=1))
    ins.plot(poses[:, 1], poses[:, 0], color=_PATH, lw=2)
    ins.add_patch(Polygon(harbour.hull_world(*poses[-1])[:, ::-1], closed=True, fc=_ROD, ec="black", lw=1,
                          alpha=0.9, zorder=4))
    _thruster_arrows(ins, poses[-1], action, positions, tunnel, 0.5, _FORCE)  # 100 kN = 50 m
    if overlay is not None:
        cpose = docking_pose(np.asarray(overlay[0], dtype=np.float64)[:3], harbour.berth)
        ins.add_patch(Polygon(harbour.hull_world(*cpose)[:, ::-1], closed=True, fill=False, ec=_OVERLAY, lw=2,
                              ls="--", zorder=5))
        _thruster_arrows(ins, cpose, np.asarray(overlay[1], dtype=np.float64).reshape(-1), positions, tunnel, 0.5,
                         _OVERLAY, style="--")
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

    harbour, positions, tunnel = _docking_geometry()
    all_states = np.asarray(states, dtype=np.float64)
    _row(all_states, step)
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
    ax.set_facecolor(_WATER)
    for poly in harbour.obstacles.values():
        ax.add_patch(Polygon(poly[:, ::-1], closed=True, fc=_LAND, ec="#8C7F66", lw=1, zorder=1))
    berth_hull = harbour.hull_world(*harbour.berth)
    ax.add_patch(Polygon(berth_hull[:, ::-1], closed=True, fill=False, ec=_BERTH, lw=2, ls="--", zorder=2))
    ax.plot(poses[:, 1], poses[:, 0], color=_PATH, lw=2, zorder=3)
    ax.add_patch(Polygon(harbour.hull_world(*pose)[:, ::-1], closed=True, fc=_ROD, ec="black", lw=1, zorder=4,
                         alpha=0.9))
    scale = 0.12 * 2 * half / 100.0
    if not inset:  # with the close-up the arrows are drawn there, where they can be read
        _thruster_arrows(ax, pose, a, positions, tunnel, scale, _FORCE)
    if overlay is not None:
        cpose = docking_pose(np.asarray(overlay[0], dtype=np.float64)[:3], harbour.berth)
        ax.add_patch(Polygon(harbour.hull_world(*cpose)[:, ::-1], closed=True, fill=False, ec=_OVERLAY, lw=2.5,
                             ls="--", zorder=5))
        if not inset:
            _thruster_arrows(ax, cpose, np.asarray(overlay[1], dtype=np.float64).reshape(-1), positions, tunnel,
                             scale, _OVERLAY, style="--")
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
