"""Discrete LQR (the paper's equations 6-8) and a gain schedule over the pose.

The linearised WIP depends on the pose only through the equivalent pendulum's ``l_p`` and ``I_p``
(``m_p``, the wheel mass, spin inertia and radius are the same in every pose of a rigid robot), and
the yaw subsystem through one number, ``b = d / (2 R J)``. So the forward gain is tabulated over an
``(l_p, I_p)`` grid that covers every reachable pose and interpolated bilinearly, and the yaw gain
over a ``b`` grid. A lookup is a few floating-point operations; the Riccati equations are solved
once, when the schedule is built, never inside the 1 ms tick. :meth:`GainSchedule.max_error`
measures the schedule against exact solves.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from whleaper.control import wip
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.model.robot import RobotModel


@dataclass(frozen=True)
class LqrWeights:
    """LQR weights. Forward state ``[x, ẋ, θ, θ̇]`` [m, m/s, rad, rad/s], input total torque [N m];
    yaw state ``[ψ, ψ̇]`` [rad, rad/s], input torque difference ``M_right − M_left`` [N m]."""

    q_forward: tuple[float, float, float, float] = (100.0, 10.0, 100.0, 1.0)
    r_forward: float = 1.0
    q_yaw: tuple[float, float] = (10.0, 1.0)
    r_yaw: float = 1.0


def dlqr(ad: np.ndarray, bd: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Gain ``K`` of ``u = −K x`` minimising ``Σ xᵀQx + uᵀRu`` (discrete algebraic Riccati)."""
    p = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    return np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)


def forward_gain(params: wip.WipParameters, weights: LqrWeights, dt: float, slope_rad: float = 0.0) -> np.ndarray:
    """Exact forward gain ``K`` (4,) at the (slope) equilibrium, ZOH-discretised at ``dt``."""
    ad, bd = wip.discretize(*wip.linearize(params, slope_rad), dt)
    return dlqr(ad, bd, np.diag(weights.q_forward), np.array([[weights.r_forward]])).ravel()


def yaw_gain(b: float, weights: LqrWeights, dt: float) -> np.ndarray:
    """Exact yaw gain (2,) for ``ψ̈ = b u``."""
    a, bm = wip.symbolic().yaw_jacobians(np.zeros(2), 0.0, b)
    ad, bd = wip.discretize(np.array(a), np.array(bm), dt)
    return dlqr(ad, bd, np.diag(weights.q_yaw), np.array([[weights.r_yaw]])).ravel()


@dataclass(slots=True)
class ScheduledGain:
    k_forward: np.ndarray  # (4,) for [x, ẋ, θ, θ̇]
    k_yaw: np.ndarray  # (2,) for [ψ, ψ̇]
    theta_eq_rad: float  # equilibrium tilt (non-zero on a slope)
    torque_eq_nm: float  # equilibrium total wheel torque (non-zero on a slope)
    in_range: bool  # False if the pose was outside the tabulated range (gain clamped to the edge)


