"""Equivalent pendulum of a pose (the paper's equation 1), computed with Pinocchio.

Everything above the wheels is one rigid body, the pendulum: mass ``m_p``, centre of mass ``c_p``,
inertia ``I_p`` about the pitch axis through ``c_p``. Its pivot is the midpoint of the two wheel
centres. The *axle frame* has its origin at that midpoint, ``y`` along the line from the right wheel
centre to the left one, ``z`` the ground normal made perpendicular to ``y``, and ``x = y × z``
(forward). In that frame, with ``r = c_p − midpoint``:

- ``l_p = sqrt(r_x² + r_z²)``: the pendulum length, in the plane perpendicular to the axle;
- ``tilt = atan2(r_x, r_z)``: the pendulum's tilt from the ground normal, positive forward. With the
  ground normal taken as the base ``z`` axis this is the *tilt offset* of the pendulum from the base:
  the pendulum tilt ``θ`` is the base pitch about the axle plus this offset;
- ``I_p``: the pendulum's moment of inertia about the axis through ``c_p`` parallel to ``y``.

The composite inertias come from Pinocchio's CRBA (world convention): the whole robot minus the two
wheel subtrees. Split legs, unequal leg lengths and hip yaw simply move the wheel centres and the
axle line, and the frame follows them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from whleaper.errors import InvalidInputError
from whleaper.model.robot import RobotModel, check_vector


@dataclass(slots=True)  # not frozen: a frozen dataclass's __init__ costs microseconds at 1 kHz
class EquivalentPendulum:
    """Wheeled-inverted-pendulum parameters of one pose. Vectors are in the base frame."""

    m_p: float  # [kg] mass above the wheels
    I_p: float  # [kg m^2] about the axle-parallel axis through the pendulum CoM
    l_p: float  # [m] axle midpoint to pendulum CoM, perpendicular to the axle
    tilt_offset_rad: float  # pendulum tilt from the ground normal given (base z by default)
    com: np.ndarray  # [m] pendulum CoM
    axle_midpoint: np.ndarray  # [m]
    axle_axis: np.ndarray  # unit, right wheel centre -> left wheel centre
    forward_axis: np.ndarray  # unit, x of the axle frame
    normal_axis: np.ndarray  # unit, z of the axle frame
    wheel_mass: float  # [kg] both wheels (with whatever turns with them) together
    wheel_spin_inertia: float  # [kg m^2] both wheels together, each about its own axle (pose-independent)
    wheel_radius: float  # [m]
    wheel_track: float  # [m] distance between the contact points along the axle
    yaw_inertia: float  # [kg m^2] whole robot (wheels as rigid bodies) about the normal through the midpoint
    wheel_centers: tuple[np.ndarray, np.ndarray]  # [m] left, right
    wheel_axles: tuple[np.ndarray, np.ndarray]  # unit axle of each wheel, pointing left
    contact_points: tuple[np.ndarray, np.ndarray]  # [m] left, right

    @property
    def offset_vector(self) -> np.ndarray:
        """``c_p − axle midpoint`` [m]."""
        return self.com - self.axle_midpoint


def contact_point(center: np.ndarray, axle: np.ndarray, normal: np.ndarray, radius: float) -> np.ndarray:
    """Contact point of a wheel of ``radius`` on a ground of unit ``normal``.

    The point of the rim lowest along ``normal``: from the centre, ``radius`` along the direction in
    the wheel plane (perpendicular to ``axle``) that points most against the normal.
    """
    return np.array(_contact(np.asarray(center, float).tolist(), np.asarray(axle, float).tolist(),
                             np.asarray(normal, float).tolist(), float(radius)))


def equivalent_pendulum(robot: RobotModel, joint_positions, ground_normal=None, *, checked: bool = False) -> EquivalentPendulum:
    """Equivalent pendulum of the pose ``joint_positions`` [rad] (all actuated joints).

    ``ground_normal`` is the ground's up direction in the base frame (for the estimator: the world
    up axis seen from the base); by default the base ``z`` axis, which gives the tilt offset.
    """
    qj = joint_positions if checked else robot.check_joints("joint_positions", joint_positions)
    model, data = robot.model, robot.data
    q = robot.configuration(qj, checked=True)
    pin.crba(model, data, q, pin.Convention.WORLD)  # forward kinematics + composite inertias
    left, right = robot.legs["left"], robot.legs["right"]
    c_l = pin.updateFramePlacement(model, data, left.wheel_center_frame_id).translation
    c_r = pin.updateFramePlacement(model, data, right.wheel_center_frame_id).translation
    return _pendulum_and_floats(robot, c_l, c_r, ground_normal)[0]


def _axis_inertia(p: list[float], u: tuple[float, float, float], point: tuple[float, float, float] | None = None) -> float:
    """Moment of inertia about the axis ``u`` (unit) through ``point`` (default: the CoM).

    ``p`` are Pinocchio dynamic parameters ``[m, m c, I_O]`` with ``I_O`` about the frame origin
    (order xx, xy, yy, xz, yz, zz). Parallel-axis theorem: from the origin to the CoM, then to
    ``point``.
    """
    m, hx, hy, hz, ixx, ixy, iyy, ixz, iyz, izz = p
    ux, uy, uz = u
    i_o = (ixx * ux * ux + iyy * uy * uy + izz * uz * uz
           + 2.0 * (ixy * ux * uy + ixz * ux * uz + iyz * uy * uz))
    cx, cy, cz = hx / m, hy / m, hz / m
    cu = cx * ux + cy * uy + cz * uz
    i_c = i_o - m * (cx * cx + cy * cy + cz * cz - cu * cu)
    if point is None:
        return i_c
    dx, dy, dz = cx - point[0], cy - point[1], cz - point[2]
    du = dx * ux + dy * uy + dz * uz
    return i_c + m * (dx * dx + dy * dy + dz * dz - du * du)


def _dot(a, b) -> float:
    """Dot product of two 3-sequences of floats."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(x: float, y: float, z: float) -> tuple[float, float, float]:
    s = 1.0 / math.sqrt(x * x + y * y + z * z)
    return x * s, y * s, z * s


