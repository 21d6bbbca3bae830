"""3-DOF dynamics of Fossen's supply vessel and its three thrusters.

Model (SPEC §6; Fossen's linear DP supply-vessel model, MSS ``supply.m``)::

    eta_dot = R(psi) nu,          eta = (x north, y east, psi heading, clockwise from north)
    M nu_dot + D nu = tau,        nu = (u surge, v sway, r yaw rate), body frame (x fwd, y starboard)

with ``M = m T Mbis T`` and ``D = m sqrt(g/L) T Dbis T``, ``T = diag(1, 1, L)``.
The linear model has no Coriolis term; it is valid at the low speeds of
docking (< 3 m/s).

Integration: the thrust is held constant over one control period (zero-order
hold) and the 6-state ODE is integrated with ``n_substeps`` classical RK4 steps.
The stiffest mode of the model has a time constant of about 11.6 s (yaw), so
RK4 (stable for ``|lambda h| < 2.78``) is stable for sub-steps up to ~30 s; the
default of two 0.5 s sub-steps per 1 s control period keeps the error of a
full period below 1e-6 m against a 100-sub-step reference (see the tests).

Thrusters (body frame, metres): two aft azimuth thrusters at ``(-35, -5)``
(port, f1/a1) and ``(-35, +5)`` (starboard, f2/a2), angle 0 = thrust forward,
+90 deg = thrust to starboard; a fore tunnel thruster at ``(+30, 0)`` fixed at
+90 deg (positive f3 pushes the bow to starboard). Forces and moment follow
Paper C eq. 13–15: ``Fx = sum f_i cos a_i``, ``Fy = sum f_i sin a_i``,
``T = sum f_i (l_ix sin a_i - l_iy cos a_i)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "VESSEL_LENGTH", "VESSEL_BEAM", "VESSEL_MASS", "MASS_MATRIX", "DAMPING_MATRIX",
    "THRUSTER_POSITIONS", "TUNNEL_ANGLE_DEG", "thrust_to_tau", "VesselModel",
]

#: length between perpendiculars [m], beam [m], mass [kg] (Fossen's supply vessel)
VESSEL_LENGTH = 76.2
VESSEL_BEAM = 18.8
VESSEL_MASS = 6.0e6
GRAVITY = 9.81

_MBIS = np.array([[1.1274, 0.0, 0.0], [0.0, 1.8902, -0.0744], [0.0, -0.0744, 0.1278]])
_DBIS = np.array([[0.0358, 0.0, 0.0], [0.0, 0.1183, -0.0124], [0.0, -0.0041, 0.0308]])
_T = np.diag([1.0, 1.0, VESSEL_LENGTH])
#: rigid-body + added mass [kg, kg m, kg m^2]
MASS_MATRIX = VESSEL_MASS * _T @ _MBIS @ _T
#: linear damping [N s/m, N s, N m s]
DAMPING_MATRIX = VESSEL_MASS * math.sqrt(GRAVITY / VESSEL_LENGTH) * _T @ _DBIS @ _T

#: thruster positions (l_x, l_y) in the body frame [m]: azimuth 1 (port aft), azimuth 2 (starboard aft), tunnel
THRUSTER_POSITIONS = np.array([[-35.0, -5.0], [-35.0, 5.0], [30.0, 0.0]])
TUNNEL_ANGLE_DEG = 90.0


def thrust_to_tau(actions: np.ndarray) -> np.ndarray:
    """Body-frame surge force, sway force and yaw moment from physical actions (Paper C eq. 13–15).

    ``actions`` has shape ``(..., 5)`` in the docking action order
    ``[f1, f2, f3, a1, a2]`` (kN, kN, kN, deg, deg); returns ``(..., 3)`` =
    ``[Fx kN, Fy kN, T kN m]``. The tunnel thruster's angle is fixed at 90 deg.
    Used by the simulator (times 1000 for SI) and as a surrogate-fidelity metric.
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.shape[-1:] != (5,):
        raise ValueError(f"actions must have shape (..., 5) = [f1, f2, f3, a1, a2], got {a.shape}")
    f = a[..., :3]
    ang = np.deg2rad(np.stack([a[..., 3], a[..., 4], np.full(a.shape[:-1], TUNNEL_ANGLE_DEG)], axis=-1))
    s, c = np.sin(ang), np.cos(ang)
    lx, ly = THRUSTER_POSITIONS[:, 0], THRUSTER_POSITIONS[:, 1]
    fx = (f * c).sum(-1)
    fy = (f * s).sum(-1)
    t = (f * (lx * s - ly * c)).sum(-1)
    return np.stack([fx, fy, t], axis=-1)