class GainSchedule:
    """Forward gains tabulated over ``(l_p, I_p)``, yaw gains over ``b``; bilinear lookup."""

    def __init__(self, base: wip.WipParameters, l_range: tuple[float, float], i_range: tuple[float, float],
                 b_range: tuple[float, float], weights: LqrWeights = LqrWeights(), dt: float = 1e-3,
                 slope_rad: float = 0.0, n_l: int = 24, n_i: int = 12, n_b: int = 24):
        self.base, self.weights, self.dt, self.slope_rad = base, weights, dt, slope_rad
        self.l_grid = np.linspace(*l_range, n_l)
        self.i_grid = np.linspace(*i_range, n_i)
        self.b_grid = np.linspace(*b_range, n_b)
        # Per grid point: K (4 entries), θ_eq, M_eq, so one product interpolates all six.
        self._table = np.zeros((n_l, n_i, 6))
        for a, l_p in enumerate(self.l_grid):
            for c, i_p in enumerate(self.i_grid):
                p = replace(base, l_p=float(l_p), I_p=float(i_p))
                x_eq, u_eq = wip.equilibrium(p, slope_rad)
                self._table[a, c, :4] = forward_gain(p, weights, dt, slope_rad)
                self._table[a, c, 4:] = x_eq[2], u_eq
        self.k_forward = self._table[..., :4]  # (n_l, n_i, 4) view of the tabulated gains
        self.k_yaw = np.array([yaw_gain(float(b), weights, dt) for b in self.b_grid])
        self._l0, self._dl, self._nl = float(self.l_grid[0]), float(self.l_grid[1] - self.l_grid[0]), n_l
        self._i0, self._di, self._ni = float(self.i_grid[0]), float(self.i_grid[1] - self.i_grid[0]), n_i
        self._b0, self._db, self._nb = float(self.b_grid[0]), float(self.b_grid[1] - self.b_grid[0]), n_b
        self.lookups_out_of_range = 0

    @classmethod
    def for_robot(cls, robot: RobotModel, weights: LqrWeights = LqrWeights(), dt: float = 1e-3,
                  slope_rad: float = 0.0, samples: int = 3000, margin: float = 0.05, seed: int = 0,
                  **grid) -> GainSchedule:
        """A schedule covering the robot's whole joint range (sampled, plus a margin)."""
        rng = np.random.default_rng(seed)
        values = []
        for k in range(samples):
            qj = robot.random_positions(rng)
            if k < 2:  # the range corners that set the extreme lengths
                qj = np.where(np.isfinite(robot.lower_rad), robot.lower_rad if k == 0 else robot.upper_rad, 0.0)
            values.append(wip.WipParameters.from_pendulum(equivalent_pendulum(robot, qj, checked=True)))
        l = np.array([v.l_p for v in values])
        i = np.array([v.I_p for v in values])
        b = np.array([v.yaw_input_gain for v in values])

        def widen(x: np.ndarray) -> tuple[float, float]:
            span = float(x.max() - x.min()) or abs(float(x.max())) or 1.0
            return float(x.min()) - margin * span, float(x.max()) + margin * span

        return cls(values[0], widen(l), widen(i), widen(b), weights, dt, slope_rad, **grid)

    @staticmethod
    def _cell(x: float, x0: float, dx: float, n: int) -> tuple[int, float, bool]:
        s = (x - x0) / dx
        inside = -1e-9 <= s <= n - 1 + 1e-9
        s = min(max(s, 0.0), n - 1.0)
        k = min(int(s), n - 2)
        return k, s - k, inside

    def lookup(self, l_p: float, I_p: float, yaw_input_gain: float) -> ScheduledGain:
        """Interpolated gains for a pendulum; costs microseconds (no Riccati solve)."""
        a, fa, ok_l = self._cell(l_p, self._l0, self._dl, self._nl)
        c, fc, ok_i = self._cell(I_p, self._i0, self._di, self._ni)
        e, fe, ok_b = self._cell(yaw_input_gain, self._b0, self._db, self._nb)
        # Bilinear weights of the cell's four corners; one product interpolates K, θ_eq and M_eq.
        weights = np.array(((1 - fa) * (1 - fc), (1 - fa) * fc, fa * (1 - fc), fa * fc))
        row = weights @ self._table[a:a + 2, c:c + 2].reshape(4, 6)
        k_yaw = np.array((1 - fe, fe)) @ self.k_yaw[e:e + 2]
        inside = ok_l and ok_i and ok_b
        if not inside:
            self.lookups_out_of_range += 1
        return ScheduledGain(row[:4], k_yaw, float(row[4]), float(row[5]), inside)

    def exact(self, params: wip.WipParameters) -> tuple[np.ndarray, np.ndarray]:
        """Exact forward and yaw gains for ``params`` (a Riccati solve each: not for the tick)."""
        return (forward_gain(params, self.weights, self.dt, self.slope_rad),
                yaw_gain(params.yaw_input_gain, self.weights, self.dt))

    @property
    def table(self) -> np.ndarray:
        """The tabulated ``[k_forward (4), θ_eq, τ_eq]`` over the ``(l_p, I_p)`` grid, (n_l, n_i, 6)
        (read-only: the compiled tick interpolates the same table)."""
        view = self._table.view()
        view.flags.writeable = False
        return view

    def relative_error(self, params: wip.WipParameters) -> float:
        """Largest element-wise relative error of the scheduled gains against exact solves."""
        g = self.lookup(params.l_p, params.I_p, params.yaw_input_gain)
        kf, ky = self.exact(params)
        return float(max(np.max(np.abs(g.k_forward - kf) / np.abs(kf)), np.max(np.abs(g.k_yaw - ky) / np.abs(ky))))


__all__ = ["LqrWeights", "dlqr", "forward_gain", "yaw_gain", "GainSchedule", "ScheduledGain"]
