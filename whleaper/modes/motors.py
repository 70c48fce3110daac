"""The motors' own control law and the robot side's command clamps, shared by the simulator and
the hardware bridge (and its motor emulator).

Each motor runs an impedance loop ``tau = kp (q_des − q) + kd (dq_des − dq) + tau_ff``, clamped to
its peak torque. Near its no-load speed a motor cannot keep its peak torque: the torque that would
speed the joint up falls linearly from the peak at ``knee × v_max`` to zero at ``v_max`` (braking
torque is not limited), which is how the robot side enforces the velocity limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whleaper.model.robot import RobotModel


@dataclass(frozen=True)
class CommandLimits:
    """What the robot side accepts, per joint (wire order). Everything a client sends is clamped
    to these before it reaches a motor."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray
    effort_nm: np.ndarray
    kp_max: np.ndarray
    kd_max: np.ndarray
    damping_kd: np.ndarray  # [N m s/rad] damping mode (watchdog, disabled, emergency stop)
    speed_knee: float = 0.8  # share of v_max up to which the peak torque is available

    @classmethod
    def for_robot(cls, robot: RobotModel, kp_max: float = 400.0, kd_max: float = 20.0,
                  damping_kd_legs: float = 1.0, damping_kd_wheels: float = 0.3) -> CommandLimits:
        wheels = np.zeros(robot.num_joints, bool)
        for leg in robot.legs.values():
            wheels[leg.wheel_idx] = True
        n = robot.num_joints
        return cls(robot.lower_rad.copy(), robot.upper_rad.copy(), robot.velocity_limit_rad_s.copy(),
                   robot.effort_nm.copy(), np.full(n, kp_max), np.full(n, kd_max),
                   np.where(wheels, damping_kd_wheels, damping_kd_legs))


def packed_bounds(limits: CommandLimits) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of :func:`clamp_command` laid out as a command's floats on the wire (q_des,
    dq_des, kp, kd, tau_ff, one value a joint each): clamping the 50 floats at once is two array
    operations, not ten."""
    lo = np.concatenate((limits.lower_rad, -limits.velocity_rad_s, np.zeros_like(limits.kp_max),
                         np.zeros_like(limits.kd_max), -limits.effort_nm))
    hi = np.concatenate((limits.upper_rad, limits.velocity_rad_s, limits.kp_max, limits.kd_max, limits.effort_nm))
    return lo, hi


def clamp_packed(bounds: tuple[np.ndarray, np.ndarray], floats: np.ndarray):
    """:func:`clamp_command` of a command's floats as they come off the wire (``floats``: q_des,
    dq_des, kp, kd, tau_ff concatenated; ``bounds``: :func:`packed_bounds`): the same five arrays,
    views of one."""
    lo, hi = bounds
    return packed_views(np.minimum(np.maximum(floats, lo), hi))


def packed_views(floats: np.ndarray):
    """A command's floats (q_des, dq_des, kp, kd, tau_ff concatenated) as the five arrays, views of one."""
    n = len(floats) // 5
    return floats[:n], floats[n:2 * n], floats[2 * n:3 * n], floats[3 * n:4 * n], floats[4 * n:]


def clamp_command(limits: CommandLimits, q_des, dq_des, kp, kd, tau_ff):
    """The command clamped into the joints' limits (position into the range, velocity, gains
    non-negative and bounded, torque to the peak). Continuous joints (infinite range) keep q_des."""
    q_des = np.minimum(np.maximum(q_des, limits.lower_rad), limits.upper_rad)
    dq_des = np.minimum(np.maximum(dq_des, -limits.velocity_rad_s), limits.velocity_rad_s)
    kp = np.minimum(np.maximum(kp, 0.0), limits.kp_max)
    kd = np.minimum(np.maximum(kd, 0.0), limits.kd_max)
    tau_ff = np.minimum(np.maximum(tau_ff, -limits.effort_nm), limits.effort_nm)
    return q_des, dq_des, kp, kd, tau_ff


def impedance_torque(limits: CommandLimits, q, dq, q_des, dq_des, kp, kd, tau_ff) -> tuple[np.ndarray, np.ndarray]:
    """Motor torques of the impedance law (inputs already clamped) and a mask of the joints whose
    torque was derated by the speed limit."""
    tau = kp * (q_des - q) + kd * (dq_des - dq) + tau_ff
    peak = limits.effort_nm
    tau = np.minimum(np.maximum(tau, -peak), peak)
    v_max = limits.velocity_rad_s
    speed = np.abs(dq)
    knee = limits.speed_knee * v_max
    available = peak * np.clip((v_max - speed) / (v_max - knee), 0.0, 1.0)
    motoring = tau * dq > 0.0
    derated = motoring & (np.abs(tau) > available)
    if derated.any():
        tau = np.where(derated, np.sign(tau) * available, tau)
    return tau, derated


def damping_torque(limits: CommandLimits, dq) -> np.ndarray:
    """Damping mode: kp = 0, kd = ``damping_kd``, tau_ff = 0, clamped to the peak."""
    return np.clip(-limits.damping_kd * dq, -limits.effort_nm, limits.effort_nm)
