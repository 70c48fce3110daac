"""Rotation helpers, the one home of every quaternion and rotation formula in the stack.

Quaternions are ``(w, x, y, z)`` (the wire's and Pinocchio's order) unless a name says ``xyzw``
(pybullet's order). Angles in radians; roll, pitch, yaw are ZYX Euler angles (yaw about the world
z, then pitch about the new y, then roll about the new x).
"""

from __future__ import annotations

import math

import numpy as np


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (normalised here)."""
    w, x, y, z = q.tolist()
    k = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w * k, x * k, y * k, z * k
    return np.array((
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    ))


def cross(a, b) -> tuple[float, float, float]:
    """``a × b`` of two 3-vectors, in floats (cheaper than ``np.cross`` on a 1 kHz path)."""
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def roll_pitch_of(quat_wxyz: np.ndarray) -> tuple[float, float]:
    """The roll and pitch [rad] (ZYX) of an attitude quaternion ``(w, x, y, z)``."""
    w, x, y, z = quat_wxyz.tolist()
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    return roll, pitch


def heading_of(quat_wxyz) -> float:
    """The heading [rad] (ZYX yaw) of an attitude quaternion ``(w, x, y, z)``."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def gravity_in_base(quat_wxyz) -> np.ndarray:
    """Gravity's direction (unit vector, pointing down) in the frame the quaternion rotates from."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    # Third row of R(q) is the world z axis in body coordinates; gravity is −z.
    return -np.array([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)])


def quat_mul_xyzw(a, b) -> tuple[float, float, float, float]:
    """Hamilton product ``a ⊗ b`` of ``(x, y, z, w)`` quaternions (pybullet's order)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def rot_y(a: float) -> np.ndarray:
    """Rotation matrix about y by ``a`` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array(((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c)))


def rot_z(a: float) -> np.ndarray:
    """Rotation matrix about z by ``a`` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


def rpy_to_wxyz(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """The quaternion ``(w, x, y, z)`` of ZYX roll, pitch, yaw [rad]."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2),
                              math.cos(yaw / 2), math.sin(yaw / 2))
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """The rotation matrix of ZYX roll, pitch, yaw [rad]: ``R_z(yaw) R_y(pitch) R_x(roll)``."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


__all__ = ["cross", "gravity_in_base", "heading_of", "quat_mul_xyzw", "quat_wxyz_to_matrix", "roll_pitch_of", "rot_y",
           "rot_z", "rpy_matrix", "rpy_to_wxyz"]
