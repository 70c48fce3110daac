"""WALK mode: the trained walking policy inside the 1 kHz controller, and the switches between
sliding and walking.

SLIDE → WALK goes through a safe intermediate pose: the LQR keeps balancing while the teleop's pose
and speeds are replaced by the walking stance (the standing pose the policy acts around, hips
neutral, legs together) at standstill; once the pendulum is still there (``settle``), the wheels
are braked and the policy takes over (its wheel targets stay within a radian of the braked
angle: ankles, not drive). WALK → SLIDE: the policy is commanded to stand for
``stop.min_s`` (it steps in place) and until its reference gait is between two swings (both feet
down) with the base level and not rocking (at most ``stop.max_s``: the LQR catches a pendulum
near rest), then the legs are brought to the stance with the wheels braked for ``stop.handback_s`` and the
LQR takes over, its references from the first estimate, at the pose the legs are in (the
controller's ``walk_return_s``).

The policy runs every :data:`whleaper.walking.policy.POLICY_DECIMATION` ticks (50 Hz) on the observation
of :func:`whleaper.walking.policy.observation`; between two evaluations the leg targets hold. For a policy
file that asks for them (``tracking_loops`` in its metadata), two loops close around the policy
walking forward or turning: a heading hold on the IMU's yaw and a forward-speed PI on
:class:`LegOdometry`; stopped after walking, a PI holds it against its forward drift. They change
only the command the policy sees, within its trained range.
The policy's joint targets are clamped to the joint ranges here and, like every command, by the
robot side's limits.

A configuration may also have a sideways policy (``role = "sideways"`` in its file's metadata:
trained on pure lateral commands from the walking policy, same observation and reference gait).
While a sideways command is asked it takes over from the walking policy, and hands back when
another command (or the stop) comes; either change waits for the reference gait to be between
two swings, both feet down. A policy trained with the wheels holding its heading
(``wheel_heading_hold`` in its metadata: :class:`whleaper.walking.policy.WheelHeadingHold`) gets the
same hold here while it acts: its wheels' brake angles turned apart by a heading PI; one trained
with the wheels holding its forward speed too (``wheel_speed_hold``) gets that, the brake angles
rolled together by a PI on :class:`LegOdometry`'s forward speed. A sideways policy whose file
names a ``mirrored_side`` walks to that side on the robot's mirror image
(:class:`whleaper.walking.policy.RobotMirror`): its observation mirrored, its action mirrored back.

The braked wheels also help the walking policy (its loops acting; :func:`walk_settings`, the
controller's ``--walk-wheels``): by default (``assist``), once it has walked forward
``wheels.after_s``, they join, their authority ramping in over ``wheels.ramp_s``:
they hold the heading hold's reference (a :class:`whleaper.walking.policy.WheelHeadingHold` of their
own, with a softer integral) and roll forward, at most ``wheels.speed_m_s``, where the
policy walks slower than asked (a :class:`whleaper.walking.policy.WheelSpeedHold`), never back where it
walks faster (``wheels.against``); stopped after walking they roll back against its drift,
at most that fast. ``steer`` does not roll them
forward. The policy sees its wheels' angles from the brake angles, so it sees them braked where
it was trained to.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from whleaper.control.ik import PoseCommand
from whleaper.control.pi import PI
from whleaper.model.robot import RobotModel
from whleaper.rotations import cross, gravity_in_base, heading_of, quat_wxyz_to_matrix
from whleaper.walking.policy import (
    ACTION_SIZE,
    COMMAND_RANGE,
    GAIT_PERIOD_S,
    POLICY_DT_S,
    LegJoints,
    MlpPolicy,
    PolicyFileError,
    RobotMirror,
    WheelHeadingHold,
    WheelSpeedHold,
    fastest_lateral_m_s,
    gait_period,
    joint_targets,
    lateral_stride_gain,
    observation,
    reference_offsets,
    stand_pose,
    walk_gains,
)


class WalkPhase(enum.IntEnum):
    SETTLE = 0  # still in SLIDE: going to the stance at standstill
    WALK = 1  # the policy acts
    STOP = 2  # the policy, commanded to stand, before the hand-back
    HANDBACK = 3  # the stance, wheels braked; then SLIDE


@dataclass(frozen=True)
class SettleSettings:
    """SLIDE → WALK: the stance at standstill before the policy starts."""

    min_s: float = 1.0  # [s] at least this long in the stance before the policy starts
    max_s: float = 6.0  # [s] give up (stay in SLIDE) when not still by then
    rate_rad_s: float = 0.15  # pitch rate under which the pendulum counts as still
    speed_m_s: float = 0.05  # forward speed under which the robot counts as stopped


@dataclass(frozen=True)
class StopSettings:
    """WALK → SLIDE: the policy at a zero command, then the hand-back to the LQR; and the fall."""

    min_s: float = 0.6  # [s] the policy at a zero command before the hand-back
    max_s: float = 3.0  # [s] hand back by then even if the base never was still
    handback_rate_rad_s: float = 0.3  # roll and pitch rate under which the base counts as still
    handback_tilt_rad: float = math.radians(4.0)  # and tilt
    handback_s: float = 0.1  # [s] stance, wheels braked, before the LQR
    fall_tilt_rad: float = math.radians(45.0)  # tilt beyond which WALK has fallen


@dataclass(frozen=True)
class HeadingLoopSettings:
    """The heading hold around the walking policy: a PI on the IMU's yaw → yaw-rate command."""

    kp: float = 0.5  # [1/s] heading error → yaw-rate command to the policy
    ki: float = 0.1  # [1/s²] its integral (the policy's own yaw drift)
    max_rate_rad_s: float = 0.25  # the most it adds to the commanded yaw rate
    max_error_rad: float = 0.5  # the reference waits for a base that lags it by more
    min_turn_rad_s: float = 0.05  # the heading hold acts walking forward or turning this fast


