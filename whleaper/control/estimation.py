"""State estimation from the IMU (orientation quaternion, gyro) and the joint encoders.

Per tick, with the base placed at the origin (so Pinocchio's world axes are the base axes at this
instant) and the free-flyer velocity set to the gyro's angular rate with zero linear velocity:

- **attitude**: ``R_base = R_imu · (base_R_imu)ᵀ``; the world's up axis seen from the base is
  ``R_baseᵀ z``, which is the ground normal handed to the equivalent pendulum (flat ground).
- **pendulum tilt** ``θ``: the equivalent pendulum's tilt about the axle from that up axis, so it is
  the base pitch plus the pose-dependent offset, exactly, for any pose. ``θ̇`` from the velocity of
  the pendulum CoM relative to the axle midpoint (Pinocchio subtree CoM and frame velocities, which
  include the base rotation), projected on the axle frame.
- **forward velocity** ``ẋ``: each wheel rolls without slipping, so its centre moves at
  ``ω_wheel × (c − p_contact)``, with ``ω_wheel`` the wheel's absolute angular velocity (encoder
  rate + leg joint rates + base rate, which is the correction for pitch motion: pitching the body
  turns the encoder without moving the robot). ``ẋ`` is the mean of the two centres' velocities along
  the axle frame's x; ``x`` is its integral (trapezoidal).
- **yaw** ``ψ``: heading of the axle frame's x axis in the world (unwrapped), so turning the base on
  its hip-yaw joints (twist) does not move it; ``ψ̇`` from the rotation rate of the line between the
  wheel centres (rigid kinematics, no slip assumption).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from whleaper.control.pendulum import EquivalentPendulum, _dot, _pendulum_and_floats
from whleaper.errors import InvalidInputError
from whleaper.model.robot import RobotModel, check_scalar, check_vector
from whleaper.rotations import cross, quat_wxyz_to_matrix

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(slots=True)  # not frozen: cheaper to build at 1 kHz
class EstimatedState:
    base_rotation: np.ndarray  # world_R_base (3x3)
    roll_rad: float  # base attitude, ZYX Euler angles
    pitch_rad: float
    yaw_rad: float
    base_angular_velocity: np.ndarray  # [rad/s] base frame
    theta_rad: float  # pendulum tilt from the vertical, positive forward
    theta_dot_rad_s: float
    x_m: float  # axle travel along the ground since reset
    x_dot_m_s: float
    psi_rad: float  # heading of the axle frame (unwrapped)
    psi_dot_rad_s: float
    pendulum: EquivalentPendulum  # evaluated with the measured ground normal

    @property
    def forward_state(self) -> np.ndarray:
        return np.array([self.x_m, self.x_dot_m_s, self.theta_rad, self.theta_dot_rad_s])

    @property
    def yaw_state(self) -> np.ndarray:
        return np.array([self.psi_rad, self.psi_dot_rad_s])


#: The wheels' rolling speeds may disagree by this much [m/s] (measurement noise, scrub in a
#: turn; 0.03 at most in the simulated scenarios) before the one running away from the last
#: estimate is discounted (StateEstimator). The estimate can be off by half of it as a slip starts.
SLIP_DEADBAND_M_S = 0.2


@dataclass
class EstimatorMemory:
    """What the estimator carries from one update to the next: the distance rolled, the unwrapped
    heading, the last update's time and speed, and the count of updates with a slipping wheel
    discounted. The compiled tick reads and writes this same record (part of
    :class:`whleaper.control.tick.TickState`)."""

    x_m: float = 0.0  # axle travel along the ground since reset
    psi_rad: float | None = None  # unwrapped heading; None: the next update's
    t_prev_s: float | None = None  # the last update's time
    x_dot_prev_m_s: float | None = None  # the last update's forward speed
    slip_ticks: int = 0  # updates where a wheel's slip was discounted (see _slip_guarded_speed)


class StateEstimator:
    """Estimates the LQR state ``[x, ẋ, θ, θ̇]`` and ``[ψ, ψ̇]`` from IMU and encoders."""

    def __init__(self, robot: RobotModel):
        self.robot = robot
        placement = robot.imu_placement()
        self.base_r_imu = placement.rotation.copy()  # the IMU's axes in the base frame
        self.imu_aligned = bool(np.allclose(self.base_r_imu, np.eye(3), atol=1e-12))
        # Is each wheel's CoM (with what turns with it) at its centre frame? Then its velocity is
        # the centre's, which the estimator reads anyway.
        data = robot.model.createData()
        pin.centerOfMass(robot.model, data, robot.configuration(np.zeros(robot.num_joints), checked=True), True)
        pin.framesForwardKinematics(robot.model, data, robot.configuration(np.zeros(robot.num_joints), checked=True))
        self.wheel_com_at_centre = all(
            np.linalg.norm(data.oMi[leg.wheel_joint_id].act(data.com[leg.wheel_joint_id])
                           - data.oMf[leg.wheel_center_frame_id].translation) < 1e-12
            for leg in robot.legs.values())
        self._left, self._right = robot.legs["left"], robot.legs["right"]
        self.memory = EstimatorMemory()
        self.reset()

    @property
    def x_m(self) -> float:
        """The axle's travel along the ground since reset [m]."""
        return self.memory.x_m

    @x_m.setter
    def x_m(self, value: float) -> None:
        self.memory.x_m = value

    @property
    def slip_ticks(self) -> int:
        """The updates where a wheel's slip was discounted (see _slip_guarded_speed)."""
        return self.memory.slip_ticks

    def reset(self, x_m: float = 0.0, psi_rad: float | None = None) -> None:
        m = self.memory
        m.x_m = check_scalar("x_m", x_m)
        m.psi_rad, m.x_dot_prev_m_s, m.t_prev_s = psi_rad, None, None

    def _slip_guarded_speed(self, roll_l: float, roll_r: float, kin_diff: float) -> float:
        """The wheel midpoint's forward speed from the wheels' rolling speeds ``roll_l``, ``roll_r``
        (each centre's, if its wheel rolls without slipping) and ``kin_diff``, the difference of
        the centres' forward speeds the legs and the base's rotation make (kinematics, no wheel).

        Rolling, each wheel says the midpoint moves at its rolling speed plus half the
        kinematic difference; both say the same, and the speed is their mean. A wheel that spins
        (unloaded, under its torque) or skids makes them disagree: past a dead band of
        ``SLIP_DEADBAND_M_S`` the speed moves from the mean to the wheel nearer the last
        estimate (the other runs away), wholly so at twice the band; ``slip_ticks`` counts the
        updates with a wheel discounted."""
        s_l, s_r = roll_l - 0.5 * kin_diff, roll_r + 0.5 * kin_diff
        mean = 0.5 * (s_l + s_r)
        excess = abs(s_l - s_r) - SLIP_DEADBAND_M_S
        prev = self.memory.x_dot_prev_m_s
        if excess <= 0.0 or prev is None:
            return mean
        self.memory.slip_ticks += 1
        nearer = s_l if abs(s_l - prev) <= abs(s_r - prev) else s_r
        w = min(1.0, excess / SLIP_DEADBAND_M_S)
        return (1.0 - w) * mean + w * nearer

    def update(self, t_s: float, imu_quat_wxyz, gyro_rad_s, joint_positions, joint_velocities, *,
               checked: bool = False) -> EstimatedState:
        """One estimation step at time ``t_s`` [s]; every array is checked (typed errors), the
        joint arrays only if ``checked`` is false (a caller that has checked them already)."""
        t_s = check_scalar("t_s", t_s)
        m = self.memory
        if m.t_prev_s is not None and t_s <= m.t_prev_s:
            raise InvalidInputError(f"t_s: time {t_s:.6f} s is not after the previous update ({m.t_prev_s:.6f} s)")
        quat = check_vector("imu_quat_wxyz", imu_quat_wxyz, 4)
        n2 = float(quat @ quat)
        if not 0.5 < n2 < 2.0:
            raise InvalidInputError(f"imu_quat_wxyz: not a unit quaternion (norm² {n2:.3g})")
        gyro = check_vector("gyro_rad_s", gyro_rad_s, 3)
        robot = self.robot
        if checked:
            qj, dqj = joint_positions, joint_velocities
        else:
            qj = robot.check_joints("joint_positions", joint_positions)
            dqj = robot.check_joints("joint_velocities", joint_velocities)
        model, data = robot.model, robot.data
        r_imu = quat_wxyz_to_matrix(quat)
        if self.imu_aligned:
            r_base, omega = r_imu, gyro.copy()  # the state must not alias the caller's buffer
        else:
            r_base, omega = r_imu @ self.base_r_imu.T, self.base_r_imu @ gyro
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r_base.tolist()
        q = robot.configuration(qj, checked=True)
        v = robot.velocity(dqj, omega, checked=True)
        pin.crba(model, data, q, pin.Convention.WORLD)
        lf, rf = self._left.wheel_center_frame_id, self._right.wheel_center_frame_id
        c_l = pin.updateFramePlacement(model, data, lf).translation
        c_r = pin.updateFramePlacement(model, data, rf).translation
        # The world's up axis seen from the base (third row of world_R_base) is the ground normal.
        ep, (x_ax, y_ax, z_ax, r, rx, rz, cl, cr, p_l, p_r) = _pendulum_and_floats(robot, c_l, c_r, (r20, r21, r22))
        pin.centerOfMass(model, data, q, v, True)  # also forward kinematics with velocities
        # Velocities (base axes) of the pendulum CoM and of the wheel centres.
        wl, wr = self._left.wheel_joint_id, self._right.wheel_joint_id
        m_tot, m_l, m_r = data.mass[0], data.mass[wl], data.mass[wr]
        m_p = m_tot - m_l - m_r
        vc_l = pin.getFrameVelocity(model, data, lf, _LWA).linear.tolist()
        vc_r = pin.getFrameVelocity(model, data, rf, _LWA).linear.tolist()
        v0 = data.vcom[0].tolist()
        if self.wheel_com_at_centre:  # then the wheels' CoM velocities are their centres'
            vl, vr = vc_l, vc_r
        else:  # subtree CoM velocities of joints > 0 are in their joint's frame
            vl = (data.oMi[wl].rotation @ data.vcom[wl]).tolist()
            vr = (data.oMi[wr].rotation @ data.vcom[wr]).tolist()
        rdot = [(m_tot * v0[i] - m_l * vl[i] - m_r * vr[i]) / m_p - 0.5 * (vc_l[i] + vc_r[i]) for i in range(3)]
        rdx, rdz = _dot(rdot, x_ax), _dot(rdot, z_ax)
        theta_dot = (rdx * rz - rdz * rx) / (rx * rx + rz * rz)
        # Rolling: centre velocity = ω_wheel × (c − p_contact), ω_wheel absolute, in base axes.
        rolling = []
        for c, p, jid in ((cl, p_l, wl), (cr, p_r, wr)):
            w_abs = pin.getVelocity(model, data, jid, _LWA).angular.tolist()
            rolling.append(_dot(cross(w_abs, (c[0] - p[0], c[1] - p[1], c[2] - p[2])), x_ax))
        speed = self._slip_guarded_speed(rolling[0], rolling[1], _dot(vc_l, x_ax) - _dot(vc_r, x_ax))
        # Axle heading in the world and its rate: rotation of the centre line about the up axis.
        lx, ly, lz = cl[0] - cr[0], cl[1] - cr[1], cl[2] - cr[2]
        inv = 1.0 / math.sqrt(lx * lx + ly * ly + lz * lz)
        ydot = [(vc_l[i] - vc_r[i]) * inv for i in range(3)]
        psi_dot = _dot(cross(y_ax, ydot), z_ax)
        psi_raw = math.atan2(r10 * x_ax[0] + r11 * x_ax[1] + r12 * x_ax[2],
                             r00 * x_ax[0] + r01 * x_ax[1] + r02 * x_ax[2])
        m.psi_rad = psi_raw if m.psi_rad is None else m.psi_rad + (
            (psi_raw - m.psi_rad + math.pi) % (2.0 * math.pi) - math.pi)
        if m.t_prev_s is not None:
            m.x_m += 0.5 * (speed + m.x_dot_prev_m_s) * (t_s - m.t_prev_s)
        m.t_prev_s, m.x_dot_prev_m_s = t_s, speed
        roll = math.atan2(r21, r22)
        pitch = -math.asin(max(-1.0, min(1.0, r20)))
        yaw = math.atan2(r10, r00)
        return EstimatedState(r_base, roll, pitch, yaw, omega, ep.tilt_offset_rad, theta_dot,
                              m.x_m, speed, m.psi_rad, psi_dot, ep)
