"""The walking policy's interface, shared by the training environment and the controller: what
the policy sees (the observation, built from what the real robot measures), what it outputs
(joint-position targets about the standing pose; the wheels' about the angle they were braked at,
so a wheel acts as an ankle that can roll its foot up to 9 cm, not as a drive), and the policy
itself, a small MLP evaluated with numpy alone (the weights exported from training to a ``.npz``).

One definition of each, so the policy the controller runs sees exactly what it was trained on.

Observation (``OBS_SIZE`` = 41 floats), in this order:

====================  ====  ===================================================================
gravity in base       3     unit vector of gravity in the IMU frame (from the attitude quaternion)
gyro × 0.25           3     [rad/s] body rates
leg q − q_stand       8     [rad] hip roll, yaw, pitch, knee, left then right (wire order less wheels)
leg dq × 0.05         8     [rad/s]
wheel dq × 0.05       2     [rad/s]
wheel q − q_brake     2     [rad] each wheel's angle from where it was braked (WALK's start)
last action           10    the previous output (unitless, in [-1, 1])
command               3     forward speed / 0.5, lateral speed / 0.2, yaw rate / 1.0
gait phase            2     sin, cos of 2π t / T (T: the policy's gait period, GAIT_PERIOD_S by default)
====================  ====  ===================================================================

Action: 10 values in [-1, 1], the legs' 8 (wire order, wheels left out) then the wheels' 2: leg
target = q_stand + reference + ``ACTION_SCALE_RAD`` × action, clamped to the joint ranges (and, in the
controller, by every limit the command path applies); wheel target = q_brake +
``WHEEL_ACTION_SCALE_RAD`` × action. The reference (:func:`reference_offsets`) is a gait clock's
stepping in place: the swing foot lifted by a half sine, the feet alternating every half
``GAIT_PERIOD_S``; the policy's actions are residuals about it (a policy file states its
reference's lift in its metadata, ``swing_lift_m``; 0, no reference, when absent, and its gait
period when it was trained on another, ``gait_period_s``: :func:`gait_period`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whleaper.control.pi import PI
from whleaper.errors import InvalidInputError
from whleaper.model.robot import RobotModel, nominal_joint_positions
from whleaper.resources import POLICIES_DIR
from whleaper.rotations import gravity_in_base, heading_of

#: The policy runs once every this many 1 kHz ticks (50 Hz).
POLICY_DECIMATION = 20
POLICY_DT_S = 0.02
GAIT_PERIOD_S = 0.6
ACTION_SCALE_RAD = 0.25
WHEEL_ACTION_SCALE_RAD = 1.0
OBS_SIZE = 41
ACTION_SIZE = 10
#: The stance the policy acts around: hip pitch −30°, knee 60° (the standing pose), hips neutral.
STAND_HIP_PITCH_RAD = -math.pi / 6
STAND_KNEE_RAD = math.pi / 3
#: Thigh and shank length [m] (the URDF's: hip pitch to knee, knee to wheel centre).
LEG_LINK_M = 0.25
#: Hip to wheel centre [m] in the stance (2 × LEG_LINK_M × cos 30°).
STANCE_LEG_M = 2.0 * LEG_LINK_M * math.cos(math.pi / 6)
#: The swing foot's clearance at mid-swing [m] of the reference gait (and of the swing-height reward).
SWING_LIFT_M = 0.06
#: Command scales (the observation divides by them) and the ranges trained on.
COMMAND_SCALE = np.array([0.5, 0.2, 1.0])
COMMAND_RANGE = np.array([[-0.2, 0.4], [-0.15, 0.15], [-0.5, 0.5]])
#: The PD gains of the walking legs [N m/rad], [N m s/rad] (hip roll, yaw, pitch, knee) and of the
#: braked wheels.
WALK_KP = np.array([40.0, 30.0, 40.0, 60.0])
WALK_KD = np.array([1.0, 0.8, 1.0, 1.5])
WHEEL_BRAKE_KP, WHEEL_BRAKE_KD = 20.0, 0.5


@dataclass(frozen=True)
class LegJoints:
    """Indices (wire order) of the legs' eight joints and the two wheels."""

    legs: np.ndarray
    wheels: np.ndarray

    @classmethod
    def for_robot(cls, robot: RobotModel) -> LegJoints:
        wheels = np.array([robot.legs[s].wheel_idx for s in ("left", "right")])
        legs = np.array([i for i in range(robot.num_joints) if i not in set(wheels.tolist())])
        return cls(legs, wheels)


