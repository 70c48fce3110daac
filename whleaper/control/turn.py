"""The turn posture: hard turns at speed (docs/control.md, "Turning at speed").

With the legs together (track ``d``, centre of mass ``h`` over the ground) the robot tips over its
outer wheel once the sideways acceleration ``a = v ψ̇`` passes ``g (d/2) / h`` (about 2.5 m/s² for
Whleaper), and on the nominal leg gains a coupled roll–yaw sway sets in at speed well before
that (the legs' PD springs let the body roll, the roll shifts the wheels' load, the load the
yaw): the drive envelope holds the legs-together turn to 0.76 m/s². A turn asked beyond it forms
the turn posture first:

- the legs spread to ``split_m`` and the base lowers to ``height_m``: the track doubles and the
  centre of mass drops by a quarter, the tip-over threshold grows almost three times, and the
  outer wheel leans into the turn. The wheels roll apart, toed out by at most ``toe_max_rad``
  (they cannot slide apart under the robot's weight at speed: the hip roll's torque is short of
  the friction), so the posture forms in ``form_s`` or ``0.5 split / (v tan toe_max)``, whichever
  is longer; at a standstill it holds where it is;
- the legs' PD gains grow ``stiffness`` times (the damping ``√stiffness`` times) with the
  posture: the body no longer rolls on its legs and the sway is gone;
- once formed, the sideways acceleration allowed is ``sideways_share`` of the formed posture's
  tip-over threshold (from the robot's model at that pose), and the yaw rate rises past the
  legs-together bound at most ``yaw_accel_rad_s2`` (a faster rise tips the robot in the
  transient that the steady turn holds). Until then the legs-together bound holds.

The posture forms while the turn asked is beyond the legs-together bound and returns once it is
below ``release_share`` of it (toed in, at ``close_share`` of the toe's rate); a turn within the
bound changes nothing. Pure computation on the command.

Experimental, off by default (``ControllerSettings.turn_posture``, ``whleaper controller
--turn-posture``): 2 m/s with 2 rad/s is held, but after the turn the legs close only part of
the way. Spread 0.24 m, the loaded hips hold the legs against their 18 N m and the toed-in wheels
roll together at a fraction of the rate their toe implies: driving on at 1 m/s for 3 s leaves
the track at about 0.40 m of 0.24 m, the hip rolls 8° out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from whleaper.control.ik import LegIK, PoseCommand
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.control.wip import GRAVITY
from whleaper.errors import ParameterError
from whleaper.model.robot import RobotModel, nominal_joint_positions


@dataclass(frozen=True)
class TurnSettings:
    height_m: float = 0.36  # the base this low …
    split_m: float = 0.24  # … and the legs this far apart when formed
    stiffness: float = 5.0  # the legs' kp times this when formed (kd times its square root)
    sideways_share: float = 0.6  # of the formed posture's tip-over threshold
    release_share: float = 0.8  # a turn asked below this share of the legs-together bound ends it
    form_s: float = 0.8  # λ from 0 to 1 in this time …
    return_s: float = 1.0  # … and back
    yaw_accel_rad_s2: float = 1.0  # the yaw rate's rise past the legs-together bound
    toe_max_rad: float = math.radians(4.5)  # the wheels toed out at most this much while they roll apart
    close_share: float = 0.4  # closing, λ falls this share of the toe's rate (the legs lag it, loaded)


@dataclass(frozen=True)
class TurnGeometry:
    """The formed posture's support and centre of mass, from the robot's model."""

    track_m: float  # [m] contact points apart
    com_height_m: float  # [m] centre of mass over the ground

    @classmethod
    def of_pose(cls, robot: RobotModel, pose: PoseCommand) -> TurnGeometry:
        q = nominal_joint_positions(robot)
        legs = np.concatenate([q[leg.pose_idx] for leg in robot.legs.values()])  # from the nominal bend
        for side, res in LegIK(robot, posture=legs).solve_pose(pose, q0=legs).items():
            if not res.reachable:
                raise ParameterError(f"the turn posture {pose}: the {side} leg cannot reach it "
                                             f"({res.position_error_m * 1e3:.0f} mm off)")
            q[robot.legs[side].pose_idx] = res.q
        p = equivalent_pendulum(robot, q, checked=True)
        return cls(p.wheel_track, robot.wheel_radius_m + p.l_p * p.m_p / (p.m_p + p.wheel_mass))

    def tip_m_s2(self, gravity_m_s2: float = GRAVITY) -> float:
        return gravity_m_s2 * 0.5 * self.track_m / self.com_height_m


class TurnPosture:
    """The turn posture of one controller. ``legs_together_m_s2``: the drive envelope's sideways
    bound with the legs together (the level's zero); ``geometry``: the formed posture's (None: from
    ``robot``'s model at ``settings``' height and split)."""

    def __init__(self, robot: RobotModel, legs_together_m_s2: float, settings: TurnSettings | None = None,
                 geometry: TurnGeometry | None = None):
        self.settings = s = settings or TurnSettings()
        self.geometry = geometry or TurnGeometry.of_pose(robot, PoseCommand(base_height_m=s.height_m, leg_split_m=s.split_m))
        self.a0 = legs_together_m_s2
        self.a_max = max(s.sideways_share * self.geometry.tip_m_s2(), self.a0)
        self.level = 0.0  # λ
        self.gain_scale = 1.0  # the legs' kp this tick, times the settings' (kd: its square root)
        self._yaw = 0.0  # the yaw rate allowed last tick
        self._forming = False  # the turn asked is beyond the legs-together bound (λ rises)
        self._pose: tuple[PoseCommand, float, float, PoseCommand] | None = None  # (asked, level, toe, formed) of last tick

    @property
    def active(self) -> bool:
        return self.level > 0.0

    def reset(self) -> None:
        self.level, self.gain_scale, self._yaw, self._pose, self._forming = 0.0, 1.0, 0.0, None, False

    def sideways_max_m_s2(self) -> float:
        """The sideways acceleration the posture holds now: the legs' until it is formed."""
        return self.a_max if self.level >= 1.0 else self.a0

    def step(self, dt: float, speed_m_s: float, yaw_rate_rad_s: float, pose: PoseCommand,
             rolling_m_s: float | None = None) -> tuple[float, PoseCommand, bool]:
        """``(yaw rate, pose, limited)`` of this tick for the turn asked (``speed_m_s``: the
        speed the turn is bounded at, ``yaw_rate_rad_s``: the yaw rate asked; ``rolling_m_s``:
        the speed the wheels roll at now, the estimate's, default ``speed_m_s``), ``limited``
        when the yaw rate is held below the one asked."""
        s = self.settings
        v = abs(speed_m_s)
        rolling = speed_m_s if rolling_m_s is None else rolling_m_s
        asked = v * abs(yaw_rate_rad_s)
        before = lv = self.level
        if asked > self.a0:
            self._forming = True
        elif asked < s.release_share * self.a0:
            self._forming = False
        target = 1.0 if self._forming else 0.0
        spread = max(pose.leg_split_m, s.split_m) - pose.leg_split_m
        # The wheels roll apart (toed out), they cannot slide apart: each wheel's sideways speed
        # 0.5 spread λ' stays within v tan(toe_max).
        # At a standstill the posture holds where it is, and goes on as the robot rolls again.
        roll_apart = abs(rolling) * math.tan(s.toe_max_rad) / (0.5 * spread) if spread > 1e-6 else math.inf
        if target != lv:
            up, down = min(1.0 / s.form_s, roll_apart), min(1.0 / s.return_s, s.close_share * roll_apart)
            lv += min(max(target - lv, -down * dt), up * dt)
        self.level = lv
        smooth = lv * lv * (3.0 - 2.0 * lv)  # the crouch starts and stops without a jolt
        self.gain_scale = 1.0 + (s.stiffness - 1.0) * (smooth if self._forming else min(1.0, 4.0 * lv))
        bound = self.a_max if lv >= 1.0 else self.a0  # past the legs' bound once formed
        yaw = yaw_rate_rad_s
        if v > 1e-6 and asked > bound:
            yaw = math.copysign(bound / v, yaw_rate_rad_s)
        legs_together = self.a0 / v if v > 1e-6 else math.inf
        prev = self._yaw
        if abs(yaw) > legs_together and abs(yaw) > abs(prev) and yaw * prev >= 0.0:
            rise = max(abs(prev), legs_together) + s.yaw_accel_rad_s2 * dt
            if abs(yaw) > rise:
                yaw = math.copysign(rise, yaw)
        self._yaw = yaw
        if lv > 0.0 or before > 0.0:
            toe = 0.0
            if lv != before and abs(rolling) > 0.05:
                lateral = 0.5 * spread * (lv - before) / dt
                toe = min(max(math.atan(lateral / rolling), -s.toe_max_rad), s.toe_max_rad)
            cached = self._pose
            if cached is not None and cached[0] is pose and cached[1] == lv and cached[2] == toe:
                pose = cached[3]  # the same object: the legs' IK targets are not remade
            else:
                height = pose.base_height_m + (min(pose.base_height_m, s.height_m) - pose.base_height_m) * smooth
                formed = replace(pose, base_height_m=height, leg_split_m=pose.leg_split_m + spread * lv,
                                 wheel_toe_rad=pose.wheel_toe_rad + toe)
                self._pose, pose = (pose, lv, toe, formed), formed
        return yaw, pose, abs(yaw) < abs(yaw_rate_rad_s) - 1e-9


__all__ = ["TurnGeometry", "TurnPosture", "TurnSettings"]
