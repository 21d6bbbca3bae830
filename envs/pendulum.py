"""Pendulum swing-up as an xaiframe environment: gymnasium's ``Pendulum-v1`` with explainer metadata.

The dynamics, reward and rendering are gymnasium's own (the wrapped
``gymnasium.envs.classic_control.PendulumEnv``); this class adds what the
explainers need (thesis Paper E, SPEC §6): feature and action names and units,
the policy's ``[-1, 1]`` action space scaled to the physical torque
``[-2, 2]`` N·m, valid state ranges, and :meth:`PendulumEnv.sample_states`,
which draws *feasible* states (``x² + y² = 1``) by sampling the angle rather
than ``x`` and ``y`` independently.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.pendulum import PendulumEnv as _GymPendulum

from xaiframe.core.environment import XaiEnv

from .scene_style import FORCE, OVERLAY, ROD, step_row

__all__ = ["PendulumEnv", "MAX_EPISODE_STEPS", "PENDULUM_GROUPS", "draw_pendulum", "pendulum_scene",
           "pendulum_scene_shapes"]

#: gymnasium's time limit for Pendulum-v1 (applied here, so ``make_env`` needs no TimeLimit wrapper)
MAX_EPISODE_STEPS = 200
#: compressed features of the pendulum operator view: the angle is carried by (x, y) together
PENDULUM_GROUPS: dict[str, list[str]] = {"Angle": ["x", "y"], "Angular velocity": ["theta_dot"]}


class PendulumEnv(XaiEnv):
    """gymnasium ``Pendulum-v1`` with observation ``[x, y, theta_dot]`` and a normalised torque action.

    ``x = cos θ`` and ``y = sin θ`` are the tip coordinates of the 1 m
    pendulum (θ = 0 is upright), ``theta_dot`` its angular velocity. The action
    ``a ∈ [-1, 1]`` is the torque ``2a`` N·m. Episodes are truncated after
    ``max_episode_steps`` steps (200, as in gymnasium). ``g`` and
    ``render_mode`` are passed to gymnasium's environment.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 30}

    feature_names = ("x", "y", "theta_dot")
    feature_units = ("m", "m", "rad/s")
    action_names = ("torque",)
    action_units = ("N·m",)
    action_low = np.array([-2.0])
    action_high = np.array([2.0])
    state_low = np.array([-1.0, -1.0, -8.0])
    state_high = np.array([1.0, 1.0, 8.0])
    control_period_s = 0.05

    def __init__(self, render_mode: str | None = None, g: float = 10.0,
                 max_episode_steps: int = MAX_EPISODE_STEPS) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if not (isinstance(max_episode_steps, (int, np.integer)) and max_episode_steps > 0):
            raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}")
        self._inner = _GymPendulum(render_mode=render_mode, g=g)
        self.render_mode = render_mode
        self.max_episode_steps = int(max_episode_steps)
        # the physical bounds come from gymnasium's env so they cannot drift apart
        self.action_low = -np.array([self._inner.max_torque], dtype=np.float64)
        self.action_high = np.array([self._inner.max_torque], dtype=np.float64)
        self.state_low = np.array([-1.0, -1.0, -self._inner.max_speed], dtype=np.float64)
        self.state_high = np.array([1.0, 1.0, self._inner.max_speed], dtype=np.float64)
        self.control_period_s = float(self._inner.dt)
        self.observation_space = self._inner.observation_space
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._obs: np.ndarray | None = None
        self._steps = 0

    # ------------------------------------------------------------- gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset to θ ~ U[-π, π], θ̇ ~ U[-1, 1] (gymnasium's start distribution; ``options`` as gymnasium's)."""
        super().reset(seed=seed)
        obs, info = self._inner.reset(seed=seed, options=options)
        self._obs = obs
        self._steps = 0
        return obs, info

    def step(self, action: Any):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,):
            raise ValueError(f"action must have one entry (torque), got shape {np.shape(action)}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a}")
        torque = self.scale_action(a).astype(np.float32)
        obs, reward, terminated, truncated, info = self._inner.step(torque)
        self._obs = obs
        self._steps += 1
        truncated = bool(truncated) or self._steps >= self.max_episode_steps
        return obs, float(reward), bool(terminated), truncated, info

    def render(self):
        """gymnasium's rendering (needs ``pygame``: ``pip install "gymnasium[classic_control]"``)."""
        return self._inner.render()

    def close(self) -> None:
        self._inner.close()

    # --------------------------------------------------------------- xaiframe
    @property
    def theta(self) -> float:
        """The current angle in radians (unnormalised, as gymnasium integrates it)."""
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return float(self._inner.state[0])

    @property
    def physical_state(self) -> np.ndarray:
        """gymnasium's own state ``[θ, θ̇]`` as float64 (θ unnormalised, as gymnasium integrates it)."""
        return np.asarray(self._inner.state, dtype=np.float64)

    def current_state(self) -> np.ndarray:
        """The last observation ``[x, y, theta_dot]`` as float64 (exactly what the agent saw)."""
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return np.asarray(self._obs, dtype=np.float64).copy()

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` feasible states: θ ~ U[-π, π], θ̇ ~ U[-8, 8], returned as ``(cos θ, sin θ, θ̇)``."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        theta = rng.uniform(-np.pi, np.pi, size=int(n))
        theta_dot = rng.uniform(self.state_low[2], self.state_high[2], size=int(n))
        return np.column_stack([np.cos(theta), np.sin(theta), theta_dot])

    @staticmethod
    def states_from_angles(theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """Observations ``(cos θ, sin θ, θ̇)`` for angles and angular velocities (for plots and counterfactuals)."""
        theta, theta_dot = np.broadcast_arrays(np.asarray(theta, dtype=np.float64), np.asarray(theta_dot, dtype=np.float64))
        return np.stack([np.cos(theta), np.sin(theta), theta_dot], axis=-1)


# ------------------------------------------------------------------ operator view (EnvSpec.draw_scene)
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
    s = step_row(states, step)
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
        ax.plot(trace[:, 0], trace[:, 1], color=ROD, alpha=0.35, lw=2)
    tx, ty = _pendulum_tip(s)
    ax.plot([0, tx], [0, ty], color=ROD, lw=7, solid_capstyle="round", label="actual")
    ax.plot([tx], [ty], marker="o", color=ROD, markersize=12)
    _torque_arc(ax, float(a[0]), max_torque, 0.28, FORCE)
    if overlay is not None:
        cs = np.asarray(overlay[0], dtype=np.float64)
        ca = np.asarray(overlay[1], dtype=np.float64).reshape(-1)
        ox, oy = _pendulum_tip(cs)
        ax.plot([0, ox], [0, oy], color=OVERLAY, lw=5, ls=(0, (3, 1.5)), label="counterfactual")
        ax.plot([ox], [oy], marker="o", color=OVERLAY, markersize=10)
        _torque_arc(ax, float(ca[0]), max_torque, 0.42, OVERLAY, style="--")
        ax.text(0.0, -1.22, f"torque {float(a[0]):+.2f} N·m", color=FORCE, ha="right", fontsize=10)
        ax.text(0.08, -1.22, f"counterfactual {float(ca[0]):+.2f} N·m", color=OVERLAY, ha="left", fontsize=10)
    else:
        ax.text(0.0, -1.22, f"torque {float(a[0]):+.2f} N·m", color=FORCE, ha="center", fontsize=10)
    ax.plot([0], [0], marker="o", color="#333333", markersize=8)


def _circle(xy: Sequence[float], r: float, **kw: Any) -> Any:
    from matplotlib.patches import Circle

    return Circle(xy, r, **kw)


# ------------------------------------------------------------------ browser scene (EnvSpec.scene, scene_shapes)
def _arc_points(torque: float, max_torque: float, radius: float) -> list[list[float]]:
    """Points of the torque arc around the pivot: its length shows |torque|, it runs in the torque's direction.

    As :func:`xaiframe_envs.scenes.draw_pendulum`: centred below the pivot (the upright rod stays in the gap),
    at most 270° at full torque, counter-clockwise for a positive torque.
    """
    frac = min(abs(torque) / max_torque, 1.0) if max_torque > 0 else 0.0
    span = np.radians(270.0) * frac
    start = -np.pi / 2 - np.copysign(span / 2, torque)
    t = start + np.linspace(0.0, np.copysign(span, torque), 24)
    return [[round(float(radius * np.cos(a)), 4), round(float(radius * np.sin(a)), 4)] for a in t]


def pendulum_scene(meta: dict | None = None) -> dict:
    """Static geometry of the pendulum for the browser: the circle the tip moves on (world units: metres)."""
    return {"viewBox": [-1.35, -1.35, 2.7, 2.7],
            "shapes": [{"type": "circle", "cx": 0.0, "cy": 0.0, "r": 1.0, "role": "guide", "dash": True,
                        "width": 1}],
            "legend": [["agent", "rod (upright = up)"], ["force", "torque (arc length = |torque|)"],
                       ["overlay", "counterfactual"]]}


def pendulum_scene_shapes(state, action, overlay: bool = False, max_torque: float = 2.0) -> list[dict]:
    """One step of the pendulum for the browser: the rod at ``state``, the torque as an arc, the tip's trace.

    The tip is drawn where ``(x, y)`` put it, not projected onto the circle, so an infeasible counterfactual
    (``x² + y² ≠ 1``) shows as a rod too long or too short against the dotted circle.
    """
    s = np.asarray(state, dtype=np.float64).reshape(-1)
    a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
    tx, ty = -float(s[1]), float(s[0])  # upright (theta = 0) is up, positive theta turns counter-clockwise
    role = "overlay" if overlay else "agent"
    radius = 0.42 if overlay else 0.28
    shapes: list[dict] = []
    if not overlay:
        shapes.append({"type": "trace", "id": "tip", "x": tx, "y": ty, "max_points": 11, "role": "path",
                       "width": 2, "opacity": 0.5})
    shapes.append({"type": "line", "x1": 0.0, "y1": 0.0, "x2": tx, "y2": ty, "role": role,
                   "width": 5 if overlay else 8, "dash": overlay})
    shapes.append({"type": "circle", "cx": tx, "cy": ty, "r": 0.07 if overlay else 0.08, "role": role,
                   "fill": "none" if overlay else None})
    pts = _arc_points(a, max_torque, radius)
    arc_role = "overlay" if overlay else "force"
    if abs(a) / max_torque >= 1e-3:
        shapes.append({"type": "polyline", "points": pts[:-2], "role": arc_role, "width": 4, "dash": overlay})
        shapes.append({"type": "arrow", "x1": pts[-3][0], "y1": pts[-3][1], "x2": pts[-1][0], "y2": pts[-1][1],
                       "role": arc_role, "width": 4})
    label = f"counterfactual {a:+.2f} N·m" if overlay else f"torque {a:+.2f} N·m"
    shapes.append({"type": "text", "x": 0.0, "y": -1.12 if overlay else -1.26, "text": label, "size": 14,
                   "anchor": "middle", "role": arc_role})
    if not overlay:
        shapes.append({"type": "circle", "cx": 0.0, "cy": 0.0, "r": 0.045, "role": "pivot"})
    return [{k: v for k, v in sh.items() if v is not None} for sh in shapes]
