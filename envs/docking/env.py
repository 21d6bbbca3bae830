"""``DockingEnv``: a PPO agent docks Fossen's supply vessel at a quay (thesis Paper A §II, B §2, C §2).

Observation (SPEC §6), in this order and these units::

    x~ [m], y~ [m]      vector from the vessel to the berth point in the body frame
    psi~ [rad]          heading error psi - psi_berth, wrapped to [-pi, pi)
    u, v [m/s], r [rad/s]  body velocities
    l [-]               contact flag (1 when the hull touches an obstacle)
    d_obs [m]           distance from the hull outline to the closest obstacle
    psi~_obs [rad]      bearing of that closest obstacle point, seen from the vessel centre, body frame

Action: five policy outputs in [-1, 1] scaled to ``[f1, f2, f3, a1, a2]``
(kN, kN, kN, deg, deg): aft azimuth forces in [-70, 100] kN, tunnel force in
[-50, 50] kN, azimuth angles in [-90, 90] deg. Control period 1 s.

Reward (eq. 3, ``R = R_d + R_psi + R_obs + R_d~``), per step:

* ``R_d = -0.01 - 0.05 min(d, 400)/400 + 0.1 exp(-d / 25 m)``, plus ``+0.1`` while inside the
  berth tolerances (closeness: a time cost, a far-field slope and a near-berth pull, so that
  hovering off the quay is never better than docking);
* ``R_psi = -0.05 max(0, 1 - d/100) min(|psi~|/(pi/4), 1)`` (heading, weighted in once within 100 m);
* ``R_obs = -0.1 exp(-d_obs / 5 m) - 1.0 max(0, dd_obs - (0.05 + 0.02 d_obs/m) * 1 s)`` (obstacle
  proximity, and closing in on an obstacle faster than a safe speed that shrinks with the
  distance; ``dd_obs`` is the clearance lost this step), so the hull does not drift into the quay;
* ``R_d~ = 0.05 (min(dd, v_safe) - 2 max(0, dd - v_safe))`` with ``dd = d_prev - d`` the
  distance gained this step and ``v_safe = (0.2 + d/100 m) * 1 s``: decreasing the distance is
  rewarded up to a safe approach speed that shrinks near the berth, and approaching faster is
  penalised, so the agent is neither afraid of the quay nor rams it.

Termination: contact (``-50``), leaving the operating area (``d > 700 m``,
``-50``) or success (``+50``): holding the berth pose — distance <= 5 m,
``|psi~|`` <= 5 deg, speed ``sqrt(u^2 + v^2)`` <= 0.2 m/s and ``|r|`` <= 0.01 rad/s —
for 10 consecutive control periods. Truncation after ``max_steps`` (1000) steps.

Starts: position uniform within ±400 m of the berth (Paper B Table 2),
rejected until it is at most ``start_distance_max`` (default 400 m) from the
berth with at least 25 m of hull clearance to every obstacle; heading within
±pi/4 of the berth heading, ``u`` ±0.5 m/s, ``v`` ±0.05 m/s, ``r`` ±0.005 rad/s.
``start_distance_max`` can be lowered for a curriculum (:meth:`set_start_distance`).
"""
from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from xaiframe.core.environment import XaiEnv

from .dynamics import VesselModel
from .harbour import Harbour, default_harbour

__all__ = ["DockingEnv", "SUCCESS_TOLERANCES"]

_TWO_PI = 2.0 * math.pi

#: berth pose tolerances that count as holding the berth, and how long they must hold
SUCCESS_TOLERANCES = {"distance_m": 5.0, "heading_rad": math.radians(5.0), "speed_mps": 0.2,
                      "yaw_rate_radps": 0.01, "hold_steps": 10}

# reward weights (see module docstring)
W_TIME, W_DIST, D_REF, W_NEAR, D_NEAR, W_IN = 0.01, 0.05, 400.0, 0.1, 25.0, 0.1
W_HEAD, D_HEAD, PSI_REF = 0.05, 100.0, math.pi / 4
W_OBS, D_OBS = 0.1, 5.0
W_CLOSE, V_OBS0, V_OBS_SLOPE = 1.0, 0.05, 0.02
W_PROG, V_SAFE0, V_SAFE_SLOPE = 0.05, 0.2, 0.01
CONTACT_PENALTY, OUT_PENALTY, SUCCESS_BONUS = 50.0, 50.0, 50.0
MAX_DISTANCE = 700.0

# Paper B Table 2 (relative to the berth) and the start clearance
START_HALF_BOX = 400.0
START_PSI, START_U, START_V, START_R = math.pi / 4, 0.5, 0.05, 0.005
START_CLEARANCE = 25.0

_OBS_HIGH = np.array([1000.0, 1000.0, math.pi, 5.0, 5.0, 0.5, 1.0, 2000.0, math.pi], dtype=np.float32)
_OBS_LOW = -_OBS_HIGH.copy()
_OBS_LOW[6] = 0.0
_OBS_LOW[7] = 0.0


