"""Wheeled inverted pendulum (Kim et al.; the paper's equations 2-5), written once with CasADi.

Forward subsystem, generalised coordinates ``q = [x, θ]``: ``x`` the distance the axle travelled
along the ground [m], ``θ`` the pendulum's tilt from the vertical [rad], positive forward. Input
``M``: the total wheel torque of both wheels [N m], positive forward; the pendulum feels ``−M``.
On a slope of angle ``α`` (rising along +x) the Lagrangian is

    T = ½ (m_w + I_w/R²) ẋ² + ½ m_p (ẋ² + l² θ̇² + 2 l ẋ θ̇ cos(θ+α)) + ½ I_p θ̇²
    V = (m_w + m_p) g x sin α + m_p g l cos θ

with generalised forces ``Q = [M/R, −M]``. The mass matrix and bias are obtained symbolically from
``T`` and ``V`` (equation 3); for ``α = 0`` they are exactly equations 4 and 5. ``m_w`` and ``I_w``
are the totals of both wheels.

Yaw subsystem ``[ψ, ψ̇]``: ``J ψ̈ = d/(2R) (M_right − M_left)``, with ``J`` the robot's inertia
about the ground normal through the axle midpoint plus the wheels' spin inertia reflected through
rolling, ``I_w (d/2R)²``, and ``d`` the wheel track.

All functions work on numpy arrays; CasADi builds the expressions and their exact Jacobians once.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from whleaper.control.pendulum import EquivalentPendulum

GRAVITY = 9.81  # [m/s^2]
SUBSTEPS = 4  # RK4 steps per control period in the simulation


@dataclass(frozen=True)
class WipParameters:
    """Physical parameters of the wheeled inverted pendulum."""

    m_w: float  # [kg] both wheels
    I_w: float  # [kg m^2] both wheels, about their axles
    R: float  # [m] wheel radius
    m_p: float  # [kg] pendulum mass
    I_p: float  # [kg m^2] pendulum pitch inertia about its CoM
    l_p: float  # [m] axle to pendulum CoM
    yaw_inertia: float = 0.0  # [kg m^2] whole robot about the normal through the axle midpoint
    track: float = 0.0  # [m] distance between the wheel contact points
    g: float = GRAVITY

    @classmethod
    def from_pendulum(cls, ep: EquivalentPendulum) -> WipParameters:
        return cls(ep.wheel_mass, ep.wheel_spin_inertia, ep.wheel_radius, ep.m_p, ep.I_p, ep.l_p,
                   ep.yaw_inertia, ep.wheel_track)

    def vector(self) -> np.ndarray:
        return np.array([self.m_w, self.I_w, self.R, self.m_p, self.I_p, self.l_p, self.g])

    @property
    def yaw_input_gain(self) -> float:
        """``b`` in ``ψ̈ = b (M_right − M_left)`` [1/(kg m^2)]."""
        return _yaw_input_gain(self.R, self.track, self.yaw_inertia, self.I_w)


def _yaw_input_gain(radius: float, track: float, yaw_inertia: float, spin_inertia: float) -> float:
    j = yaw_inertia + spin_inertia * (track / (2.0 * radius)) ** 2
    return track / (2.0 * radius * j)


def yaw_input_gain(ep: EquivalentPendulum) -> float:
    """``b = d / (2 R J)`` of the yaw subsystem for a pendulum (``J`` includes the wheels' spin
    inertia reflected through rolling)."""
    return _yaw_input_gain(ep.wheel_radius, ep.wheel_track, ep.yaw_inertia, ep.wheel_spin_inertia)


class _Symbolic:
    """The CasADi expressions and functions, built once per process."""

    def __init__(self) -> None:
        x, th, xd, thd = (ca.SX.sym(n) for n in ("x", "theta", "x_dot", "theta_dot"))
        u = ca.SX.sym("M")
        m_w, i_w, r, m_p, i_p, l_p, g = (ca.SX.sym(n) for n in ("m_w", "I_w", "R", "m_p", "I_p", "l_p", "g"))
        alpha = ca.SX.sym("alpha")
        q, qd = ca.vertcat(x, th), ca.vertcat(xd, thd)
        p = ca.vertcat(m_w, i_w, r, m_p, i_p, l_p, g)
        kinetic = (0.5 * (m_w + i_w / r**2) * xd**2
                   + 0.5 * m_p * (xd**2 + l_p**2 * thd**2 + 2 * l_p * xd * thd * ca.cos(th + alpha))
                   + 0.5 * i_p * thd**2)
        potential = (m_w + m_p) * g * x * ca.sin(alpha) + m_p * g * l_p * ca.cos(th)
        lagrangian = kinetic - potential
        # Euler-Lagrange (eq. 3): M(q) q̈ + (∂²L/∂q̇∂q) q̇ − ∂L/∂q = Q
        dl_dqd = ca.gradient(lagrangian, qd)
        mass = ca.jacobian(dl_dqd, qd)
        bias = ca.jacobian(dl_dqd, q) @ qd - ca.gradient(lagrangian, q)
        forces = ca.vertcat(u / r, -u)
        qdd = ca.solve(mass, forces - bias)
        state = ca.vertcat(x, xd, th, thd)
        rhs = ca.vertcat(xd, qdd[0], thd, qdd[1])
        self.mass_matrix = ca.Function("mass_matrix", [q, p, alpha], [mass])
        self.bias = ca.Function("bias", [q, qd, p, alpha], [bias])
        self.dynamics = ca.Function("wip_dynamics", [state, u, p, alpha], [rhs])
        # One control period, RK4 in SUBSTEPS steps, as a single function (one call per period).
        dt = ca.SX.sym("dt")
        h = dt / SUBSTEPS
        xk = state
        for _ in range(SUBSTEPS):
            k1 = self.dynamics(xk, u, p, alpha)
            k2 = self.dynamics(xk + 0.5 * h * k1, u, p, alpha)
            k3 = self.dynamics(xk + 0.5 * h * k2, u, p, alpha)
            k4 = self.dynamics(xk + h * k3, u, p, alpha)
            xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        self.rk4_period = ca.Function("wip_rk4_period", [state, u, p, alpha, dt], [xk])
        self.jacobians = ca.Function("wip_jacobians", [state, u, p, alpha],
                                     [ca.jacobian(rhs, state), ca.jacobian(rhs, u)])
        # Yaw: J ψ̈ = b u_yaw, written the same way so its Jacobians are exact too.
        psi, psid, u_yaw, b = ca.SX.sym("psi"), ca.SX.sym("psi_dot"), ca.SX.sym("u_yaw"), ca.SX.sym("b")
        yaw_state = ca.vertcat(psi, psid)
        yaw_rhs = ca.vertcat(psid, b * u_yaw)
        self.yaw_jacobians = ca.Function("yaw_jacobians", [yaw_state, u_yaw, b],
                                         [ca.jacobian(yaw_rhs, yaw_state), ca.jacobian(yaw_rhs, u_yaw)])


@functools.cache
def symbolic() -> _Symbolic:
    return _Symbolic()


def equilibrium(params: WipParameters, slope_rad: float = 0.0) -> tuple[np.ndarray, float]:
    """Equilibrium state ``[0, 0, θ_eq, 0]`` and torque ``M_eq`` standing still on a slope.

    From ``q̈ = 0``: ``M/R = (m_w + m_p) g sin α`` and ``M = m_p g l sin θ``, so the pendulum
    leans uphill by ``θ_eq = asin((m_w + m_p) R sin α / (m_p l))``.
    """
    torque = (params.m_w + params.m_p) * params.g * math.sin(slope_rad) * params.R
    s = torque / (params.m_p * params.g * params.l_p)
    if abs(s) >= 1.0:
        raise ValueError(f"no equilibrium on a {math.degrees(slope_rad):.1f} deg slope for this pendulum")
    return np.array([0.0, 0.0, math.asin(s), 0.0]), torque


def linearize(params: WipParameters, slope_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``A (4x4), B (4x1)`` at the (slope) equilibrium: exact CasADi Jacobians."""
    x_eq, u_eq = equilibrium(params, slope_rad)
    a, b = symbolic().jacobians(x_eq, u_eq, params.vector(), slope_rad)
    return np.array(a), np.array(b)