def robot_config(locked) -> str:
    """The configuration a policy is trained for: ``10dof``, ``8dof`` (hip yaw locked), ``6dof``
    (hip roll and yaw locked), else ``lock_<kinds>``."""
    kinds = tuple(sorted(locked))
    return {(): "10dof", ("hip_yaw",): "8dof", ("hip_roll", "hip_yaw"): "6dof"}.get(kinds, "lock_" + "_".join(kinds))


def policy_key(config: str, role: str = "walk") -> str:
    """The key of a policy among a controller's: its configuration (``10dof``) for the walking
    policy, ``<config>/<role>`` for another role (``10dof/sideways``)."""
    return config if role == "walk" else f"{config}/{role}"


def stand_pose(robot: RobotModel) -> np.ndarray:
    """The ten joint angles the policy acts around."""
    return nominal_joint_positions(robot, STAND_HIP_PITCH_RAD, STAND_KNEE_RAD)


def observation(joints: LegJoints, q_stand: np.ndarray, wheel_brake: np.ndarray, quat_wxyz, gyro, q, dq,
                last_action, command, phase_t_s: float, period_s: float = GAIT_PERIOD_S) -> np.ndarray:
    """The policy's input (see the module's table). ``q``, ``dq``: all ten joints, wire order;
    ``wheel_brake``: the wheels' angles when braked; ``command``: (forward m/s, lateral m/s, yaw
    rate rad/s); ``phase_t_s``: the gait clock, of period ``period_s``."""
    out = np.empty(OBS_SIZE)
    out[0:3] = gravity_in_base(quat_wxyz)
    out[3:6] = 0.25 * np.asarray(gyro, float)
    q, dq = np.asarray(q, float), np.asarray(dq, float)
    out[6:14] = q[joints.legs] - q_stand[joints.legs]
    out[14:22] = 0.05 * dq[joints.legs]
    out[22:24] = 0.05 * dq[joints.wheels]
    out[24:26] = q[joints.wheels] - wheel_brake
    out[26:36] = last_action
    out[36:39] = np.asarray(command, float) / COMMAND_SCALE
    phase = 2.0 * math.pi * phase_t_s / period_s
    out[39], out[40] = math.sin(phase), math.cos(phase)
    return out


def swing_foot(phase_t_s: float, period_s: float = GAIT_PERIOD_S) -> tuple[int, float]:
    """(swing leg: 0 left, 1 right; progress through its swing in [0, 1)) at gait time
    ``phase_t_s`` of a gait of period ``period_s``: the right foot swings in the first half period
    (while sin(phase) ≥ 0), the left in the second."""
    phi = (phase_t_s / period_s) % 1.0
    return (1, 2.0 * phi) if phi < 0.5 else (0, 2.0 * phi - 1.0)