@dataclass(frozen=True)
class VesselModel:
    """The vessel's ODE with its matrices unrolled into floats (the simulator's hot path is scalar)."""

    n_substeps: int = 2

    def __post_init__(self) -> None:
        if int(self.n_substeps) < 1:
            raise ValueError(f"n_substeps must be >= 1, got {self.n_substeps}")
        mi = np.linalg.inv(MASS_MATRIX)
        object.__setattr__(self, "_minv", tuple(float(v) for v in mi.ravel()))
        object.__setattr__(self, "_d", tuple(float(v) for v in DAMPING_MATRIX.ravel()))
        (tx1, ty1), (tx2, ty2), (tx3, ty3) = THRUSTER_POSITIONS.tolist()
        object.__setattr__(self, "_arms", (tx1, ty1, tx2, ty2, tx3, ty3))

    def tau_si(self, f1: float, f2: float, f3: float, a1_rad: float, a2_rad: float) -> tuple[float, float, float]:
        """Scalar eq. 13–15 in SI units (forces in N given in N, angles in rad)."""
        tx1, ty1, tx2, ty2, tx3, _ = self._arms
        c1, s1, c2, s2 = math.cos(a1_rad), math.sin(a1_rad), math.cos(a2_rad), math.sin(a2_rad)
        fx = f1 * c1 + f2 * c2
        fy = f1 * s1 + f2 * s2 + f3
        t = f1 * (tx1 * s1 - ty1 * c1) + f2 * (tx2 * s2 - ty2 * c2) + f3 * tx3
        return fx, fy, t

    def derivatives(self, psi: float, u: float, v: float, r: float,
                    fx: float, fy: float, t: float) -> tuple[float, ...]:
        """``(x_dot, y_dot, psi_dot, u_dot, v_dot, r_dot)`` for body velocities and SI thrust."""
        m = self._minv
        d = self._d
        c, s = math.cos(psi), math.sin(psi)
        g0 = fx - (d[0] * u + d[1] * v + d[2] * r)
        g1 = fy - (d[3] * u + d[4] * v + d[5] * r)
        g2 = t - (d[6] * u + d[7] * v + d[8] * r)
        return (c * u - s * v, s * u + c * v, r,
                m[0] * g0 + m[1] * g1 + m[2] * g2,
                m[3] * g0 + m[4] * g1 + m[5] * g2,
                m[6] * g0 + m[7] * g1 + m[8] * g2)

    def step(self, state: tuple[float, float, float, float, float, float], tau: tuple[float, float, float],
             dt: float) -> tuple[float, float, float, float, float, float]:
        """Advance ``(x, y, psi, u, v, r)`` by ``dt`` seconds under constant SI thrust ``tau`` (RK4)."""
        x, y, p, u, v, r = state
        fx, fy, t = tau
        h = dt / self.n_substeps
        f = self.derivatives
        for _ in range(self.n_substeps):
            k1 = f(p, u, v, r, fx, fy, t)
            h2 = 0.5 * h
            k2 = f(p + h2 * k1[2], u + h2 * k1[3], v + h2 * k1[4], r + h2 * k1[5], fx, fy, t)
            k3 = f(p + h2 * k2[2], u + h2 * k2[3], v + h2 * k2[4], r + h2 * k2[5], fx, fy, t)
            k4 = f(p + h * k3[2], u + h * k3[3], v + h * k3[4], r + h * k3[5], fx, fy, t)
            h6 = h / 6.0
            x += h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
            y += h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
            p += h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
            u += h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
            v += h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
            r += h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
        return x, y, p, u, v, r

    def steady_velocity(self, tau_si: np.ndarray) -> np.ndarray:
        """Body velocity the model settles at under constant thrust: ``D nu = tau``."""
        return np.linalg.solve(DAMPING_MATRIX, np.asarray(tau_si, dtype=np.float64))
