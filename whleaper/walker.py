"""WALK mode: the trained walking policy inside the 1 kHz controller, and the switches between
sliding and walking.

SLIDE → WALK goes through a safe intermediate pose: the LQR keeps balancing while the teleop's pose
and speeds are replaced by the walking stance (the standing pose the policy acts around, hips
neutral, legs together) at standstill; once the pendulum is still there (``settle``), the wheels
are braked and the policy takes over (its wheel targets stay within a radian of the braked
angle: ankles, not drive). WALK → SLIDE: the policy is commanded to stand for
``stop_s`` (it steps in place) and until its reference gait is between two swings (both feet
down) with the base level and not rocking (at most ``stop_max_s``: the LQR catches a pendulum
near rest), then the legs are brought to the stance with the wheels braked for ``handback_s`` and the
LQR takes over, its references from the first estimate.

The policy runs every :data:`whleaper.walking.POLICY_DECIMATION` ticks (50 Hz) on the observation
of :func:`whleaper.walking.observation`; between two evaluations the leg targets hold. Its joint
targets are clamped to the joint ranges here and, like every command, by the robot side's limits.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from .ik import PoseCommand
from .model import RobotModel
from .walking import (ACTION_SIZE, COMMAND_RANGE, GAIT_PERIOD_S, POLICY_DT_S, LegJoints, MlpPolicy, gravity_in_base,
                      joint_targets, observation, reference_offsets, stand_pose, walk_gains)


class WalkPhase(enum.IntEnum):
    SETTLE = 0  # still in SLIDE: going to the stance at standstill
    WALK = 1  # the policy acts
    STOP = 2  # the policy, commanded to stand, before the hand-back
    HANDBACK = 3  # the stance, wheels braked; then SLIDE


@dataclass(frozen=True)
class WalkSettings:
    settle_min_s: float = 1.0  # [s] at least this long in the stance before the policy starts
    settle_max_s: float = 6.0  # [s] give up (stay in SLIDE) when not still by then
    settle_rate_rad_s: float = 0.15  # pitch rate under which the pendulum counts as still
    settle_speed_m_s: float = 0.05  # forward speed under which the robot counts as stopped
    stop_s: float = 0.6  # [s] the policy at a zero command before the hand-back
    stop_max_s: float = 3.0  # [s] hand back by then even if the base never was still
    handback_rate_rad_s: float = 0.3  # roll and pitch rate under which the base counts as still
    handback_tilt_rad: float = math.radians(4.0)  # and tilt
    handback_s: float = 0.1  # [s] stance, wheels braked, before the LQR
    fall_tilt_rad: float = math.radians(45.0)  # tilt beyond which WALK has fallen


class Walker:
    """One walk: from the SLIDE it starts in, through the policy, back to SLIDE."""

    def __init__(self, robot: RobotModel, policy: MlpPolicy, settings: WalkSettings | None = None,
                 stance: PoseCommand | None = None):
        """``stance``: :func:`stance_pose` of ``robot``, when the caller has it (it costs an IK set-up)."""
        self.robot, self.policy = robot, policy
        self.settings = settings or WalkSettings()
        self.joints = LegJoints.for_robot(robot)
        self.q_stand = stand_pose(robot)
        self.kp, self.kd = walk_gains(robot, self.joints)
        self.lower, self.upper = robot.lower_rad, robot.upper_rad
        self.stance = stance or stance_pose(robot)
        self.lift_m = float(policy.meta.get("swing_lift_m", 0.0))  # the reference gait it was trained with
        self.stride = bool(policy.meta.get("stride", False))
        self.phase = WalkPhase.SETTLE
        self.t_phase = 0.0
        self.still_since: float | None = None
        self.wheel_hold = np.zeros(2)
        self.last_action = np.zeros(ACTION_SIZE)
        self.q_des = self.q_stand.copy()
        self.policy_t = 0.0
        self.next_policy_t = 0.0
        self.evaluations = 0

    def begin(self, t_s: float, pose: PoseCommand, speed_m_s: float, yaw_rate_rad_s: float) -> None:
        """Starts settling from the SLIDE command in force (``pose``, speeds)."""
        self.phase, self.t_phase, self.still_since = WalkPhase.SETTLE, t_s, None
        self._from = (pose, speed_m_s, yaw_rate_rad_s)

    def settle_command(self, t_s: float) -> tuple[PoseCommand, float, float]:
        """The SLIDE command while settling: from the one in force to the stance at standstill,
        linearly over ``settle_min_s``."""
        pose, speed, yaw_rate = self._from
        a = min(1.0, max(0.0, (t_s - self.t_phase) / self.settings.settle_min_s))
        b = 1.0 - a
        st = self.stance
        mixed = PoseCommand(b * pose.base_height_m + a * st.base_height_m, b * pose.base_roll_rad, b * pose.leg_split_m,
                            b * pose.wheel_heading_rad, b * pose.base_twist_rad, b * pose.wheel_forward_m,
                            b * pose.wheel_toe_rad)
        return mixed, b * speed, b * yaw_rate

    def settled(self, t_s: float, pitch_rate_rad_s: float, speed_m_s: float) -> bool | None:
        """In SETTLE: True when the policy may start, None to keep settling, False to give up."""
        s = self.settings
        still = abs(pitch_rate_rad_s) < s.settle_rate_rad_s and abs(speed_m_s) < s.settle_speed_m_s
        if not still:
            self.still_since = None
        elif self.still_since is None:
            self.still_since = t_s
        if self.still_since is not None and t_s - self.t_phase >= s.settle_min_s and t_s - self.still_since >= 0.3:
            return True
        return False if t_s - self.t_phase > s.settle_max_s else None

    def start_policy(self, t_s: float, q: np.ndarray) -> None:
        self.phase, self.t_phase = WalkPhase.WALK, t_s
        self.wheel_hold = np.asarray(q, float)[self.joints.wheels].copy()
        self.last_action = np.zeros(ACTION_SIZE)
        self.policy_t, self.next_policy_t = 0.0, t_s
        self.q_des = np.asarray(q, float).copy()

    def stop(self, t_s: float) -> None:
        if self.phase == WalkPhase.WALK:
            self.phase, self.t_phase = WalkPhase.STOP, t_s

    def tick(self, t_s: float, quat_wxyz, gyro, q, dq, command) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_des, kp, kd) for all ten joints while the policy acts (WALK, STOP, HANDBACK)."""
        s = self.settings
        due = t_s >= self.next_policy_t - 1e-6
        if self.phase == WalkPhase.STOP and t_s - self.t_phase >= s.stop_s and due and self._double_support() \
                and (self._still(quat_wxyz, gyro) or t_s - self.t_phase >= s.stop_max_s):
            self.phase, self.t_phase = WalkPhase.HANDBACK, t_s
        if self.phase == WalkPhase.HANDBACK:
            q_des = self.q_stand.copy()
            q_des[self.joints.wheels] = np.asarray(q, float)[self.joints.wheels]  # braked where they are
        else:
            if due:
                cmd = np.zeros(3) if self.phase == WalkPhase.STOP else np.clip(command, COMMAND_RANGE[:, 0],
                                                                                COMMAND_RANGE[:, 1])
                obs = observation(self.joints, self.q_stand, self.wheel_hold, quat_wxyz, gyro, q, dq, self.last_action,
                                  cmd, self.policy_t)
                action = np.clip(self.policy(obs), -1.0, 1.0)
                self.q_des = joint_targets(self.joints, self.q_stand, self.wheel_hold, self.lower, self.upper, action,
                                           reference_offsets(self.joints, self.policy_t, self.lift_m,
                                                             cmd if self.stride else None))
                self.last_action = action
                self.policy_t += POLICY_DT_S
                self.next_policy_t += POLICY_DT_S
                if t_s > self.next_policy_t:  # states were missed: keep the rate, do not catch up
                    self.next_policy_t = t_s + POLICY_DT_S
                self.evaluations += 1
            q_des = self.q_des.copy()
        return q_des, self.kp, self.kd

    def _still(self, quat_wxyz, gyro) -> bool:
        """Whether the base is level and not rocking: the LQR is handed a pendulum near rest."""
        s = self.settings
        cos_tilt = -gravity_in_base(quat_wxyz)[2]
        return cos_tilt > math.cos(s.handback_tilt_rad) and max(abs(float(gyro[0])), abs(float(gyro[1]))) < s.handback_rate_rad_s

    def _double_support(self) -> bool:
        """Whether the reference gait is between two swings (always, without a reference): the
        policy step now due would start a swing, so the last one has just touched down."""
        if self.lift_m <= 0.0:
            return True
        half = 0.5 * GAIT_PERIOD_S
        into = self.policy_t % half
        return into < 0.5 * POLICY_DT_S or half - into < 0.5 * POLICY_DT_S

    def handed_back(self, t_s: float) -> bool:
        return self.phase == WalkPhase.HANDBACK and t_s - self.t_phase >= self.settings.handback_s


def stance_pose(robot: RobotModel) -> PoseCommand:
    """The SLIDE pose of the walking stance: the base at the height the standing pose puts it,
    level, the legs together."""
    from .ik import LegIK
    q = stand_pose(robot)
    legs = np.concatenate([q[robot.legs[s].pose_idx] for s in ("left", "right")])
    centres = LegIK(robot).forward(legs)
    return PoseCommand(base_height_m=float(-min(c[0][2] for c in centres.values()) + robot.wheel_radius_m))