def reference_offsets(joints: LegJoints, phase_t_s: float, lift_m: float, command=None,
                      lateral_gain: float = 1.0, period_s: float = GAIT_PERIOD_S) -> np.ndarray:
    """The reference gait the policy's leg actions are added to. Eight offsets [rad], the legs'
    order of :class:`LegJoints`; zero when ``lift_m`` is 0 (a policy trained without a reference).

    - Lift: the swing leg shortened by a half sine of ``lift_m`` (hip pitch −δ, knee +2δ, which
      keeps the wheel under the hip: thigh and shank are both ``LEG_LINK_M``).
    - Stride, when ``command`` (forward, lateral m/s, …) is given: each wheel's position under its
      hip goes from ``v T/4`` ahead to ``v T/4`` behind over its stance (so the base moves at ``v``
      over the standing foot) and back over its swing, by a cosine: hip pitch (forward) and hip roll
      (sideways) turn the whole leg about the hip. ``lateral_gain`` scales the sideways stride
      (a policy's ``lateral_stride_gain``; the policies walk sideways slower than the stride
      says, and this widens it for training).
    - ``period_s``: the gait's period ``T`` (a policy's :func:`gait_period`); the stride is
      ``v T/2`` long, so a faster clock at the same speed takes shorter steps."""
    out = np.zeros(len(joints.legs))
    if lift_m <= 0.0:
        return out
    swing, s = swing_foot(phase_t_s, period_s)
    h = lift_m * math.sin(math.pi * s)
    a0 = -STAND_HIP_PITCH_RAD  # the stance's half knee angle
    delta = math.acos(max(-1.0, math.cos(a0) - h / (2.0 * LEG_LINK_M))) - a0
    per_leg = len(joints.legs) // 2
    out[swing * per_leg + 2] = -delta  # hip pitch
    out[swing * per_leg + 3] = 2.0 * delta  # knee
    if command is not None:
        half = 0.25 * period_s * np.clip(np.asarray(command, float)[:2], COMMAND_RANGE[:2, 0], COMMAND_RANGE[:2, 1])
        half[1] *= lateral_gain
        for leg in (0, 1):
            # Where the wheel is under the hip, in units of ``half``: −1 (behind) → +1 (ahead) in swing.
            where = -math.cos(math.pi * s) if leg == swing else math.cos(math.pi * s)
            dx, dy = where * half / STANCE_LEG_M
            out[leg * per_leg + 2] += -math.asin(dx)  # hip pitch about +y: a positive angle swings the wheel back
            out[leg * per_leg + 0] += (-1.0 if leg == 0 else 1.0) * math.asin(dy)  # hip roll: left axis −x, right +x
    return out


def joint_targets(joints: LegJoints, q_stand: np.ndarray, wheel_brake: np.ndarray, lower: np.ndarray,
                  upper: np.ndarray, action, reference: np.ndarray | None = None) -> np.ndarray:
    """Ten joint-position targets from ``action`` (clipped to [-1, 1]) added to ``reference`` (the
    legs' eight offsets of :func:`reference_offsets`, none by default), the legs' clamped to the
    joint ranges."""
    a = np.clip(np.asarray(action, float), -1.0, 1.0)
    q = q_stand.copy()
    q[joints.legs] += ACTION_SCALE_RAD * a[:8]
    if reference is not None:
        q[joints.legs] += reference
    q = np.clip(q, lower, upper)
    q[joints.wheels] = wheel_brake + WHEEL_ACTION_SCALE_RAD * a[8:]
    return q