@dataclass(frozen=True)
class SpeedLoopSettings:
    """The forward-speed PI around the walking policy, on the leg odometry → speed command."""

    kp: float = 0.5  # forward speed error [m/s] → speed command [m/s]
    ki: float = 0.5  # [1/s] its integral (the policy walks slower than it is asked)
    min_m_s: float = 0.05  # the speed loop acts when asked at least this fast (forward)
    max_m_s: float = 0.15  # and adds at most this to the command, never reversing it


@dataclass(frozen=True)
class StopHoldSettings:
    """Stopped after walking: a PI asks the policy back against its forward drift."""

    kp: float = 1.0  # forward speed [m/s] → speed command [m/s]
    ki: float = 0.5  # [1/s] its integral (the displacement since the hold began)
    max_m_s: float = 0.15  # the most it asks, either way
    after_s: float = 1.0  # [s] from the stop (asked back at once, while still going forward, the base tips forward)


@dataclass(frozen=True)
class SidewaysSettings:
    """The sideways policy's hand-over: which commands are sideways, and what it is asked."""

    min_m_s: float = 0.03  # a command is sideways (for a sideways policy) from this lateral speed,
    max_other: float = 0.03  # with forward speed [m/s] and yaw rate [rad/s] under this
    ramp_s: float = 1.0  # [s] the sideways policy's lateral command ramps up over this after it takes over
    gain: float = 1.2  # the lateral speed asked of it: the teleop's times this (it walks slower than
    # asked), at most the fastest it was trained on, never less than the teleop's


@dataclass(frozen=True)
class WheelSettings:
    """The braked wheels' part around the walking policy (:func:`walk_settings`)."""

    heading: bool = True  # the wheels hold the heading too while the walking policy's loops act
    heading_ki: float = 0.2  # [1/s²] that hold's integral (its kp: WheelHeadingHold's, 1 /s)
    heading_max_rad_s: float = 0.5  # the most yaw rate it asks of the wheels
    after_s: float = 2.0  # [s] of the loops acting before the wheels join them
    ramp_s: float = 1.5  # [s] over which their authority then ramps in from nothing
    speed_m_s: float = 0.05  # the most the wheels' speed hold rolls them [m/s]:
    roll: bool = True  # walking forward, where the policy walks slower than asked (assist)
    against: bool = False  # and against the command where it walks faster (rolling the feet
    # back under a base falling forward tips it over faster)
    stop_hold: bool = True  # and stopped after walking, against the drift (with the hold, after hold.after_s)


@dataclass(frozen=True)
class WalkSettings:
    """The WALK mode's settings, by concern (the controller's ``ControllerSettings.walk``)."""

    settle: SettleSettings = field(default_factory=SettleSettings)
    stop: StopSettings = field(default_factory=StopSettings)
    heading: HeadingLoopSettings = field(default_factory=HeadingLoopSettings)
    speed: SpeedLoopSettings = field(default_factory=SpeedLoopSettings)
    hold: StopHoldSettings = field(default_factory=StopHoldSettings)
    sideways: SidewaysSettings = field(default_factory=SidewaysSettings)
    wheels: WheelSettings = field(default_factory=WheelSettings)


