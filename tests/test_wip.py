"""The symbolic wheeled inverted pendulum: equations 4-5, exact Jacobians, slope equilibrium, ZOH."""

import math

import numpy as np
import pytest
import scipy.signal
from conftest import leg_pose

from whleaper.control import wip
from whleaper.control.pendulum import equivalent_pendulum


@pytest.fixture(scope="module")
def params(robot):
    return wip.WipParameters.from_pendulum(equivalent_pendulum(robot, leg_pose(robot, -30, 60)))


def test_lagrangian_gives_exactly_the_papers_equations_4_and_5(params, rng):
    sym = wip.symbolic()
    p = params
    for _ in range(20):
        x, th, xd, thd = rng.uniform(-1, 1, 4)
        mass = np.array(sym.mass_matrix([x, th], p.vector(), 0.0))
        bias = np.array(sym.bias([x, th], [xd, thd], p.vector(), 0.0)).ravel()
        expected_mass = [[p.m_w + p.m_p + p.I_w / p.R**2, p.m_p * p.l_p * math.cos(th)],
                         [p.m_p * p.l_p * math.cos(th), p.m_p * p.l_p**2 + p.I_p]]
        expected_bias = [-p.m_p * p.l_p * math.sin(th) * thd**2, -p.m_p * p.g * p.l_p * math.sin(th)]
        np.testing.assert_allclose(mass, expected_mass, rtol=1e-12)
        np.testing.assert_allclose(bias, expected_bias, rtol=1e-12, atol=1e-12)


def test_jacobians_match_finite_differences_of_the_nonlinear_dynamics(params):
    for slope in (0.0, math.radians(15)):
        x_eq, u_eq = wip.equilibrium(params, slope)
        a, b = wip.linearize(params, slope)
        h = 1e-6
        for k in range(4):
            dx = np.zeros(4)
            dx[k] = h
            fd = (wip.dynamics(params, x_eq + dx, u_eq, slope) - wip.dynamics(params, x_eq - dx, u_eq, slope)) / (2 * h)
            np.testing.assert_allclose(a[:, k], fd, rtol=1e-6, atol=1e-7)
        fd_u = (wip.dynamics(params, x_eq, u_eq + h, slope) - wip.dynamics(params, x_eq, u_eq - h, slope)) / (2 * h)
        np.testing.assert_allclose(b[:, 0], fd_u, rtol=1e-6, atol=1e-7)


def test_upright_is_unstable_at_the_free_wheel_falling_rate(params):
    a, _ = wip.linearize(params)
    rate = max(np.linalg.eigvals(a).real)
    # With no torque the wheels roll back as the body falls: a ẍ + b θ̈ = 0, b ẍ + c θ̈ = m g l θ
    # gives θ̈ = m g l / (c − b²/a) θ.
    p = params
    a_x, b, c = p.m_w + p.m_p + p.I_w / p.R**2, p.m_p * p.l_p, p.m_p * p.l_p**2 + p.I_p
    assert rate == pytest.approx(math.sqrt(p.m_p * p.g * p.l_p / (c - b * b / a_x)), rel=1e-9)


def test_slope_equilibrium_leans_uphill_and_is_at_rest(params):
    slope = math.radians(15)
    x_eq, u_eq = wip.equilibrium(params, slope)
    assert x_eq[2] > 0.0  # CoM ahead of (uphill of) the axle
    assert u_eq == pytest.approx((params.m_w + params.m_p) * 9.81 * math.sin(slope) * params.R)
    np.testing.assert_allclose(wip.dynamics(params, x_eq, u_eq, slope), 0.0, atol=1e-12)


def test_zero_order_hold_matches_scipy_cont2discrete(params):
    a, b = wip.linearize(params)
    ad, bd = wip.discretize(a, b, 1e-3)
    ad_ref, bd_ref, *_ = scipy.signal.cont2discrete((a, b, np.eye(4), np.zeros((4, 1))), 1e-3, method="zoh")
    np.testing.assert_allclose(ad, ad_ref, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(bd, bd_ref, rtol=1e-10, atol=1e-14)


def test_nonlinear_simulation_conserves_energy_without_torque(params):
    p = params

    def energy(s):
        x, xd, th, thd = s
        kinetic = (0.5 * (p.m_w + p.I_w / p.R**2) * xd**2
                   + 0.5 * p.m_p * (xd**2 + p.l_p**2 * thd**2 + 2 * p.l_p * xd * thd * math.cos(th))
                   + 0.5 * p.I_p * thd**2)
        return kinetic + p.m_p * p.g * p.l_p * math.cos(th)

    traj = wip.simulate(p, [0.0, 0.0, 0.05, 0.0], lambda t, s: 0.0, 0.6)
    assert abs(traj.state[-1, 2]) > 0.5  # it fell over, a real fall
    e = np.array([energy(s) for s in traj.state])
    assert np.max(np.abs(e - e[0])) < 1e-6 * abs(e[0])