def linearize_yaw(params: WipParameters) -> tuple[np.ndarray, np.ndarray]:
    a, b = symbolic().yaw_jacobians(np.zeros(2), 0.0, params.yaw_input_gain)
    return np.array(a), np.array(b)


def discretize(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation: ``expm([[A, B], [0, 0]] dt)``."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    e = scipy.linalg.expm(block * dt)
    return e[:n, :n], e[:n, n:]


def dynamics(params: WipParameters, state: np.ndarray, torque: float, slope_rad: float = 0.0) -> np.ndarray:
    """Nonlinear state derivative ``[ẋ, ẍ, θ̇, θ̈]``."""
    return np.array(symbolic().dynamics(state, torque, params.vector(), slope_rad)).ravel()


@dataclass
class Trajectory:
    t: np.ndarray  # [s] (N,)
    state: np.ndarray  # (N, 4) [x, ẋ, θ, θ̇]
    torque: np.ndarray  # [N m] (N,) commanded total wheel torque, before saturation
    applied: np.ndarray  # [N m] (N,) after saturation


def simulate(params: WipParameters, x0, controller, duration_s: float, dt: float = 1e-3,
             slope_rad: float = 0.0, torque_limit: float = math.inf) -> Trajectory:
    """Integrate the nonlinear WIP (RK4) under ``controller(t, state) -> torque``, held over ``dt``."""
    step = symbolic().rk4_period
    p = params.vector()
    n = int(round(duration_s / dt))
    xs = np.zeros((n + 1, 4))
    us = np.zeros(n + 1)
    ua = np.zeros(n + 1)
    xs[0] = np.asarray(x0, float)
    for k in range(n + 1):
        u = float(controller(k * dt, xs[k]))
        us[k], ua[k] = u, float(np.clip(u, -torque_limit, torque_limit))
        if k == n:
            break
        xs[k + 1] = np.array(step(xs[k], ua[k], p, slope_rad, dt)).ravel()
    return Trajectory(np.arange(n + 1) * dt, xs, us, ua)
