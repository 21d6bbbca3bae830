"""Vessel dynamics and thrust allocation of the docking environment (issue 5)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from xaiframe_envs.docking.dynamics import (DAMPING_MATRIX, MASS_MATRIX, THRUSTER_POSITIONS, VESSEL_LENGTH,
                                            VESSEL_MASS, VesselModel, thrust_to_tau)


def test_matrices_follow_the_supply_vessel_data():
    L, m = VESSEL_LENGTH, VESSEL_MASS
    assert MASS_MATRIX[0, 0] == pytest.approx(1.1274 * m)
    assert MASS_MATRIX[1, 2] == pytest.approx(-0.0744 * m * L)
    assert MASS_MATRIX[2, 2] == pytest.approx(0.1278 * m * L * L)
    s = m * math.sqrt(9.81 / L)
    assert DAMPING_MATRIX[0, 0] == pytest.approx(0.0358 * s)
    assert DAMPING_MATRIX[2, 1] == pytest.approx(-0.0041 * s * L)
    assert DAMPING_MATRIX[2, 2] == pytest.approx(0.0308 * s * L * L)


def test_zero_thrust_at_rest_stays_at_rest():
    model = VesselModel()
    state = (12.0, -3.0, 0.4, 0.0, 0.0, 0.0)
    for _ in range(500):
        state = model.step(state, (0.0, 0.0, 0.0), 1.0)
    assert state == (12.0, -3.0, 0.4, 0.0, 0.0, 0.0)


def test_constant_surge_thrust_converges_to_the_damping_speed():
    model = VesselModel()
    fx = 150e3
    state = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(1500):  # ~17 surge time constants (M11/D11 ~ 88 s)
        state = model.step(state, (fx, 0.0, 0.0), 1.0)
    assert state[3] == pytest.approx(fx / DAMPING_MATRIX[0, 0], rel=1e-6)
    assert abs(state[4]) < 1e-9 and abs(state[5]) < 1e-12
    # heading 0 = north: the vessel moved along +x only
    assert state[0] > 1000.0 and abs(state[1]) < 1e-6
    # and the speed rose monotonically towards that value (first-order response, no overshoot)
    s, speeds = (0.0,) * 6, []
    for _ in range(300):
        s = model.step(s, (fx, 0.0, 0.0), 1.0)
        speeds.append(s[3])
    assert np.all(np.diff(speeds) > 0)


def test_pure_tunnel_thrust_turns_the_bow_to_starboard():
    model = VesselModel()
    # the tunnel thruster sits forward (l_x = +30 m): positive force to starboard gives a positive moment
    tau = model.tau_si(0.0, 0.0, 50e3, 0.0, 0.0)
    assert tau == pytest.approx((0.0, 50e3, 50e3 * THRUSTER_POSITIONS[2, 0]))
    state = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(10):
        state = model.step(state, tau, 1.0)
    assert state[5] > 0.0 and state[2] > 0.0  # yaw rate and heading: clockwise seen from above (NED)
    neg = model.step((0.0,) * 6, model.tau_si(0.0, 0.0, -50e3, 0.0, 0.0), 1.0)
    assert neg[5] < 0.0


def test_rk4_substeps_match_a_fine_reference():
    tau = VesselModel().tau_si(80e3, 40e3, -20e3, math.radians(30), math.radians(-60))
    start = (5.0, 5.0, 0.3, 1.0, 0.1, 0.01)
    coarse, fine = VesselModel(n_substeps=2), VesselModel(n_substeps=100)
    a, b = start, start
    for _ in range(100):
        a = coarse.step(a, tau, 1.0)
        b = fine.step(b, tau, 1.0)
    assert np.allclose(a, b, atol=1e-5)


def test_tau_matches_eq_13_to_15_by_hand():
    # f1 = 100 kN at 0 deg, f2 = -70 kN at 90 deg, f3 = 50 kN (tunnel, fixed at 90 deg)
    tau = thrust_to_tau(np.array([100.0, -70.0, 50.0, 0.0, 90.0]))
    (l1x, l1y), (l2x, l2y), (l3x, l3y) = THRUSTER_POSITIONS
    fx = 100.0 * 1 + (-70.0) * 0 + 50.0 * 0
    fy = 100.0 * 0 + (-70.0) * 1 + 50.0 * 1
    t = 100.0 * (l1x * 0 - l1y * 1) + (-70.0) * (l2x * 1 - l2y * 0) + 50.0 * (l3x * 1 - l3y * 0)
    assert tau == pytest.approx([fx, fy, t], abs=1e-9)
    assert t == pytest.approx(100 * 5 + 70 * 35 + 50 * 30)
    # 45 deg on both azimuths, no tunnel: symmetric thrusters give no moment from lateral arms
    tau = thrust_to_tau(np.array([[10.0, 10.0, 0.0, 45.0, 45.0]]))
    h = 10.0 * math.sqrt(0.5)
    assert tau[0] == pytest.approx([2 * h, 2 * h, 2 * 10.0 * (-35.0) * math.sqrt(0.5)])


def test_tau_agrees_with_the_simulator_and_checks_its_input():
    rng = np.random.default_rng(0)
    model = VesselModel()
    acts = np.column_stack([rng.uniform(-70, 100, 20), rng.uniform(-70, 100, 20), rng.uniform(-50, 50, 20),
                            rng.uniform(-90, 90, 20), rng.uniform(-90, 90, 20)])
    got = thrust_to_tau(acts)
    for a, g in zip(acts, got):
        ref = model.tau_si(1e3 * a[0], 1e3 * a[1], 1e3 * a[2], math.radians(a[3]), math.radians(a[4]))
        assert np.allclose(np.array(ref) / 1e3, g)
    with pytest.raises(ValueError, match="shape"):
        thrust_to_tau(np.zeros(4))
    with pytest.raises(ValueError, match="n_substeps"):
        VesselModel(n_substeps=0)