WALK_WHEELS = ("assist", "steer", "braked")
WALK_WHEELS_DEFAULT = "assist"


def walk_settings(wheels: str = WALK_WHEELS_DEFAULT) -> WalkSettings:
    """The WALK settings for the braked wheels' part around the walking policy: ``"assist"`` (the
    default), walking forward they hold the policy's heading reference and roll forward, at most
    ``wheels.speed_m_s``, where the policy walks slower than asked, and stopped after walking
    they roll back against its drift, at most that fast; ``"steer"``, they do not roll forward;
    ``"braked"``, they stay braked, as the policy was trained."""
    base = WalkSettings()
    if wheels == "assist":
        return base
    if wheels == "steer":
        return replace(base, wheels=replace(base.wheels, roll=False))
    if wheels == "braked":
        return replace(base, wheels=replace(base.wheels, heading=False, speed_m_s=0.0, stop_hold=False))
    raise ValueError(f"walk wheels {wheels!r}: expected one of {', '.join(WALK_WHEELS)}")


class LegOdometry:
    """The base's velocity over the ground while walking, from the IMU and the encoders.

    A wheel on the ground rolls, so its centre moves at ``ω_wheel × (c − p_contact)``
    (``ω_wheel`` absolute: encoder, leg joints and base rates), and the base at that less the
    centre's velocity relative to the base (Pinocchio, the base placed at the origin turning at
    the gyro's rate). Each policy step gives one such estimate per wheel on the ground (the lower
    one; both when within ``double_m`` of each other); the velocity is their median over a gait
    period, in the heading frame: (forward, left) [m/s]. The median, not the mean: a braked wheel
    that touches down or is pushed over spins for a step or two, and its estimates then, far from
    the base's speed and all of one sign, would bias a mean; the median leaves them out."""

    def __init__(self, robot: RobotModel, window_s: float = GAIT_PERIOD_S, double_m: float = 0.003):
        self.robot = robot
        self.data = robot.model.createData()  # its own: the controller's estimator keeps robot.data
        self._base_r_imu = robot.imu_placement().rotation.copy()
        self._wheels = [(leg.wheel_center_frame_id, leg.wheel_joint_id) for leg in robot.legs.values()]
        self.double_m = double_m
        self._window: deque[list] = deque(maxlen=max(1, round(window_s / POLICY_DT_S)))
        self.velocity = np.zeros(2)  # the last median, heading frame [m/s]

    def reset(self) -> None:
        self._window.clear()
        self.velocity = np.zeros(2)

    @property
    def full(self) -> bool:
        """Whether a whole gait period is in the median (before it, the speed loops wait)."""
        return len(self._window) == self._window.maxlen

    def update(self, quat_wxyz, gyro, q, dq) -> np.ndarray:
        robot, model, data = self.robot, self.robot.model, self.data
        r_base = quat_wxyz_to_matrix(np.asarray(quat_wxyz, float)) @ self._base_r_imu.T
        omega = self._base_r_imu @ np.asarray(gyro, float)
        pin.forwardKinematics(model, data, robot.configuration(q), robot.velocity(dq, omega))
        up = r_base[2]  # the world's up axis in base axes
        rn = (robot.wheel_radius_m * up).tolist()
        psi = math.atan2(r_base[1, 0], r_base[0, 0])
        cos, sin = math.cos(psi), math.sin(psi)
        to_heading = (np.array([[cos, sin, 0.0], [-sin, cos, 0.0]]) @ r_base).tolist()
        heights, estimates = [], []
        for frame_id, joint_id in self._wheels:
            c = pin.updateFramePlacement(model, data, frame_id).translation
            v_rel = pin.getFrameVelocity(model, data, frame_id, _LWA).linear.tolist()
            w_abs = pin.getVelocity(model, data, joint_id, _LWA).angular.tolist()
            heights.append(float(up @ c))
            roll = cross(w_abs, rn)  # the centre's velocity over the ground, base axes
            v = [roll[i] - v_rel[i] for i in range(3)]  # the base's
            estimates.append(tuple(sum(row[i] * v[i] for i in range(3)) for row in to_heading))
        low = min(heights)
        self._window.append([v for h, v in zip(heights, estimates) if h - low <= self.double_m])
        self.velocity = np.median(np.array([v for step in self._window for v in step]), axis=0)
        return self.velocity


