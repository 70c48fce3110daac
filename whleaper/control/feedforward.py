"""Gravity-compensation feed-forward for the position-controlled leg joints.

With both wheels on the ground and the robot still, the joint torques ``τ``, the ground's contact
forces ``f`` (one 3-vector per wheel, at the contact point, acting on the robot) and gravity balance:

    g(q) = Sᵀ τ + J_cᵀ f

``g(q)`` is Pinocchio's generalised gravity, ``J_c`` the stacked linear Jacobians of the wheels'
material points at the contacts. The base rows (6, unactuated) and the wheel rows (τ_wheel = 0:
the wheels are torque-controlled by the LQR, which carries no static load on flat ground) fix ``f``
(least squares; the minimum-norm solution adds no internal squeeze between the wheels); the leg
rows then give ``τ = g_leg − J_c,legᵀ f``. The attitude used is the balanced one: the axle level and
the pendulum upright above it, which is where the LQR holds the robot. A yawed and cambered wheel
touches the ground up to a millimetre off the point below its centre, so in such poses a small
pitch moment remains for the wheels (the LQR) to carry; the leg torques are unaffected by it.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from whleaper.control.pendulum import EquivalentPendulum, _contact, _dot, equivalent_pendulum
from whleaper.model.robot import RobotModel

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def balanced_attitude(ep: EquivalentPendulum) -> np.ndarray:
    """world_R_base that levels the axle frame of ``ep`` and sets the pendulum upright (for an
    ``ep`` evaluated with any ground normal: its axle frame and tilt are relative to that normal)."""
    x, y, z = ep.forward_axis.tolist(), ep.axle_axis.tolist(), ep.normal_axis.tolist()
    c, s = math.cos(ep.tilt_offset_rad), math.sin(ep.tilt_offset_rad)
    # Ry(−tilt) · [x; y; z] (rows): the axle frame onto the world axes, then the pendulum upright.
    return np.array((
        (c * x[0] - s * z[0], c * x[1] - s * z[1], c * x[2] - s * z[2]),
        y,
        (s * x[0] + c * z[0], s * x[1] + c * z[1], s * x[2] + c * z[2]),
    ))


class GravityFeedforward:
    """Computes the leg joints' gravity feed-forward torques for a pose (wheels on the ground).

    Works in the base frame: the base stays at the origin and gravity is rotated into the base
    frame instead (joint torques do not depend on where the world's axes are), so the pendulum's
    points and axes are used as they are. The model is copied so its gravity can be set per call.
    """

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.model = pin.Model(robot.model)
        self.data = self.model.createData()
        self._leg_v = np.concatenate([leg.pose_idx_v for leg in robot.legs.values()])
        self._leg_idx = np.concatenate([leg.pose_idx for leg in robot.legs.values()])
        self._contact_wrench = pin.Force.Zero()
        self._fext = pin.StdVec_Force()
        for _ in range(self.model.njoints):
            self._fext.append(pin.Force.Zero())
        self.gravity_m_s2 = float(np.linalg.norm(robot.model.gravity.linear))
        self.weight_n = robot.total_mass_kg * self.gravity_m_s2
        self._wheels = (robot.legs["left"].wheel_joint_id, robot.legs["right"].wheel_joint_id)

    def torques(self, joint_positions, pendulum: EquivalentPendulum | None = None, *,
                checked: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Joint torques [N m] (all joints, wheels 0) and the contact forces on the robot [N]
        (2x3 in the base frame; rows left, right).

        In the balanced attitude on flat ground the contact forces are along the ground normal
        (the wheel rows forbid a tangential force, the minimum-norm solution has no lateral
        squeeze) and their split follows from the roll-moment balance about the whole robot's CoM,
        ``f_left = m g (y_com − y_right) / (y_left − y_right)`` along the axle; the torques then come
        from one static inverse-dynamics pass with the contact forces as external forces.
        ``pendulum`` may be evaluated with any ground normal (the estimator's measured one).
        """
        robot, model, data = self.robot, self.model, self.data
        qj = joint_positions if checked else robot.check_joints("joint_positions", joint_positions)
        ep = pendulum if pendulum is not None else equivalent_pendulum(robot, qj, checked=True)
        # Balanced attitude: the up axis in base coordinates is the pendulum direction,
        # sin(θ) x + cos(θ) z in the pendulum's axle frame (the third row of balanced_attitude).
        st, ct = math.sin(ep.tilt_offset_rad), math.cos(ep.tilt_offset_rad)
        up = st * ep.forward_axis + ct * ep.normal_axis
        model.gravity.linear = -self.gravity_m_s2 * up
        q = robot.configuration(qj, checked=True)
        y, u = ep.axle_axis.tolist(), up.tolist()
        c_l, c_r = ep.wheel_centers[0].tolist(), ep.wheel_centers[1].tolist()
        p_l = _contact(c_l, ep.wheel_axles[0].tolist(), u, ep.wheel_radius)
        p_r = _contact(c_r, ep.wheel_axles[1].tolist(), u, ep.wheel_radius)
        m_w = 0.5 * ep.wheel_mass
        com = ep.com.tolist()
        com_y = (ep.m_p * _dot(com, y) + m_w * (_dot(c_l, y) + _dot(c_r, y))) / (ep.m_p + ep.wheel_mass)
        y_l, y_r = _dot(p_l, y), _dot(p_r, y)
        f_l = self.weight_n * (com_y - y_r) / (y_l - y_r)
        f_r = self.weight_n - f_l
        pin.forwardKinematics(model, data, q)
        fext = self._fext
        ux, uy, uz = u
        for jid, p, fz in ((self._wheels[0], p_l, f_l), (self._wheels[1], p_r, f_r)):
            # Force on the wheel at p, as a wrench about the base origin, moved into the joint frame.
            px, py, pz = p
            wrench = self._contact_wrench
            wrench.linear = fz * up
            wrench.angular = np.array((fz * (py * uz - pz * uy), fz * (pz * ux - px * uz), fz * (px * uy - py * ux)))
            fext[jid] = data.oMi[jid].actInv(wrench)
        tau_all = pin.computeStaticTorque(model, data, q, fext)
        tau = np.zeros(robot.num_joints)
        tau[self._leg_idx] = tau_all[self._leg_v]
        return tau, np.array((f_l * up, f_r * up))