class RobotMirror:
    """The robot's mirror image across its sagittal plane (the base's y → −y), in the joints'
    and the policy's terms: a policy run on the mirrored observation, its action mirrored back,
    does on the robot the mirror image of what it does unmirrored (to the left for a gait it has
    to the right), on a robot that is its own mirror image.

    The legs swap; each joint pair's sign comes from the joints' axes in the base frame (the
    neutral pose): a turn θ about ``a`` is, mirrored, a turn −θ about ``M a``, so a right joint
    whose axis is ``M a_left`` takes −θ (the hip yaws, both about +z) and one whose axis is
    ``−M a_left`` takes θ (hip roll about −x and +x; pitch, knee, wheel all about +y).
    Gravity, a vector, mirrors as ``M g``; the gyro's rates, a pseudovector, as ``−M ω`` (both in
    the IMU's frame); the command as (forward, −lateral, −yaw rate); the gait phase moves half a
    period, so the swing leg is the other one's mirror image. ModelConfigurationError for a model
    that is not its own mirror image (joints, axes, ranges), or whose stance is not."""

    def __init__(self, robot: RobotModel, tol: float = 1e-9):
        import pinocchio as pin

        from whleaper.errors import ModelConfigurationError
        model, data = robot.model, robot.model.createData()
        q0 = pin.neutral(model)
        pin.computeJointJacobians(model, data, q0)
        m = np.diag([1.0, -1.0, 1.0])
        n = robot.num_joints
        self.perm, self.sign = np.full(n, -1), np.zeros(n)  # the mirror image's q[k] = sign[k] q[perm[k]]
        left, right = robot.legs["left"], robot.legs["right"]
        pairs = list(zip((*left.pose_joints, left.wheel_joint), (*right.pose_joints, right.wheel_joint)))
        if len({a for p in pairs for a in p}) != n:
            raise ModelConfigurationError(f"mirror: the legs' joints {pairs} are not all {n} joints")
        for a, b in pairs:
            ja, jb = model.getJointId(a), model.getJointId(b)
            axis_a = pin.getJointJacobian(model, data, ja, pin.ReferenceFrame.WORLD)[3:, model.joints[ja].idx_v]
            axis_b = pin.getJointJacobian(model, data, jb, pin.ReferenceFrame.WORLD)[3:, model.joints[jb].idx_v]
            if not np.allclose(m @ data.oMi[ja].translation, data.oMi[jb].translation, atol=tol):
                raise ModelConfigurationError(f"mirror: joints {a} and {b} are not each other's mirror image")
            if np.allclose(axis_b, m @ axis_a, atol=tol):
                sign = -1.0
            elif np.allclose(axis_b, -(m @ axis_a), atol=tol):
                sign = 1.0
            else:
                raise ModelConfigurationError(f"mirror: the axes of {a} {axis_a.tolist()} and {b} "
                                              f"{axis_b.tolist()} are not each other's mirror image")
            ia, ib = robot.joint_index(a), robot.joint_index(b)
            self.perm[ia], self.perm[ib], self.sign[ia], self.sign[ib] = ib, ia, sign, sign
        self.joint_matrix = np.zeros((n, n))  # the same as a matrix: q_mirrored = joint_matrix @ q
        self.joint_matrix[np.arange(n), self.perm] = self.sign
        lo, hi = self.joints(robot.lower_rad), self.joints(robot.upper_rad)
        if not np.array_equal(np.minimum(lo, hi), robot.lower_rad) or not np.array_equal(np.maximum(lo, hi), robot.upper_rad):
            raise ModelConfigurationError("mirror: the joint ranges are not each other's mirror image")
        if not np.allclose(self.joints(stand_pose(robot)), stand_pose(robot), atol=tol):
            raise ModelConfigurationError("mirror: the stance is not its own mirror image")
        joints = LegJoints.for_robot(robot)
        order = np.concatenate([joints.legs, joints.wheels])  # the action's order
        self.action_matrix = self.joint_matrix[np.ix_(order, order)]
        r_imu = robot.imu_placement().rotation
        m_imu = r_imu.T @ m @ r_imu  # the mirror in the IMU's axes
        legs, wheels = self.joint_matrix[np.ix_(joints.legs, joints.legs)], self.joint_matrix[np.ix_(joints.wheels, joints.wheels)]
        blocks = [m_imu, -m_imu, legs, legs, wheels, wheels, self.action_matrix, np.diag([1.0, -1.0, -1.0]), -np.eye(2)]
        self.obs_matrix = np.zeros((OBS_SIZE, OBS_SIZE))  # the observation's table order
        k = 0
        for block in blocks:
            size = block.shape[0]
            self.obs_matrix[k:k + size, k:k + size] = block
            k += size
        if k != OBS_SIZE:
            raise ModelConfigurationError(f"mirror: {k} observation entries, not {OBS_SIZE}")

    def joints(self, q) -> np.ndarray:
        """All ten joints' values (wire order) of the mirror image."""
        return self.sign * np.asarray(q, float)[self.perm]

    def observation(self, obs) -> np.ndarray:
        """The observation of :func:`observation` the mirror image would make."""
        return self.obs_matrix @ np.asarray(obs, float)

    def action(self, action) -> np.ndarray:
        """The action (legs' eight, wheels' two) that is the mirror image of ``action``."""
        return self.action_matrix @ np.asarray(action, float)