_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class Walker:
    """One walk: from the SLIDE it starts in, through the policy, back to SLIDE."""

    def __init__(self, robot: RobotModel, policy: MlpPolicy, settings: WalkSettings | None = None,
                 stance: PoseCommand | None = None, sideways: MlpPolicy | None = None):
        """``stance``: :func:`stance_pose` of ``robot``, when the caller has it (it costs an IK set-up);
        ``sideways``: the configuration's sideways policy, if it has one (its reference gait's lift
        and stride must be the walking policy's; each runs at its own gait period, ``gait_period_s``
        in its metadata, on a shared clock counted in gait cycles, so a handover between two swings
        lands between two swings of the other)."""
        self.robot = robot
        if sideways is not None:
            for key in ("swing_lift_m", "stride"):
                if sideways.meta.get(key) != policy.meta.get(key):
                    raise ValueError(f"the sideways policy's {key} {sideways.meta.get(key)!r} is not the walking "
                                     f"policy's {policy.meta.get(key)!r}: they share one reference gait")
        self.policies = {"walk": policy, "sideways": sideways}
        self.active = "walk"  # the policy acting now
        self.mirrored = False  # whether it acts on the robot's mirror image (see mirrored_side)
        self.handovers = 0  # changes between the walking and the sideways policy, or of its side
        self.handover_t = 0.0  # policy_t at the last handover
        # The side a sideways policy walks to as the mirror image of its gait to the other side
        # (``mirrored_side`` in its metadata: it walks the other way better, or was trained only that way).
        self.mirrored_side = (sideways.meta.get("mirrored_side") if sideways is not None else None)
        if self.mirrored_side not in (None, "left", "right"):
            raise PolicyFileError(f"the sideways policy's mirrored_side {self.mirrored_side!r}: expected 'left' or 'right'")
        self.mirror = RobotMirror(robot) if self.mirrored_side is not None else None
        self.settings = settings or WalkSettings()
        self.joints = LegJoints.for_robot(robot)
        self.q_stand = stand_pose(robot)
        # each policy with the leg gains it was trained with (its metadata's, else the default)
        self._gains = {role: walk_gains(robot, self.joints, p.meta) for role, p in self.policies.items() if p is not None}
        # the policies trained with the wheels holding their heading (the hold starts afresh at each handover)
        self._wheel_held = {role: p is not None and bool(p.meta.get("wheel_heading_hold", False))
                            for role, p in self.policies.items()}
        self.wheel_heading = WheelHeadingHold(robot) if any(self._wheel_held.values()) else None
        st = self.settings
        self.forward_heading = (WheelHeadingHold(robot, ki=st.wheels.heading_ki,
                                                 max_rate_rad_s=st.wheels.heading_max_rad_s)
                                if st.wheels.heading else None)
        self._speed_held = {role: p is not None and bool(p.meta.get("wheel_speed_hold", False))
                            for role, p in self.policies.items()}
        self.wheel_speed = WheelSpeedHold(robot) if any(self._speed_held.values()) else None
        self.forward_speed = (WheelSpeedHold(robot, max_m_s=st.wheels.speed_m_s)
                              if st.wheels.speed_m_s > 0.0 else None)
        self.lower, self.upper = robot.lower_rad, robot.upper_rad
        self.stance = stance or stance_pose(robot)
        self.lift_m = float(policy.meta.get("swing_lift_m", 0.0))  # the reference gait it was trained with
        self.stride = bool(policy.meta.get("stride", False))
        # each policy's sideways stride in the reference (the shared gait clock, its own width)
        self._lateral_gain = {role: lateral_stride_gain(p.meta) for role, p in self.policies.items() if p is not None}
        # and its gait period [s] (PolicyFileError for one that is not a whole number of steps a half)
        self._period = {role: gait_period(p.meta) for role, p in self.policies.items() if p is not None}
        # the fastest the sideways policy was trained to walk, the most it is asked [m/s]
        self._sideways_fastest = fastest_lateral_m_s(sideways.meta) if sideways is not None else 0.0
        # The speed and heading loops of _track, for a policy checked with them through the
        # processes (its file's metadata says so).
        self.loops = bool(policy.meta.get("tracking_loops", False))
        self.phase = WalkPhase.SETTLE
        self.t_phase = 0.0
        self.still_since: float | None = None
        self.wheel_hold = np.zeros(2)
        self.last_action = np.zeros(ACTION_SIZE)
        self.q_des = self.q_stand.copy()
        self.policy_t = 0.0  # [s] of policy steps since the policy started
        self.gait_cycles = 0.0  # the gait clock [periods]: the active policy's phase time is this × its period
        self.next_policy_t = 0.0
        self.evaluations = 0
        self.odometry = LegOdometry(robot)
        self.policy_command = np.zeros(3)  # what the policy was last asked (forward, left m/s, yaw rad/s)
        self.heading_ref: float | None = None  # [rad] where the heading hold points the base
        st = self.settings
        self._speed = PI(st.speed.kp, st.speed.ki, *COMMAND_RANGE[0])
        self._heading = PI(st.heading.kp, st.heading.ki, *COMMAND_RANGE[2])
        self._hold = PI(st.hold.kp, st.hold.ki, -st.hold.max_m_s, st.hold.max_m_s)
        self._walked = False  # a forward speed or a turn was asked in WALK since the last standstill command
        self._forward_held = False  # the wheels hold the walking policy's heading (wheels.heading)
        self._stop_held = False  # stopped after walking, the wheels roll back against the drift (wheels.stop_hold)
        self._stop_since: float | None = None  # policy_t when stopped after walking
        self._loops_since: float | None = None  # policy_t when the loops began to act

    def begin(self, t_s: float, pose: PoseCommand, speed_m_s: float, yaw_rate_rad_s: float) -> None:
        """Starts settling from the SLIDE command in force (``pose``, speeds)."""
        self.phase, self.t_phase, self.still_since = WalkPhase.SETTLE, t_s, None
        self._from = (pose, speed_m_s, yaw_rate_rad_s)

    def settle_command(self, t_s: float) -> tuple[PoseCommand, float, float]:
        """The SLIDE command while settling: from the one in force to the stance at standstill,
        linearly over ``settle.min_s``."""
        pose, speed, yaw_rate = self._from
        a = min(1.0, max(0.0, (t_s - self.t_phase) / self.settings.settle.min_s))
        b = 1.0 - a
        return pose.towards(self.stance, a), b * speed, b * yaw_rate

    def settled(self, t_s: float, pitch_rate_rad_s: float, speed_m_s: float) -> bool | None:
        """In SETTLE: True when the policy may start, None to keep settling, False to give up."""
        s = self.settings
        still = abs(pitch_rate_rad_s) < s.settle.rate_rad_s and abs(speed_m_s) < s.settle.speed_m_s
        if not still:
            self.still_since = None
        elif self.still_since is None:
            self.still_since = t_s
        if self.still_since is not None and t_s - self.t_phase >= s.settle.min_s and t_s - self.still_since >= 0.3:
            return True
        return False if t_s - self.t_phase > s.settle.max_s else None

    def start_policy(self, t_s: float, q: np.ndarray) -> None:
        self.phase, self.t_phase = WalkPhase.WALK, t_s
        self.wheel_hold = np.asarray(q, float)[self.joints.wheels].copy()
        self.last_action = np.zeros(ACTION_SIZE)
        self.policy_t, self.gait_cycles, self.next_policy_t = 0.0, 0.0, t_s
        self.q_des = np.asarray(q, float).copy()
        self.odometry.reset()

    def stop(self, t_s: float) -> None:
        if self.phase == WalkPhase.WALK:
            self.phase, self.t_phase = WalkPhase.STOP, t_s

    def tick(self, t_s: float, quat_wxyz, gyro, q, dq, command) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_des, kp, kd) for all ten joints while the policy acts (WALK, STOP, HANDBACK)."""
        s = self.settings
        due = t_s >= self.next_policy_t - 1e-6
        if self.phase == WalkPhase.STOP and t_s - self.t_phase >= s.stop.min_s and due and self._double_support() \
                and (self._still(quat_wxyz, gyro) or t_s - self.t_phase >= s.stop.max_s):
            self.phase, self.t_phase = WalkPhase.HANDBACK, t_s
        if self.phase == WalkPhase.HANDBACK:
            q_des = self.q_stand.copy()
            q_des[self.joints.wheels] = np.asarray(q, float)[self.joints.wheels]  # braked where they are
        else:
            if due:
                cmd = np.zeros(3) if self.phase == WalkPhase.STOP else np.clip(command, COMMAND_RANGE[:, 0],
                                                                                COMMAND_RANGE[:, 1])
                self._choose(cmd)
                asked_speed = float(cmd[0])
                if self.active == "walk":
                    cmd = self._track(cmd, quat_wxyz, gyro, q, dq)
                else:
                    cmd = self._sideways_command(cmd, quat_wxyz, gyro, q, dq)
                period = self._period[self.active]
                phase_t = self.gait_cycles * period
                obs = observation(self.joints, self.q_stand, self.wheel_hold, quat_wxyz, gyro, q, dq, self.last_action,
                                  cmd, phase_t, period)
                if self.mirrored:  # the policy on the mirror image; its action mirrored back
                    action = np.clip(self.mirror.action(self.policies[self.active](self.mirror.observation(obs))), -1.0, 1.0)
                else:
                    action = np.clip(self.policies[self.active](obs), -1.0, 1.0)
                if self._wheel_held[self.active]:  # as in training: after the observation, before the targets
                    self.wheel_hold = self.wheel_hold + self.wheel_heading.update(quat_wxyz, float(cmd[2]), POLICY_DT_S)
                elif self._forward_held and self.active == "walk":  # the loops act: the wheels hold the heading too,
                    self.wheel_hold = self.wheel_hold + self._forward_authority() * self.forward_heading.update(
                        quat_wxyz, 0.0, POLICY_DT_S, reference=self.heading_ref)  # the policy's reference
                if self.active == "walk" and self.forward_speed is not None and self.odometry.full and (
                        self._stop_held or self._forward_held and s.wheels.roll
                        and abs(asked_speed) >= s.speed.min_m_s):
                    authority = 1.0 if self._stop_held else self._forward_authority()
                    self.wheel_hold = self.wheel_hold + authority * self.forward_speed.update(
                        float(self.odometry.velocity[0]), asked_speed, POLICY_DT_S,
                        against=self._stop_held or s.wheels.against)
                if self._speed_held[self.active] and self.odometry.full:
                    self.wheel_hold = self.wheel_hold + self.wheel_speed.update(float(self.odometry.velocity[0]),
                                                                                float(cmd[0]), POLICY_DT_S)
                self.q_des = joint_targets(self.joints, self.q_stand, self.wheel_hold, self.lower, self.upper, action,
                                           reference_offsets(self.joints, phase_t, self.lift_m,
                                                             cmd if self.stride else None,
                                                             self._lateral_gain[self.active], period))
                self.last_action = action
                self.policy_t += POLICY_DT_S
                self.gait_cycles += POLICY_DT_S / period
                self.next_policy_t += POLICY_DT_S
                if t_s > self.next_policy_t:  # states were missed: keep the rate, do not catch up
                    self.next_policy_t = t_s + POLICY_DT_S
                self.evaluations += 1
            q_des = self.q_des.copy()
        kp, kd = self._gains[self.active]
        return q_des, kp, kd

    def _forward_authority(self) -> float:
        """The share of their holds' increments the wheels get walking forward: from 0 when they
        join the loops (``wheels.after_s``) to 1 over ``wheels.ramp_s``."""
        ramp = self.settings.wheels.ramp_s
        into = self.policy_t - self._loops_since - self.settings.wheels.after_s
        return 1.0 if ramp <= 0.0 else min(1.0, max(0.0, into / ramp))

    def _choose(self, cmd: np.ndarray) -> None:
        """The policy for the command ``cmd`` (clipped; zero when stopping): the sideways one, where
        there is one, for a sideways command while walking (on the mirror image to its
        ``mirrored_side``), else the walking one; a change only between two swings. A zero
        command leaves the sideways policy acting, on its side: it stands where it walked and
        keeps the stop before the hand-back (it was trained with a zero command in a fifth of its
        commands; the walking policy taking over from its sideways gait at a stop risks a fall)."""
        s = self.settings
        no_other = abs(float(cmd[0])) < s.sideways.max_other and abs(float(cmd[2])) < s.sideways.max_other
        lateral = abs(float(cmd[1])) >= s.sideways.min_m_s
        if no_other and not lateral and self.active == "sideways":
            return  # it stops where it walked, on the same side
        sideways = self.policies["sideways"] is not None and self.phase == WalkPhase.WALK and lateral and no_other
        want = "sideways" if sideways else "walk"
        mirrored = sideways and self.mirrored_side == ("left" if float(cmd[1]) > 0.0 else "right")
        if (want, mirrored) != (self.active, self.mirrored) and self._double_support():
            self.active, self.mirrored = want, mirrored
            self.handovers += 1
            self.handover_t = self.policy_t
            # the loops start afresh (the sideways policy's heading hold from the heading then)
            self.heading_ref, self._heading.integral, self._speed.integral = None, 0.0, 0.0
            self._forward_held, self._loops_since = False, None
            if self.wheel_heading is not None:
                self.wheel_heading.reset()
            if self.wheel_speed is not None:
                self.wheel_speed.reset()

    def _track(self, cmd: np.ndarray, quat_wxyz, gyro, q, dq) -> np.ndarray:
        """The command asked of the policy, still in its trained range: the teleop's, with
        loops closed around the policy while no lateral speed is asked.

        - **Forward speed**, PI on :class:`LegOdometry`'s, while a forward speed is asked: the
          policy walks slower than it is asked. It adds at most ``speed.max_m_s`` and never
          reverses the command.
        - **Heading**, PI on the IMU's yaw; its reference is the heading when the loops start
          (a forward speed or a yaw rate asked), turned at the commanded yaw rate: the policy
          drifts on its own.

        - **Stopped after walking** (a zero command in WALK after a forward speed or a turn), a
          PI on the odometry's forward speed asks the policy back against its drift, at most
          ``hold.max_m_s`` either way. Not while it steps in place before walking: there the
          policy is asked what it was trained on.

        Otherwise (stepping in place before walking, the stop before the hand-back, walking
        sideways) no loop acts.

        Walking sideways the policy turns as it goes (its lateral gait is also a turn): holding
        the heading against it (or a lateral speed PI) cuts the distance it walks sideways, so
        both loops leave a lateral command alone. A policy without ``tracking_loops`` gets the
        command unchanged."""
        s, dt = self.settings, POLICY_DT_S
        out = np.array(cmd, float)
        if not self.loops:
            if self._speed_held["walk"]:
                self.odometry.update(quat_wxyz, gyro, q, dq)
            self.policy_command = out
            return out
        v = self.odometry.update(quat_wxyz, gyro, q, dq)
        heading = heading_of(quat_wxyz)
        c = float(cmd[0])
        moving = abs(c) >= s.speed.min_m_s or abs(float(cmd[2])) >= s.heading.min_turn_rad_s
        sideways = abs(cmd[1]) >= s.speed.min_m_s
        if self.phase != WalkPhase.WALK or sideways:
            self._walked = False
        elif moving:
            self._walked = True
        self._stop_held = False
        if self._walked and not moving:
            if self._stop_since is None:
                self._stop_since = self.policy_t
            # stopped after walking, once the policy has had time to stop: back against the forward drift
            if self.odometry.full and self.policy_t - self._stop_since >= s.hold.after_s - 1e-9:
                out[0] = self._hold(-float(v[0]), dt, base=float(cmd[0]))
                self._stop_held = s.wheels.stop_hold  # the wheels too
        else:
            self._hold.integral = 0.0
            self._stop_since = None
        if self.phase != WalkPhase.WALK or not moving or sideways:
            # standing, stopping or sideways: the policy as trained; the loops start afresh
            self.heading_ref, self._heading.integral, self._speed.integral = None, 0.0, 0.0
            self._loops_since = None
            if self._forward_held:  # the wheels' holds start afresh too
                self.forward_heading.reset()
                if self.forward_speed is not None:
                    self.forward_speed.reset()
                self._forward_held = False
            self.policy_command = out
            return out
        if self._loops_since is None:
            self._loops_since = self.policy_t
        # the wheels join once the policy has been walking a while, not as it starts to walk
        self._forward_held = s.wheels.heading and self.policy_t - self._loops_since >= s.wheels.after_s - 1e-9
        if self.odometry.full and abs(c) >= s.speed.min_m_s:
            lo, hi = COMMAND_RANGE[0]
            bound = s.speed.max_m_s
            self._speed.lo, self._speed.hi = (0.0, min(hi, c + bound)) if c > 0 else (max(lo, c - bound), 0.0)
            out[0] = self._speed(c - v[0], dt, base=c)
        out[2] = self._hold_heading(float(cmd[2]), heading, s.heading.max_rate_rad_s)
        self.policy_command = out
        return out

    def _sideways_command(self, cmd: np.ndarray, quat_wxyz, gyro, q, dq) -> np.ndarray:
        """The command asked of the sideways policy: the teleop's, its lateral speed ``sideways.gain``
        times the teleop's (at most the fastest of its ``lateral_speed_m_s`` in training) and ramped in over
        ``sideways.ramp_s`` from the handover (asked the full speed at once, its gait meets the
        walking policy's last steps with a lurch), with the heading held where
        the policy was trained to follow a yaw rate while walking sideways (``lateral_yaw_rad_s``
        in its metadata: the authority of the hold); a policy trained without turning gets it
        unchanged (it cannot see its heading, only its yaw rate), and so does one whose heading the
        wheels hold (``wheel_heading_hold``)."""
        if self.loops or self._speed_held["sideways"]:
            self.odometry.update(quat_wxyz, gyro, q, dq)  # its window current for the hand-back and the speed hold
        out = np.array(cmd, float)
        # asked more than the teleop's (it walks slower than asked), at most as fast as it was trained
        asked = min(abs(out[1]) * self.settings.sideways.gain, max(abs(out[1]), self._sideways_fastest))
        out[1] = math.copysign(asked, out[1])
        ramp = self.settings.sideways.ramp_s
        if ramp > 0.0:
            out[1] *= min(1.0, (self.policy_t - self.handover_t) / ramp)
        authority = float(self.policies["sideways"].meta.get("lateral_yaw_rad_s", 0.0))
        if authority > 0.0 and not self._wheel_held["sideways"]:
            out[2] = self._hold_heading(float(cmd[2]), heading_of(quat_wxyz),
                                        min(authority, self.settings.heading.max_rate_rad_s))
        self.policy_command = out
        return out

    def _hold_heading(self, yaw_rate: float, heading: float, bound: float) -> float:
        """The yaw rate asked of the policy: ``yaw_rate`` (the teleop's) plus the heading PI's
        correction, at most ``bound`` either way; the reference is the heading when the hold
        starts, turned at ``yaw_rate``."""
        s, dt = self.settings, POLICY_DT_S
        if self.heading_ref is None:
            self.heading_ref = heading
        self.heading_ref += yaw_rate * dt  # turned at the commanded rate
        error = (self.heading_ref - heading + math.pi) % (2.0 * math.pi) - math.pi
        if abs(error) > s.heading.max_error_rad:  # the reference waits for a base lagging it
            error = math.copysign(s.heading.max_error_rad, error)
            self.heading_ref = heading + error
        lo, hi = COMMAND_RANGE[2]
        self._heading.lo, self._heading.hi = max(lo, yaw_rate - bound), min(hi, yaw_rate + bound)
        return self._heading(error, dt, base=yaw_rate)

    def _still(self, quat_wxyz, gyro) -> bool:
        """Whether the base is level and not rocking: the LQR is handed a pendulum near rest."""
        s = self.settings
        cos_tilt = -gravity_in_base(quat_wxyz)[2]
        return cos_tilt > math.cos(s.stop.handback_tilt_rad) and max(abs(float(gyro[0])), abs(float(gyro[1]))) < s.stop.handback_rate_rad_s

    def _double_support(self) -> bool:
        """Whether the reference gait is between two swings (always, without a reference): the
        policy step now due would start a swing, so the last one has just touched down."""
        if self.lift_m <= 0.0:
            return True
        into = self.gait_cycles % 0.5
        tol = 0.5 * POLICY_DT_S / self._period[self.active]  # half a step of the active clock
        return into < tol or 0.5 - into < tol

    def handed_back(self, t_s: float) -> bool:
        return self.phase == WalkPhase.HANDBACK and t_s - self.t_phase >= self.settings.stop.handback_s


def stance_pose(robot: RobotModel) -> PoseCommand:
    """The SLIDE pose of the walking stance: the base at the height the standing pose puts it,
    level, the legs together."""
    from whleaper.control.ik import LegIK
    q = stand_pose(robot)
    legs = np.concatenate([q[robot.legs[s].pose_idx] for s in ("left", "right")])
    centres = LegIK(robot).forward(legs)
    return PoseCommand(base_height_m=float(-min(c[0][2] for c in centres.values()) + robot.wheel_radius_m))