class DockingEnv(XaiEnv):
    """Dock a 76.2 m, 6000 t supply vessel at its berth without touching the harbour."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    feature_names = ("x~", "y~", "psi~", "u", "v", "r", "l", "d_obs", "psi~_obs")
    feature_units = ("m", "m", "rad", "m/s", "m/s", "rad/s", "-", "m", "rad")
    action_names = ("f1", "f2", "f3", "a1", "a2")
    action_units = ("kN", "kN", "kN", "deg", "deg")
    action_low = np.array([-70.0, -70.0, -50.0, -90.0, -90.0])
    action_high = np.array([100.0, 100.0, 50.0, 90.0, 90.0])
    control_period_s = 1.0

    def __init__(self, render_mode: str | None = None, max_steps: int = 1000, n_substeps: int = 2,
                 start_distance_max: float = 400.0, harbour: Harbour | None = None) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.render_mode = render_mode
        self.max_steps = int(max_steps)
        self.model = VesselModel(n_substeps=int(n_substeps))
        self.harbour = harbour if harbour is not None else default_harbour()
        self.berth = tuple(float(v) for v in self.harbour.berth)
        self.set_start_distance(start_distance_max)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(_OBS_LOW, _OBS_HIGH, dtype=np.float32)
        # valid state ranges (Table 2 mapped to observations): used by sample_states and as CF bounds
        half_diag = START_HALF_BOX * math.sqrt(2.0)
        self.state_low = np.array([-half_diag, -half_diag, -START_PSI, -START_U, -START_V, -START_R, 0.0, 0.0, -math.pi])
        self.state_high = np.array([half_diag, half_diag, START_PSI, START_U, START_V, START_R, 1.0,
                                    half_diag, math.pi])
        self._lo = self.action_low.tolist()
        self._span = (self.action_high - self.action_low).tolist()
        self._state = (self.berth[0], self.berth[1], self.berth[2], 0.0, 0.0, 0.0)
        self._tau = (0.0, 0.0, 0.0)
        self._last_action = np.zeros(5)
        self._steps = 0
        self._hold = 0
        self._obs_cache: tuple[float, ...] = ()
        self._d = 0.0
        self._contact = False
        self._update_obs()

    # ----------------------------------------------------------------- configuration
    def set_start_distance(self, distance: float) -> None:
        """Limit starts to ``distance`` metres from the berth (curriculum); 400 m is the full task."""
        d = float(distance)
        if not (0.0 < d <= START_HALF_BOX * math.sqrt(2.0)):
            raise ValueError(f"start distance must be in (0, {START_HALF_BOX * math.sqrt(2):.0f}] m, got {distance}")
        self.start_distance_max = d

    # ----------------------------------------------------------------- geometry
    def _observe(self, x: float, y: float, psi: float, u: float, v: float, r: float) -> tuple[float, ...]:
        c, s = math.cos(psi), math.sin(psi)
        dx, dy = self.berth[0] - x, self.berth[1] - y
        d_obs, qx, qy, contact = self.harbour.clearance(x, y, psi)
        ox, oy = qx - x, qy - y
        bearing = math.atan2(-s * ox + c * oy, c * ox + s * oy)
        head = math.remainder(psi - self.berth[2], _TWO_PI)
        return (c * dx + s * dy, -s * dx + c * dy, head, u, v, r, 1.0 if contact else 0.0, d_obs, bearing)

    def _update_obs(self) -> None:
        x, y, p, u, v, r = self._state
        self._obs_cache = self._observe(x, y, p, u, v, r)
        self._d = math.hypot(self.berth[0] - x, self.berth[1] - y)
        self._contact = self._obs_cache[6] > 0.5

    def _obs(self) -> np.ndarray:
        o = np.array(self._obs_cache, dtype=np.float32)
        return np.clip(o, _OBS_LOW, _OBS_HIGH, out=o)

    def current_state(self) -> np.ndarray:
        """The current observation in float64 (unclipped)."""
        return np.array(self._obs_cache, dtype=np.float64)

    @property
    def vessel_state(self) -> np.ndarray:
        """World pose and body velocities ``[x, y, psi, u, v, r]``."""
        return np.array(self._state, dtype=np.float64)

    @property
    def last_action(self) -> np.ndarray:
        """Physical action ``[f1, f2, f3, a1, a2]`` applied in the last step (kN, deg)."""
        return self._last_action.copy()

    def _sample_pose(self, rng: np.random.Generator, max_distance: float, clearance: float) -> tuple[float, ...]:
        bx, by, bp = self.berth
        half = min(START_HALF_BOX, max_distance)
        for _ in range(100_000):
            x = bx + rng.uniform(-half, half)
            y = by + rng.uniform(-half, half)
            if math.hypot(x - bx, y - by) > max_distance:
                continue
            psi = bp + rng.uniform(-START_PSI, START_PSI)
            d_obs, _, _, contact = self.harbour.clearance(x, y, psi)
            if contact or d_obs < clearance:
                continue
            return (x, y, psi, rng.uniform(-START_U, START_U), rng.uniform(-START_V, START_V),
                    rng.uniform(-START_R, START_R))
        raise RuntimeError("no valid start found: the harbour leaves no navigable water in the start box")

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` observations of random contact-free states in the Table 2 ranges (surrogate data)."""
        n = int(n)
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        out = np.empty((n, len(self.feature_names)))
        big = START_HALF_BOX * math.sqrt(2.0)
        for i in range(n):
            out[i] = self._observe(*self._sample_pose(rng, big, 1e-6))
        return out

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start a new episode; ``options={"state": [x, y, psi, u, v, r]}`` places the vessel exactly."""
        super().reset(seed=seed)
        if options and "state" in options:
            st = np.asarray(options["state"], dtype=np.float64)
            if st.shape != (6,) or not np.all(np.isfinite(st)):
                raise ValueError(f"options['state'] must be 6 finite numbers [x, y, psi, u, v, r], got {options['state']!r}")
            self._state = tuple(float(v) for v in st)
        else:
            self._state = self._sample_pose(self.np_random, self.start_distance_max, START_CLEARANCE)
        self._steps = 0
        self._hold = 0
        self._tau = (0.0, 0.0, 0.0)
        self._last_action = np.zeros(5)
        self._update_obs()
        return self._obs(), self._info(False)

    def _info(self, success: bool) -> dict[str, Any]:
        return {"distance": self._d, "heading_error": self._obs_cache[2], "d_obs": self._obs_cache[7],
                "contact": self._contact, "out_of_area": self._d > MAX_DISTANCE, "success": success,
                "is_success": success, "steps": self._steps}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (5,):
            raise ValueError(f"action must have shape (5,) = [f1, f2, f3, a1, a2] in [-1, 1], got shape {a.shape}")
        vals = a.tolist()
        for i, val in enumerate(vals):
            if not math.isfinite(val):
                raise ValueError(f"action {self.action_names[i]} is not finite ({val}); the simulation state is unchanged")
        lo, span = self._lo, self._span
        phys = [lo[i] + ((-1.0 if q < -1.0 else (1.0 if q > 1.0 else q)) + 1.0) * 0.5 * span[i]
                for i, q in enumerate(vals)]
        self._last_action = np.array(phys)
        f1, f2, f3, a1, a2 = phys
        tau = self.model.tau_si(1e3 * f1, 1e3 * f2, 1e3 * f3, math.radians(a1), math.radians(a2))
        self._tau = tau
        d_prev = self._d
        d_obs_prev = self._obs_cache[7]
        x, y, p, u, v, r = self.model.step(self._state, tau, self.control_period_s)
        self._state = (x, y, math.remainder(p, _TWO_PI), u, v, r)
        self._steps += 1
        self._update_obs()
        o = self._obs_cache
        d = self._d

        tol = SUCCESS_TOLERANCES
        inside = (d <= tol["distance_m"] and abs(o[2]) <= tol["heading_rad"]
                  and u * u + v * v <= tol["speed_mps"] ** 2 and abs(r) <= tol["yaw_rate_radps"])
        self._hold = self._hold + 1 if inside else 0
        r_d = (-W_TIME - W_DIST * min(d, D_REF) / D_REF + W_NEAR * math.exp(-d / D_NEAR)
               + (W_IN if inside else 0.0))
        r_psi = -W_HEAD * max(0.0, 1.0 - d / D_HEAD) * min(abs(o[2]) / PSI_REF, 1.0)
        v_obs = (V_OBS0 + V_OBS_SLOPE * o[7]) * self.control_period_s
        r_obs = -W_OBS * math.exp(-o[7] / D_OBS) - W_CLOSE * max(0.0, (d_obs_prev - o[7]) - v_obs)
        gain = d_prev - d
        v_safe = (V_SAFE0 + V_SAFE_SLOPE * d) * self.control_period_s
        r_prog = W_PROG * (min(gain, v_safe) - 2.0 * max(0.0, gain - v_safe))
        reward = r_d + r_psi + r_obs + r_prog

        success = self._hold >= tol["hold_steps"]
        terminated = False
        if self._contact:
            reward -= CONTACT_PENALTY
            terminated = True
        elif d > MAX_DISTANCE:
            reward -= OUT_PENALTY
            terminated = True
        elif success:
            reward += SUCCESS_BONUS
            terminated = True
        truncated = not terminated and self._steps >= self.max_steps
        info = self._info(success and not self._contact)
        info["reward_parts"] = (r_d, r_psi, r_obs, r_prog)
        return self._obs(), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """An RGB top view (vessel, harbour, berth, thruster forces) when ``render_mode='rgb_array'``."""
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from .render import render_top_view  # lazy: PIL loads only to render, not with the environment

        return render_top_view(self.harbour, self.vessel_state, self._last_action)