def leg_gains(meta: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One leg's (kp, kd), hip roll, yaw, pitch, knee: ``leg_kp`` and ``leg_kd`` of a policy's
    metadata where it has them, else :data:`WALK_KP`, :data:`WALK_KD`; PolicyFileError for
    anything but four positive kp and four non-negative kd."""
    meta = meta or {}
    kp = np.asarray(meta.get("leg_kp", WALK_KP), float)
    kd = np.asarray(meta.get("leg_kd", WALK_KD), float)
    if kp.shape != (4,) or kd.shape != (4,) or not (np.all(kp > 0) and np.all(kd >= 0)):
        raise PolicyFileError(f"leg gains kp {kp.tolist()}, kd {kd.tolist()}: expected four positive kp "
                              "and four non-negative kd (hip roll, yaw, pitch, knee)")
    return kp, kd


def lateral_stride_gain(meta: dict | None = None) -> float:
    """The sideways stride's scale in a policy's reference gait (``lateral_stride_gain`` of its
    metadata, else 1: :func:`reference_offsets`' ``lateral_gain``); PolicyFileError unless it is
    a number in [0.5, 3]."""
    value = (meta or {}).get("lateral_stride_gain", 1.0)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.5 <= value <= 3.0:
        raise PolicyFileError(f"lateral_stride_gain {value!r}: expected a number in [0.5, 3]")
    return float(value)


def check_lateral_speed(low_high) -> tuple[float, float]:
    """``(low, high)`` [m/s] as floats, or ValueError unless 0 < low <= high <= the policy's
    command range (beyond it the controller would clip the command): the sideways speeds a
    policy is trained on (``lateral_speed_m_s``)."""
    try:
        lo, hi = (float(v) for v in low_high)
    except (TypeError, ValueError):
        lo = hi = math.nan
    top = float(COMMAND_RANGE[1, 1])
    if not 0.0 < lo <= hi <= top:
        raise ValueError(f"lateral_speed_m_s {low_high!r}: expected 0 < low <= high <= {top:g} m/s "
                         "(the policy's command range)")
    return lo, hi


def fastest_lateral_m_s(meta: dict | None = None) -> float:
    """The fastest sideways speed a policy was trained to walk [m/s]: the high end of its
    metadata's ``lateral_speed_m_s`` (:func:`check_lateral_speed`; a single speed as both ends),
    else the command range's; PolicyFileError for one that is not."""
    value = (meta or {}).get("lateral_speed_m_s")
    if value is None:
        return float(COMMAND_RANGE[1, 1])
    single = isinstance(value, (int, float)) and not isinstance(value, bool)
    try:
        return check_lateral_speed((value, value) if single else value)[1]
    except ValueError as exc:
        raise PolicyFileError(str(exc)) from None


#: The gait periods a policy may be trained on [s]: whole numbers of policy steps in a half
#: period (a touch-down on a policy step: the walker's handovers and stop wait for one).
GAIT_PERIOD_RANGE_S = (0.4, 1.0)


def gait_period(meta: dict | None = None) -> float:
    """The gait period [s] of a policy's reference and phase (``gait_period_s`` of its metadata,
    else :data:`GAIT_PERIOD_S`); PolicyFileError unless it is a number in
    :data:`GAIT_PERIOD_RANGE_S` whose half is a whole number of policy steps (2 × ``POLICY_DT_S``
    = 0.04 s apart: 0.48, 0.52, 0.56, 0.6, …)."""
    value = (meta or {}).get("gait_period_s", GAIT_PERIOD_S)
    lo, hi = GAIT_PERIOD_RANGE_S
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    halves = value / (2.0 * POLICY_DT_S) if number else math.nan  # policy steps in a half period
    if not (lo <= halves * 2.0 * POLICY_DT_S <= hi and abs(halves - round(halves)) < 1e-6):
        raise PolicyFileError(f"gait_period_s {value!r}: expected a period in [{lo:g}, {hi:g}] s, "
                              f"a multiple of {2.0 * POLICY_DT_S:g} s (a whole number of policy steps each half)")
    return float(value)


def walk_gains(robot: RobotModel, joints: LegJoints, meta: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(kp, kd) for all ten joints in WALK: the legs' PD gains and the wheels' brake. A policy
    trained with other leg gains says so in its metadata (``leg_kp``, ``leg_kd``: hip roll, yaw,
    pitch, knee), and is run with them."""
    leg_kp, leg_kd = leg_gains(meta)
    kp, kd = np.empty(robot.num_joints), np.empty(robot.num_joints)
    kp[joints.legs], kd[joints.legs] = np.tile(leg_kp, 2), np.tile(leg_kd, 2)
    kp[joints.wheels], kd[joints.wheels] = WHEEL_BRAKE_KP, WHEEL_BRAKE_KD
    return kp, kd


class WheelHeadingHold:
    """Holds the heading with the braked wheels, outside the policy: a PI on the heading error
    turns the two wheels' brake angles apart, so that where a wheel stands on the ground it rolls,
    and with both down the robot turns about the vertical (a wheel rolling at ω moves its contact
    ``r ω``; the two contacts ``W`` apart give a yaw rate ``r (ω_right − ω_left) / W``).

    A stepping robot on two wheels barely resists a yaw (each contact is a point): a policy whose
    sideways gait also turns it (the committed walking policy's does) cannot be held by asking it
    for a yaw rate it was not trained to follow. The policy sees the wheels' angles from their
    brake angles (:func:`observation`), so it sees a braked wheel where it was trained to,
    wherever the hold has moved the brake.

    The reference is the heading when the hold starts, turned at the commanded yaw rate; a base
    lagging it by more than ``max_error_rad`` makes it wait. A caller with its own heading
    reference (the walker's heading hold) passes it to :meth:`update` instead."""

    def __init__(self, robot: RobotModel, kp: float = 1.0, ki: float = 0.5, max_rate_rad_s: float = 0.5,
                 max_error_rad: float = 0.5):
        import pinocchio as pin
        data = robot.model.createData()
        pin.framesForwardKinematics(robot.model, data, robot.configuration(stand_pose(robot)))
        centres = [data.oMf[robot.legs[side].wheel_center_frame_id].translation for side in ("left", "right")]
        self.forward_sign = np.array([robot.legs[side].wheel_forward_sign for side in ("left", "right")])
        self.track_m = float(abs(centres[0][1] - centres[1][1]))
        self.wheel_radius_m = float(robot.wheel_radius_m)
        self.pi = PI(kp, ki, -max_rate_rad_s, max_rate_rad_s, windup="clamp")
        self.max_error = float(max_error_rad)
        self.reset()

    def reset(self) -> None:
        self.reference: float | None = None
        self.pi.reset()
        self.rate = 0.0  # the last yaw rate asked of the wheels [rad/s]

    def update(self, quat_wxyz, yaw_rate_rad_s: float, dt: float, reference: float | None = None) -> np.ndarray:
        """The (left, right) wheels' brake-angle increments [rad] for this step of ``dt``; with a
        ``reference`` heading [rad], that one is held (and ``yaw_rate_rad_s`` is not used)."""
        heading = heading_of(quat_wxyz)
        if reference is not None:
            self.reference, yaw_rate_rad_s = float(reference), 0.0
        elif self.reference is None:
            self.reference = heading
        else:
            self.reference += yaw_rate_rad_s * dt  # turned at the commanded rate from where it started
        error = math.remainder(self.reference - heading, 2.0 * math.pi)
        if abs(error) > self.max_error:
            error = math.copysign(self.max_error, error)
            if error * yaw_rate_rad_s > 0.0:  # a commanded turn ahead of the base waits for it
                self.reference = heading + error
        self.rate = self.pi(error, dt)
        roll = 0.5 * self.rate * self.track_m / self.wheel_radius_m * dt  # each wheel's roll [rad]
        return np.array([-roll, roll]) * self.forward_sign


class WheelSpeedHold:
    """Holds the forward speed with the braked wheels, outside the policy: a PI on the base's
    forward speed over the ground (:class:`whleaper.walking.walker.LegOdometry`'s, a gait period's
    median) against the commanded one rolls both wheels' brake angles together, backwards
    against a creep forward, at most ``max_m_s``. A policy trained on pure sideways commands
    does not follow a forward command, and one that creeps forward walking sideways cannot be
    held through it."""

    def __init__(self, robot: RobotModel, kp: float = 0.5, ki: float = 0.5, max_m_s: float = 0.15):
        self.forward_sign = np.array([robot.legs[side].wheel_forward_sign for side in ("left", "right")])
        self.wheel_radius_m = float(robot.wheel_radius_m)
        self.pi = PI(kp, ki, -max_m_s, max_m_s, windup="clamp")
        self.reset()

    def reset(self) -> None:
        self.pi.reset()
        self.speed = 0.0  # the last speed the wheels were rolled at [m/s]

    def update(self, forward_m_s: float, commanded_m_s: float, dt: float, against: bool = True) -> np.ndarray:
        """The (left, right) wheels' brake-angle increments [rad] for this step of ``dt``; with
        ``against`` false they only roll the way the command goes (a command forward: at least
        0 m/s, backward: at most 0), never against a base faster than asked."""
        ahead = float(commanded_m_s) >= 0.0
        bounds = {} if against else ({"hi": 0.0} if ahead else {"lo": 0.0})  # of -speed
        self.speed = -self.pi(float(forward_m_s) - float(commanded_m_s), dt, **bounds)
        return self.speed / self.wheel_radius_m * dt * self.forward_sign


class PolicyFileError(InvalidInputError):
    """A policy file that is missing, malformed or for another observation/action layout."""


class MlpPolicy:
    """The deterministic actor of a trained policy: observation normalisation, then tanh hidden
    layers, then a linear output (the action's mean). Evaluated with numpy alone.

    File format (``.npz``): ``obs_mean``, ``obs_var`` (the running normalisation, ``clip_obs``),
    ``W0, b0, …, Wn, bn`` (``Wi`` of shape (out, in)), and ``meta`` (a JSON string)."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], obs_mean: np.ndarray, obs_var: np.ndarray,
                 clip_obs: float = 10.0, meta: dict | None = None):
        if not weights or weights[0][0].shape[1] != OBS_SIZE or weights[-1][0].shape[0] != ACTION_SIZE:
            raise PolicyFileError(f"policy: expected {OBS_SIZE} inputs and {ACTION_SIZE} outputs")
        for (w, b), (w_next, _) in zip(weights, weights[1:]):
            if w.shape[0] != b.shape[0] or w_next.shape[1] != w.shape[0]:
                raise PolicyFileError("policy: layer shapes do not chain")
        self.weights = [(np.ascontiguousarray(w, float), np.asarray(b, float)) for w, b in weights]
        self.obs_mean = np.asarray(obs_mean, float)
        self.obs_scale = 1.0 / np.sqrt(np.asarray(obs_var, float) + 1e-8)
        self.clip_obs = float(clip_obs)
        self.meta = dict(meta or {})
        leg_gains(self.meta)  # a file with bad leg gains is refused when it loads, not when WALK starts
        lateral_stride_gain(self.meta)
        gait_period(self.meta)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.clip((obs - self.obs_mean) * self.obs_scale, -self.clip_obs, self.clip_obs)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(self.weights):
            x = w @ x + b
            if i < last:
                np.tanh(x, out=x)
        return x

    def save(self, path: Path) -> None:
        import json
        arrays = {"obs_mean": self.obs_mean, "obs_var": 1.0 / self.obs_scale ** 2 - 1e-8,
                  "clip_obs": np.array(self.clip_obs), "meta": np.array(json.dumps(self.meta))}
        for i, (w, b) in enumerate(self.weights):
            arrays[f"W{i}"], arrays[f"b{i}"] = w, b
        np.savez(path, **arrays)

    @classmethod
    def load(cls, path: Path) -> MlpPolicy:
        import json
        path = Path(path)
        if not path.is_file():
            raise PolicyFileError(f"policy file {path} not found")
        try:
            with np.load(path, allow_pickle=False) as f:
                n = sum(1 for k in f.files if k.startswith("W"))
                weights = [(f[f"W{i}"], f[f"b{i}"]) for i in range(n)]
                return cls(weights, f["obs_mean"], f["obs_var"], float(f["clip_obs"]), json.loads(str(f["meta"])))
        except (KeyError, ValueError, OSError) as exc:
            raise PolicyFileError(f"policy file {path}: {exc}") from exc


def load_walk_policies(paths: list[Path] | None, directory: Path = POLICIES_DIR,
                       skipped: Callable[[str], None] = print) -> dict[str, MlpPolicy]:
    """The walking policies by robot configuration: the files given (their configuration from
    their metadata), else every ``walk_*.npz`` in ``directory`` (the repository's ``whleaper/policies/``);
    a sideways policy (``role`` in its metadata) under ``<config>/sideways``.
    A given file that does not load stops the controller (PolicyFileError); one found in the
    directory that does not is skipped, saying so through ``skipped``."""
    policies: dict[str, MlpPolicy] = {}
    for path in paths or []:
        policy = MlpPolicy.load(path)
        policies[policy_key(policy.meta.get("config", "10dof"), policy.meta.get("role", "walk"))] = policy
    if paths:
        return policies
    for path in sorted(Path(directory).glob("walk_*.npz")):
        try:
            policy = MlpPolicy.load(path)
        except PolicyFileError as exc:
            skipped(f"skipping {path.name}: {exc}")
            continue
        policies[policy_key(policy.meta.get("config", path.stem.removeprefix("walk_")), policy.meta.get("role", "walk"))] = policy
    return policies