def _contact(c, a, n, radius: float) -> tuple[float, float, float]:
    """:func:`contact_point` on tuples."""
    na = n[0] * a[0] + n[1] * a[1] + n[2] * a[2]
    dx, dy, dz = na * a[0] - n[0], na * a[1] - n[1], na * a[2] - n[2]
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    if length < 1e-9:
        return c[0] - radius * n[0], c[1] - radius * n[1], c[2] - radius * n[2]
    s = radius / length
    return c[0] + s * dx, c[1] + s * dy, c[2] + s * dz


def _pendulum_and_floats(robot: RobotModel, c_l: np.ndarray, c_r: np.ndarray, ground_normal):
    """Pendulum (and its vectors as float tuples) from ``robot.data`` after CRBA (world convention)
    at the pose of interest.

    Composite inertias in the world frame are linear in their dynamic parameters
    ``[m, m c, I_O]`` (about the world origin, here the base origin), so the pendulum's are the
    whole robot's minus the two wheel subtrees'. The arithmetic is on Python floats: on 3-vectors
    that is several times faster than numpy, which matters at 1 kHz.
    """
    data = robot.data
    left, right = robot.legs["left"], robot.legs["right"]
    pi_tot = data.oYcrb[0].toDynamicParameters()
    pp = (pi_tot - data.oYcrb[left.wheel_joint_id].toDynamicParameters()
          - data.oYcrb[right.wheel_joint_id].toDynamicParameters()).tolist()
    m_p = pp[0]
    c_p = (pp[1] / m_p, pp[2] / m_p, pp[3] / m_p)

    cl, cr = c_l.tolist(), c_r.tolist()
    y = _unit(cl[0] - cr[0], cl[1] - cr[1], cl[2] - cr[2])
    if ground_normal is None:
        up = (0.0, 0.0, 1.0)
    else:
        up = ground_normal.tolist() if type(ground_normal) is np.ndarray else ground_normal
        if len(up) != 3 or not math.isfinite(up[0] + up[1] + up[2]):
            check_vector("ground_normal", ground_normal, 3)  # raises the typed error
    uy = up[0] * y[0] + up[1] * y[1] + up[2] * y[2]
    zx, zy, zz = up[0] - uy * y[0], up[1] - uy * y[1], up[2] - uy * y[2]
    if zx * zx + zy * zy + zz * zz < 1e-12:
        raise InvalidInputError("ground_normal: zero, or parallel to the wheel axle")
    z = _unit(zx, zy, zz)
    x = (y[1] * z[2] - y[2] * z[1], y[2] * z[0] - y[0] * z[2], y[0] * z[1] - y[1] * z[0])
    mid = (0.5 * (cl[0] + cr[0]), 0.5 * (cl[1] + cr[1]), 0.5 * (cl[2] + cr[2]))
    r = (c_p[0] - mid[0], c_p[1] - mid[1], c_p[2] - mid[2])
    rx = r[0] * x[0] + r[1] * x[1] + r[2] * x[2]
    rz = r[0] * z[0] + r[1] * z[1] + r[2] * z[2]

    a_l = robot.axle(data, "left").tolist()
    a_r = robot.axle(data, "right").tolist()
    radius = robot.wheel_radius_m
    p_l = _contact(cl, a_l, z, radius)
    p_r = _contact(cr, a_r, z, radius)
    ep = EquivalentPendulum(
        m_p=m_p,
        I_p=_axis_inertia(pp, y),
        l_p=math.hypot(rx, rz),
        tilt_offset_rad=math.atan2(rx, rz),
        com=np.array(c_p),
        axle_midpoint=np.array(mid),
        axle_axis=np.array(y),
        forward_axis=np.array(x),
        normal_axis=np.array(z),
        wheel_mass=robot.wheel_mass_kg,
        wheel_spin_inertia=robot.wheel_spin_inertia,
        wheel_radius=radius,
        wheel_track=(p_l[0] - p_r[0]) * y[0] + (p_l[1] - p_r[1]) * y[1] + (p_l[2] - p_r[2]) * y[2],
        yaw_inertia=_axis_inertia(pi_tot.tolist(), z, mid),
        wheel_centers=(np.array(cl), np.array(cr)),  # copies: c_l, c_r are views into robot.data
        wheel_axles=(np.array(a_l), np.array(a_r)),
        contact_points=(np.array(p_l), np.array(p_r)),
    )
    # The same vectors as float tuples, for the estimator's arithmetic (no conversions back).
    return ep, (x, y, z, r, rx, rz, cl, cr, p_l, p_r)
